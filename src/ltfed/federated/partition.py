"""Partitioning a recording's episodes into silos (vehicles), IID or not.

Whole episodes are the unit: an episode is never split across silos, so every temporal window
(current frame + history) stays inside one silo. An episode's condition is the categorical
label `recording.conditions[episode_id]["condition"]` (e.g. "dusk_fog").

Schemes (`PARTITION_SCHEMES`):
- `condition` (default): non-IID like the paper's Carla lighting/weather silos. Each silo holds
  as few conditions as possible: with at least as many conditions as silos, conditions are never
  split (each goes whole to one silo, largest first onto the silo with fewest episodes); with
  more silos than conditions, every silo holds exactly one condition, and each condition gets a
  number of silos proportional to its episodes (its episodes dealt in contiguous blocks).
  Deterministic: `seed` is not used.
- `iid`: a seeded random permutation of the episodes cut into equal parts (sizes differ by ≤ 1).
- `dirichlet`: per condition c, silo proportions p_c ~ Dir(alpha · 1) (seeded) and each of c's
  episodes goes to silo i with probability p_c,i. Large alpha ≈ a uniform random assignment; small
  alpha puts each condition in few silos. An empty silo is then filled deterministically (below).

- `given`: the silos the data defines: episode e goes to silo `conditions[e]["silo"]` (the
  official LTTD split's `train/<k>.npz` files). Chosen automatically in place of `condition`
  (the default) when every episode has an integer "silo" label, or asked for explicitly
  (`federation.partition = "given"`, an error without the labels); `iid` and `dirichlet` still
  re-partition such data. The labels must be 0..K-1 with K equal to `n_silos` (the topology's
  node count), else a ConfigError naming both numbers.

Sizes are balanced in episodes, not frames: episodes are the unit of assignment.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError, DataError

PARTITION_SCHEMES = ("condition", "iid", "dirichlet")
GIVEN = "given"  # not in PARTITION_SCHEMES (the schemes for any data): it needs the data's silo labels
UNKNOWN_CONDITION = "unknown"


def episode_condition(recording: DrivingRecording, episode_id: int) -> str:
    """The categorical condition label of one episode ("unknown" where the recording has none)."""
    conditions = recording.conditions
    if 0 <= episode_id < len(conditions):
        label = conditions[episode_id].get("condition")
        if label is not None:
            return str(label)
    return UNKNOWN_CONDITION


def given_silos(recording: DrivingRecording) -> np.ndarray | None:
    """(n_episodes,) the "silo" label of every episode in storage order, or None unless all have one."""
    labels = []
    for e in recording.episode_ids().tolist():
        info = recording.conditions[e] if 0 <= e < len(recording.conditions) else {}
        label = info.get("silo")
        if isinstance(label, bool) or not isinstance(label, (int, np.integer)):
            return None
        labels.append(int(label))
    return np.asarray(labels, dtype=np.int64) if labels else None


def resolve_scheme(recording: DrivingRecording, scheme: str) -> str:
    """The scheme `partition_episodes` applies: `given` in place of `condition` when every episode
    has a "silo" label, else `scheme` itself."""
    if scheme == "condition" and given_silos(recording) is not None:
        return GIVEN
    return scheme


def partition_episodes(recording: DrivingRecording, n_silos: int, *, scheme: str = "condition",
                       alpha: float = 0.5, seed: int = 0) -> list[np.ndarray]:
    """Episode ids per silo: a list of `n_silos` int64 arrays, each non-empty, in storage order.

    Every episode of `recording` is in exactly one silo. Raises `ConfigError` for an unknown
    scheme, a non-positive `alpha`, or an `n_silos` outside 1..n_episodes.
    """
    if scheme not in PARTITION_SCHEMES and scheme != GIVEN:
        raise ConfigError(f"unknown partition scheme {scheme!r}; valid schemes: "
                          f"{', '.join(PARTITION_SCHEMES + (GIVEN,))}")
    if resolve_scheme(recording, scheme) == GIVEN:
        return _given(recording, given_silos(recording), n_silos)
    episodes = recording.episode_ids()
    if not isinstance(n_silos, (int, np.integer)) or not 1 <= n_silos <= len(episodes):
        raise ConfigError(f"n_silos must be an integer between 1 and the number of episodes "
                          f"({len(episodes)} in {recording.name!r}), got {n_silos!r}: every silo needs "
                          f"at least one whole episode")
    if scheme == "dirichlet" and not alpha > 0:
        raise ConfigError(f"dirichlet alpha must be > 0, got {alpha}")
    labels = [episode_condition(recording, int(e)) for e in episodes]

    if scheme == "condition":
        silo_of = _by_condition(labels, int(n_silos))
    elif scheme == "iid":
        silo_of = _iid(len(episodes), int(n_silos), np.random.default_rng(seed))
    else:
        silo_of = _dirichlet(labels, int(n_silos), alpha, np.random.default_rng(seed))
    return [episodes[silo_of == s] for s in range(n_silos)]


def _given(recording: DrivingRecording, silo_of: np.ndarray | None, n_silos: int) -> list[np.ndarray]:
    if silo_of is None:
        raise ConfigError(f"partition 'given': not every episode of {recording.name!r} has a \"silo\" label; "
                          f"use partition condition, iid or dirichlet")
    found = sorted(set(silo_of.tolist()))
    if found != list(range(len(found))):
        raise DataError(f"{recording.name!r}: silo labels must be 0..K-1 without gaps, got {found}")
    if len(found) != n_silos:
        raise ConfigError(f"the data defines {len(found)} silos but the topology has {n_silos} nodes; pick a "
                          f"topology with {len(found)} nodes (e.g. synthetic:{len(found)}) or re-partition with "
                          f"federation.partition=iid or dirichlet")
    episodes = recording.episode_ids()
    return [episodes[silo_of == s] for s in range(n_silos)]


# Each helper returns `silo_of`: (n_episodes,) the silo of each episode, in storage order.

def _by_condition(labels: list[str], n_silos: int) -> np.ndarray:
    groups: dict[str, list[int]] = {}
    for index, label in enumerate(labels):
        groups.setdefault(label, []).append(index)
    names = sorted(groups)
    silo_of = np.empty(len(labels), dtype=np.int64)

    if n_silos <= len(names):
        # Whole conditions, largest first, each onto the silo holding the fewest episodes so far.
        load = np.zeros(n_silos, dtype=np.int64)
        for name in sorted(names, key=lambda n: (-len(groups[n]), n)):
            silo = int(np.argmin(load))
            silo_of[groups[name]] = silo
            load[silo] += len(groups[name])
        return silo_of

    # More silos than conditions: k_c >= 1 silos per condition, each extra silo going to the
    # condition with the most episodes per silo (that still has an episode to spare).
    sizes = np.array([len(groups[n]) for n in names])
    k = np.ones(len(names), dtype=np.int64)
    for _ in range(n_silos - len(names)):
        ratio = np.where(k < sizes, sizes / k, -1.0)
        k[int(np.argmax(ratio))] += 1
    first_silo = 0
    for name, k_c in zip(names, k):
        for offset, block in enumerate(np.array_split(np.array(groups[name]), k_c)):
            silo_of[block] = first_silo + offset
        first_silo += int(k_c)
    return silo_of


def _iid(n_episodes: int, n_silos: int, rng: np.random.Generator) -> np.ndarray:
    silo_of = np.empty(n_episodes, dtype=np.int64)
    for silo, block in enumerate(np.array_split(rng.permutation(n_episodes), n_silos)):
        silo_of[block] = silo
    return silo_of


def _dirichlet(labels: list[str], n_silos: int, alpha: float, rng: np.random.Generator) -> np.ndarray:
    silo_of = np.empty(len(labels), dtype=np.int64)
    for name in sorted(set(labels)):
        members = [i for i, label in enumerate(labels) if label == name]
        p = rng.dirichlet(np.full(n_silos, alpha))
        silo_of[members] = rng.choice(n_silos, size=len(members), p=p)
    return _fill_empty_silos(silo_of, labels, n_silos)


def _fill_empty_silos(silo_of: np.ndarray, labels: list[str], n_silos: int) -> np.ndarray:
    """Give each empty silo one episode from the fullest silo (of that silo's commonest condition).

    A fix-up rather than a re-draw: with small alpha and few episodes a re-draw may need very
    many tries, and re-drawing until no silo is empty biases the draws toward even proportions.
    Moving single episodes changes the draw as little as possible and is deterministic.
    """
    silo_of = silo_of.copy()
    for empty in range(n_silos):
        if np.any(silo_of == empty):
            continue
        counts = np.bincount(silo_of, minlength=n_silos)
        donor = int(np.argmax(counts))  # has >= 2 episodes, since n_silos <= n_episodes
        held = np.flatnonzero(silo_of == donor)
        commonest = Counter(labels[i] for i in held).most_common(1)[0][0]
        moved = [i for i in held if labels[i] == commonest][-1]
        silo_of[moved] = empty
    return silo_of


# ---------------------------------------------------------------------------------------------
# using and reporting a partition
# ---------------------------------------------------------------------------------------------

def silo_recordings(recording: DrivingRecording, parts: list[np.ndarray]) -> list[DrivingRecording]:
    """One recording per silo holding its episodes (named `<name>/silo<i>`)."""
    _check_parts(recording, parts)
    return [recording.select_episodes(ids, name=f"{recording.name}/silo{i}") for i, ids in enumerate(parts)]


def partition_stats(recording: DrivingRecording, parts: list[np.ndarray]) -> list[dict[str, Any]]:
    """Per silo: episodes, frames, condition counts and steering mean/std (rad), for logs (JSON-ready)."""
    _check_parts(recording, parts)
    bounds = dict(zip(recording.episode_ids().tolist(), recording.episode_bounds()))
    stats = []
    for silo, ids in enumerate(parts):
        steering = np.concatenate([recording.steering_rad[slice(*bounds[int(e)])] for e in ids] or [np.zeros(0)])
        conditions = Counter(episode_condition(recording, int(e)) for e in ids)
        stats.append({
            "silo": silo,
            "episodes": len(ids),
            "frames": int(steering.size),
            "conditions": dict(sorted(conditions.items())),
            "steering_mean_rad": float(steering.mean()) if steering.size else float("nan"),
            "steering_std_rad": float(steering.std()) if steering.size else float("nan"),
        })
    return stats


def partition_summary(recording: DrivingRecording, parts: list[np.ndarray]) -> str:
    """A printable table: one row per silo (episodes, frames, steering, conditions held × count)."""
    header = f"{'silo':>4}  {'episodes':>8}  {'frames':>7}  {'steering mean ± std (rad)':>25}  conditions"
    rows = [header, "-" * len(header)]
    for s in partition_stats(recording, parts):
        held = ", ".join(f"{name}×{count}" for name, count in s["conditions"].items())
        steering = f"{s['steering_mean_rad']:+.4f} ± {s['steering_std_rad']:.4f}"
        rows.append(f"{s['silo']:>4}  {s['episodes']:>8}  {s['frames']:>7}  {steering:>25}  {held}")
    return "\n".join(rows)


def _check_parts(recording: DrivingRecording, parts: list[np.ndarray]) -> None:
    known = set(recording.episode_ids().tolist())
    seen: set[int] = set()
    for silo, ids in enumerate(parts):
        for e in np.asarray(ids).tolist():
            if e not in known:
                raise DataError(f"silo {silo}: episode {e} is not in recording {recording.name!r}")
            if e in seen:
                raise DataError(f"silo {silo}: episode {e} is already in another silo")
            seen.add(e)
