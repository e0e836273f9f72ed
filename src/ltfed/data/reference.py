"""The paper's reference-implementation windowing (`data.windowing = "reference"`), to compare with its numbers.

The reference code cut each file list (a silo's `train/<k>.npz`, `test/test.npz`) into chunks of
`chunk_len` = 100 consecutive frames, zero-padded the history at each chunk's start, trained on
every `train_stride` = 5th frame and tested on every frame. Here, after the whole-episode split
(so no test frame reaches training), each split is cut the same way:

* A *file list* is a maximal run of consecutive episodes (storage order: the reader's name-sorted
  order within each file) with the same "source", "silo" and "split" labels; an episode without
  a "source" (the embedded world) is a file list of its own. Episodes the split put elsewhere
  (validation carved from a silo) simply drop out of their list.
* Each file list is cut into consecutive chunks of `chunk_len` frames, the last one shorter, and
  the chunks become the episodes: a window never crosses a chunk boundary, and every chunk's
  first frame has no history. Chunks deliberately ignore the true sequence boundaries inside a
  file list, as the reference did: a chunk may end one sequence and start the next, its windows
  then drawing history from the previous sequence. That is what the paper's numbers measured;
  the default `sequence` windowing respects true boundaries instead.
* A chunk keeps the labels (condition, silo, split, group, ...) of the episode holding its first
  frame, in its own copy of that episode's conditions dict, plus "parent_episode".
* Training targets (train split only) are the chunk positions 0, stride, 2 x stride, ...
  (`extras[TARGET_MASK]`); position 0 is a sample with an all-padded history, as in the
  reference. Validation and test carry no mask: evaluation scores every frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import TARGET_MASK
from ltfed.errors import ConfigError

WINDOWINGS = ("sequence", "reference")
FILE_LIST_KEYS = ("source", "silo", "split")

S = TypeVar("S")


@dataclass(frozen=True)
class ReferenceWindowing:
    """The reference implementation's chunking (`data.windowing = "reference"`)."""

    chunk_len: int = 100  # frames per chunk; each chunk's history starts zero-padded
    train_stride: int = 5  # training targets: every train_stride-th frame of a chunk, from its first

    def __post_init__(self) -> None:
        for name in ("chunk_len", "train_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"data.reference_windowing.{name} must be an integer >= 1, got {value!r}")


def file_lists(recording: DrivingRecording) -> list[tuple[int, int]]:
    """[(start, stop), ...] frame ranges of the recording's file lists, in storage order."""
    out: list[tuple[int, int]] = []
    previous: tuple[Any, ...] | None = None
    for (a, b), e in zip(recording.episode_bounds(), recording.episode_ids().tolist()):
        info = recording.conditions[e] if 0 <= e < len(recording.conditions) else {}
        key = tuple(info.get(k) for k in FILE_LIST_KEYS) if "source" in info else None
        if out and key is not None and key == previous:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
        previous = key
    return out


def chunk_recording(recording: DrivingRecording, config: ReferenceWindowing, *, training: bool) -> DrivingRecording:
    """The recording re-cut into chunks (episodes 0..n_chunks-1); frames are shared, not copied.

    training: add `extras[TARGET_MASK]` (n_frames,) bool, true at chunk positions 0, stride, 2 x stride, ...
    """
    chunk = np.empty(recording.n_frames, dtype=np.int64)
    position = np.empty(recording.n_frames, dtype=np.int64)
    conditions: list[dict[str, Any]] = []
    for a, b in file_lists(recording):
        for start in range(a, b, config.chunk_len):
            stop = min(start + config.chunk_len, b)
            chunk[start:stop] = len(conditions)
            position[start:stop] = np.arange(stop - start)
            parent = int(recording.episode[start])
            info = recording.conditions[parent] if 0 <= parent < len(recording.conditions) else {}
            conditions.append({**info, "parent_episode": parent})
    extras = dict(recording.extras)
    if training:
        extras[TARGET_MASK] = position % config.train_stride == 0
    else:
        extras.pop(TARGET_MASK, None)
    return DrivingRecording(frames=recording.frames, steering_rad=recording.steering_rad, episode=chunk,
                            conditions=conditions, extras=extras, name=recording.name)


def apply_windowing(splits: S, windowing: str, reference: ReferenceWindowing) -> S:
    """`splits` (a dataclass with train, val and test recordings) windowed per `data.windowing`:
    unchanged for "sequence", re-cut by `chunk_recording` for "reference"."""
    if windowing not in WINDOWINGS:
        raise ConfigError(f"data.windowing: unknown {windowing!r}; valid: {list(WINDOWINGS)}")
    if windowing == "sequence":
        return splits
    return dataclasses.replace(splits, train=chunk_recording(splits.train, reference, training=True),
                               val=chunk_recording(splits.val, reference, training=False),
                               test=chunk_recording(splits.test, reference, training=False))
