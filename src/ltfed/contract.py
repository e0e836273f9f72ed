"""The tensor layouts shared by training, evaluation, streaming inference and export.

Stored frames are uint8 RGB, channels last: (..., height, width, 3). Models take float
images in [0, 1], channels first: (..., 3, height, width). Steering angles are radians,
positive = turning left. A *run* is `history_len + targets` consecutive frames of one
episode; positions before the episode's first frame are padding (`valid = False`).
History slots are ordered oldest first: slot `history_len - 1` is the previous frame.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def frames_to_tensor(frames: np.ndarray | Tensor) -> Tensor:
    """uint8 (..., height, width, 3) -> float32 (..., 3, height, width) in [0, 1]."""
    if isinstance(frames, Tensor):
        return frames.movedim(-1, -3).to(torch.float32).div_(255.0)
    # convert in numpy: the one copy a float conversion makes anyway, and a read-only source
    # (a memory-mapped frame cache) never becomes a tensor that aliases it
    return torch.from_numpy(np.asarray(frames).astype(np.float32)).movedim(-1, -3).div_(255.0)


def history_windows(sequence: Tensor, history_len: int) -> Tensor:
    """The `history_len` entries before each target position of a run.

    sequence: (runs, length, ...) -> (runs, length - history_len, history_len, ...): window `t`
    holds positions `t .. t + history_len - 1`, the history of target position `t + history_len`.
    """
    windows = sequence.unfold(1, history_len, 1)[:, :-1]  # (runs, length - H, ..., H)
    return windows.movedim(-1, 2)
