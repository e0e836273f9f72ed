"""The round protocol: what happens in a federated round, written once for every transport.

Per round `RoundProtocol.plan` says the learning rate, who takes part (`present`: the participation
λ, the silos up (`federation.availability`: a probability or a trace) and on time (a deadline over
the stragglers' compute times), all drawn from the federation's one rng), which consensus matrix DFL
mixes with (the overlay's A, or this round's A_t for a time-varying overlay, restricted to the
present silos by `mask_consensus`), and whether the global model is evaluated;
`proximal` gives FedProx's anchor, `combine` applies the aggregation to the silos' stacked
states (SFL `fedavg_round`, DFL `mix`: the pure functions of `ltfed.federated.algorithms`), and
`entry` builds the round's log line. `initial_model` is the one initialisation every silo
starts from.

The transports only move tensors and call this module: the in-process simulator
(`ltfed.federated.simulator`, every silo's state stacked), torch.distributed
(`ltfed.federated.distributed`, one silo per rank: it mixes its own row of `plan.matrix`) and
Flower (`ltfed.federated.flower.app`: the server combines the replies).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError, DataError
from ltfed.federated.algorithms import (StackedState, broadcast, draw_availability, draw_participation, fedavg_round,
                                        mask_consensus, mix, robust_average)
from ltfed.federated.config import FederationConfig
from ltfed.federated.cycle_time import Stragglers
from ltfed.federated.overlays import ring_over_present
from ltfed.models import ModelConfig, SteeringModel, build
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import TrainConfig, check_finite_loss, learning_rate_factor, validation_scores

if TYPE_CHECKING:
    from ltfed.federated.overlays import Overlay


def initial_model(config: ModelConfig, seed: int) -> SteeringModel:
    """The model every silo starts from (one initialisation, as in FedAvg and DPASGD): built right
    after `torch.manual_seed(seed)` (`train.seed`), so every transport and process builds the same."""
    torch.manual_seed(seed)
    return build(config)


def round_learning_rate(train: TrainConfig, fed: FederationConfig, round_index: int) -> float:
    """The learning rate of round `round_index` (0-based): the schedule over rounds × local steps."""
    return train.lr * learning_rate_factor(train, round_index * fed.local_steps, fed.rounds * fed.local_steps)


@dataclass(frozen=True)
class Proximal:
    """FedProx's proximal term (μ/2)·||θ − anchor||² on a silo's local loss: `anchor` is the global
    model's parameters (name -> tensor) at the start of the round."""

    anchor: dict[str, Tensor]
    mu: float


@dataclass(frozen=True)
class Mixing:
    """The overlay as DFL mixes with it: a fixed consensus matrix `matrix` (S, S), or `sampler(round,
    rng) -> A_t` for a time-varying overlay (MATCHA draws its matchings every round)."""

    matrix: Tensor | None = None
    sampler: Callable[[int, np.random.Generator], np.ndarray] | None = None
    # a ring's tour: with silos absent, the ring is re-formed over the present ones (`ring_over_present`)
    # instead of masking A (where a silo whose one predecessor is absent would not mix at all)
    tour: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if (self.matrix is None) == (self.sampler is None):
            raise ConfigError("Mixing takes a consensus matrix or a per-round sampler, exactly one")
        if self.matrix is not None:
            object.__setattr__(self, "matrix", torch.as_tensor(self.matrix, dtype=torch.float64).clone())

    @classmethod
    def of(cls, overlay: "Overlay") -> "Mixing":
        """An overlay's mixing: its per-round draw when it has matchings (MATCHA), else its A."""
        if overlay.matchings:
            return cls(sampler=overlay.sample_matrix)
        tour = tuple(overlay.info["tour"]) if overlay.name == "ring" and "tour" in overlay.info else None
        return cls(matrix=torch.from_numpy(overlay.A), tour=tour)

    def over_present(self, matrix: Tensor, present: Tensor) -> Tensor:
        """A_t over the present silos: the ring re-formed around the absent (with a tour), else
        `mask_consensus` (absent rows e_i, present rows renormalised over present in-neighbours)."""
        if self.tour is not None:
            return torch.from_numpy(ring_over_present(list(self.tour), present.numpy()))
        return mask_consensus(matrix, present)

    def for_round(self, round_index: int, rng: np.random.Generator) -> Tensor:
        """A_t (S, S) float64 of round `round_index` (a sampler draws from `rng`)."""
        if self.sampler is None:
            return self.matrix
        return torch.as_tensor(self.sampler(round_index, rng), dtype=torch.float64)


def read_availability_trace(path: str | Path, n_silos: int) -> np.ndarray:
    """Who is up when, from a CSV: one line per round, one 0/1 column per silo (commas or spaces; blank
    lines and '#' comments skipped). Returns (rounds, n_silos) bool; DataError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"federation.availability.trace: {path} is not a file")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"federation.availability.trace {path}: cannot read it ({error})") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        if len(text) != n_silos or any(v not in ("0", "1") for v in text):
            raise DataError(f"federation.availability.trace {path}, line {number}: expected {n_silos} values 0 or 1 "
                            f"(one per silo), got {line.strip()!r}")
        rows.append([v == "1" for v in text])
    if not rows:
        raise DataError(f"federation.availability.trace {path}: no rounds in it (one line of 0/1 per round)")
    trace = np.asarray(rows, dtype=bool)
    if not trace.any():  # a model nobody ever trains would be reported as trained
        raise DataError(f"federation.availability.trace {path}: no silo is ever up (every value is 0): no round "
                        f"would train anything")
    return trace


@dataclass(frozen=True)
class RoundPlan:
    """What round `index` (0-based; logged as `number` = index + 1) does."""

    index: int
    lr: float
    evaluates: bool  # the global model is scored (validation, test) after this round
    # SFL: λ ∩ present (S,), the silos whose models the server averages (who answered)
    participation: Tensor | None = None
    matrix: Tensor | None = None  # DFL: A_t (S, S) float64 over the present silos, the consensus matrix mixed with
    present: Tensor | None = None  # (S,) bool: the silos taking part (λ, up, on time); None: every silo
    round_ms: float | None = None  # under a deadline: this round's simulated length (ms)
    drawn: Tensor | None = None  # DFL: A_t (S, S) before its restriction to the present (`RoundProtocol.restrict`)

    @property
    def number(self) -> int:
        return self.index + 1

    @property
    def trains(self) -> Tensor | None:
        """(S,) bool: the silos that run local steps (None: all). DFL: the present ones; an absent silo
        keeps its model. SFL: all (an absent silo's update just never reaches the server, as on Flower)."""
        return self.present if self.matrix is not None else None


class RoundProtocol:
    """The rounds of one federated run (SFL or DFL), for `n_silos` silos.

    mixing: DFL's overlay (required for DFL); weights: SFL's per-silo aggregation weights (None:
    equal, the paper's); stragglers: the per-silo round times a deadline (`fed.availability.deadline_ms`)
    is checked against (required with one). All randomness of the protocol comes from one
    `default_rng(fed.seed)`, `rng`, drawn in round order and, within a round, in a fixed order: SFL's λ
    (DFL's only when participation < 1), DFL's A_t (MATCHA), who is up (probability < 1), the stragglers'
    compute times (spread > 0). Every transport draws the same, a resumed run restores it
    (`ltfed.federated.state`), and with the defaults nothing new is drawn.
    """

    def __init__(self, fed: FederationConfig, train: TrainConfig, n_silos: int, *, mixing: Mixing | None = None,
                 weights: Tensor | None = None, stragglers: Stragglers | None = None) -> None:
        if fed.scenario not in ("sfl", "dfl"):
            raise ConfigError(f"a federated round runs sfl or dfl, not {fed.scenario!r} "
                              f"(CLL: ltfed.train.loop.train_model)")
        if fed.scenario == "dfl" and mixing is None:
            raise ConfigError("federation: DFL needs a consensus matrix (an overlay)")
        if fed.rounds < 1:
            raise ConfigError("federation.rounds must be >= 1 here (0 is resolved from train.epochs by "
                              "ltfed.federated.run: rounds_for_epochs)")
        if mixing is not None and mixing.matrix is not None and tuple(mixing.matrix.shape) != (n_silos, n_silos):
            raise ConfigError(f"federation: the consensus matrix must be ({n_silos}, {n_silos}) for {n_silos} silos, "
                              f"got {tuple(mixing.matrix.shape)}")
        availability = fed.availability
        if availability.deadline_ms > 0 and stragglers is None:
            raise ConfigError("federation.availability.deadline_ms needs the silos' round times (Stragglers; "
                              "ltfed.federated.run builds them from the cycle-time model)")
        if stragglers is not None and stragglers.n_silos != n_silos:
            raise ConfigError(f"federation.availability: {stragglers.n_silos} silo compute times for {n_silos} silos")
        self.fed, self.train, self.n_silos = fed, train, n_silos
        self.mixing, self.weights = mixing, weights
        self.stragglers = stragglers if availability.deadline_ms > 0 else None
        self._trace: np.ndarray | None = None  # read on the first plan: a Flower client never plans, nor needs the file
        self.rng = np.random.default_rng(fed.seed)

    @property
    def rounds(self) -> int:
        return self.fed.rounds

    def plan(self, round_index: int) -> RoundPlan:
        """Round `round_index`'s plan; draws this round's randomness from `rng` (call once per round, in order)."""
        fed = self.fed
        evaluates = (round_index + 1) % fed.monitor.eval_every == 0 or round_index + 1 == fed.rounds
        lr = round_learning_rate(self.train, fed, round_index)
        if fed.scenario == "sfl":
            chosen = draw_participation(self.rng, self.n_silos, fed.participation)
            present, round_ms = self._present(round_index, chosen)
            answered = chosen if present is None else present
            return RoundPlan(round_index, lr, evaluates, participation=answered, present=present, round_ms=round_ms)
        chosen = draw_participation(self.rng, self.n_silos, fed.participation) if fed.participation < 1 else None
        drawn = self.mixing.for_round(round_index, self.rng)
        present, round_ms = self._present(round_index, chosen)
        matrix = drawn if present is None else self.mixing.over_present(drawn, present)
        return RoundPlan(round_index, lr, evaluates, matrix=matrix, present=present, round_ms=round_ms, drawn=drawn)

    def restrict(self, plan: RoundPlan, up: Tensor) -> RoundPlan:
        """DFL's `plan` with the silos not `up` (S,) bool also absent: a transport that lost a silo during the
        round (a torchrun rank that vanished) mixes over the rest, as if the plan had drawn it absent. Draws
        nothing; `plan` itself when every silo is up."""
        if plan.drawn is None:
            raise ValueError("RoundProtocol.restrict takes a DFL plan (one with a consensus matrix)")
        up = torch.as_tensor(up, dtype=torch.bool)
        if bool(up.all()):
            return plan
        present = up if plan.present is None else plan.present & up
        return dataclasses.replace(plan, present=present, matrix=self.mixing.over_present(plan.drawn, present))

    @property
    def drops_silos(self) -> bool:
        """Whether a silo may be absent from a round (participation < 1, availability, a deadline)."""
        return self.fed.participation < 1 or self.fed.availability.drops_silos

    def _present(self, round_index: int, chosen: Tensor | None) -> tuple[Tensor | None, float | None]:
        """(present (S,) bool or None when no silo can be absent, the round's length under a deadline):
        `chosen` (λ) ∩ up (drawn, or the trace's line) ∩ on time."""
        if not self.drops_silos:
            return None, None
        availability = self.fed.availability
        present = torch.ones(self.n_silos, dtype=torch.bool) if chosen is None else chosen.clone()
        if availability.trace:
            if self._trace is None:
                self._trace = read_availability_trace(availability.trace, self.n_silos)
            present &= torch.from_numpy(self._trace[round_index % len(self._trace)].copy())
        else:
            present &= draw_availability(self.rng, self.n_silos, availability.probability)
        round_ms = None
        if self.stragglers is not None:
            arrivals = self.stragglers.arrivals_ms(self.rng)
            present &= torch.from_numpy(arrivals <= self.stragglers.deadline_ms)
            round_ms = self.stragglers.round_ms(arrivals)
        return present, round_ms

    def proximal(self, global_model: nn.Module) -> Proximal | None:
        """FedProx's anchor for this round (a copy of the global parameters), or None (FedAvg, DFL)."""
        if self.fed.scenario != "sfl" or self.fed.sfl.algorithm != "fedprox":
            return None
        return Proximal({k: v.detach().clone() for k, v in global_model.named_parameters()}, self.fed.sfl.fedprox_mu)

    def combine(self, stacked: StackedState, plan: RoundPlan,
                previous: dict[str, Tensor] | None = None) -> StackedState:
        """The aggregation of the silos' trained states `(S, ...)`: SFL's weighted average of the silos
        that answered (or their coordinate-wise median / trimmed mean, `federation.sfl.aggregation`; every
        silo receives it), or DFL's mixing θ_i ← Σ_j A_ij θ_j with A over the present.

        previous: SFL's global model at the start of the round (name -> tensor): what every silo gets
        when nobody answered (required then; a ValueError says so)."""
        if plan.participation is not None:
            if not bool(plan.participation.any()):
                if previous is None:
                    raise ValueError(f"round {plan.number}: no silo answered, and combine was not given the global "
                                     "model the round started from (previous=)")
                return broadcast(previous, len(plan.participation))
            if self.fed.sfl.aggregation != "mean":
                robust = robust_average(stacked, plan.participation, method=self.fed.sfl.aggregation,
                                        trim_fraction=self.fed.sfl.trim_fraction)
                return broadcast(robust, len(plan.participation))
            return fedavg_round(stacked, self.weights, plan.participation)
        return mix(stacked, plan.matrix)

    def saves_state(self, completed_rounds: int) -> bool:
        """Whether the resumable state is written after `completed_rounds` rounds."""
        every = self.fed.monitor.checkpoint_every
        return every > 0 and (completed_rounds % every == 0 or completed_rounds == self.fed.rounds)

    @staticmethod
    def entry(plan: RoundPlan, losses: list[float], started: float, **metrics: Any) -> dict[str, Any]:
        """The round's log line: round number, lr, the mean training loss of the silos that trained (DFL)
        or answered (SFL; a silo that did not reports NaN; one that did and reports NaN or inf stops the
        run: `TrainingDiverged`), `metrics`, and the seconds since `started` (a `time.perf_counter()`).
        When silos may be absent: `present`, how many took part; under a deadline `round_ms`."""
        counted = plan.trains if plan.trains is not None else plan.participation  # DFL: who trained; SFL: answered
        if counted is not None and len(losses) == len(counted):  # one loss per silo: only those count
            trained = [float(v) for v, took_part in zip(losses, counted.tolist()) if took_part]
        else:
            trained = [float(v) for v in losses]
        for loss in trained:  # one line and no checkpoint once a silo diverged, on every transport
            check_finite_loss(loss, f"round {plan.number}", plan.lr)
        entry = {"round": plan.number, "lr": plan.lr, "train_loss": float(np.mean(trained)) if trained else math.nan}
        if plan.present is not None:
            entry["present"] = int(plan.present.sum())
        if plan.round_ms is not None:
            entry["round_ms"] = plan.round_ms
        return {**entry, **metrics, "seconds": time.perf_counter() - started}


class BestRound:
    """The global model of the evaluated round with the lowest validation score so far (ties: the earlier;
    the score is `ltfed.train.loop.validation_scores`'s `val_score`, kept as `val_rmse`); under
    `federation.monitor.model_selection = "best_drive"` the fewest interventions per km driving the
    validation episodes (`drive`) first, ties broken by the score."""

    def __init__(self) -> None:
        self.round, self.val_rmse, self.drive, self.state = 0, math.inf, math.inf, None

    def offer(self, round_number: int, val_score: float, model: nn.Module, drive: float = 0.0) -> None:
        if (drive, val_score) < (self.drive, self.val_rmse):  # a NaN never wins
            self.round, self.val_rmse, self.drive = round_number, float(val_score), float(drive)
            self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}


class RoundMonitor:
    """What follows a round's training and combination, the same on every transport: on the rounds the plan
    evaluates, the global model scored on the validation episodes (and, under `federation.monitor.model_selection
    = "best_drive"`, by validation drives), offered to the selection (`BestRound`), and scored on the test
    episodes; then the round's log line. `finish` gives back the selected round's model.

    A transport where one process evaluates (torch.distributed's rank 0, Flower's server) gives the validation
    and test episodes to that process's monitor only; the others log and select nothing."""

    def __init__(self, fed: FederationConfig, train: TrainConfig, *, validation: DrivingRecording | None = None,
                 validation_features: np.ndarray | None = None, test: DrivingRecording | None = None,
                 test_features: np.ndarray | None = None, drive_score: Callable[[SteeringModel], float] | None = None,
                 selection: BestRound | None = None, log: Callable[[dict], None] | None = None) -> None:
        self.selecting = fed.monitor.model_selection
        if self.selecting == "best_drive" and validation is not None and drive_score is None:
            raise ConfigError("federation.monitor.model_selection = best_drive: this run has no world to drive the "
                              "validation episodes in (the embedded world, split by whole episodes, has one)")
        self.train, self.validation, self.validation_features = train, validation, validation_features
        self.test, self.test_features, self.drive_score, self.log = test, test_features, drive_score, log
        selects = validation is not None and self.selecting in ("best_val", "best_drive")
        self.best = (selection if selection is not None else BestRound()) if selects else None

    def observe(self, plan: RoundPlan, entry: dict[str, Any], global_model: SteeringModel) -> None:
        """Score `global_model` (this round's) where `plan` evaluates, add the scores to `entry`, log it."""
        if plan.evaluates:
            if self.validation is not None:
                entry.update(validation_scores(global_model, self.validation, self.train,
                                               features=self.validation_features))
                if self.selecting == "best_drive":
                    entry["val_drive_interventions_per_km"] = float(self.drive_score(global_model))
                if self.best is not None:
                    self.best.offer(plan.number, entry["val_score"], global_model,
                                    entry.get("val_drive_interventions_per_km", 0.0))
            if self.test is not None:
                result = evaluate(global_model, self.test, features=self.test_features)
                entry.update(test_rmse=result.rmse, test_mae=result.mae)
        if self.log:
            self.log(entry)

    def finish(self, global_model: SteeringModel) -> SteeringModel:
        """`global_model` holding the selected round's weights (the last round's where nothing was selected)."""
        if self.best is not None and self.best.state is not None:
            global_model.load_state_dict(self.best.state)
        return global_model.eval()
