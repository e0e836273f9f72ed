"""Federated algorithms as pure functions over stacked parameters.

A model's parameters for S silos are one dict `name -> Tensor (S, *shape)`: entry `[i]` is
silo i's copy. Every algorithm here is a few lines over such dicts; the transports (the
in-process simulator, Flower, torch.distributed) only move tensors and never appear here.

- layout: `stack_states` / `unstack_state`, `broadcast`, and `flatten` / `unflatten` (all
  floating-point entries in one contiguous `(S, P)` buffer: what a transport sends, and what a silo mixes
  with `mix_one`);
- server-based FL (SFL): `fedavg` (`eq:aggr_model`, with participation λ_i ∈ {0, 1} and optional
  data-size weights), `fedavg_round`, and FedProx's proximal term (`fedprox_gradient`,
  `fedprox_penalty`);
- decentralised FL (DFL): `mix` (gossip θ_i ← Σ_j A_ij θ_j per stacked entry: neighbour by neighbour for a sparse
  A, one matmul for a dense one) and `dpasgd_should_mix`, the
  schedule of DPASGD (`eq:skipbatch_DFL`); `consensus_distance` measures how far silos disagree;
- who takes part in a round: `draw_availability` (each silo up independently) and
  `mask_consensus` (A restricted to the silos present: absent rows e_i, present rows renormalised);
- `StackedSGD`, `StackedAdam`, `StackedRMSprop`: element-wise optimisers over stacked tensors,
  exactly one torch.optim optimiser (defaults: no nesterov/amsgrad/centered) per silo.

Integer (and bool) entries, e.g. BatchNorm's `num_batches_tracked`, are counters, not weights:
they are never averaged or mixed. `mix` keeps each silo's own value; `fedavg` takes the maximum
over the participating silos (the most-trained counter, which is what a restarted BatchNorm
would use for its momentum schedule).

Devices: every function works on the device its stacked tensors are on (the CPU or one GPU) and returns
its result there; the small control tensors (weights, participation, consensus matrices: float64 or
bool on the CPU) are moved and cast where they meet the parameters. The stacked optimisers keep their
buffers on the parameters' device, and Adam's per-silo step counters on the CPU, as torch.optim does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

StackedState = dict[str, Tensor]  # name -> (S, *shape)


# ---------------------------------------------------------------------------------------------
# layout: stacking, broadcasting, one flat buffer
# ---------------------------------------------------------------------------------------------

def stack_states(states: list[dict[str, Tensor]]) -> StackedState:
    """Stack S per-silo state dicts (same names and shapes) into `name -> (S, *shape)`."""
    if not states:
        raise ValueError("stack_states needs at least one state dict, got an empty list")
    names = list(states[0])
    for i, state in enumerate(states[1:], start=1):
        if list(state) != names:
            missing, extra = set(names) - set(state), set(state) - set(names)
            raise ValueError(f"state {i} has different entries than state 0: missing {sorted(missing)}, "
                             f"extra {sorted(extra)}")
    stacked = {}
    for name in names:
        shapes = {tuple(state[name].shape) for state in states}
        if len(shapes) != 1:
            raise ValueError(f"entry {name!r} has different shapes across states: {sorted(shapes)}")
        stacked[name] = torch.stack([state[name].detach() for state in states])
    return stacked


def unstack_state(stacked: StackedState, silo: int) -> dict[str, Tensor]:
    """Silo `silo`'s own state dict `name -> (*shape)` (a copy, safe to load into a module)."""
    return {name: value[silo].clone() for name, value in stacked.items()}


def n_silos_of(stacked: StackedState) -> int:
    """S, the leading dimension shared by every entry."""
    sizes = {value.shape[0] for value in stacked.values()}
    if len(sizes) != 1:
        raise ValueError(f"stacked entries disagree on the number of silos: {sorted(sizes)}")
    return sizes.pop()


def broadcast(global_state: dict[str, Tensor], n_silos: int) -> StackedState:
    """Every silo gets its own copy of `global_state`: `name -> (n_silos, *shape)`.

    Copies, not an `expand` view: optimisers update silos in place and must not alias them.
    """
    return {name: value.detach().unsqueeze(0).repeat(n_silos, *([1] * value.dim()))
            for name, value in global_state.items()}


def _is_mixable(value: Tensor) -> bool:
    return value.is_floating_point() or value.is_complex()


@dataclass(frozen=True)
class FlatField:
    """Where one floating-point entry lives in the flat buffer: columns `[offset, offset + numel)`."""

    name: str
    shape: tuple[int, ...]  # per silo, without the leading S
    dtype: torch.dtype
    offset: int
    numel: int


@dataclass(frozen=True)
class FlatSpec:
    """How to turn a `(S, P)` buffer back into a stacked state.

    fields: the floating-point entries, in buffer order.
    kept:   the entries that are not mixed (integer/bool buffers), stacked `(S, *shape)`, as they
            were when flattened; `unflatten` returns them unchanged (silo-wise).
    names:  every entry's name, in the original dict order.
    """

    fields: tuple[FlatField, ...]
    kept: dict[str, Tensor]
    names: tuple[str, ...]

    @property
    def numel(self) -> int:
        """P, the number of columns of the flat buffer."""
        return sum(f.numel for f in self.fields)


def flatten(stacked: StackedState) -> tuple[Tensor, FlatSpec]:
    """All floating-point entries as one contiguous buffer `(S, P)`, plus the spec to undo it.

    The buffer's dtype is the promotion of the entries' dtypes (float32 for a float32 model);
    integer/bool entries are not in the buffer but carried silo-wise in `spec.kept`.
    """
    n = n_silos_of(stacked)
    fields, columns, kept, offset = [], [], {}, 0
    for name, value in stacked.items():
        if not _is_mixable(value):
            kept[name] = value
            continue
        numel = value[0].numel() if n else 0
        fields.append(FlatField(name, tuple(value.shape[1:]), value.dtype, offset, numel))
        columns.append(value.reshape(n, numel))
        offset += numel
    if columns:
        dtype = columns[0].dtype
        for column in columns[1:]:
            dtype = torch.promote_types(dtype, column.dtype)
        flat = torch.cat([column.to(dtype) for column in columns], dim=1)
    else:
        flat = torch.zeros(n, 0, device=next(iter(stacked.values())).device if stacked else None)
    return flat, FlatSpec(tuple(fields), kept, tuple(stacked))


def unflatten(flat: Tensor, spec: FlatSpec) -> StackedState:
    """Inverse of `flatten`: `(S, P)` -> `name -> (S, *shape)`, each entry in its own dtype."""
    if flat.dim() != 2 or flat.shape[1] != spec.numel:
        raise ValueError(f"flat buffer must have shape (S, {spec.numel}), got {tuple(flat.shape)}")
    n = flat.shape[0]
    out = {f.name: flat[:, f.offset:f.offset + f.numel].reshape(n, *f.shape).to(f.dtype)
           for f in spec.fields}
    out.update(spec.kept)
    return {name: out[name] for name in spec.names}


# ---------------------------------------------------------------------------------------------
# server-based FL: FedAvg (eq:aggr_model) and FedProx
# ---------------------------------------------------------------------------------------------

def aggregation_coefficients(n_silos: int, weights: Tensor | None = None,
                             participation: Tensor | None = None) -> Tensor:
    """c_i = λ_i w_i / Σ_j λ_j w_j, `(S,)` float64; raises ValueError if no silo contributes."""
    w = torch.ones(n_silos, dtype=torch.float64) if weights is None else torch.as_tensor(weights).double()
    lam = torch.ones(n_silos, dtype=torch.bool) if participation is None else torch.as_tensor(participation).bool()
    if w.shape != (n_silos,) or lam.shape != (n_silos,):
        raise ValueError(f"weights and participation must have shape ({n_silos},), "
                         f"got {tuple(w.shape)} and {tuple(lam.shape)}")
    if not torch.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"weights must be finite and non-negative, got {w.tolist()}")
    c = torch.where(lam, w, torch.zeros_like(w))
    total = c.sum()
    if total <= 0:
        raise ValueError("no silo contributes to the aggregate: participation is all-zero "
                         f"({lam.int().tolist()}) or the participating silos' weights are zero")
    return c / total


def fedavg(stacked: StackedState, weights: Tensor | None = None,
           participation: Tensor | None = None) -> dict[str, Tensor]:
    """The global model θ = Σ_i λ_i w_i θ_i / Σ_i λ_i w_i (`eq:aggr_model`): `name -> (*shape)`.

    weights:       `(S,)` non-negative, e.g. each silo's number of samples; None = equal (the paper).
    participation: `(S,)` bool λ_i; None = every silo. Non-participating silos are dropped before
                   the sum, so their values (even NaN) have no influence; so are silos of weight 0.
    Integer/bool entries: the maximum over the contributing silos.
    """
    n = n_silos_of(stacked)
    c = aggregation_coefficients(n, weights, participation)
    index = torch.nonzero(c > 0).squeeze(1)  # drop silos with λ_i w_i = 0 before summing: 0 · NaN is NaN
    c = c[index]
    out = {}
    for name, value in stacked.items():
        chosen = value[index.to(value.device)]
        if _is_mixable(value):
            out[name] = torch.tensordot(c.to(dtype=value.dtype, device=value.device), chosen, dims=1)  # (k,)·(k, ...)
        else:
            out[name] = chosen.amax(dim=0)
    return out


def robust_average(stacked: StackedState, participation: Tensor | None = None, *, method: str = "median",
                   trim_fraction: float = 0.1) -> dict[str, Tensor]:
    """A global model `name -> (*shape)` that a few poisoned silos cannot drag: coordinate by coordinate
    over the k participating silos, the median (the mean of the two middle values for even k; robust
    to ⌊(k−1)/2⌋ arbitrary silos) or the trimmed mean (the mean after dropping the t = ⌊trim_fraction·k⌋
    lowest and highest values; robust to t). Silos are unweighted. Integer/bool entries: the maximum."""
    n = n_silos_of(stacked)
    lam = torch.ones(n, dtype=torch.bool) if participation is None else torch.as_tensor(participation).bool()
    index = torch.nonzero(lam).squeeze(1)
    k = len(index)
    if k == 0:
        raise ValueError("no silo contributes to the aggregate: participation is all-zero")
    if method not in ("median", "trimmed_mean"):
        raise ValueError(f"method must be median or trimmed_mean, got {method!r}")
    trim = int(math.floor(trim_fraction * k)) if method == "trimmed_mean" else 0
    if k - 2 * trim < 1:
        raise ValueError(f"trim_fraction {trim_fraction} drops every one of the {k} silos")
    out = {}
    for name, value in stacked.items():
        chosen = value[index.to(value.device)]
        if not _is_mixable(value):
            out[name] = chosen.amax(dim=0)
        elif method == "median":
            ordered = chosen.sort(dim=0).values
            out[name] = (ordered[(k - 1) // 2] + ordered[k // 2]) / 2
        else:
            out[name] = chosen.sort(dim=0).values[trim:k - trim].mean(dim=0)
    return out


def draw_participation(rng: np.random.Generator, n_silos: int, fraction: float) -> Tensor:
    """λ (n_silos,) bool for one SFL round: max(1, round(fraction · n_silos)) silos drawn from `rng`
    without replacement (the simulator and the Flower server both draw it this way)."""
    k = max(1, round(fraction * n_silos))
    participation = torch.zeros(n_silos, dtype=torch.bool)
    participation[torch.from_numpy(rng.choice(n_silos, size=k, replace=False))] = True
    return participation


def draw_availability(rng: np.random.Generator, n_silos: int, probability: float) -> Tensor:
    """up (n_silos,) bool: each silo is up independently with `probability`, from ONE `rng.random(n_silos)`
    draw; at probability 1 nothing is drawn, so a run where every silo is always up draws what it drew before."""
    if not 0 < probability <= 1:
        raise ValueError(f"availability probability must be in (0, 1], got {probability}")
    if probability == 1:
        return torch.ones(n_silos, dtype=torch.bool)
    return torch.from_numpy(rng.random(n_silos) < probability)


def fedavg_round(stacked: StackedState, weights: Tensor | None = None,
                 participation: Tensor | None = None) -> StackedState:
    """One server round: aggregate with `fedavg`, then send the global model to EVERY silo.

    Non-participating silos also receive the new global model (standard FedAvg: a silo that
    skipped a round restarts from the current global model next time), but have no influence on it.
    """
    return broadcast(fedavg(stacked, weights, participation), n_silos_of(stacked))


def _prox_pairs(params: dict[str, Tensor], global_params: dict[str, Tensor]):
    for name, value in params.items():
        if not _is_mixable(value):
            continue
        if name not in global_params:
            raise ValueError(f"global_params has no entry {name!r}")
        yield name, value, global_params[name].detach()


def fedprox_gradient(params: dict[str, Tensor], global_params: dict[str, Tensor],
                     mu: float) -> dict[str, Tensor]:
    """∇ of FedProx's proximal term: μ (θ − θ_global), to add to the local gradient.

    `params` may be one silo's `(*shape)` or stacked `(S, *shape)`; `global_params` is `(*shape)`
    (broadcast over silos) or the same shape as `params`. Integer entries are skipped.
    """
    return {name: mu * (value.detach() - g) for name, value, g in _prox_pairs(params, global_params)}


def fedprox_penalty(params: dict[str, Tensor], global_params: dict[str, Tensor], mu: float) -> Tensor:
    """FedProx's proximal term μ/2 ||θ − θ_global||², a differentiable scalar.

    With stacked `params` it is the sum of the silos' penalties, so its gradient with respect to
    silo i's parameters is silo i's own `fedprox_gradient`.
    """
    terms = [((value - g) ** 2).sum() for _, value, g in _prox_pairs(params, global_params)]
    device = next(iter(params.values())).device if params else None
    total = torch.stack(terms).sum() if terms else torch.zeros((), device=device)
    return 0.5 * mu * total


# ---------------------------------------------------------------------------------------------
# decentralised FL: gossip mixing and DPASGD (eq:skipbatch_DFL)
# ---------------------------------------------------------------------------------------------

MIX_METHODS = ("auto", "neighbours", "matmul")


def mix(stacked: StackedState, A: Tensor, method: str = "auto") -> StackedState:
    """Gossip: θ_i ← Σ_j A_ij θ_j for every silo, per floating-point entry `θ (S, numel)`.

    A's row i holds silo i's weights over its in-neighbours and itself (zero elsewhere); a silo
    with no in-neighbour has row e_i and keeps its model, which is `eq:skipbatch_DFL`'s
    `|N_i^+| > 1` condition. Integer/bool entries keep each silo's own value, and an entry every silo holds
    alike (`held_alike`: the steering statistics, frozen weights, or one tensor broadcast to every silo) is
    returned as it is: a row-stochastic A leaves it unchanged, but in floating point its weighted sum would
    round it a little every round (0.1 mixed over 11 silos is not 0.1). Each entry is mixed in its own dtype
    (A cast to it), without first copying every parameter into `flatten`'s `(S, P)` buffer.

    method (`mix_method`): "neighbours" sums each row's non-zeros neighbour by neighbour (`neighbour_slots`,
    `mix_by_neighbours`), "matmul" takes one matmul `A @ θ` per entry, "auto" the first for a sparse A over
    many silos (a ring, a tree or a matching over Exodus's 79) and the second otherwise (a few silos, a star's
    hub, the complete overlay). The same sums over the same non-zeros (the matmul adds the zeros too and may
    order the terms otherwise, so the two agree to rounding); at 79 silos on a ring the neighbour sums are
    3-4x the matmul's speed.
    """
    n = n_silos_of(stacked)
    if tuple(A.shape) != (n, n):
        raise ValueError(f"consensus matrix must have shape ({n}, {n}) for {n} silos, got {tuple(A.shape)}")
    slots = neighbour_slots(A) if mix_method(A, method) == "neighbours" else None
    mixed, cast = {}, {}
    for name, value in stacked.items():
        if not _is_mixable(value) or held_alike(value):
            mixed[name] = value
            continue
        key = (value.dtype, value.device)
        if key not in cast:
            cast[key] = (A.to(dtype=value.dtype, device=value.device) if slots is None else
                         (slots[0].to(value.device), slots[1].to(dtype=value.dtype, device=value.device)))
        rows = value.reshape(n, -1)
        if slots is None:
            mixed[name] = (cast[key] @ rows).reshape(value.shape)
        else:
            mixed[name] = mix_by_neighbours(rows, *cast[key]).reshape(value.shape)
    return mixed


# "auto" mixes neighbour by neighbour when no row of A has more than S / this many non-zeros. Measured (2
# threads, the paper-size head: 1.26 M parameters per silo; `mix` neighbours / matmul): a ring (2 non-zeros a
# row) 0.78x at 11 silos, 0.98x at 22, 1.18x at 32, 3.81x at 79; 3 non-zeros a row 0.93x at 32, 3.04x at 79.
SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR = 12
# Columns of (S, P) mixed per pass on the CPU: S x columns = MIX_BLOCK_ELEMENTS elements (4 MiB of float32), so
# each neighbour's row of the block is read from the cache, not from memory (1.9x over whole rows at 79 silos).
MIX_BLOCK_ELEMENTS = 1 << 20


def mix_method(A: Tensor, method: str = "auto") -> str:
    """The way `mix` sums with A (S, S): `method` itself unless "auto", which is "neighbours" when no row has
    more than S / `SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR` non-zeros and "matmul" otherwise."""
    if method not in MIX_METHODS:
        raise ValueError(f"mix method: {method!r} is not one of {list(MIX_METHODS)}")
    if method != "auto":
        return method
    n = A.shape[0]
    longest = int((torch.as_tensor(A) != 0).sum(dim=1).max()) if n else 0
    return "neighbours" if longest * SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR <= n else "matmul"


def neighbour_slots(A: Tensor) -> tuple[Tensor, Tensor]:
    """A (S, S) as slots: `index (S, k)` int64 and `weight (S, k)` float64 (CPU), row i's non-zeros A_ij in
    increasing j, padded to the longest row's k with (i, 0.0); an all-zero row gets one slot (i, 0.0)."""
    A = torch.as_tensor(A).detach().to("cpu", torch.float64)
    n = A.shape[0]
    nonzero = A != 0
    k = max(1, int(nonzero.sum(dim=1).max())) if n else 1
    # a stable sort puts each row's non-zero columns first, in increasing column order
    order = torch.sort((~nonzero).to(torch.int8), dim=1, stable=True).indices[:, :k]
    present = torch.gather(nonzero, 1, order)
    index = torch.where(present, order, torch.arange(n)[:, None].expand(n, k))
    weight = torch.where(present, torch.gather(A, 1, order), torch.zeros((), dtype=torch.float64))
    return index, weight


def mix_by_neighbours(rows: Tensor, index: Tensor, weight: Tensor) -> Tensor:
    """out_i = Σ_k weight[i, k] rows[index[i, k]], the slots summed in order (`neighbour_slots`).

    rows: `(S, P)`; index `(S, k)` int64 and weight `(S, k)` in rows' dtype, on rows' device. Returns
    `(S, P)`. On the CPU in blocks of columns (`MIX_BLOCK_ELEMENTS`), whole rows on a GPU."""
    n, columns = rows.shape
    out = torch.empty((n, columns), dtype=rows.dtype, device=rows.device)
    step = max(1, MIX_BLOCK_ELEMENTS // max(n, 1)) if rows.device.type == "cpu" else max(columns, 1)
    for start in range(0, columns, step):
        block, total = rows[:, start:start + step], out[:, start:start + step]
        torch.mul(block.index_select(0, index[:, 0]), weight[:, :1], out=total)
        for slot in range(1, index.shape[1]):
            total.addcmul_(block.index_select(0, index[:, slot]), weight[:, slot:slot + 1])
    return out


def held_alike(value: Tensor) -> bool:
    """Whether every silo holds the same tensor: `value (S, ...)` broadcast over the silos (stride 0) or with
    equal rows. A few leading elements are compared first, so an entry that differs (any trained weight) costs
    almost nothing to reject."""
    n = value.shape[0]
    if n < 2 or value.stride(0) == 0 or value[0].numel() == 0:
        return True
    if value.device.type == "meta":  # no values to compare (the device checks run the algorithms on it)
        return False
    rows = value.reshape(n, -1)
    probe = rows[:, :8]
    return bool((probe == probe[:1]).all()) and bool((rows == rows[:1]).all())


def mask_consensus(A: Tensor, present: Tensor) -> Tensor:
    """A (S, S) restricted to the silos `present` (S,) bool this round, float64 (S, S).

    An absent silo neither sends nor mixes: its row is e_i (it keeps its model) and no present row
    weighs it. A present silo's row is renormalised over its present in-neighbours and itself
    (a row that lost no weight is A's row, bit for bit); a present silo with no present in-neighbour
    (or whose present weights do not sum to a positive number) keeps its own model, row e_i. With
    every silo present this is A itself. For a non-negative A the result is row-stochastic.
    """
    A = torch.as_tensor(A, dtype=torch.float64)
    present = torch.as_tensor(present, dtype=torch.bool)
    n = A.shape[0]
    if tuple(A.shape) != (n, n) or tuple(present.shape) != (n,):
        raise ValueError(f"mask_consensus needs A (S, S) and present (S,), got {tuple(A.shape)} and "
                         f"{tuple(present.shape)}")
    if bool(present.all()):
        return A
    keep = present[:, None] & present[None, :]  # (S, S): weight of j in i's row kept iff both are present
    masked = torch.where(keep, A, torch.zeros_like(A))
    lost = ((A != 0) & ~keep).any(dim=1)  # (S,) rows that lost a weight
    total = masked.sum(dim=1, keepdim=True)  # (S, 1)
    others = ((masked != 0) & ~torch.eye(n, dtype=torch.bool)).any(dim=1)  # a present in-neighbour is left
    renormalised = torch.where(lost[:, None], masked / torch.where(total > 0, total, torch.ones_like(total)), A)
    alone = ~present | ~others | (total.squeeze(1) <= 0)
    return torch.where(alone[:, None], torch.eye(n, dtype=torch.float64), renormalised)


def mix_one(buffers: dict[int, Tensor], weights: Tensor) -> Tensor:
    """One silo's gossip step alone, from the flat buffers it holds: Σ_j weights[j] x_j.

    buffers: silo j -> its flat buffer `(P,)` (`flatten`'s row j), for every j with weights[j] ≠ 0
             (the silo itself and its in-neighbours); weights: the silo's row of A, `(S,)`.
    The weights are cast to the buffers' dtype, as `mix` does, so the result is `mix`'s row i up to
    the summation order of the matmul (and to the rounding of an entry every silo holds alike, which `mix`
    leaves as it is and a silo, seeing only its neighbours, mixes). Returns `(P,)`.
    """
    needed = torch.nonzero(torch.as_tensor(weights) != 0).squeeze(1).tolist()
    missing = sorted(set(needed) - set(buffers))
    if missing:
        raise ValueError(f"mix_one needs the buffers of silos {missing} (non-zero weights), got {sorted(buffers)}")
    if not needed:
        raise ValueError("mix_one: the consensus row is all-zero; a silo's row of A must sum to 1")
    rows = torch.stack([buffers[j] for j in needed])  # (k, P)
    return torch.as_tensor(weights)[needed].to(dtype=rows.dtype, device=rows.device) @ rows


def dpasgd_should_mix(step: int, local_steps: int) -> bool:
    """Whether DPASGD's iteration `step` is a mixing step (`eq:skipbatch_DFL`).

    Indexing: iteration k maps θ(k) to θ(k+1); a run counts iterations k = 1, 2, 3, ... (θ(1) is
    the initial model). Iteration k mixes iff k ≡ 0 (mod u + 1), and k = 0 never mixes. So with
    u = `local_steps`: iterations 1..u are local SGD steps, u+1 mixes, u+2..2u+1 are local, 2u+2
    mixes, ...: exactly u local steps, then one mixing step.
    """
    if local_steps < 1:
        raise ValueError(f"local_steps (u) must be >= 1, got {local_steps}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return step > 0 and step % (local_steps + 1) == 0


def consensus_distance(stacked: StackedState) -> float:
    """(1/S) Σ_i ||θ_i − θ̄||², θ̄ = (1/S) Σ_i θ_i the unweighted mean over silos.

    The norm is the Euclidean norm over all floating-point entries together (the flat buffer);
    integer entries are ignored. Computed in float64. 0 iff all silos hold the same model.
    """
    flat, _ = flatten(stacked)
    flat = flat.detach().double()
    return float(((flat - flat.mean(dim=0, keepdim=True)) ** 2).sum(dim=1).mean())


# ---------------------------------------------------------------------------------------------
# stacked optimisers: one torch.optim optimiser per silo, element-wise over (S, ...) tensors
# ---------------------------------------------------------------------------------------------

def _on(rows: Tensor, like: Tensor) -> Tensor:
    """`rows` (k,) int64 on `like`'s device, to index its leading dimension."""
    return rows.to(like.device)


# On the CPU the optimisers update each stacked tensor a block of silos at a time, about 1 MiB of fp32 per
# block: every element-wise pass then reads what the previous one wrote from the cache, not from memory. One
# pass per operation over a whole (79, 1024, 256) tensor streams 83 MB through memory five or six times; a
# step of the batched engine's RMSprop on 79 paper-size heads took 3.9x longer that way (docs/benchmarks.md).
# On a GPU a block is the whole tensor (more, smaller kernels would only add launches).
CPU_BLOCK_ELEMENTS = 1 << 18


def silo_blocks(tensor: Tensor, block_elements: int | None) -> list[slice]:
    """Slices of `tensor`'s leading (silo) dimension, each at most `block_elements` elements (but at least one
    silo), covering it in order; one slice of every silo for block_elements None."""
    n = tensor.shape[0]
    per_silo = max(1, tensor[0].numel()) if n else 1
    rows = n if block_elements is None else max(1, block_elements // per_silo)
    return [slice(start, min(start + rows, n)) for start in range(0, n, rows)] or [slice(0, 0)]


class StackedOptimizer:
    """Common state handling: `self.state[buffer][param_name] -> (S, *shape)` plus a step counter.

    lr: a float, or a `(S,)` tensor for one learning rate per silo. Mutable between steps (an
    adaptive learning rate just assigns `opt.lr`); it is configuration, not state, so it is not
    in `state_dict()`. block_elements: on the CPU, how many elements of a stacked tensor one block of
    the update covers (`CPU_BLOCK_ELEMENTS`; None: each tensor in one block, as on a GPU). The blocks
    change the order of memory traffic, not the arithmetic: every element gets the same operations.
    """

    buffers: tuple[str, ...] = ()
    # the class's update of one whole stacked tensor as a pure function that a compiler may fuse (`use_kernel`);
    # None where the class has none (SGD, Adam: their updates stay eager)
    kernel_fn = None

    def __init__(self, lr: float | Tensor, weight_decay: float, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        if isinstance(lr, Tensor):
            if lr.dim() != 1 or (lr < 0).any():
                raise ValueError(f"per-silo lr must be a non-negative (S,) tensor, got shape {tuple(lr.shape)}")
        elif lr < 0:
            raise ValueError(f"lr must be >= 0, got {lr}")
        if weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
        if block_elements is not None and block_elements < 1:
            raise ValueError(f"block_elements must be >= 1 (or None), got {block_elements}")
        self.lr = lr
        self.weight_decay = weight_decay
        self.block_elements = block_elements
        self._kernel = None
        self.n_steps = 0
        self.state: dict[str, dict[str, Tensor]] = {b: {} for b in self.buffers}

    def use_kernel(self, kernel) -> None:
        """Update each parameter by `kernel`, this class's `kernel_fn` compiled (train.compile = on, the batched
        engine), over its whole stacked tensor: the compiled kernel makes one pass over memory where the eager
        update makes one per operation, so the cache-sized blocks go (block_elements None). The arithmetic is
        the eager update's up to the compiler's rounding."""
        if self.kernel_fn is None:
            raise ValueError(f"{type(self).__name__} has no whole-tensor update to compile")
        self._kernel = kernel
        self.block_elements = None

    def _lr_for(self, param: Tensor, rows: slice) -> float | Tensor:
        """lr of the silos `rows`, broadcastable against their block `param (k, *shape)`: a float or
        `(k, 1, ..., 1)`."""
        if not isinstance(self.lr, Tensor):
            return self.lr
        return self.lr[rows].to(param).reshape(-1, *([1] * (param.dim() - 1)))

    def _decayed(self, param: Tensor, grad: Tensor) -> Tensor:
        # L2 weight decay folded into the gradient, as torch.optim's SGD/Adam/RMSprop do.
        return grad.add(param, alpha=self.weight_decay) if self.weight_decay else grad

    def _descend(self, param: Tensor, rows: slice, direction: Tensor, denominator: Tensor | None = None,
                 scale: float | Tensor | None = None) -> None:
        """θ ← θ − scale · direction [/ denominator] on the block `param` of silos `rows`; scale defaults to
        lr. A float scale goes through `add_` / `addcdiv_`, as torch.optim does; a per-silo one broadcasts."""
        scale = self._lr_for(param, rows) if scale is None else scale
        if isinstance(scale, Tensor):
            param.sub_(scale * (direction if denominator is None else direction / denominator))
        elif denominator is None:
            param.add_(direction, alpha=-scale)
        else:
            param.addcdiv_(direction, denominator, value=-scale)

    def step(self, params: dict[str, Tensor], grads: dict[str, Tensor | None], active: Tensor | None = None) -> None:
        """Update `params` (`(S, *shape)` each) in place from `grads`; a missing/None grad is skipped.

        active: `(S,)` bool, the silos that take this step (None: all). The others' parameters and
        optimiser state are left exactly as they were, as if their own optimiser had not been called.
        """
        self.n_steps += 1
        if isinstance(self.lr, Tensor):
            n = next(iter(params.values())).shape[0]
            if self.lr.shape[0] != n:
                raise ValueError(f"per-silo lr has {self.lr.shape[0]} entries, parameters have {n} silos")
        active = None if active is None else torch.as_tensor(active, dtype=torch.bool).cpu()
        idle = None if active is None or bool(active.all()) else ~active
        if idle is not None:
            for store in self.state.values():  # a counter saved shared by all silos (older states): one per silo
                for name, value in store.items():
                    if value.dim() == 0 and name in params:
                        store[name] = value.repeat(params[name].shape[0])
            rows = torch.nonzero(idle).squeeze(1)  # (k,) the idle silos, indexed on each tensor's own device
            kept_params = {name: param.index_select(0, _on(rows, param)) for name, param in params.items()}
            kept_state = {kind: {name: value.index_select(0, _on(rows, value)) for name, value in store.items()}
                          for kind, store in self.state.items()}
        with torch.no_grad():
            for name, param in params.items():
                grad = grads.get(name)
                if grad is None:
                    continue
                self._begin(name, param)
                grad = grad.detach()
                for block in silo_blocks(param, self.block_elements if param.device.type == "cpu" else None):
                    self._update(name, param[block], self._decayed(param[block], grad[block]), block)
            if idle is not None:  # the idle silos' rows back; a buffer created by this step starts at 0 for them
                for name, param in params.items():
                    param.index_copy_(0, _on(rows, param), kept_params[name])
                for kind, store in self.state.items():
                    for name, value in store.items():
                        if name in kept_state[kind]:
                            value.index_copy_(0, _on(rows, value), kept_state[kind][name])
                        else:
                            value.index_fill_(0, _on(rows, value), 0)

    def _begin(self, name: str, param: Tensor) -> None:
        """Before the blocks of `param`'s update: create its zero buffers (`_zero_buffers`) where missing."""
        for kind in self._zero_buffers():
            store = self.state[kind]
            if name not in store:
                store[name] = torch.zeros_like(param, memory_format=torch.contiguous_format)

    def _zero_buffers(self) -> tuple[str, ...]:
        """The buffers this configuration keeps per parameter, starting at zero."""
        return ()

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        """One step on the block `param` (k, *shape) of the silos `rows`, gradient `grad` (weight decay
        folded in); its buffers are `self.state[kind][name][rows]`."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Tensor]:
        """Tensors only (safetensors-ready): `"step"` and `"<buffer>/<param name>"` -> `(S, *shape)`."""
        out = {"step": torch.tensor(self.n_steps, dtype=torch.int64)}
        for kind, store in self.state.items():
            out.update({f"{kind}/{name}": value.clone() for name, value in store.items()})
        return out

    def to(self, device: torch.device) -> None:
        """Move the buffers to `device` (the parameters'); step counters stay on the CPU, as torch.optim's."""
        for kind, store in self.state.items():
            if kind != "step":
                for name, value in store.items():
                    store[name] = value.to(device)

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore what `state_dict()` returned (on the CPU, as saved: `to` moves it); unknown keys raise
        ValueError naming them."""
        if "step" not in state:
            raise ValueError("optimiser state has no 'step' entry")
        restored: dict[str, dict[str, Tensor]] = {b: {} for b in self.buffers}
        for key, value in state.items():
            if key == "step":
                continue
            kind, _, name = key.partition("/")
            if kind not in restored or not name:
                raise ValueError(f"unknown optimiser state key {key!r}; expected 'step' or "
                                 f"'<buffer>/<param>' with buffer in {list(self.buffers)}")
            restored[kind][name] = value.clone()
        self.n_steps = int(state["step"])
        self.state = restored


class StackedSGD(StackedOptimizer):
    """torch.optim.SGD (dampening 0, no nesterov) per silo: b ← m b + g (b₁ = g); θ ← θ − lr b."""

    buffers = ("momentum_buffer",)

    def __init__(self, lr: float | Tensor, momentum: float = 0.0, weight_decay: float = 0.0,
                 block_elements: int | None = CPU_BLOCK_ELEMENTS) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.momentum = momentum

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("momentum_buffer",) if self.momentum else ()

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        if self.momentum:  # b starts at 0, so the first step's m·0 + g is exactly g, as torch.optim's b₁ = g
            grad = self.state["momentum_buffer"][name][rows].mul_(self.momentum).add_(grad)
        self._descend(param, rows, grad)


class StackedAdam(StackedOptimizer):
    """torch.optim.Adam (L2 weight decay, no amsgrad) per silo.

    m ← β₁ m + (1−β₁) g;  v ← β₂ v + (1−β₂) g²;  θ ← θ − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)
    """

    buffers = ("exp_avg", "exp_avg_sq", "step")  # step (S,): per parameter and silo, as torch.optim.Adam counts

    def __init__(self, lr: float | Tensor = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.betas = betas
        self.eps = eps
        self._one_clock = True  # whether every silo has taken as many steps (set per parameter by `_begin`)

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("exp_avg", "exp_avg_sq")

    def _begin(self, name: str, param: Tensor) -> None:
        super()._begin(name, param)
        steps = self._silo_steps(name, param.shape[0]).add_(1)  # (S,), once per step of every silo
        # decided over all silos, not per block, so that blocks never change which arithmetic a silo gets
        self._one_clock = bool((steps == steps[0]).all())

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        beta1, beta2 = self.betas
        exp_avg = self.state["exp_avg"][name][rows]
        exp_avg_sq = self.state["exp_avg_sq"][name][rows]
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        steps = self.state["step"][name][rows]  # (k,)
        lr = self._lr_for(param, rows)
        if self._one_clock:  # every silo on the same clock: plain floats, as torch.optim
            t = int(steps[0])
            step_size = lr / (1 - beta1 ** t)
            denom = (exp_avg_sq.sqrt() / (1 - beta2 ** t) ** 0.5).add_(self.eps)
        else:  # silos that skipped steps (absent from rounds) correct with their own t
            shape = (-1, *[1] * (param.dim() - 1))
            bias1 = torch.tensor([1 - beta1 ** int(t) for t in steps], dtype=torch.float64).reshape(shape)
            bias2 = torch.tensor([(1 - beta2 ** int(t)) ** 0.5 for t in steps], dtype=torch.float64).reshape(shape)
            step_size = (lr / bias1.to(param.device)).to(param.dtype)
            denom = (exp_avg_sq.sqrt() / bias2.to(dtype=param.dtype, device=param.device)).add_(self.eps)
        self._descend(param, rows, exp_avg, denom, scale=step_size)

    def _silo_steps(self, name: str, n_silos: int) -> Tensor:
        """The (S,) step counter of parameter `name` (a state saved with one shared counter is spread to S)."""
        store = self.state["step"]
        if name not in store:
            store[name] = torch.zeros(n_silos, dtype=torch.int64)
        elif store[name].dim() == 0:
            store[name] = store[name].repeat(n_silos)
        return store[name]


def rmsprop_update(param: Tensor, grad: Tensor, square_avg: Tensor, momentum_buffer: Tensor | None, lr: Tensor,
                   alpha: float, eps: float, momentum: float) -> None:
    """One RMSprop step (torch.optim.RMSprop's, not centered) in place on stacked tensors `(S, *shape)`, written
    as one function for a compiler to fuse into a single loop (`StackedRMSprop.kernel_fn`): v ← α v + (1−α) g²;
    d = g / (√v + ε); with a momentum buffer b ← m b + d and θ ← θ − lr b, else θ ← θ − lr d. lr is a tensor
    (0-d, or `(S, 1, ..., 1)` per silo), so that a new learning rate is an input, not a recompilation."""
    square_avg.mul_(alpha).addcmul_(grad, grad, value=1 - alpha)
    avg = square_avg.sqrt().add_(eps)
    if momentum_buffer is None:
        param.sub_(lr * (grad / avg))
    else:
        param.sub_(lr * momentum_buffer.mul_(momentum).addcdiv_(grad, avg))


class StackedRMSprop(StackedOptimizer):
    """torch.optim.RMSprop (not centered) per silo: the paper's optimiser.

    v ← α v + (1−α) g²;  d = g / (√v + ε);  with momentum b ← m b + d, θ ← θ − lr b; else θ ← θ − lr d
    """

    buffers = ("square_avg", "momentum_buffer")
    kernel_fn = staticmethod(rmsprop_update)

    def __init__(self, lr: float | Tensor = 1e-2, alpha: float = 0.99, eps: float = 1e-8,
                 momentum: float = 0.0, weight_decay: float = 0.0, block_elements: int | None = CPU_BLOCK_ELEMENTS
                 ) -> None:
        super().__init__(lr, weight_decay, block_elements)
        self.alpha = alpha
        self.eps = eps
        self.momentum = momentum

    def _zero_buffers(self) -> tuple[str, ...]:
        return ("square_avg", "momentum_buffer") if self.momentum else ("square_avg",)

    def _update(self, name: str, param: Tensor, grad: Tensor, rows: slice) -> None:
        square_avg = self.state["square_avg"][name][rows]
        if self._kernel is not None:  # train.compile: the fused whole-tensor update
            lr = self._lr_for(param, rows)
            lr = lr if isinstance(lr, Tensor) else torch.tensor(lr, dtype=param.dtype, device=param.device)
            buffer = self.state["momentum_buffer"][name][rows] if self.momentum else None
            self._kernel(param, grad, square_avg, buffer, lr, self.alpha, self.eps, self.momentum)
            return
        square_avg.mul_(self.alpha).addcmul_(grad, grad, value=1 - self.alpha)
        avg = square_avg.sqrt().add_(self.eps)
        if self.momentum:
            direction = self.state["momentum_buffer"][name][rows].mul_(self.momentum).addcdiv_(grad, avg)
            self._descend(param, rows, direction)
        else:
            self._descend(param, rows, grad, avg)


OPTIMIZERS: dict[str, type[StackedOptimizer]] = {
    "sgd": StackedSGD,
    "adam": StackedAdam,
    "rmsprop": StackedRMSprop,
}
