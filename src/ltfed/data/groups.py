"""Whole-group episode selection: the unit a split must not cut.

Real recordings label episodes with a "group" in `recording.conditions` (the pieces of one
recorded sequence, its side cameras): putting one piece in train and the next in test would
leak. Episodes without a "group" are groups of their own.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ltfed.data.recording import DrivingRecording


def episode_groups(recording: DrivingRecording, ids: np.ndarray | list[int]) -> list[list[int]]:
    """Episode ids grouped by their "group" label, groups in first-appearance order."""
    groups: dict[Any, list[int]] = {}
    for e in np.asarray(ids, dtype=np.int64).tolist():
        info = recording.conditions[e] if 0 <= e < len(recording.conditions) else {}
        groups.setdefault(info.get("group", ("episode", e)), []).append(int(e))
    return list(groups.values())


def take_groups(groups: list[list[int]], fraction: float, rng: np.random.Generator, *, keep: int = 1,
                minimum: int = 1) -> tuple[list[int], list[int]]:
    """Seeded whole groups taken until they hold round(fraction x episodes) episodes (at least
    `minimum`, none when fraction is 0), leaving at least `keep` groups.

    Returns (taken episode ids, remaining episode ids), each in the groups' order.
    """
    n_episodes = sum(len(g) for g in groups)
    want = max(minimum, round(n_episodes * fraction)) if fraction > 0 else 0
    chosen: set[int] = set()
    left = len(groups)
    for g in rng.permutation(len(groups)).tolist():
        if sum(len(groups[i]) for i in chosen) >= want or left <= keep:
            break
        chosen.add(g)
        left -= 1
    taken = [e for i, g in enumerate(groups) if i in chosen for e in g]
    rest = [e for i, g in enumerate(groups) if i not in chosen for e in g]
    return taken, rest
