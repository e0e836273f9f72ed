"""`FederationConfig`: how silos train together (the `[federation]` section of a run's config).

`ltfed.train.loop.TrainConfig` still sets the optimiser, learning rate and batch shape; each
silo's share of it is `ltfed.federated.silo.silo_train_config`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ltfed.checks import check_at_least, check_between, check_choice, check_positive
from ltfed.errors import ConfigError
from ltfed.federated.partition import GIVEN, PARTITION_SCHEMES

SCENARIOS = ("cll", "sfl", "dfl")
LR_SCALINGS = ("auto", "none")
TRANSPORTS = ("simulator", "distributed")
SFL_ALGORITHMS = ("fedavg", "fedprox")
AGGREGATIONS = ("mean", "median", "trimmed_mean")
MODEL_SELECTIONS = ("best_val", "best_drive", "last")
ENGINES = ("auto", "loop", "batched")
BACKENDS = ("auto", "gloo", "nccl")


@dataclass(frozen=True)
class MonitorConfig:
    """`federation.monitor.*`: what a run watches, keeps and returns. Changing it never changes what a
    silo trains, so a resumed run may change it."""

    eval_every: int = 1  # rounds between evaluations of the global model (validation and test)
    # which global model a run returns: "best_val" (the evaluated round with the lowest validation RMSE,
    # pooled over the validation episodes; in a real federation each silo scores its own and reports
    # sums) | "best_drive" (the fewest interventions per km driving the validation episodes of a world to
    # drive in, the embedded world; ties by validation RMSE) | "last" (the final round's)
    model_selection: str = "best_val"
    checkpoint_every: int = 5  # rounds between resumable states (0: none)

    def __post_init__(self) -> None:
        check_at_least("federation.monitor.eval_every", self.eval_every, 1)
        check_choice("federation.monitor.model_selection", self.model_selection, MODEL_SELECTIONS)
        check_at_least("federation.monitor.checkpoint_every", self.checkpoint_every, 0, note="(0: none)")


@dataclass(frozen=True)
class TransportConfig:
    """`federation.transport.*`: where the rounds run and how parameters travel. Every transport runs
    the same rounds (`ltfed.federated.rounds`), so this never changes the result."""

    # simulator (every silo in this process) | distributed (DFL, one torchrun rank per silo,
    # ltfed.federated.distributed); SFL on Flower has its own apps (ltfed.federated.flower)
    kind: str = "simulator"
    timeout_s: float = 300.0  # distributed: the bound on every exchange and on joining
    backend: str = "auto"  # distributed: auto (gloo; nccl with a GPU per rank) | gloo | nccl
    # distributed: torch.distributed has no authentication or encryption, so a rendezvous address other
    # than loopback is refused unless the ranks are inside a private network (docs/distributed.md "Security")
    private_network: bool = False
    # distributed: a rank that has not finished its local steps within timeout_s of rank 0 is dropped from the
    # round and from the rest of the run (the others mix over who is left) instead of ending the run
    drop_silent: bool = False

    def __post_init__(self) -> None:
        check_choice("federation.transport.kind", self.kind, TRANSPORTS)
        check_positive("federation.transport.timeout_s", self.timeout_s, unit="seconds")
        check_choice("federation.transport.backend", self.backend, BACKENDS)


@dataclass(frozen=True)
class CostConfig:
    """`federation.cost.*`: the inputs of the cycle-time model (Marfoq et al.; `ltfed.federated.cycle_time`).
    None: the model's real size, and a local step timed on this machine."""

    model_bits: float | None = None
    compute_ms: float | None = None

    def __post_init__(self) -> None:
        if self.model_bits is not None:
            check_positive("federation.cost.model_bits", self.model_bits)
        if self.compute_ms is not None:
            check_between("federation.cost.compute_ms", self.compute_ms, 0, float("inf"))


@dataclass(frozen=True)
class AvailabilityConfig:
    """`federation.availability.*`: which silos take part in a round: those up (a probability, or a trace
    of who is up when) that also finish before the round's deadline (stragglers: per-silo compute times
    in the cycle-time model, `ltfed.federated.cycle_time.Stragglers`). An absent silo, in DFL, neither
    trains nor mixes (it keeps its model; present silos renormalise their row of A over the present
    in-neighbours); in SFL the server averages only who answered. It decides the parameters a run ends
    with, so it is part of `algorithm_keys`. The defaults (every silo, every round) draw nothing: a run
    ends with exactly the parameters it had before this section existed."""

    probability: float = 1.0  # each silo is up in each round independently with this probability
    # a CSV of who is up when: one line per round, one 0/1 column per silo ("1,0,1,...", '#' comments);
    # a run longer than the trace starts it again from its first line. Set it or `probability`, not both
    trace: str = ""
    deadline_ms: float = 0.0  # the round's deadline: a silo whose computation + upload ends later is dropped (0: none)
    # sigma of the lognormal factor exp(sigma z), z ~ N(0, 1) drawn per silo and round, on the compute time (0: fixed)
    compute_spread: float = 0.0
    # one local step per silo in ms, e.g. as measured on each site (empty: federation.cost.compute_ms for all)
    silo_compute_ms: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        check_between("federation.availability.probability", self.probability, 0, 1, include_low=False,
                      include_high=True)
        if self.trace and self.probability != 1:
            raise ConfigError("federation.availability: set trace (who is up when) or probability, not both")
        check_between("federation.availability.deadline_ms", self.deadline_ms, 0, float("inf"))
        check_between("federation.availability.compute_spread", self.compute_spread, 0, float("inf"))
        for i, ms in enumerate(self.silo_compute_ms):
            check_positive(f"federation.availability.silo_compute_ms[{i}]", ms, unit="ms")

    @property
    def drops_silos(self) -> bool:
        """Whether some silo may be absent from a round."""
        return self.probability < 1 or bool(self.trace) or self.deadline_ms > 0


@dataclass(frozen=True)
class SFLConfig:
    """Server-based FL's algorithm (`federation.scenario = sfl`): how the server anchors and combines the silos."""

    algorithm: str = "fedavg"  # fedavg | fedprox (a proximal term towards the server's model)
    fedprox_mu: float = 0.01  # algorithm = fedprox: the proximal term's weight
    weight_by_data: bool = False  # weight silos by their number of frames (the paper: equal)
    # how the server combines the silos: mean (FedAvg, the paper) | median | trimmed_mean (coordinate-wise,
    # unweighted: robust to a few vehicles sending poisoned parameters; `algorithms.robust_average`)
    aggregation: str = "mean"
    trim_fraction: float = 0.1  # trimmed_mean: the fraction of silos dropped at each end, per coordinate

    def __post_init__(self) -> None:
        check_choice("federation.sfl.algorithm", self.algorithm, SFL_ALGORITHMS)
        check_at_least("federation.sfl.fedprox_mu", self.fedprox_mu, 0)
        check_choice("federation.sfl.aggregation", self.aggregation, AGGREGATIONS)
        check_between("federation.sfl.trim_fraction", self.trim_fraction, 0, 0.5, include_low=True,
                      include_high=False)
        if self.aggregation != "mean" and self.weight_by_data:
            raise ConfigError(f"federation.sfl.aggregation = {self.aggregation} weighs every silo alike: set "
                              f"federation.sfl.weight_by_data = false, or federation.sfl.aggregation = mean")


@dataclass(frozen=True)
class DFLConfig:
    """Decentralised FL's gossip (`federation.scenario = dfl`): which silos exchange with which."""

    overlay: str = "ring"  # ring | mst | mbst | matcha | complete | star (`ltfed.federated.overlays`)


@dataclass(frozen=True)
class FederationConfig:
    """How silos train together. `train` (TrainConfig) still sets the optimiser, lr and batch shape.

    The top-level keys are the algorithm: they decide the parameters a run ends with, as do the keys of one
    scenario only (`sfl`: the server's algorithm, `dfl`: the gossip's overlay) and who takes part
    (`availability`). What does not (`monitor`, `transport`, `cost`) sits in its own section."""

    # old flat keys -> their section (a run directory written before the sections is read as before)
    MOVED_KEYS: ClassVar[dict[str, str]] = {
        "eval_every": "monitor.eval_every", "model_selection": "monitor.model_selection",
        "checkpoint_every": "monitor.checkpoint_every", "timeout_s": "transport.timeout_s",
        "backend": "transport.backend", "model_bits": "cost.model_bits", "compute_ms": "cost.compute_ms",
        "transport": "transport.kind", "availability": "availability.probability",
        **{key: f"sfl.{key}" for key in ("algorithm", "fedprox_mu", "weight_by_data", "aggregation", "trim_fraction")},
        "overlay": "dfl.overlay"}

    scenario: str = "cll"  # cll (centralised: ltfed.train.loop) | sfl (server) | dfl (decentralised gossip)
    topology: str = "gaia"  # a name, a .gml path or synthetic:N (ltfed.federated.topology)
    rounds: int = 0  # communication rounds (0: the data budget of train.epochs, see `rounds_for_epochs`)
    # u: optimiser steps per silo between aggregations. On the demo world fewer, staler mixes cost more
    # accuracy than the extra communication rounds cost time (docs/federated.md "Federated learning" measures u)
    local_steps: int = 1
    # a silo's local batch, in runs (0: ceil(train.runs_per_batch / silos), so that all silos'
    # batches together are about the centralised batch); see `silo_train_config`
    silo_runs_per_batch: int = 0
    lr_scaling: str = "auto"  # auto: silo lr = train.lr * sqrt(train batch / silo batch) for rmsprop/adam | none
    partition: str = "condition"  # condition (non-IID, the paper's) | iid | dirichlet | given (the data's silos)
    dirichlet_alpha: float = 0.5  # partition = dirichlet: concentration per silo (smaller: more skewed silos)
    # fraction of silos with λ_i = 1 each round (at least one, drawn without replacement). sfl: the server
    # averages them; dfl: the others are absent that round, exactly as silos `availability` finds down
    participation: float = 1.0
    # loop (the reference) | batched (vmap over silos; frozen backbone) | auto: the same parameters either
    # way (tested), but each keeps its own resumable optimiser state
    engine: str = "auto"
    seed: int = 0  # fixes the partition, the batches of every silo and the protocol's draws
    sfl: SFLConfig = field(default_factory=SFLConfig)  # the server's algorithm (scenario = sfl)
    dfl: DFLConfig = field(default_factory=DFLConfig)  # the gossip (scenario = dfl)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    availability: AvailabilityConfig = field(default_factory=AvailabilityConfig)

    def __post_init__(self) -> None:
        check_at_least("federation.seed", self.seed, 0)
        check_choice("federation.scenario", self.scenario, SCENARIOS)
        check_choice("federation.partition", self.partition, PARTITION_SCHEMES + (GIVEN,))
        check_at_least("federation.rounds", self.rounds, 0, note="(0: from train.epochs)")
        check_at_least("federation.local_steps", self.local_steps, 1)
        check_at_least("federation.silo_runs_per_batch", self.silo_runs_per_batch, 0, note="(0: automatic)")
        check_choice("federation.lr_scaling", self.lr_scaling, LR_SCALINGS)
        check_choice("federation.engine", self.engine, ENGINES)
        check_between("federation.participation", self.participation, 0, 1, include_low=False, include_high=True)
        check_positive("federation.dirichlet_alpha", self.dirichlet_alpha)
        if self.sfl.aggregation != "mean" and self.scenario != "sfl":
            raise ConfigError(f"federation.sfl.aggregation = {self.sfl.aggregation} is how SFL's server combines the "
                              f"silos; DFL mixes with its overlay's weights: set federation.sfl.aggregation = mean")
        if self.transport.kind == "distributed" and self.scenario != "dfl":
            raise ConfigError(f"federation.transport.kind = distributed runs DFL only, not {self.scenario!r}: set "
                              "federation.scenario = dfl, or federation.transport.kind = simulator")
        if self.scenario == "dfl" and self.sfl.algorithm == "fedprox":
            raise ConfigError("federation.sfl.algorithm = fedprox is SFL's (a proximal term towards the server's "
                              "model); DFL has no global model to anchor to: set federation.sfl.algorithm = fedavg, or "
                              "federation.scenario = sfl")
        if self.availability.deadline_ms > 0 and self.cost.compute_ms is None and not self.availability.silo_compute_ms:
            raise ConfigError("federation.availability.deadline_ms drops silos by their compute time: set "
                              "federation.cost.compute_ms or federation.availability.silo_compute_ms, so that a run "
                              "does not depend on this machine's timing")

    def algorithm_keys(self) -> dict[str, Any]:
        """The config without its `monitor`, `transport` and `cost` sections, as JSON-able values: what
        every silo (rank, resumed run) must agree on."""
        values = dataclasses.asdict(self)
        return {k: v for k, v in values.items() if k not in ("monitor", "transport", "cost")}
