"""The in-process federated simulator: the round loop, its two engines, and resumable state.

A round is `local_steps` optimiser steps on every silo's own data, then the aggregation:
SFL averages the participating silos on a server (`fedavg_round`; FedProx adds the proximal
term to the local loss), DFL mixes every silo with its overlay neighbours (`mix` with the
consensus matrix A, DPASGD `eq:skipbatch_DFL`). The evaluated global model is the silos'
average (`eq:aggr_model`). The algorithms are the pure functions of `ltfed.federated.algorithms`;
this module only moves state between the engines and those functions.

Engines: `LoopEngine` (the readable reference: one module and one torch.optim optimiser per
silo) and `BatchedEngine` (all silos' parameters stacked `(silos, ...)`, one vmap-ped pass,
element-wise optimisers); a test shows both end with the same parameters.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor, nn
from torch.func import functional_call, grad_and_value, vmap
from tqdm.auto import tqdm

from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import RunBatch, tile_runs
from ltfed.errors import CheckpointError, ConfigError
from ltfed.federated.algorithms import (StackedAdam, StackedRMSprop, StackedSGD, StackedState, consensus_distance,
                                        draw_participation, fedavg, fedavg_round, fedprox_penalty, mix, stack_states,
                                        unstack_state)
from ltfed.federated.partition import GIVEN, PARTITION_SCHEMES
from ltfed.io import atomic_path
from ltfed.models.steering import SteeringModel
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import (TrainConfig, epoch_runs, fit_closed_form, gradient_step, learning_rate_factor,
                              make_optimizer, masked_mse, sample_batches, validation_scores)

SCENARIOS = ("cll", "sfl", "dfl")
LR_SCALINGS = ("auto", "none")
TRANSPORTS = ("simulator", "distributed")
SFL_ALGORITHMS = ("fedavg", "fedprox")
MODEL_SELECTIONS = ("best_val", "last")


@dataclass(frozen=True)
class FederationConfig:
    """How silos train together. `train` (TrainConfig) still sets the optimiser, lr and batch shape."""

    scenario: str = "cll"  # cll (centralised: ltfed.train.loop) | sfl (server) | dfl (decentralised gossip)
    algorithm: str = "fedavg"  # sfl: fedavg | fedprox
    topology: str = "gaia"  # a name, a .gml path or synthetic:N (ltfed.federated.topology)
    overlay: str = "ring"  # dfl: ring | mst | mbst | matcha | complete | star
    rounds: int = 0  # communication rounds (0: the data budget of train.epochs, see `rounds_for_epochs`)
    # u: optimiser steps per silo between aggregations. Measured on the demo world (Gaia ring, 4 epochs
    # of data, seed 0): u = 1, 2, 5 gave test RMSE 0.0217, 0.0231, 0.0335: fewer, staler mixes cost more
    # accuracy than the extra communication rounds cost time
    local_steps: int = 1
    # a silo's local batch, in runs (0: ceil(train.runs_per_batch / silos), so that all silos'
    # batches together are about the centralised batch); see `silo_train_config`
    silo_runs_per_batch: int = 0
    lr_scaling: str = "auto"  # auto: silo lr = train.lr * sqrt(train batch / silo batch) for rmsprop/adam | none
    partition: str = "condition"  # condition (non-IID, the paper's) | iid | dirichlet | given (the data's silos)
    dirichlet_alpha: float = 0.5
    participation: float = 1.0  # sfl: fraction of silos with λ_i = 1 each round (at least one)
    fedprox_mu: float = 0.01
    weight_by_data: bool = False  # sfl: weight silos by their number of frames (the paper: equal)
    eval_every: int = 1  # rounds between evaluations of the global model (validation and test)
    # which global model a run returns: "best_val" (the evaluated round with the lowest validation RMSE,
    # pooled over the validation episodes; in a real federation each silo scores its own and reports
    # sums) | "last" (the final round's)
    model_selection: str = "best_val"
    engine: str = "auto"  # loop (reference) | batched (vmap over silos; frozen backbone) | auto
    checkpoint_every: int = 5  # rounds between resumable states (0: none)
    # cycle-time inputs (Marfoq et al.): None = the model's real size / a step timed on this machine
    model_bits: float | None = None
    compute_ms: float | None = None
    seed: int = 0
    # dfl: where the rounds run. simulator (this process) | distributed (one torchrun rank per silo,
    # ltfed.federated.distributed); timeout_s bounds every exchange; backend: auto (gloo; nccl with a GPU per rank)
    transport: str = "simulator"
    timeout_s: float = 300.0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"federation.scenario: unknown {self.scenario!r}; valid: {list(SCENARIOS)}")
        if self.algorithm not in SFL_ALGORITHMS:
            raise ConfigError(f"federation.algorithm: unknown {self.algorithm!r}; valid: {list(SFL_ALGORITHMS)}")
        if self.partition not in PARTITION_SCHEMES + (GIVEN,):
            raise ConfigError(f"federation.partition: unknown {self.partition!r}; "
                              f"valid: {list(PARTITION_SCHEMES + (GIVEN,))}")
        if self.rounds < 0:
            raise ConfigError(f"federation.rounds must be >= 1 (or 0: from train.epochs), got {self.rounds}")
        for name in ("local_steps", "eval_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"federation.{name} must be >= 1, got {getattr(self, name)}")
        if self.silo_runs_per_batch < 0:
            raise ConfigError(f"federation.silo_runs_per_batch must be >= 0 (0: automatic), got {self.silo_runs_per_batch}")
        if self.lr_scaling not in LR_SCALINGS:
            raise ConfigError(f"federation.lr_scaling: unknown {self.lr_scaling!r}; valid: {list(LR_SCALINGS)}")
        if self.model_selection not in MODEL_SELECTIONS:
            raise ConfigError(f"federation.model_selection: unknown {self.model_selection!r}; "
                              f"valid: {list(MODEL_SELECTIONS)}")
        if self.engine not in ("auto", "loop", "batched"):
            raise ConfigError(f"federation.engine: unknown {self.engine!r}; valid: ['auto', 'batched', 'loop']")
        if not 0 < self.participation <= 1:
            raise ConfigError(f"federation.participation must be in (0, 1], got {self.participation}")
        if self.transport not in TRANSPORTS:
            raise ConfigError(f"federation.transport: unknown {self.transport!r}; valid: {list(TRANSPORTS)}")
        if self.transport == "distributed" and self.scenario != "dfl":
            raise ConfigError(f"federation.transport = distributed runs DFL only, not {self.scenario!r}: set "
                              "federation.scenario = dfl, or federation.transport = simulator")
        if self.backend not in ("auto", "gloo", "nccl"):
            raise ConfigError(f"federation.backend: unknown {self.backend!r}; valid: ['auto', 'gloo', 'nccl']")
        if not self.timeout_s > 0:
            raise ConfigError(f"federation.timeout_s must be > 0 seconds, got {self.timeout_s}")


def silo_train_config(train: TrainConfig, fed: FederationConfig, n_silos: int) -> TrainConfig:
    """The optimisation each silo runs: `train` (the centralised recipe) with the silo's batch and lr.

    A silo holds about 1/n_silos of the data, so the centralised batch would leave it a handful
    of steps per epoch: by default a silo's batch is ceil(train.runs_per_batch / n_silos) runs,
    and the silos' batches of one step together are about the centralised batch.
    Why the lr grows as the batch shrinks (`lr_scaling = "auto"`, RMSprop and Adam): an adaptive
    optimiser divides each coordinate by the root mean square of its gradient, which for a small,
    noisy batch is mostly noise, so the signal in a silo's normalised step shrinks like sqrt(batch).
    Averaging the silos (FedAvg, or gossip once it has mixed) cancels their noise but keeps that
    shrunken signal; scaling the lr by sqrt(train batch / silo batch) makes the silos' average move
    like the centralised model. Measured on the demo world (Gaia, 11 silos, ring, 2-run batches,
    88 rounds of 2 steps): test RMSE 0.0246 at lr 1e-3, 0.0204 at the scaled 2.83e-3 (the default
    50-step warmup keeps the silos from drifting apart early), 0.0203 on a complete overlay;
    centralised, 4 epochs: 0.0181. Plain SGD's step is linear in the gradient, so averaging
    already restores the signal: no scaling.
    """
    runs = fed.silo_runs_per_batch or math.ceil(train.runs_per_batch / n_silos)
    lr = train.lr
    if fed.lr_scaling == "auto" and train.optimizer in ("rmsprop", "adam"):
        lr = train.lr * math.sqrt(train.runs_per_batch / runs)
    return dataclasses.replace(train, runs_per_batch=runs, lr=lr)


def rounds_for_epochs(train: TrainConfig, silos: list[DrivingRecording], local_steps: int) -> int:
    """Rounds in which the silos together see their data `train.epochs` times: the same data
    budget as `train.epochs` of centralised training. `train` is the silos' (`silo_train_config`);
    every silo takes the same number of steps, so a small silo sees its own data more often.
    """
    runs_per_epoch = sum(len(tile_runs(silo, targets_per_run=train.targets_per_run)) for silo in silos)
    steps = math.ceil(train.epochs * runs_per_epoch / (len(silos) * train.runs_per_batch))
    return max(1, math.ceil(steps / local_steps))


class BatchStream:
    """Endless RunBatches of exactly `config.runs_per_batch` runs over a silo's recording.

    Epoch after epoch (each epoch: every training target once, in random order: every frame, or
    those of the recording's target mask, `ltfed.data.windows.TARGET_MASK`); a batch may span
    two epochs, so every silo's batches have the same shape and can be stacked. Its whole state
    (the rng and the runs not yet served) can be saved and restored, so a resumed run draws
    exactly the batches an uninterrupted one would.
    """

    def __init__(self, recording: DrivingRecording, config: TrainConfig, history_len: int,
                 rng: np.random.Generator, with_images: bool, features: np.ndarray | None = None) -> None:
        self.recording, self.config, self.history_len = recording, config, history_len
        self.rng, self.with_images, self.features = rng, with_images, features
        self.pending = np.zeros((0, 3), dtype=np.int64)

    def __iter__(self) -> "BatchStream":
        return self

    def __next__(self) -> RunBatch:
        size = self.config.runs_per_batch
        while len(self.pending) < size:
            self.pending = np.concatenate([self.pending, epoch_runs(self.recording, self.config, self.rng)])
        chunk, self.pending = self.pending[:size], self.pending[size:]
        return next(sample_batches(self.recording, chunk, self.config, self.history_len, self.rng,
                                   with_images=self.with_images, features=self.features))

    def state(self) -> tuple[dict, np.ndarray]:
        """(the rng's JSON-able state, the pending runs (n, 3))."""
        return self.rng.bit_generator.state, self.pending.copy()

    def load_state(self, rng_state: dict, pending: np.ndarray) -> None:
        self.rng.bit_generator.state = rng_state
        self.pending = np.asarray(pending, dtype=np.int64).reshape(-1, 3)


def steering_moments(silo: DrivingRecording) -> tuple[float, float, float]:
    """(count, sum, sum of squares) of one silo's steering, float64: all a silo shares for the statistics."""
    return (float(silo.n_frames), float(np.sum(silo.steering_rad, dtype=np.float64)),
            float(np.sum(np.square(silo.steering_rad, dtype=np.float64))))


def statistics_from_moments(count: float, total: float, squares: float) -> tuple[float, float]:
    """Mean and std from the silos' summed `steering_moments`."""
    mean = total / count
    return mean, float(np.sqrt(max(squares / count - mean**2, 0.0)))


def federation_steering_statistics(silos: list[DrivingRecording]) -> tuple[float, float]:
    """Mean and std of steering over all silos from each silo's count, sum and sum of squares.

    Every silo's model must standardise steering the same way or averaging them is meaningless;
    these three numbers per silo are all that is shared (no frames, no labels).
    """
    moments = [steering_moments(s) for s in silos]
    return statistics_from_moments(*(sum(m[k] for m in moments) for k in range(3)))


def silo_stream(recording: DrivingRecording, train: TrainConfig, template: SteeringModel, seed: int, silo: int,
                features: np.ndarray | None = None) -> BatchStream:
    """Silo `silo`'s endless batches, drawn with its own rng `default_rng([seed, silo])`: the same
    batches whichever transport (this simulator or one torch.distributed rank per silo) runs it."""
    return BatchStream(recording, train, template.history_len, np.random.default_rng([seed, silo]),
                       template.uses_images, features)


def round_learning_rate(train: TrainConfig, fed: FederationConfig, round_index: int) -> float:
    """The learning rate of round `round_index` (0-based): the schedule over rounds × local steps."""
    return train.lr * learning_rate_factor(train, round_index * fed.local_steps, fed.rounds * fed.local_steps)


class LoopEngine:
    """Reference engine: one module and one torch.optim optimiser per silo, stepped in a Python loop."""

    def __init__(self, template: SteeringModel, streams: list[BatchStream], train: TrainConfig) -> None:
        self.models = [copy.deepcopy(template) for _ in streams]
        self.optimizers = [make_optimizer(train, [p for p in m.parameters() if p.requires_grad]) for m in self.models]
        self.streams = streams
        self.grad_clip = train.grad_clip

    def local_steps(self, steps: int, lr: float, prox: tuple[dict[str, Tensor], float] | None) -> list[float]:
        """`steps` optimiser steps on every silo; each silo's mean loss."""
        return [self._silo_steps(i, steps, lr, prox) for i in range(len(self.models))]

    def _silo_steps(self, silo: int, steps: int, lr: float, prox) -> float:
        model, optimizer = self.models[silo], self.optimizers[silo]
        model.train()
        for group in optimizer.param_groups:
            group["lr"] = lr
        params = [p for p in model.parameters() if p.requires_grad]
        losses = []
        for _ in range(steps):
            loss = masked_mse(model, next(self.streams[silo]))
            objective = loss
            if prox is not None:
                own = {k: v for k, v in model.named_parameters() if v.requires_grad}
                objective = loss + fedprox_penalty(own, {k: prox[0][k] for k in own}, prox[1])
            gradient_step(optimizer, objective, params, self.grad_clip)
            losses.append(loss.item())
        return float(np.mean(losses))

    def stacked_state(self) -> StackedState:
        return stack_states([m.state_dict() for m in self.models])

    def optimizer_state(self) -> dict[str, Tensor]:
        """Every silo's torch.optim state as flat tensors `silo<i>/<param>/<key>`."""
        flat = {}
        for i, optimizer in enumerate(self.optimizers):
            for index, entries in optimizer.state_dict()["state"].items():
                for key, value in entries.items():
                    flat[f"silo{i}/{index}/{key}"] = torch.as_tensor(value).clone()
        return flat

    def load_optimizer_state(self, flat: dict[str, Tensor]) -> None:
        for i, optimizer in enumerate(self.optimizers):
            state: dict[int, dict[str, Tensor]] = {}
            for name, value in flat.items():
                silo, index, key = name.split("/")
                if silo == f"silo{i}":
                    state.setdefault(int(index), {})[key] = value
            optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})

    def load_stacked(self, stacked: StackedState) -> None:
        for i, model in enumerate(self.models):
            model.load_state_dict(unstack_state(stacked, i))


class _LossOnTokens(nn.Module):
    """forward(tokens, steering, valid, target_mask, rollout) -> the model's masked MSE: what vmap
    differentiates per silo."""

    def __init__(self, model: SteeringModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, tokens: Tensor | None, steering_rad: Tensor, valid: Tensor, target_mask: Tensor,
                rollout: Tensor | None) -> Tensor:
        return masked_mse(self.model, RunBatch(None, steering_rad, valid, self.model.history_len, tokens, target_mask,
                                               rollout))


SILOS_PER_PASS = 64  # silos in one vmap pass (more only grows the working set beyond the caches)


class BatchedEngine:
    """All silos at once: parameters stacked (S, ...), one `vmap`-ped forward/backward per step over
    every silo's batch, element-wise optimisers over the stacked tensors (exactly one optimiser per silo).

    It trains on cached backbone features (or on steering alone), so the backbone must be frozen:
    batch statistics of a trainable BatchNorm would depend on how padding is batched. Everything
    not trained (the frozen backbone, buffers) is therefore the same in every silo and is kept
    once, shared by all silos (`vmap` in_dims None), not copied S times.
    """

    def __init__(self, template: SteeringModel, streams: list[BatchStream], train: TrainConfig) -> None:
        if template.encodes_while_training:
            raise ConfigError("federation.engine = batched trains on cached features: set model.backbone.frozen = "
                              "true, or use federation.engine = loop")
        self.module = _LossOnTokens(copy.deepcopy(template)).train()
        n = len(streams)
        state = self.module.state_dict()
        trainable = {f"model.{k}" for k, p in template.named_parameters() if p.requires_grad}
        self.params = {k: v.detach().unsqueeze(0).repeat(n, *[1] * v.dim()) for k, v in state.items() if k in trainable}
        self.shared = {k: v.detach().clone() for k, v in state.items() if k not in trainable}
        self.n_silos = n
        self.keys = list(state)
        self.streams = streams
        self.grad_clip = train.grad_clip
        self.optimizer = _stacked_optimizer(train)
        self.rollout = train.history_rollout_fraction > 0  # else no rollout tensor: nothing to vmap over
        self._grad = vmap(grad_and_value(self._loss), in_dims=(0, None, 0, 0, 0, 0, 0 if self.rollout else None),
                          randomness="different")

    def _chunked_grad(self, tokens: Tensor, steering: Tensor, valid: Tensor, targets: Tensor,
                      rollout: Tensor | None) -> tuple[dict[str, Tensor], Tensor]:
        """Per-silo gradients and losses, `SILOS_PER_PASS` silos per vmap pass: the working set stays
        bounded, so the cost of a round grows linearly with the number of silos."""
        n = steering.shape[0]
        grads, losses = [], []
        for start in range(0, n, SILOS_PER_PASS):
            part = slice(start, start + SILOS_PER_PASS)
            g, loss = self._grad({k: v[part] for k, v in self.params.items()},
                                 self.shared, tokens[part], steering[part], valid[part], targets[part],
                                 None if rollout is None else rollout[part])
            grads.append(g)
            losses.append(loss)
        if len(grads) == 1:
            return grads[0], losses[0]
        return {k: torch.cat([g[k] for g in grads]) for k in grads[0]}, torch.cat(losses)

    def _loss(self, params, shared, tokens, steering, valid, targets, rollout):
        return functional_call(self.module, {**params, **shared}, (tokens, steering, valid, targets, rollout))

    def local_steps(self, steps: int, lr: float, prox: tuple[dict[str, Tensor], float] | None) -> list[float]:
        self.optimizer.lr = lr
        losses = []
        for _ in range(steps):
            batches = [next(stream) for stream in self.streams]
            tokens = torch.stack([b.tokens for b in batches]) if batches[0].tokens is not None else None
            steering = torch.stack([b.steering_rad for b in batches])
            valid = torch.stack([b.valid for b in batches])
            targets = torch.stack([b.target_valid for b in batches])  # honours each silo's target mask
            rollout = torch.stack([b.rollout for b in batches]) if self.rollout else None
            if tokens is None:  # a model that reads no frames: vmap needs a tensor, any will do
                tokens = torch.zeros(len(batches), 1)
            grads, loss = self._chunked_grad(tokens, steering, valid, targets, rollout)
            if prox is not None:
                global_params, mu = prox
                for k in grads:
                    grads[k] = grads[k] + mu * (self.params[k] - global_params[k.removeprefix("model.")])
            if self.grad_clip > 0:
                _clip_per_silo(grads, self.grad_clip)
            self.optimizer.step(self.params, grads)
            losses.append(loss)
        return torch.stack(losses).mean(dim=0).tolist()

    def optimizer_state(self) -> dict[str, Tensor]:
        return self.optimizer.state_dict()

    def load_optimizer_state(self, flat: dict[str, Tensor]) -> None:
        self.optimizer.load_state_dict(flat)

    def stacked_state(self) -> StackedState:
        """name -> (S, *shape); the shared entries as broadcast views (no copies)."""
        def stacked(k: str) -> Tensor:
            if k in self.params:
                return self.params[k]
            return self.shared[k].unsqueeze(0).expand(self.n_silos, *self.shared[k].shape)

        return {k.removeprefix("model."): stacked(k) for k in self.keys}

    def load_stacked(self, stacked: StackedState) -> None:
        """Load the trained entries; the shared ones are equal in every silo and stay as they are."""
        for k in self.params:
            self.params[k].copy_(stacked[k.removeprefix("model.")])


def _stacked_optimizer(train: TrainConfig):
    # the same hyper-parameters as make_optimizer's torch.optim optimisers
    if train.optimizer == "rmsprop":
        return StackedRMSprop(lr=train.lr, alpha=0.99, eps=1e-8, momentum=train.momentum,
                              weight_decay=train.weight_decay)
    if train.optimizer == "sgd":
        return StackedSGD(lr=train.lr, momentum=train.momentum, weight_decay=train.weight_decay)
    return StackedAdam(lr=train.lr, weight_decay=train.weight_decay)


def _clip_per_silo(grads: dict[str, Tensor], max_norm: float) -> None:
    """torch.nn.utils.clip_grad_norm_ applied to each silo's gradients separately, in place."""
    first = next(iter(grads.values()))
    squared = sum(g.double().pow(2).reshape(g.shape[0], -1).sum(dim=1) for g in grads.values())
    coef = (max_norm / (squared.sqrt() + 1e-6)).clamp(max=1.0).to(first.dtype)
    for g in grads.values():
        g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))


ENGINES = {"loop": LoopEngine, "batched": BatchedEngine}


# --------------------------------------------------------------------------- resumable state

STATE_VERSION = 1


def save_federation_state(path: Path, *, completed_rounds: int, engine, rng: np.random.Generator,
                          streams: list[BatchStream], fed: FederationConfig, best: "BestRound | None" = None) -> None:
    """Everything a run needs to continue bit-identically, in ONE safetensors file (one atomic rename):
    every silo's parameters and buffers, optimiser states, batch-stream and rng states, the round,
    and the best validation round's global model so far."""
    tensors = {f"model/{k}": v.contiguous() for k, v in engine.stacked_state().items()}
    if best is not None and best.state is not None:
        tensors.update({f"best/{k}": v.contiguous() for k, v in best.state.items()})
    tensors.update({f"optim/{k}": v.contiguous() for k, v in engine.optimizer_state().items()})
    tensors["rng/torch"] = torch.get_rng_state()
    meta = {"version": STATE_VERSION, "completed_rounds": completed_rounds, "rng": rng.bit_generator.state,
            "streams": [], "federation": dataclasses.asdict(fed),
            "best": None if best is None else {"round": best.round, "val_rmse": best.val_rmse}}
    for i, stream in enumerate(streams):
        rng_state, pending = stream.state()
        meta["streams"].append(rng_state)
        tensors[f"stream/{i}"] = torch.from_numpy(pending)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"ltfed": json.dumps(meta)})


def read_federation_state(path: Path) -> tuple[dict, dict[str, Tensor]]:
    """(metadata, tensors) of a `save_federation_state` file; CheckpointError if unreadable."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads(handle.metadata()["ltfed"])
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    except Exception as error:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path}: cannot read the federation state ({error})") from None
    if meta.get("version") != STATE_VERSION:
        raise CheckpointError(f"{path}: federation state version {meta.get('version')} is not {STATE_VERSION}")
    return meta, tensors


def _restore(path: Path, engine, rng: np.random.Generator, streams: list[BatchStream],
             fed: FederationConfig, best: "BestRound | None") -> int:
    meta, tensors = read_federation_state(path)
    saved = {k: v for k, v in meta["federation"].items() if k not in RESUMABLE_CHANGES}
    current = {k: v for k, v in dataclasses.asdict(fed).items() if k not in RESUMABLE_CHANGES}
    if json.loads(json.dumps(saved)) != json.loads(json.dumps(current)):
        changed = sorted(k for k in current if saved.get(k) != current[k])
        raise CheckpointError(f"{path}: saved with a different federation config (changed: {changed})")
    engine.load_stacked({k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")})
    engine.load_optimizer_state({k.removeprefix("optim/"): v for k, v in tensors.items() if k.startswith("optim/")})
    torch.set_rng_state(tensors["rng/torch"])
    rng.bit_generator.state = meta["rng"]
    for i, stream in enumerate(streams):
        stream.load_state(meta["streams"][i], tensors[f"stream/{i}"].numpy())
    if best is not None and meta.get("best") and meta["best"]["round"]:
        best.round, best.val_rmse = int(meta["best"]["round"]), float(meta["best"]["val_rmse"])
        best.state = {k.removeprefix("best/"): v for k, v in tensors.items() if k.startswith("best/")}
    return int(meta["completed_rounds"])


# a resumed run may extend its budget; the transport settings do not change the simulator's state
RESUMABLE_CHANGES = ("rounds", "checkpoint_every", "eval_every", "transport", "timeout_s", "backend",
                     "model_selection")



def run_federation(template: SteeringModel, silo_data: list[DrivingRecording], test: DrivingRecording | None,
                   fed: FederationConfig, train: TrainConfig, *, consensus: torch.Tensor | np.ndarray | None = None,
                   consensus_sampler: Callable[[int, np.random.Generator], np.ndarray] | None = None,
                   features: list[np.ndarray] | None = None, test_features: np.ndarray | None = None,
                   progress: bool = True,
                   log: Callable[[dict], None] | None = None, state_path: Path | None = None,
                   resume: bool = False, validation: DrivingRecording | None = None,
                   validation_features: np.ndarray | None = None,
                   selection: "BestRound | None" = None) -> SteeringModel:
    """Train `template`'s architecture across `silo_data`; returns the global model (the silos' average):
    with `validation` and `fed.model_selection = "best_val"`, that of the evaluated round (every
    `fed.eval_every` rounds and the last) with the lowest validation RMSE, else the last round's.

    consensus: A (S, S) for DFL; consensus_sampler(round, rng) -> A_t for time-varying overlays (MATCHA).
    features: per silo, cached backbone tokens (n_frames, n_tokens, d) to train on instead of frames;
    test_features: the same for `test`, so each round's evaluation does not re-encode its frames.
    Every silo starts from `template`'s parameters (one initialisation, as in FedAvg/DPASGD).
    state_path: where to save the resumable state every `fed.checkpoint_every` rounds (and at the end);
    resume: continue from it, ending with exactly the parameters of an uninterrupted run.
    validation_features: cached backbone tokens of `validation`, as `test_features`;
    selection: a `BestRound` to fill (the selected round and its validation RMSE) under "best_val".
    """
    torch.manual_seed(fed.seed)
    rng = np.random.default_rng(fed.seed)
    n = len(silo_data)
    if fed.scenario not in ("sfl", "dfl"):
        raise ConfigError(f"run_federation runs sfl or dfl, not {fed.scenario!r} (CLL: ltfed.train.loop.train_model)")
    if fed.scenario == "dfl" and consensus is None and consensus_sampler is None:
        raise ConfigError("federation: DFL needs a consensus matrix (an overlay)")
    if fed.rounds < 1:
        raise ConfigError("run_federation needs federation.rounds >= 1 (0 is resolved by ltfed.federated.run "
                          "from train.epochs: rounds_for_epochs)")
    mean, std = federation_steering_statistics(silo_data)
    template.set_steering_statistics(mean, std)
    fit_closed_form(template, silo_data)  # from the silos' summed least-squares moments
    streams = [silo_stream(data, train, template, fed.seed, i, features[i] if features is not None else None)
               for i, data in enumerate(silo_data)]
    engine = ENGINES[resolve_engine(fed, template)](template, streams, train)
    global_model = copy.deepcopy(template)
    weights = torch.tensor([d.n_frames for d in silo_data], dtype=torch.float64) if fed.weight_by_data else None
    start_round = 0
    best = None
    if validation is not None and fed.model_selection == "best_val":
        best = selection if selection is not None else BestRound()
    if resume:
        if state_path is None or not Path(state_path).is_file():
            raise CheckpointError(f"cannot resume: no federation state at {state_path}")
        start_round = _restore(Path(state_path), engine, rng, streams, fed, best)
        stacked = engine.stacked_state()
        global_model.load_state_dict(fedavg(stacked))
    for round_index in tqdm(range(start_round, fed.rounds), desc=f"{fed.scenario} rounds", disable=not progress,
                            initial=start_round, total=fed.rounds):
        started = time.perf_counter()
        lr = round_learning_rate(train, fed, round_index)
        prox = None
        if fed.scenario == "sfl" and fed.algorithm == "fedprox":
            prox = ({k: v.detach().clone() for k, v in global_model.named_parameters()}, fed.fedprox_mu)
        losses = engine.local_steps(fed.local_steps, lr, prox)
        stacked = engine.stacked_state()
        if fed.scenario == "sfl":
            stacked = fedavg_round(stacked, weights, draw_participation(rng, n, fed.participation))
        else:
            A = consensus if consensus_sampler is None else consensus_sampler(round_index, rng)
            stacked = mix(stacked, torch.as_tensor(A, dtype=torch.float64))
        engine.load_stacked(stacked)
        global_model.load_state_dict(fedavg(stacked))
        entry = {"round": round_index + 1, "train_loss": float(np.mean(losses)),
                 "silo_train_loss": [float(v) for v in losses], "lr": lr,
                 "consensus_distance": consensus_distance(stacked), "seconds": time.perf_counter() - started}
        if (round_index + 1) % fed.eval_every == 0 or round_index + 1 == fed.rounds:
            if validation is not None:
                entry.update(validation_scores(global_model, validation, train, features=validation_features))
                if best is not None:
                    best.offer(round_index + 1, entry["val_score"], global_model)
            if test is not None:
                result = evaluate(global_model, test, features=test_features)
                entry.update(test_rmse=result.rmse, test_mae=result.mae)
        if log:
            log(entry)
        done = round_index + 1
        if state_path is not None and fed.checkpoint_every > 0 and (done % fed.checkpoint_every == 0 or
                                                                     done == fed.rounds):
            save_federation_state(Path(state_path), completed_rounds=done, engine=engine, rng=rng, streams=streams,
                                  fed=fed, best=best)
    if best is not None and best.state is not None:
        global_model.load_state_dict(best.state)
    return global_model.eval()


class BestRound:
    """The global model of the evaluated round with the lowest validation score so far (ties: the earlier;
    the score is `ltfed.train.loop.validation_scores`'s `val_score`, kept as `val_rmse`)."""

    def __init__(self) -> None:
        self.round, self.val_rmse, self.state = 0, math.inf, None

    def offer(self, round_number: int, val_score: float, model: nn.Module) -> None:
        if val_score < self.val_rmse:  # a NaN never wins
            self.round, self.val_rmse = round_number, float(val_score)
            self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}


def resolve_engine(fed: FederationConfig, model: SteeringModel) -> str:
    """`auto`: batched where it applies (frozen backbone or no images), else the loop engine."""
    if fed.engine != "auto":
        return fed.engine
    return "loop" if model.encodes_while_training else "batched"
