"""`DrivingRecording`: the one in-memory form every data source is turned into.

A recording is a set of episodes (continuous sequences: a video, a drive). Frames of one
episode are stored contiguously and in time order, so temporal windows are index arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ltfed.errors import DataError


@dataclass
class DrivingRecording:
    """Frames and steering of one or more episodes.

    frames:       (n_frames, height, width, 3) uint8 RGB (may be a read-only memmap).
    steering_rad: (n_frames,) float32, the steering angle recorded with each frame.
    episode:      (n_frames,) int64 episode id; each episode's frames are contiguous, in time order.
    conditions:   one dict per episode id (0..n_episodes-1): how the episode was recorded
                  (light, weather, road style, ...) so silos can be split by condition.
    extras:       optional per-frame arrays (n_frames, ...) a source knows, e.g. ground-truth geometry.
    """

    frames: np.ndarray
    steering_rad: np.ndarray
    episode: np.ndarray
    conditions: list[dict[str, Any]] = field(default_factory=list)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = "recording"

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_frames(self) -> int:
        return int(self.steering_rad.shape[0])

    @property
    def n_episodes(self) -> int:
        return len(self.episode_bounds())

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of every frame."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def content_key(self, sampled_frames: int = 64) -> str:
        """A short hash of what the recording holds: its shape, every steering angle and episode id, and
        `sampled_frames` frames spread evenly over it (not every frame: cheap at any size). Equal for the
        same data read from anywhere (paths are not part of it)."""
        import hashlib

        digest = hashlib.blake2b(digest_size=8)
        digest.update(repr(self.frames.shape).encode())
        digest.update(np.ascontiguousarray(self.steering_rad, dtype=np.float32).tobytes())
        digest.update(np.ascontiguousarray(self.episode, dtype=np.int64).tobytes())
        if self.n_frames:
            for i in np.unique(np.linspace(0, self.n_frames - 1, sampled_frames).astype(np.int64)):
                digest.update(np.ascontiguousarray(self.frames[i]).tobytes())
        return digest.hexdigest()

    def episode_bounds(self) -> list[tuple[int, int]]:
        """[(start, stop), ...] frame ranges of the episodes, in storage order."""
        if self.n_frames == 0:
            return []
        change = np.flatnonzero(np.diff(self.episode) != 0) + 1
        starts = np.concatenate([[0], change])
        stops = np.concatenate([change, [self.n_frames]])
        return [(int(a), int(b)) for a, b in zip(starts, stops)]

    def episode_ids(self) -> np.ndarray:
        """Episode ids in storage order, one per episode."""
        return np.array([self.episode[a] for a, _ in self.episode_bounds()], dtype=np.int64)

    def select_episodes(self, episode_ids: np.ndarray | list[int], name: str | None = None) -> "DrivingRecording":
        """A new recording holding only the given episodes (frames are copied)."""
        wanted = set(int(e) for e in episode_ids)
        keep = np.zeros(self.n_frames, dtype=bool)
        for (a, b), eid in zip(self.episode_bounds(), self.episode_ids()):
            if int(eid) in wanted:
                keep[a:b] = True
        index = np.flatnonzero(keep)
        return DrivingRecording(
            frames=np.ascontiguousarray(self.frames[index]),
            steering_rad=self.steering_rad[index].copy(),
            episode=self.episode[index].copy(),
            conditions=self.conditions,
            extras={k: v[index].copy() for k, v in self.extras.items()},
            name=name or self.name,
        )

    def validate(self) -> None:
        """Raise `DataError` naming the field whose shape, dtype or values are wrong."""
        n = self.steering_rad.shape[0] if self.steering_rad.ndim == 1 else -1
        if self.steering_rad.ndim != 1:
            raise DataError(f"{self.name}: steering_rad must be 1-D, got shape {self.steering_rad.shape}")
        if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.shape[0] != n:
            raise DataError(
                f"{self.name}: frames must have shape (n_frames={n}, height, width, 3), got {self.frames.shape}"
            )
        if self.frames.dtype != np.uint8:
            raise DataError(f"{self.name}: frames must be uint8, got {self.frames.dtype}")
        if self.episode.shape != (n,):
            raise DataError(f"{self.name}: episode must have shape ({n},), got {self.episode.shape}")
        if not np.all(np.isfinite(self.steering_rad)):
            bad = int(np.flatnonzero(~np.isfinite(self.steering_rad))[0])
            raise DataError(f"{self.name}: steering_rad has a NaN/inf value at frame {bad}")
        ids = self.episode_ids() if n else np.zeros(0, dtype=np.int64)
        if len(set(ids.tolist())) != len(ids):
            raise DataError(f"{self.name}: an episode's frames are not contiguous (episode ids repeat: {ids.tolist()})")
        for key, value in self.extras.items():
            if value.shape[:1] != (n,):
                raise DataError(f"{self.name}: extras[{key!r}] has {value.shape[0]} rows, expected {n}")


def concatenate(parts: list[DrivingRecording], name: str = "recording") -> DrivingRecording:
    """Every episode of `parts`, in order, as one recording: episode ids renumbered 0, 1, ... in storage order
    (each episode's conditions follow it); the extras every part has are kept, the others dropped."""
    if not parts:
        raise DataError(f"{name}: nothing to concatenate")
    keys = set.intersection(*(set(part.extras) for part in parts))
    episodes, conditions = [], []
    for part in parts:
        for (a, b), eid in zip(part.episode_bounds(), part.episode_ids()):
            episodes.append(np.full(b - a, len(conditions), dtype=np.int64))
            conditions.append(part.conditions[eid] if 0 <= eid < len(part.conditions) else {})
    return DrivingRecording(
        frames=np.concatenate([np.asarray(part.frames) for part in parts]),
        steering_rad=np.concatenate([part.steering_rad for part in parts]).astype(np.float32),
        episode=np.concatenate(episodes) if episodes else np.zeros(0, dtype=np.int64),
        conditions=conditions,
        extras={key: np.concatenate([part.extras[key] for part in parts]) for key in sorted(keys)},
        name=name,
    )
