"""Frozen-backbone feature cache: every frame's tokens computed once, then memory-mapped.

With a frozen backbone, training (centralised or in every silo) touches only this cache:
`load_runs(..., features=cache)` gathers tokens instead of decoding and encoding frames.
The cache is keyed by the backbone's weights and the frames' content, and written atomically.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ltfed.contract import frames_to_tensor
from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError
from ltfed.devices import model_device, to_device
from ltfed.io import atomic_path
from ltfed.models.steering import SteeringModel

FEATURES_VERSION = 1


def feature_cache_key(model: SteeringModel, recording: DrivingRecording) -> str:
    """sha256 of the backbone's tensors and the recording's frames (first 16 hex digits)."""
    digest = hashlib.sha256(f"v{FEATURES_VERSION}".encode())
    for name, tensor in sorted(model.backbone.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    digest.update(str(recording.frames.shape).encode())
    for start in range(0, recording.n_frames, 4096):  # chunked: the frames may be a large memmap
        digest.update(np.ascontiguousarray(recording.frames[start:start + 4096]).tobytes())
    return digest.hexdigest()[:16]


@torch.no_grad()
def encode_recording(model: SteeringModel, recording: DrivingRecording, *, batch_size: int = 256,
                     progress: bool = False) -> np.ndarray:
    """Tokens of every frame: (n_frames, n_tokens, d) float32."""
    return encode_frames(model, recording.frames, batch_size=batch_size, progress=progress)


def encode_frames(model: SteeringModel, frames: np.ndarray, *, batch_size: int = 256,
                  progress: bool = False) -> np.ndarray:
    """frames (n, height, width, 3) uint8 -> tokens (n, n_tokens, d) float32, by the frozen backbone."""
    if model.encodes_while_training:
        raise ConfigError("model.backbone.frozen must be true to cache features (a trained backbone changes them)")
    model.backbone.eval()
    device = model_device(model)
    out = None
    for start in tqdm(range(0, len(frames), batch_size), desc="encode frames", disable=not progress,
                      leave=False):
        tokens, _ = model.encode(to_device(frames_to_tensor(frames[start:start + batch_size]), device))
        if out is None:
            out = np.empty((len(frames), *tokens.shape[1:]), dtype=np.float32)
        out[start:start + tokens.shape[0]] = tokens.float().cpu().numpy()
    return out if out is not None else np.zeros((0, 1, 1), dtype=np.float32)


def load_or_encode(model: SteeringModel, recording: DrivingRecording, cache_dir: str | Path, *,
                   progress: bool = False) -> np.ndarray:
    """The recording's tokens from `cache_dir/features-<key>.npy` (memory-mapped), computing them once."""
    path = Path(cache_dir) / f"features-{feature_cache_key(model, recording)}.npy"
    if not path.is_file():
        features = encode_recording(model, recording, progress=progress)
        with atomic_path(path) as tmp, open(tmp, "wb") as handle:  # a handle: np.save would append ".npy"
            np.save(handle, features)
    return np.load(path, mmap_mode="r")
