"""Centralised training (CLL): one model on all training episodes, early stopping on validation.

The loss is MSE on standardised steering (`eq:MSE`); each optimiser step sees
`runs_per_batch × targets_per_run` samples whose frames are encoded once each.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ltfed.contract import history_windows
from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import RunBatch, load_runs, tile_runs, training_targets
from ltfed.checks import check_at_least, check_between, check_choice, check_positive
from ltfed.devices import RuntimeConfig, autocast, compiled, configure_cpu_heap, resolve_device, resolve_precision
from ltfed.errors import ConfigError, DataError, TrainingDiverged
from ltfed.models.steering import SteeringModel
from ltfed.train.dagger import DaggerConfig
from ltfed.train.evaluate import evaluate

OPTIMIZERS = ("rmsprop", "adam", "sgd")
SCHEDULES = ("constant", "cosine", "step")
ROLLOUT_STARTS = ("recorded", "cold")
MODEL_SELECTIONS = ("val_score", "best_drive")


@dataclass(frozen=True)
class RecoveryViewsConfig:
    """`train.recovery.*`: synthetic recovery views without an expert (PilotNet's shifted views). A share of the
    training runs is shown turned: every frame of the run shifted horizontally by the same dx pixels (a small
    yaw rotation of the camera), and each target labelled with its steering plus the correction
    `rad_per_px` × dx that steers the car back. The history angles stay as recorded."""

    shift_px: int = 0  # largest |dx| in pixels, drawn uniformly from 1..shift_px either way (0: off)
    # the steering correction per pixel of shift (content moved right by dx: label + rad_per_px * dx). The default
    # is the embedded world's at its default camera (96 px wide, 90° field of view) and driver (4 m look-ahead,
    # 2.7 m wheelbase): the expert's command changes by -0.021 rad per pixel the view turns (a test measures it);
    # another camera or car needs its own
    rad_per_px: float = -0.021
    fraction: float = 0.5  # share of training runs shown turned
    weight: float = 1.0  # their loss weight, a recorded run weighing 1 (below 1: down-weighted synthetic samples)

    def __post_init__(self) -> None:
        check_at_least("train.recovery.shift_px", self.shift_px, 0)
        check_between("train.recovery.fraction", self.fraction, 0, 1, include_high=True)
        check_between("train.recovery.weight", self.weight, 0, math.inf, include_low=False)
        if not math.isfinite(self.rad_per_px):
            raise ConfigError(f"train.recovery.rad_per_px must be finite, got {self.rad_per_px}")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one model. RMSprop is the paper's optimiser."""

    optimizer: str = "rmsprop"  # rmsprop (the paper's) | adam | sgd
    lr: float = 1e-3  # peak learning rate (after warmup_steps; the schedule follows)
    momentum: float = 0.0  # rmsprop and sgd (heavy ball, as torch.optim); adam has its own betas
    weight_decay: float = 0.0  # L2 penalty, as torch.optim applies it
    schedule: str = "cosine"  # per-step learning rate: constant | cosine (to 0 at the last epoch) | step (x0.1 at 2/3)
    warmup_steps: int = 50  # linear warmup of the learning rate over the first steps (0: none)
    epochs: int = 6  # passes over the training targets (federated: the rounds that give this data budget)
    runs_per_batch: int = 16  # runs (contiguous windows of one episode) per batch
    targets_per_run: int = 16  # target frames per run; the run also carries history_len frames before them
    patience: int = 2  # epochs without validation improvement before stopping
    grad_clip: float = 1.0  # max gradient norm per step (0: no clipping)
    augment_flip: bool = True  # mirror a run's frames and negate its steering, with probability 1/2
    augment_shift_px: int = 2  # random translation of a run's frames, up to this many pixels
    # Closed-loop training: this fraction of the training runs reads, as steering history from its first
    # target on, the model's own predictions fed back one frame at a time (no gradient through them), so a
    # model learns from the very histories it makes when it drives by itself (0: off; costs one extra
    # forward pass of the head per rolled-out run). Validation then scores the same mix (`validation_scores`).
    # Off by default: at the demo's and the medium budget's 4 epochs it costs more measured-history accuracy
    # than it gains (docs/experiments.md "Closed-loop training, measured")
    history_rollout_fraction: float = 0.0
    # where a rolled-out run's history begins: "recorded" (the run's leading angles and frames, as recorded)
    # or "cold" (none: masked as at an episode's first frame, which is where closed-loop driving starts;
    # docs/experiments.md "Closed-loop training, measured" compares the two)
    history_rollout_start: str = "cold"
    # Noise on the steering history: every training run reads its previous angles plus N(0, this²) radians,
    # per position (the targets stay clean), so a model that reads its history cannot copy it blindly and must
    # look at the road (the copycat problem; ChauffeurNet perturbs and drops the past motion for the same
    # reason). 0: off
    history_noise_rad: float = 0.0
    # History dropout: this fraction of the training runs reads no history at all, neither previous frames nor
    # previous angles, at every target (as an episode's first frame), so the model learns to steer from the
    # current frame alone and cannot lean on its history for every sample (ChauffeurNet drops the past motion
    # for half its samples). 0: off
    history_dropout: float = 0.0
    seed: int = 0  # fixes initialisation, batches, augmentation and DAgger's rollouts
    # which epoch's weights training keeps: "val_score" (the lowest validation score: `validation_scores`) or
    # "best_drive" (the fewest interventions per km driving the validation episodes in closed loop, ties broken
    # by the validation score; needs a world to drive in: the embedded world, `ltfed.run.pipeline`). Early stopping
    # counts epochs without improvement of the same key
    model_selection: str = "val_score"
    # DAgger after behaviour cloning, where the data come from a world with an expert (`ltfed.train.dagger`)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    # recovery views without an expert: shifted frames with a corrective label (`RecoveryViewsConfig`)
    recovery: RecoveryViewsConfig = field(default_factory=RecoveryViewsConfig)

    def __post_init__(self) -> None:
        check_at_least("train.seed", self.seed, 0)
        check_choice("train.optimizer", self.optimizer, OPTIMIZERS)
        check_choice("train.schedule", self.schedule, SCHEDULES)
        for name in ("epochs", "runs_per_batch", "targets_per_run"):
            check_at_least(f"train.{name}", getattr(self, name), 1)
        check_positive("train.lr", self.lr)
        check_between("train.momentum", self.momentum, 0, 1)
        check_between("train.weight_decay", self.weight_decay, 0, math.inf)
        for name in ("warmup_steps", "patience", "augment_shift_px"):
            check_at_least(f"train.{name}", getattr(self, name), 0)
        check_between("train.grad_clip", self.grad_clip, 0, math.inf)  # 0: no clipping
        check_between("train.history_rollout_fraction", self.history_rollout_fraction, 0, 1, include_high=True)
        check_choice("train.history_rollout_start", self.history_rollout_start, ROLLOUT_STARTS)
        check_between("train.history_noise_rad", self.history_noise_rad, 0, math.inf)
        check_between("train.history_dropout", self.history_dropout, 0, 1, include_high=True)
        check_choice("train.model_selection", self.model_selection, MODEL_SELECTIONS)


def make_optimizer(config: TrainConfig, parameters) -> torch.optim.Optimizer:
    if config.optimizer == "rmsprop":
        return torch.optim.RMSprop(parameters, lr=config.lr, alpha=0.99, eps=1e-8, momentum=config.momentum,
                                   weight_decay=config.weight_decay)
    if config.optimizer == "sgd":
        return torch.optim.SGD(parameters, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)
    return torch.optim.Adam(parameters, lr=config.lr, weight_decay=config.weight_decay)


def learning_rate_factor(config: TrainConfig, step: int, total_steps: int) -> float:
    """Multiplier of `config.lr` at optimiser step `step` (0-based) of `total_steps`."""
    warm = min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps > 0 else 1.0
    progress = step / max(1, total_steps)
    if config.schedule == "cosine":
        return warm * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    if config.schedule == "step":
        return warm * (0.1 if progress >= 2 / 3 else 1.0)
    return warm


def gradient_step(optimizer: torch.optim.Optimizer, objective: torch.Tensor, parameters: list[torch.Tensor],
                  grad_clip: float) -> None:
    """One optimiser step on `objective`, the gradient norm clipped to `grad_clip` (0: no clipping)."""
    optimizer.zero_grad(set_to_none=True)
    objective.backward()
    if grad_clip > 0:
        nn.utils.clip_grad_norm_(parameters, grad_clip)
    optimizer.step()


def masked_mse(model: SteeringModel, batch: RunBatch) -> torch.Tensor:
    """MSE of standardised steering over the batch's target positions that count (`target_valid`:
    real frames, and selected by the batch's `target_mask` when it has one); where the batch carries per-frame
    weights (`RunBatch.weights`), the weighted mean."""
    pred = model.forward_batch(batch).float()  # bfloat16 under autocast: the loss is always fp32
    error = (model.standardise(pred) - model.standardise(batch.targets)) * batch.target_valid
    if batch.weights is not None:
        weights = batch.weights[:, batch.history_len:] * batch.target_valid
        return (error.pow(2) * weights).sum() / weights.sum().clamp(min=1e-12)
    return error.pow(2).sum() / batch.target_valid.sum().clamp(min=1)


def epoch_runs(recording: DrivingRecording, config: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """One epoch's runs in random order: every training frame (every frame selected by the
    recording's target mask, when it has one) is a target once."""
    targets = training_targets(recording)
    if targets is not None and recording.n_frames and not targets.any():
        raise DataError(f"{recording.name}: its training target mask selects no frame")
    runs = tile_runs(recording, targets_per_run=config.targets_per_run, rng=rng, targets=targets)
    return runs[rng.permutation(len(runs))]


def sample_batches(recording: DrivingRecording, runs: np.ndarray, config: TrainConfig, history_len: int,
                   rng: np.random.Generator, with_images: bool, augment: bool = True,
                   features: np.ndarray | None = None):
    """RunBatches over `runs`, `config.runs_per_batch` at a time, with per-run augmentation (the image
    augmentations are off when training on cached `features`; the own-prediction rollouts are not);
    the recording's target mask, if any, is honoured."""
    augment_images = augment and features is None
    targets = training_targets(recording)
    for start in range(0, len(runs), config.runs_per_batch):
        chunk = runs[start:start + config.runs_per_batch]
        flip = shift = None
        if augment_images and config.augment_flip:
            flip = rng.random(len(chunk)) < 0.5
        if augment_images and config.augment_shift_px > 0:
            shift = rng.integers(-config.augment_shift_px, config.augment_shift_px + 1, size=(len(chunk), 2))
        turned = None
        if augment_images and with_images and config.recovery.shift_px > 0:
            shift, turned = recovery_shifts(config.recovery, len(chunk), rng, shift)
        batch = load_runs(recording, chunk, history_len=history_len, targets_per_run=config.targets_per_run,
                          with_images=with_images, flip=flip, shift_px=shift, features=features, target_mask=targets)
        if turned is not None and turned.any():
            label_recovery_views(batch, shift[:, 1], turned, config.recovery)
        if augment and config.history_noise_rad > 0:
            batch.perturb_history(rng.standard_normal(tuple(batch.steering_rad.shape)) * config.history_noise_rad)
        if augment and config.history_dropout > 0:
            batch.hidden = torch.from_numpy(rng.random(len(chunk)) < config.history_dropout)
        if augment and config.history_rollout_fraction > 0:
            batch.rollout = torch.from_numpy(rng.random(len(chunk)) < config.history_rollout_fraction)
            if config.history_rollout_start == "cold":
                batch.start_cold(batch.rollout)
        yield batch


def recovery_shifts(recovery: RecoveryViewsConfig, runs: int, rng: np.random.Generator,
                    shift: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(shift_px (runs, 2) with the turned runs' (0, dx) in place of any jitter, turned (runs,) bool)."""
    turned = rng.random(runs) < recovery.fraction
    dx = rng.integers(1, recovery.shift_px + 1, size=runs) * rng.choice(np.array([-1, 1]), size=runs)
    shift = np.zeros((runs, 2), dtype=np.int64) if shift is None else shift.copy()
    shift[turned] = np.stack([np.zeros(int(turned.sum()), dtype=np.int64), dx[turned]], axis=1)
    return shift, turned


def label_recovery_views(batch: RunBatch, dx: np.ndarray, turned: np.ndarray, recovery: RecoveryViewsConfig) -> None:
    """The turned runs' targets get the correction rad_per_px * dx (radians), and their weight where it is not 1."""
    if batch.labels is None:
        batch.labels = batch.steering_rad.clone()
    correction = torch.from_numpy((np.where(turned, dx, 0) * recovery.rad_per_px).astype(np.float32))
    batch.labels += correction[:, None] * batch.valid
    if recovery.weight != 1.0:
        if batch.weights is None:
            batch.weights = torch.ones_like(batch.steering_rad)
        batch.weights[torch.from_numpy(turned)] *= recovery.weight


@dataclass
class TrainResult:
    history: list[dict]  # one dict per epoch: train_loss, val_rmse, lr, seconds
    best_epoch: int
    seconds: float


def history_design_moments(model: SteeringModel, recording: DrivingRecording) -> tuple[torch.Tensor, torch.Tensor]:
    """(XᵀX (H+1, H+1), Xᵀy (H+1,)) float64 of the design X = [standardised steering history (H), 1]
    against the standardised target y, summed over `recording`'s training targets (its target mask,
    when it has one), standardised with the model's steering statistics: what a silo shares for the
    least-squares fit of `SteeringModel.fit`."""
    hist = model.history_len
    targets = training_targets(recording)
    runs = tile_runs(recording, targets_per_run=256, targets=targets)
    gram, moment = torch.zeros(hist + 1, hist + 1, dtype=torch.float64), torch.zeros(hist + 1, dtype=torch.float64)
    for start in range(0, len(runs), 64):  # bounded memory on long recordings
        batch = load_runs(recording, runs[start:start + 64], history_len=hist, targets_per_run=256,
                          with_images=False, target_mask=targets)
        steering = model.standardise(batch.steering_rad) * batch.valid
        windows = history_windows(steering, hist)[batch.target_valid].double()
        design = torch.cat([windows, torch.ones(len(windows), 1, dtype=torch.float64)], dim=1)
        gram += design.T @ design
        moment += design.T @ model.standardise(batch.targets)[batch.target_valid].double()
    return gram, moment


def fit_closed_form(model: SteeringModel, recordings: list[DrivingRecording]) -> None:
    """Solve the model's closed-form part (`has_closed_form_part`: steering_ar, LTTD's highway) on all
    `recordings` from their summed `history_design_moments`: the same fit whether the training
    data are one recording or a federation's silos."""
    if not model.has_closed_form_part:
        return
    parts = [history_design_moments(model, r) for r in recordings]
    model.fit(sum(p[0] for p in parts), sum(p[1] for p in parts))


def validation_scores(model: SteeringModel, validation: DrivingRecording, config: TrainConfig,
                      features: np.ndarray | None = None) -> dict[str, float]:
    """What a validation pass logs: `val_rmse` (ground-truth history) and `val_score`, what model selection
    and early stopping minimise. Without closed-loop training the score is `val_rmse`; with it
    (`history_rollout_fraction` f > 0, a model that reads steering) it is sqrt((1 - f)·gt² + f·cl²) with the
    closed-loop RMSE `val_closed_loop_rmse`: the validation estimate of the mix the training optimises, so a
    model is not kept from before it learnt to drive on its own histories."""
    scores = {"val_rmse": evaluate(model, validation, features=features).rmse}
    fraction = config.history_rollout_fraction
    if fraction == 0 or not model.uses_history_steering:
        return {**scores, "val_score": scores["val_rmse"]}
    closed = evaluate(model, validation, history_mode="closed_loop", features=features).rmse
    score = math.sqrt((1 - fraction) * scores["val_rmse"] ** 2 + fraction * closed ** 2)
    return {**scores, "val_closed_loop_rmse": closed, "val_score": score}


# a loss (the MSE of standardised steering, about 1 for an untrained model) above this has exploded: the predictions
# are a thousand standard deviations off, and the next steps overflow to NaN
EXPLODED_LOSS = 1e6


def check_finite_loss(loss: float, where: str, lr: float) -> None:
    """TrainingDiverged (one line) once the loss is NaN, infinite or exploded (`EXPLODED_LOSS`)."""
    if not math.isfinite(loss) or loss > EXPLODED_LOSS:
        raise TrainingDiverged(f"{where}: the training loss is {loss} at lr {lr:g}: training diverged (lower "
                               f"train.lr, or set train.grad_clip)")


def train_model(model: SteeringModel, train: DrivingRecording, validation: DrivingRecording | None,
                config: TrainConfig, *, progress: bool = True, log: Callable[[dict], None] | None = None,
                label: str = "train", warm: bool = False,
                drive_score: Callable[[SteeringModel], float] | None = None,
                runtime: RuntimeConfig | None = None) -> TrainResult:
    """Train `model` in place; on return it holds the weights of the best validation epoch.

    warm: go on from the model's weights, steering statistics and closed-form fit as they are (DAgger's
    retraining on a grown data set), instead of setting the statistics and the fit from `train` first.
    drive_score: the model's interventions per km driving the validation episodes (lower is better), which
    `config.model_selection = "best_drive"` selects epochs by.
    runtime: where and how it computes (`ltfed.devices.RuntimeConfig`; default: its defaults)."""
    if config.model_selection == "best_drive" and drive_score is None:
        raise ConfigError("train.model_selection = best_drive: this training has no world to drive the validation "
                          "episodes in (the embedded world, split by whole episodes, has one)")
    driving = config.model_selection == "best_drive" and validation is not None
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    runtime = runtime or RuntimeConfig()
    device = resolve_device(runtime.device)  # refuses a missing CUDA device before any work
    configure_cpu_heap(runtime.cpu_heap)
    precision = resolve_precision(runtime.precision, device)
    start_time = time.perf_counter()
    if not warm:
        model.set_steering_statistics(float(np.mean(train.steering_rad)), float(np.std(train.steering_rad)))
        fit_closed_form(model, [train])
    if model.fitted_in_closed_form:
        val = evaluate(model, validation).rmse if validation is not None else float("nan")
        entry = {"epoch": 0, "train_loss": float("nan"), "val_rmse": val, "seconds": time.perf_counter() - start_time}
        if log:
            log(entry)
        return TrainResult([entry], 0, entry["seconds"])

    model.to(device)  # after the closed-form fit, which runs on the CPU
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(config, parameters)
    loss_of = compiled(masked_mse, runtime.compile, device, "the training step")
    # tile every epoch up front so the schedule knows the exact number of steps
    schedule_rng = np.random.default_rng(rng.integers(2**63))
    all_runs = [epoch_runs(train, config, schedule_rng) for _ in range(config.epochs)]
    steps = [math.ceil(len(runs) / config.runs_per_batch) for runs in all_runs]
    total_steps = sum(steps)
    best_key, best_epoch, best_state, stale = (math.inf, math.inf), -1, None, 0
    history: list[dict] = []
    step = 0
    for epoch in range(config.epochs):
        model.train()
        epoch_start = time.perf_counter()
        losses = []
        batches = sample_batches(train, all_runs[epoch], config, model.history_len, rng,
                                 with_images=model.uses_images)
        bar = tqdm(batches, total=steps[epoch], desc=f"{label} epoch {epoch + 1}/{config.epochs}",
                   disable=not progress, leave=False)
        for batch in bar:
            batch = batch.to(device)
            for group in optimizer.param_groups:
                group["lr"] = config.lr * learning_rate_factor(config, step, total_steps)
            with autocast(precision, device):
                loss = loss_of(model, batch)
            losses.append(loss.item())
            try:
                check_finite_loss(losses[-1], f"{label}: epoch {epoch + 1}, step {step + 1}", group["lr"])
            except TrainingDiverged as error:  # hand on the last finite epoch's weights, for the run to keep
                error.last_finite, error.last_finite_epoch = best_state, best_epoch
                raise
            gradient_step(optimizer, loss, parameters, config.grad_clip)
            step += 1
            if len(losses) % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-10:]):.4f}")
        scores = (validation_scores(model, validation, config) if validation is not None
                  else {"val_rmse": float("nan"), "val_score": float("nan")})
        if driving:
            scores["val_drive_interventions_per_km"] = float(drive_score(model))
        key = (scores.get("val_drive_interventions_per_km", 0.0), scores["val_score"])
        entry = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), **scores,
                 "lr": optimizer.param_groups[0]["lr"], "seconds": time.perf_counter() - epoch_start}
        history.append(entry)
        if log:
            log(entry)
        if validation is None or key < best_key:
            best_key, best_epoch, stale = key, epoch + 1, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if stale >= config.patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    return TrainResult(history, best_epoch, time.perf_counter() - start_time)
