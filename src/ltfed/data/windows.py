"""Temporal samples as runs of consecutive frames.

A sample is (current frame, `history_len` previous frames, `history_len` previous steering
angles, target steering), drawn inside one episode; history before the episode's first
frame is zero-padded and masked. Samples are grouped into *runs*: `history_len + targets`
consecutive frame positions of one episode, so a model encodes each frame once for up to
`targets` samples. An epoch tiles every training episode into runs (a random phase per
episode), so every frame is a target exactly once per epoch.

A recording may restrict which frames are training targets with a per-frame bool
`extras[TARGET_MASK]` (the reference windowing's every 5th frame, `ltfed.data.reference`):
runs keep their layout (every frame still feeds the history), only the loss skips the other
positions, and evaluation ignores the mask (it predicts every frame).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ltfed.contract import frames_to_tensor
from ltfed.data.recording import DrivingRecording
from ltfed.devices import to_device
from ltfed.errors import DataError

TARGET_MASK = "target_mask"  # extras key: (n_frames,) bool, the frames that are training targets
# extras key: (n_frames,) float32, the label a frame is trained on where it is not the steering recorded with it
# (an expert's command at the visited state: DAgger's relabelling, `ltfed.train.dagger`); the recorded steering
# stays what the car executed, which is what later frames read as steering history
LABEL = "label_rad"
# extras key: (n_frames,) bool, the frames whose recorded steering is an angle commanded and executed as given (a
# rollout: the model's own, or in DAgger's mixture the expert's) rather than a recording's measured steering:
# read as history, these slots carry the provenance bit `own`
OWN_STEERING = "own_steering"
# extras key: (n_frames,) float32 >= 0, each frame's weight as a training target (1 where the key is absent):
# DAgger's rolled-out frames against the recorded ones (`ltfed.train.dagger.DaggerConfig.rollout_weight`)
WEIGHT = "loss_weight"


@dataclass
class RunBatch:
    """A batch of runs. images (runs, length, 3, H, W) float or None; steering_rad, valid (runs, length);
    target_valid (runs, length - history_len): which target positions count (real frames, and
    selected by `target_mask` when there is one)."""

    images: Tensor | None
    steering_rad: Tensor
    valid: Tensor
    history_len: int
    tokens: Tensor | None = None  # (runs, length, n_tokens, d) cached backbone features, instead of images
    # (runs, length - history_len) bool: target positions that count in the loss; separate from `valid`,
    # which also marks the real history frames an unselected position still provides
    target_mask: Tensor | None = None
    # (runs,) bool: these runs read the model's own predictions, fed back from their first target on, as
    # steering history (training's `history_rollout_fraction`; `SteeringModel.rollout_history_shift`)
    rollout: Tensor | None = None
    # (runs, length) float: the training label per position where the recording has one (`LABEL`), else None
    # (the label is then the recorded steering)
    labels: Tensor | None = None
    # (runs, length) bool: positions whose steering is the model's own executed angle (`OWN_STEERING`)
    own: Tensor | None = None
    # (runs, length) float: each position's weight as a target where the recording has one (`WEIGHT`), else None
    weights: Tensor | None = None
    # (runs,) bool: these runs read no history at all, neither previous frames nor previous angles, at any target
    # (as an episode's first frame: training's `history_dropout`)
    hidden: Tensor | None = None

    def start_cold(self, runs: Tensor) -> None:
        """Mask the leading `history_len` positions of the selected runs (runs,) bool, frames and steering, so
        their first target sees no history at all, as an episode's first frame does."""
        self.valid[runs, :self.history_len] = False
        self.steering_rad[runs, :self.history_len] = 0.0
        for frames in (self.images, self.tokens):
            if frames is not None:
                frames[runs, :self.history_len] = 0.0

    def perturb_history(self, noise_rad: np.ndarray) -> None:
        """Add `noise_rad` (runs, length) radians to the steering the batch reads as history, at its real
        positions; the targets keep the clean angles (`labels`)."""
        if self.labels is None:
            self.labels = self.steering_rad.clone()
        self.steering_rad += torch.from_numpy(np.asarray(noise_rad, dtype=np.float32)) * self.valid

    def to(self, device: torch.device) -> "RunBatch":
        """This batch with every tensor on `device` (itself on the CPU; `ltfed.devices.to_device`)."""
        if device.type == "cpu":
            return self
        return dataclasses.replace(self, **{name: to_device(getattr(self, name), device) for name in
                                            ("images", "steering_rad", "valid", "tokens", "target_mask", "rollout",
                                             "labels", "own", "weights", "hidden")})

    @property
    def target_valid(self) -> Tensor:
        real = self.valid[:, self.history_len:]
        return real if self.target_mask is None else real & self.target_mask

    @property
    def targets(self) -> Tensor:
        """(runs, length - history_len) radians: what each target position is trained towards."""
        labels = self.steering_rad if self.labels is None else self.labels
        return labels[:, self.history_len:]


def training_targets(recording: DrivingRecording) -> np.ndarray | None:
    """The recording's `extras[TARGET_MASK]` (n_frames,) bool, or None when every frame is a target."""
    mask = recording.extras.get(TARGET_MASK)
    if mask is not None and (mask.dtype != np.bool_ or mask.ndim != 1):
        raise DataError(f"{recording.name}: extras[{TARGET_MASK!r}] must be a 1-D bool array, "
                        f"got {mask.dtype} of shape {mask.shape}")
    return mask


def tile_runs(recording: DrivingRecording, *, targets_per_run: int,
              rng: np.random.Generator | None = None, targets: np.ndarray | None = None) -> np.ndarray:
    """Runs covering every frame of every episode once as a target.

    returns (n_runs, 3) int64 rows `(first_target, episode_start, episode_stop)`. With `rng`,
    each episode's tiling starts at a random phase (its first run then has fewer real targets);
    without, runs start at the episode's first frame. `targets` (n_frames,) bool: drop the runs
    holding no selected target (each selected frame is then still a target exactly once).
    """
    rows = []
    for a, b in recording.episode_bounds():
        phase = int(rng.integers(0, targets_per_run)) if rng is not None else 0
        first = a - (targets_per_run - phase) % targets_per_run
        starts = np.arange(first, b, targets_per_run)
        rows.append(np.stack([starts, np.full_like(starts, a), np.full_like(starts, b)], axis=1))
    runs = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 3), dtype=np.int64)
    if targets is not None and len(runs):
        index = runs[:, :1] + np.arange(targets_per_run)[None, :]
        inside = (index >= runs[:, 1:2]) & (index < runs[:, 2:3])
        runs = runs[(inside & targets[np.where(inside, index, 0)]).any(axis=1)]
    return runs


def run_indices(runs: np.ndarray, *, history_len: int, targets_per_run: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (runs, history_len + targets) of `tile_runs` rows, -1 outside the run's episode,
    and their validity."""
    offsets = np.arange(-history_len, targets_per_run)
    index = runs[:, :1] + offsets[None, :]
    valid = (index >= runs[:, 1:2]) & (index < runs[:, 2:3])
    return np.where(valid, index, -1), valid


def load_runs(recording: DrivingRecording, runs: np.ndarray, *, history_len: int, targets_per_run: int,
              with_images: bool = True, flip: np.ndarray | None = None, shift_px: np.ndarray | None = None,
              features: np.ndarray | None = None, target_mask: np.ndarray | None = None) -> RunBatch:
    """Gather a RunBatch; `flip` (runs,) bool mirrors a run's frames and negates its steering,
    `shift_px` (runs, 2) int translates its frames by (dy, dx) pixels with zero fill.
    `features` (n_frames, n_tokens, d): gather cached tokens instead of frames (no image
    augmentation then: a mirrored feature map is not the features of the mirrored frame).
    `target_mask` (n_frames,) bool: only these frames count as targets (`RunBatch.target_mask`);
    training passes `training_targets(recording)`, evaluation nothing."""
    index, valid = run_indices(runs, history_len=history_len, targets_per_run=targets_per_run)
    safe = np.where(valid, index, 0)
    selected = None
    if target_mask is not None:
        selected = torch.from_numpy(np.asarray(target_mask, dtype=bool)[safe[:, history_len:]]
                                    & valid[:, history_len:])
    steering = np.where(valid, recording.steering_rad[safe], 0.0).astype(np.float32)
    labels = own = None
    if LABEL in recording.extras:
        labels = np.where(valid, recording.extras[LABEL][safe], 0.0).astype(np.float32)
    if OWN_STEERING in recording.extras:
        own = torch.from_numpy(valid & np.asarray(recording.extras[OWN_STEERING], dtype=bool)[safe])
    weights = None
    if WEIGHT in recording.extras:
        weights = torch.from_numpy(np.where(valid, recording.extras[WEIGHT][safe], 0.0).astype(np.float32))
    images = tokens = None
    if features is not None and with_images:
        if (flip is not None and flip.any()) or (shift_px is not None and np.any(shift_px)):
            raise ValueError("image augmentation (flip, shift) cannot apply to cached features")
        gathered = np.asarray(features[safe.reshape(-1)]).reshape(*safe.shape, *features.shape[1:])
        tokens = torch.from_numpy(gathered) * torch.from_numpy(valid)[..., None, None]
        with_images = False
    if with_images:
        frames = recording.frames[safe.reshape(-1)].reshape(*safe.shape, *recording.frames.shape[1:])
        images = frames_to_tensor(frames) * torch.from_numpy(valid)[..., None, None, None]
    if flip is not None and flip.any():
        steering[flip] = -steering[flip]
        if labels is not None:
            labels[flip] = -labels[flip]
        if images is not None:
            images[torch.from_numpy(flip)] = images[torch.from_numpy(flip)].flip(-1)
    if shift_px is not None and images is not None:
        for run in np.flatnonzero(np.any(shift_px != 0, axis=1)):
            images[run] = _shift(images[run], int(shift_px[run, 0]), int(shift_px[run, 1]))
    return RunBatch(images, torch.from_numpy(steering), torch.from_numpy(valid), history_len, tokens, selected,
                    labels=None if labels is None else torch.from_numpy(labels), own=own, weights=weights)


def _shift(images: Tensor, dy: int, dx: int) -> Tensor:
    """Translate (..., H, W) images by (dy, dx) pixels, filling with zeros."""
    out = torch.zeros_like(images)
    h, w = images.shape[-2:]
    if abs(dy) >= h or abs(dx) >= w:
        return out
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[..., yd, xd] = images[..., ys, xs]
    return out
