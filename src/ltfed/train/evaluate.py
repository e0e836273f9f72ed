"""Evaluation on held-out episodes: RMSE and MAE pooled over every test sample.

Two ways to fill the steering history at test time:
* `ground_truth`: the previous angles the vehicle measured (what the datasets record);
* `closed_loop`: the model's own previous predictions, as when it drives by itself.
Errors are pooled over all samples (sqrt of the mean squared error over the whole test set),
not averaged per batch as the paper's reference implementation does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from ltfed.contract import frames_to_tensor
from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import load_runs, tile_runs
from ltfed.devices import model_device, to_device
from ltfed.models.steering import SteeringModel

HISTORY_MODES = ("ground_truth", "closed_loop")


@dataclass
class EvalResult:
    rmse: float
    mae: float
    n_samples: int
    predictions_rad: np.ndarray  # (n_frames,) one prediction per frame of the recording, in storage order
    history_mode: str

    def as_dict(self, prefix: str = "") -> dict[str, float]:
        return {f"{prefix}rmse": self.rmse, f"{prefix}mae": self.mae, f"{prefix}n_samples": self.n_samples}


def pooled_errors(predictions: np.ndarray, targets: np.ndarray) -> tuple[float, float]:
    """(RMSE, MAE) over all samples."""
    error = np.asarray(predictions, dtype=np.float64) - np.asarray(targets, dtype=np.float64)
    return float(math.sqrt(np.mean(error**2))), float(np.mean(np.abs(error)))


@torch.no_grad()
def predict(model: SteeringModel, recording: DrivingRecording, *, history_mode: str = "ground_truth",
            targets_per_run: int = 64, runs_per_batch: int = 8, progress: bool = False,
            features: np.ndarray | None = None) -> np.ndarray:
    """One prediction per frame of `recording`, (n_frames,) radians.

    features: the recording's cached backbone tokens (n_frames, n_tokens, d), used instead of
    encoding its frames again (a frozen backbone's, e.g. every round of a federated run)."""
    if history_mode not in HISTORY_MODES:
        raise ValueError(f"history_mode must be one of {HISTORY_MODES}, got {history_mode!r}")
    model.eval()
    if history_mode == "closed_loop" and model.uses_history_steering:
        return _predict_closed_loop(model, recording, runs_per_batch=runs_per_batch, progress=progress,
                                    features=features)
    hist, device = model.history_len, model_device(model)
    runs = tile_runs(recording, targets_per_run=targets_per_run)
    out = np.zeros(recording.n_frames, dtype=np.float32)
    for start in tqdm(range(0, len(runs), runs_per_batch), desc=f"evaluate {recording.name}", disable=not progress,
                      leave=False):
        chunk = runs[start:start + runs_per_batch]
        batch = load_runs(recording, chunk, history_len=hist, targets_per_run=targets_per_run,
                          with_images=model.uses_images, features=features).to(device)
        pred = model.forward_batch(batch).float().cpu().numpy()  # float(): bfloat16 under autocast
        index = chunk[:, :1] + np.arange(targets_per_run)[None, :]
        keep = batch.target_valid.cpu().numpy()
        out[index[keep]] = pred[keep]
    return out


def _predict_closed_loop(model: SteeringModel, recording: DrivingRecording, *, runs_per_batch: int,
                         encode_batch: int = 256, progress: bool = False,
                         features: np.ndarray | None = None) -> np.ndarray:
    """Feed the model its own predictions as steering history, episodes in parallel, frame by frame."""
    hist, device = model.history_len, model_device(model)
    out = np.zeros(recording.n_frames, dtype=np.float32)
    bounds = recording.episode_bounds()
    for first in tqdm(range(0, len(bounds), runs_per_batch), desc=f"closed-loop {recording.name}",
                      disable=not progress, leave=False):
        group = bounds[first:first + runs_per_batch]
        length = max(b - a for a, b in group)
        n = len(group)
        valid = torch.zeros(n, hist + length, dtype=torch.bool)
        tokens = None
        for row, (a, b) in enumerate(group):
            valid[row, hist:hist + b - a] = True
        if model.uses_images:
            encoded = [torch.from_numpy(np.array(features[a:b])) if features is not None
                       else _encode_frames(model, recording, a, b, encode_batch) for a, b in group]
            tokens = encoded[0].new_zeros(n, hist + length, *encoded[0].shape[1:])
            for row, episode_tokens in enumerate(encoded):
                tokens[row, hist:hist + episode_tokens.shape[0]] = episode_tokens
        own = model.feed_back(to_device(tokens, device), torch.zeros(n, hist, device=device),
                              to_device(valid, device))  # standardised, every episode from its start
        radians = model.to_radians(own).float().cpu().numpy()
        for row, (a, b) in enumerate(group):
            out[a:b] = radians[row, : b - a]
    return out


def _encode_frames(model: SteeringModel, recording: DrivingRecording, a: int, b: int, batch: int) -> Tensor:
    device = model_device(model)
    parts = [model.encode(to_device(frames_to_tensor(recording.frames[i:min(i + batch, b)]), device))[0].cpu()
             for i in range(a, b, batch)]
    return torch.cat(parts)


def evaluate(model: SteeringModel, recording: DrivingRecording, *, history_mode: str = "ground_truth",
             progress: bool = False, features: np.ndarray | None = None) -> EvalResult:
    """Pooled RMSE/MAE of `model` on every frame of `recording` (see `predict` for `features`)."""
    predictions = predict(model, recording, history_mode=history_mode, progress=progress, features=features)
    rmse, mae = pooled_errors(predictions, recording.steering_rad)
    return EvalResult(rmse=rmse, mae=mae, n_samples=recording.n_frames, predictions_rad=predictions,
                      history_mode=history_mode)
