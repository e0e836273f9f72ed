"""Closed-loop driving in the embedded world: the model steers the car, frame after frame.

Unlike closed-loop *evaluation* (own predictions fed back on recorded frames, while the car follows the
recording), here the camera renders where the car actually is and the kinematic bicycle integrates the
model's steering. Choices, named:
* the model's angle is the front wheels' angle, held for one frame interval: the label it learned is the
  actuator's angle at the capture instant (`ltfed.data.world`), not a command. Passing it through the
  actuator's lag once more would delay it twice: a noise-free pure-pursuit driver sampled at the frame
  rate keeps its lane when its angle is applied so (mean |offset| 0.006 m at 2 fps, 4 episodes) and
  leaves it 46 times when the lag is added (at 5 and 10 fps both keep it);
* the model drives on its own history (`previous_steering_rad=None`: its earlier predictions fill it);
* a lane departure is the rear axle's centre more than `departure_offset_m` (default half a lane, 1.75 m)
  from the lane centre: the car has crossed into the next lane or onto the shoulder. Then a safety driver
  intervenes: the car is put back on the lane centre, aligned with the road, and the model starts a new
  drive (its history cleared);
* a mirrored episode is driven mirrored: the model sees the flipped frame, and its angle is negated back.

Metrics per drive (and pooled over the drives of a model): mean and max |lateral offset| from the lane
centre, distance driven until the first departure, departures per km, steering RMSE against the driver's
noise-free pure-pursuit command at the car's actual state. The recorded driver (the world's pure-pursuit
driver with its noise and lag, i.e. the recording itself) is scored the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ltfed.data.world import (
    ROAD_DS_M, WorldConfig, bicycle_step, episode_scene, pure_pursuit_command, render_view, simulate_drive,
    substeps_per_frame,
)

DRIVER = "recorded driver"


class Predictor(Protocol):
    """`StreamingPredictor` or `OnnxStreamingPredictor`."""

    def reset(self) -> None: ...

    def step(self, frame: np.ndarray, previous_steering_rad: float | None = None) -> float: ...


@dataclass
class DriveLog:
    """One drive of one episode, per frame: where the car was and how it steered."""

    episode: int
    distance_m: list[float] = field(default_factory=list)  # arc length along the road
    lateral_offset_m: list[float] = field(default_factory=list)  # from the lane centre, + left
    steering_rad: list[float] = field(default_factory=list)  # the model's (un-mirrored) angle
    driver_command_rad: list[float] = field(default_factory=list)  # pure pursuit at the car's state
    departures_at_m: list[float] = field(default_factory=list)  # where each intervention happened
    frames: list[np.ndarray] = field(default_factory=list)  # rendered frames kept for the animation

    def summary(self) -> dict[str, float]:
        return drive_summary([self])


def drive_summary(logs: list[DriveLog]) -> dict[str, float]:
    """Lane-keeping metrics pooled over drives: offsets over every frame, distances summed."""
    offsets = np.abs(np.concatenate([np.asarray(log.lateral_offset_m) for log in logs]))
    error = np.concatenate([np.asarray(log.steering_rad) - np.asarray(log.driver_command_rad) for log in logs])
    km = sum(log.distance_m[-1] - log.distance_m[0] for log in logs if log.distance_m) / 1000.0
    departures = sum(len(log.departures_at_m) for log in logs)
    first = [(log.departures_at_m[0] if log.departures_at_m else log.distance_m[-1]) - log.distance_m[0]
             for log in logs if log.distance_m]
    return {"frames": int(offsets.size), "km": km,
            "mean_abs_offset_m": float(offsets.mean()), "max_abs_offset_m": float(offsets.max()),
            "departures": departures, "departures_per_km": departures / km if km > 0 else 0.0,
            "mean_distance_to_first_departure_m": float(np.mean(first)),
            "steering_rmse_vs_pursuit_rad": float(math.sqrt(np.mean(error**2)))}


@dataclass(frozen=True)
class DriveConfig:
    """How a closed-loop drive is run and judged."""

    departure_offset_m: float | None = None  # None: half the lane width
    keep_frames: int = 0  # rendered frames kept per drive for the animation (0: none)


def drive_episode(predictor: Predictor, world: WorldConfig, episode: int,
                  config: DriveConfig = DriveConfig()) -> DriveLog:
    """Let `predictor` steer the car through episode `episode` of `world` for its `frames_per_episode` frames."""
    scene = episode_scene(world, episode)  # a fresh scene: every model sees the same jitter and noise streams
    recorded = simulate_drive(scene.road, scene.speed_mps, scene.steering_lag_s, world, scene.driver_rng)
    substeps, dt = substeps_per_frame(world)
    lane = -0.5 * world.lane_width_m
    limit = 0.5 * world.lane_width_m if config.departure_offset_m is None else config.departure_offset_m
    sign = -1.0 if scene.mirrored else 1.0
    end_m = (len(scene.road.x) - 1) * ROAD_DS_M - world.max_range_m - 10.0  # keep the modelled road ahead in view
    s, e, mu = 0.0, float(recorded.offset[0]), float(recorded.heading_error[0])
    log = DriveLog(episode=int(episode))
    predictor.reset()
    for frame_index in range(world.frames_per_episode):
        if s > end_m:
            break
        frame = render_view(scene, s, e, mu, world)
        angle = sign * predictor.step(frame)
        log.distance_m.append(s)
        log.lateral_offset_m.append(e - lane)
        log.steering_rad.append(angle)
        log.driver_command_rad.append(pure_pursuit_command(scene.road, s, e, mu, world))
        if frame_index < config.keep_frames:
            log.frames.append(frame)
        wheels = min(max(angle, -world.max_steering_rad), world.max_steering_rad)
        for _ in range(substeps):
            s, e, mu = bicycle_step(scene.road, s, e, mu, wheels, scene.speed_mps, dt, world)
        if abs(e - lane) > limit:  # intervention: back to the lane centre, aligned with the road, a new drive
            log.departures_at_m.append(s)
            e, mu = lane, 0.0
            predictor.reset()
    return log


def recorded_drive(world: WorldConfig, episode: int) -> DriveLog:
    """The world's own driver on episode `episode` (what the recording holds), scored like a model."""
    scene = episode_scene(world, episode)
    recorded = simulate_drive(scene.road, scene.speed_mps, scene.steering_lag_s, world, scene.driver_rng)
    lane = -0.5 * world.lane_width_m
    return DriveLog(episode=int(episode), distance_m=recorded.s.tolist(),
                    lateral_offset_m=(recorded.offset - lane).tolist(), steering_rad=recorded.steering.tolist(),
                    driver_command_rad=recorded.command.tolist())


def drive_report(logs: dict[str, list[DriveLog]]) -> dict[str, Any]:
    """JSON-ready: per model the pooled summary and each drive's summary."""
    return {name: {"summary": drive_summary(runs),
                   "drives": [{"episode": log.episode, **log.summary()} for log in runs]}
            for name, runs in logs.items()}


def drive_table(report: dict[str, Any]) -> str:
    """Markdown table of the pooled summaries."""
    lines = ["| driver | km | mean abs offset (m) | max abs offset (m) | departures | departures / km "
             "| mean distance to first departure (m) | steering RMSE vs pure pursuit (rad) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, entry in report.items():
        r = entry["summary"]
        lines.append(f"| {name} | {r['km']:.2f} | {r['mean_abs_offset_m']:.3f} | {r['max_abs_offset_m']:.2f} | "
                     f"{r['departures']} | {r['departures_per_km']:.1f} | "
                     f"{r['mean_distance_to_first_departure_m']:.0f} | {r['steering_rmse_vs_pursuit_rad']:.4f} |")
    return "\n".join(lines)


def write_animation(log: DriveLog, path, *, fps: float, max_steering_rad: float, scale: int = 4,
                    name: str = "") -> None:
    """A GIF of the kept frames (`DriveConfig.keep_frames`), upscaled, with a steering gauge under each:
    the model's angle (red) and the driver's pure-pursuit command at the same place (green)."""
    from PIL import Image, ImageDraw

    from ltfed.io import atomic_path

    if not log.frames:
        raise ValueError("no frames kept: drive with DriveConfig(keep_frames > 0)")
    pictures = []
    for k, frame in enumerate(log.frames):
        height, width = frame.shape[0] * scale, frame.shape[1] * scale
        canvas = Image.new("RGB", (width, height + 28), (20, 20, 20))
        canvas.paste(Image.fromarray(frame).resize((width, height), Image.NEAREST), (0, 0))
        draw = ImageDraw.Draw(canvas)
        centre, half = width // 2, width // 2 - 8
        draw.line([(8, height + 14), (width - 8, height + 14)], fill=(120, 120, 120))
        draw.line([(centre, height + 6), (centre, height + 22)], fill=(120, 120, 120))
        for angle, colour in ((log.driver_command_rad[k], (60, 200, 60)), (log.steering_rad[k], (230, 50, 50))):
            # steering left (positive) is drawn to the left, as the car turns
            x = centre - int(round(max(-1.0, min(1.0, angle / max_steering_rad)) * half))
            draw.rectangle([(x - 3, height + 7), (x + 3, height + 21)], fill=colour)
        draw.text((4, 2), f"{name} {log.distance_m[k]:.0f} m  offset {log.lateral_offset_m[k]:+.2f} m",
                  fill=(255, 255, 0))
        pictures.append(canvas)
    with atomic_path(path) as tmp:
        pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:],
                         duration=int(round(1000 / fps)), loop=0)
