"""Closed-loop drives and how they are scored: a `DriveLog` per drive, `drive_summary` over drives.

A drive is one episode of a world driven by somebody (a model, the expert, the recorded driver), logged per
frame in the road's convention (+ left). The metrics (`drive_summary`): interventions per km and the mean
distance between interventions; NVIDIA's autonomy (Bojarski et al. 2016: `100 (1 - interventions x 6 s /
elapsed s)`, floored at 0; it depends on the speed); the completion before the first intervention (the fraction
of the drive's distance); mean and max |lateral offset| from the lane centre and |heading error|; the steering
jerk (RMS of the angle's second time difference between consecutive frames of one drive, rad/s^2); the steering
RMSE against the expert's command at the car's actual state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ltfed.checks import check_at_least, check_positive

AUTONOMY_PENALTY_S = 6.0  # NVIDIA's autonomy metric: each intervention costs this much time


@dataclass
class DriveLog:
    """One drive of one episode, per frame: where the car was and how it steered (road convention: + left)."""

    episode: int
    dt_s: float = 0.0  # time between frames
    distance_m: list[float] = field(default_factory=list)  # arc length along the road
    lateral_offset_m: list[float] = field(default_factory=list)  # from the lane centre, + left
    heading_error_rad: list[float] = field(default_factory=list)  # car heading - road heading, + left
    steering_rad: list[float] = field(default_factory=list)  # the driver's (un-mirrored) angle
    driver_command_rad: list[float] = field(default_factory=list)  # pure pursuit at the car's state
    interventions_at_m: list[float] = field(default_factory=list)  # where each intervention happened
    frames: list[np.ndarray] = field(default_factory=list)  # rendered frames kept for the animation

    def summary(self) -> dict[str, float]:
        return drive_summary([self])


def _segments(log: DriveLog) -> list[np.ndarray]:
    """The drive's steering cut at its interventions (a new drive starts after each)."""
    steering = np.asarray(log.steering_rad, dtype=np.float64)
    distance = np.asarray(log.distance_m, dtype=np.float64)
    cuts = np.searchsorted(distance, np.asarray(log.interventions_at_m, dtype=np.float64), side="right")
    return [part for part in np.split(steering, cuts) if len(part)]


def drive_summary(logs: list[DriveLog]) -> dict[str, float]:
    """Lane-keeping metrics pooled over drives: offsets over every frame, distances and times summed."""
    offsets = np.abs(np.concatenate([np.asarray(log.lateral_offset_m) for log in logs]))
    headings = np.abs(np.concatenate([np.asarray(log.heading_error_rad) for log in logs]))
    error = np.concatenate([np.asarray(log.steering_rad) - np.asarray(log.driver_command_rad) for log in logs])
    driven = [log for log in logs if log.distance_m]
    km = sum(log.distance_m[-1] - log.distance_m[0] for log in driven) / 1000.0
    seconds = sum(len(log.distance_m) * log.dt_s for log in driven)
    interventions = sum(len(log.interventions_at_m) for log in logs)
    first = [(log.interventions_at_m[0] if log.interventions_at_m else log.distance_m[-1]) - log.distance_m[0]
             for log in driven]
    completion = [f / max(log.distance_m[-1] - log.distance_m[0], 1e-9) for f, log in zip(first, driven)]
    jerks = [np.diff(part, 2) / log.dt_s**2 for log in driven if log.dt_s > 0 for part in _segments(log)
             if len(part) > 2]
    jerk = np.concatenate(jerks) if jerks else np.zeros(0)
    return {"frames": int(offsets.size), "km": km, "seconds": seconds,
            "interventions": interventions, "interventions_per_km": interventions / km if km > 0 else 0.0,
            # None when the driver never needed one: the distance driven is then only a lower bound
            "mean_distance_between_interventions_m": 1000.0 * km / interventions if interventions else None,
            "autonomy_pct": max(0.0, 100.0 * (1.0 - interventions * AUTONOMY_PENALTY_S / seconds)) if seconds else 0.0,
            "completion_before_first_intervention": float(np.mean(completion)) if completion else 0.0,
            "mean_distance_to_first_intervention_m": float(np.mean(first)) if first else 0.0,
            "mean_abs_offset_m": float(offsets.mean()), "max_abs_offset_m": float(offsets.max()),
            "mean_abs_heading_error_rad": float(headings.mean()), "max_abs_heading_error_rad": float(headings.max()),
            "steering_jerk_rad_s2": float(math.sqrt(np.mean(jerk**2))) if jerk.size else 0.0,
            "steering_rmse_vs_pursuit_rad": float(math.sqrt(np.mean(error**2)))}


# the per-drive metrics a report gives as mean ± std over drives (episodes, and seeds when pooled over runs)
SPREAD_METRICS = ("interventions_per_km", "autonomy_pct", "completion_before_first_intervention",
                  "mean_abs_offset_m", "max_abs_offset_m", "mean_abs_heading_error_rad", "steering_jerk_rad_s2")


def spread(drives: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """{metric: {"mean", "std"}} over per-drive summaries (population std; 0 for one drive)."""
    return {name: {"mean": float(np.mean([d[name] for d in drives])), "std": float(np.std([d[name] for d in drives]))}
            for name in SPREAD_METRICS}


@dataclass(frozen=True)
class DriveTestConfig:
    """The closed-loop test drives a run on a world with an expert (the embedded world) scores every model by:
    each model drives the first `test_episodes` test episodes from the recorded start, by itself."""

    test_episodes: int = 3  # 0: no test drives
    # an intervention is the car this far from the lane centre (None: half a lane)
    departure_offset_m: float | None = None
    # frames a test drive lasts (None: the world's frames_per_episode); a longer drive goes on along the same
    # held-out road, generated longer (its first frames are the shorter drive's)
    frames_per_episode: int | None = None

    # a stored run config without this section (older ltfed) drove no test episodes
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {"test_episodes": 0, "departure_offset_m": None,
                                                 "frames_per_episode": None}

    def __post_init__(self) -> None:
        check_at_least("drive.test_episodes", self.test_episodes, 0)
        if self.frames_per_episode is not None:
            check_at_least("drive.frames_per_episode", self.frames_per_episode, 2)
        if self.departure_offset_m is not None:
            check_positive("drive.departure_offset_m", self.departure_offset_m)
