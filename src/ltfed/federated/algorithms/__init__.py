"""Federated algorithms as pure functions over stacked parameters.

A model's parameters for S silos are one dict `name -> Tensor (S, *shape)`: entry `[i]` is silo i's copy. Every
algorithm here is a few lines over such dicts; the transports (the in-process simulator, Flower,
torch.distributed) only move tensors and never appear here. One module per concept:

- `stacking`: the layout, `stack_states` / `unstack_state`, `broadcast`, and `flatten` / `unflatten` (all
  floating-point entries in one contiguous `(S, P)` buffer: what a transport sends);
- `aggregation`, server-based FL (SFL): `fedavg` (`eq:aggr_model`, with participation λ_i ∈ {0, 1} and optional
  data-size weights), `fedavg_round`, `robust_average`, and FedProx's proximal term (`fedprox_gradient`,
  `fedprox_penalty`);
- `gossip`, decentralised FL (DFL): `mix` (θ_i ← Σ_j A_ij θ_j per stacked entry), `mix_one` (one silo's mix of
  flat buffers), `mask_consensus` (A restricted to the silos present: absent rows e_i, present rows
  renormalised), `dpasgd_should_mix` (the schedule of DPASGD, `eq:skipbatch_DFL`) and `consensus_distance`;
- `participation`: who takes part in a round, `draw_participation` (SFL) and `draw_availability`;
- `optimizers`: `StackedSGD`, `StackedAdam`, `StackedRMSprop`, one torch.optim optimiser per silo, element-wise.

Integer (and bool) entries, e.g. BatchNorm's `num_batches_tracked`, are counters, not weights: they are never
averaged or mixed. `mix` keeps each silo's own value; `fedavg` takes the maximum over the participating silos
(the most-trained counter, which is what a restarted BatchNorm would use for its momentum schedule).

Devices: every function works on the device its stacked tensors are on (the CPU or one GPU) and returns its
result there; the small control tensors (weights, participation, consensus matrices: float64 or bool on the CPU)
are moved and cast where they meet the parameters.
"""

from ltfed.federated.algorithms.aggregation import (aggregation_coefficients, fedavg, fedavg_round, fedprox_gradient,
                                                    fedprox_penalty, robust_average)
from ltfed.federated.algorithms.gossip import (MIX_METHODS, consensus_distance, dpasgd_should_mix, mask_consensus, mix,
                                               mix_method, mix_one)
from ltfed.federated.algorithms.optimizers import StackedAdam, StackedOptimizer, StackedRMSprop, StackedSGD
from ltfed.federated.algorithms.participation import draw_availability, draw_participation
from ltfed.federated.algorithms.stacking import (FlatSpec, StackedState, broadcast, flatten, n_silos_of,
                                                 stack_states, unflatten, unstack_state)

__all__ = [
    "MIX_METHODS", "FlatSpec", "StackedAdam", "StackedOptimizer", "StackedRMSprop", "StackedSGD", "StackedState",
    "aggregation_coefficients", "broadcast", "consensus_distance", "dpasgd_should_mix", "draw_availability",
    "draw_participation", "fedavg", "fedavg_round", "fedprox_gradient", "fedprox_penalty", "flatten",
    "mask_consensus", "mix", "mix_method", "mix_one", "n_silos_of", "robust_average", "stack_states", "unflatten",
    "unstack_state",
]
