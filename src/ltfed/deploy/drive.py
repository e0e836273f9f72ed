"""Closed-loop driving in the embedded world: the model steers the car, frame after frame.

Unlike closed-loop *evaluation* (own predictions fed back on recorded frames, while the car follows the
recording), here the camera renders where the car actually is and the kinematic bicycle integrates the
model's steering (`ltfed.data.world_env.WorldEnv`, a Gymnasium environment). Choices, named:
* the model's angle is the front wheels' angle, held for one frame interval: the label it learned is the
  actuator's angle at the capture instant (`ltfed.data.world`), not a command. Passing it through the
  actuator's lag once more would delay it twice: a noise-free pure-pursuit driver sampled at the frame
  rate keeps its lane when its angle is applied so (mean |offset| 0.006 m at 2 fps, 4 episodes) and
  leaves it 46 times when the lag is added (at 5 and 10 fps both keep it);
* the model drives on its own history (`previous_steering_rad=None`: its earlier predictions fill it);
* an intervention is the rear axle's centre more than `departure_offset_m` (default half a lane, 1.75 m)
  from the lane centre: the car has crossed into the next lane or onto the shoulder. Then a safety driver
  puts the car back on the lane centre, aligned with the road, and the model starts a new drive (its
  history cleared);
* a mirrored episode is driven mirrored: the model sees the flipped frame, and its angle is negated back.

Metrics (`ltfed.data.drives.drive_summary`): interventions per km, the mean distance between them, NVIDIA's
autonomy, completion before the first intervention, lateral offset, heading error, steering jerk and the
steering error against the expert. Two reference drivers are scored the same way: the recorded driver (the
world's pure-pursuit driver with its noise and lag: what the recording holds) and the noise-free expert (pure
pursuit, applied as the models' angles are).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ltfed.data.drives import DriveLog, drive_summary, spread
from ltfed.data.world import WorldConfig, episode_scene, simulate_drive
from ltfed.data.world_env import WorldEnv

DRIVER = "recorded driver"
EXPERT = "noise-free expert"


class Predictor(Protocol):
    """`StreamingPredictor` or `OnnxStreamingPredictor`."""

    def reset(self) -> None: ...

    def step(self, frame: np.ndarray, previous_steering_rad: float | None = None) -> float: ...


class ExpertDriver:
    """The world's expert as a driver: the noise-free pure-pursuit command the environment reports for the
    state it rendered (`info["expert_action_rad"]`)."""

    reads_info = True

    def reset(self) -> None:
        pass

    def act(self, frame: np.ndarray, info: dict[str, Any]) -> float:
        return float(info["expert_action_rad"])


@dataclass(frozen=True)
class DriveConfig:
    """How a closed-loop drive is run and judged."""

    departure_offset_m: float | None = None  # None: half the lane width
    keep_frames: int = 0  # rendered frames kept per drive for the animation (0: none)


def drive_episode(predictor, world: WorldConfig, episode: int, config: DriveConfig = DriveConfig()) -> DriveLog:
    """Let `predictor` (a `Predictor`, or a driver with `reads_info` whose `act(frame, info)` reads the
    environment's info, as `ExpertDriver`) steer the car through episode `episode` of `world` for its
    `frames_per_episode` frames."""
    env = WorldEnv(world, departure_offset_m=config.departure_offset_m)
    frame, info = env.reset(options={"episode": episode})
    log = DriveLog(episode=int(episode), dt_s=info["dt_s"])
    sign = -1.0 if info["mirrored"] else 1.0
    reads_info = getattr(predictor, "reads_info", False)
    predictor.reset()
    while True:
        angle = predictor.act(frame, info) if reads_info else predictor.step(frame)
        log.distance_m.append(info["distance_m"])
        log.lateral_offset_m.append(info["lateral_offset_m"])
        log.heading_error_rad.append(info["heading_error_rad"])
        log.steering_rad.append(sign * angle)
        log.driver_command_rad.append(sign * info["expert_action_rad"])
        if len(log.frames) < config.keep_frames:
            log.frames.append(frame)
        frame, _, terminated, truncated, info = env.step(angle)
        if info["intervention"]:  # the car is back on the lane centre: a new drive, with no history
            log.interventions_at_m.append(info["distance_m"])
            predictor.reset()
        if terminated or truncated:
            return log


def recorded_drive(world: WorldConfig, episode: int) -> DriveLog:
    """The world's own driver on episode `episode` (what the recording holds), scored like a model."""
    scene = episode_scene(world, episode)
    recorded = simulate_drive(scene.road, scene.speed_mps, scene.steering_lag_s, world, scene.driver_rng)
    lane = -0.5 * world.lane_width_m
    return DriveLog(episode=int(episode), dt_s=1.0 / world.fps, distance_m=recorded.s.tolist(),
                    lateral_offset_m=(recorded.offset - lane).tolist(),
                    heading_error_rad=recorded.heading_error.tolist(), steering_rad=recorded.steering.tolist(),
                    driver_command_rad=recorded.command.tolist())


def drive_report(logs: dict[str, list[DriveLog]]) -> dict[str, Any]:
    """JSON-ready: per driver the pooled summary, each drive's summary, and mean ± std over the drives."""
    report = {}
    for name, runs in logs.items():
        drives = [{"episode": log.episode, **log.summary()} for log in runs]
        report[name] = {"summary": drive_summary(runs), "drives": drives, "spread": spread(drives)}
    return report


def drive_table(report: dict[str, Any]) -> str:
    """Markdown table: pooled distance and interventions; per-drive metrics as mean ± std over the drives (the
    value alone where there is one drive)."""
    lines = ["| driver | km | interventions | interventions / km | mean km between | autonomy % "
             "| completion before 1st | mean abs offset (m) | max abs offset (m) | mean abs heading (deg) "
             "| steering jerk (rad/s²) | steering RMSE vs expert (rad) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, entry in report.items():
        r, s = entry["summary"], entry.get("spread") or spread([entry["summary"]])
        several = len(entry.get("drives", ())) > 1

        def cell(metric: str, fmt: str, scale: float = 1.0) -> str:
            mean = f"{s[metric]['mean'] * scale:{fmt}}"
            return f"{mean} ± {s[metric]['std'] * scale:{fmt}}" if several else mean

        between = r["mean_distance_between_interventions_m"]
        between = f"{between / 1000:.2f}" if between is not None else f"> {r['km']:.2f}"
        lines.append(f"| {name} | {r['km']:.2f} | {r['interventions']} | {cell('interventions_per_km', '.2f')} | "
                     f"{between} | {cell('autonomy_pct', '.1f')} | "
                     f"{cell('completion_before_first_intervention', '.2f')} "
                     f"| {cell('mean_abs_offset_m', '.3f')} | {cell('max_abs_offset_m', '.2f')} | "
                     f"{cell('mean_abs_heading_error_rad', '.2f', 180 / math.pi)} | "
                     f"{cell('steering_jerk_rad_s2', '.2f')} | {r['steering_rmse_vs_pursuit_rad']:.4f} |")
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
