"""The embedded default dataset: a procedural first-person driving world.

Each episode is one drive along its own procedurally generated road: straights and left/right
curves of random radius joined by clothoid transitions (curvature ramps linearly with arc
length). A car with a kinematic bicycle model drives it at a constant per-episode speed, steered
by a simulated driver: pure pursuit of the lane centre at a fixed look-ahead distance, plus
temporally correlated (Ornstein-Uhlenbeck) driver noise, passed through a first-order steering
actuator lag and clipped to the maximum steering angle. A forward pinhole camera mounted above
the car renders, at `fps` frames per second, the road surface, dashed centre marking, solid edge
lines, the roadside, the horizon and the sky, under per-episode conditions (time of day, fog,
rain, road and marking colours, camera jitter).

Conventions
-----------
* World frame: x, y on the ground plane, z up; headings are counter-clockwise from +x.
* Vehicle frame: origin at the rear axle, x forward, y to the LEFT, z up.
* Curvature is positive for a road turning LEFT (counter-clockwise), in 1/m.
* Lateral offsets are positive to the LEFT of the reference line (m); heading errors are
  positive when the car points LEFT of the road direction (rad).
* `steering_rad` is the front-wheel steering angle in radians, positive = steering LEFT
  (yaw rate = speed * tan(steering) / wheelbase, counter-clockwise). It is the actuator's
  angle at the instant the frame is captured.
* Image: row 0 is the top, column 0 the left; a point to the car's left appears at smaller
  columns. Roads drive on the right: the car follows the centre of the right-hand lane.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ltfed.checks import check_at_least, check_between, check_positive
from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError, DataError

# Bump whenever a change to this module changes the generated data (invalidates caches).
GENERATOR_VERSION = 2  # 2: the road is drawn in the first frames of an episode (s < 4 m) too

TIMES_OF_DAY = ("day", "dusk", "night")
WEATHERS = ("clear", "fog", "rain")


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldConfig:
    """Everything that determines a generated world; equal configs give bit-identical worlds.

    Ranges given as (low, high) pairs are drawn uniformly per episode (speed, lag) or per road
    segment (lengths, radii, angles).

    Why `fps` = 2: the car covers 2.5-5 m between frames, about the driver's 4 m look-ahead, so
    each frame shows a new stretch of road the steering history cannot extrapolate, while at 10 fps
    steering is so smooth the history alone predicts it (docs/experiments.md "Making LTTD earn its place"
    gives the linear fit's RMSE per frame rate). The 5-frame history then spans 2.5 s, over which the lag and
    driver-noise state (invisible in a single frame) still matter.
    """

    seed: int = 0  # fixes every episode (episode k is seeded from (seed, k))
    n_episodes: int = 100  # episodes generated (split into train / validation / test by whole episodes)
    frames_per_episode: int = 500  # frames recorded per episode
    height: int = 48  # image rows
    width: int = 96  # image columns
    fps: float = 2.0  # frames recorded per simulated second (see above)

    # Road: straights and curves (|radius| >= speed^2 / max_lateral_accel) joined by clothoids.
    lane_width_m: float = 3.5  # two lanes; the road is twice this wide
    straight_length_m: tuple[float, float] = (0.0, 30.0)  # length of a straight (uniform in this range)
    curve_radius_m: tuple[float, float] = (10.0, 50.0)  # radius of a curve, uniform; at least speed² / max accel
    curve_angle_deg: tuple[float, float] = (5.0, 45.0)  # heading change of one curve
    transition_length_m: tuple[float, float] = (0.0, 3.0)  # curvature ramp into / out of a curve
    max_lateral_accel_mps2: float = 4.0  # bounds the curvature at the episode's speed
    dash_length_m: float = 3.0  # centre marking: dash, then gap
    dash_gap_m: float = 6.0  # the gap between two dashes

    # Vehicle (kinematic bicycle) and driver (pure pursuit + OU noise through a first-order lag).
    speed_mps: tuple[float, float] = (5.0, 10.0)  # constant within an episode
    wheelbase_m: float = 2.7  # the bicycle model's axle distance
    max_steering_rad: float = 0.5  # the steering angle's bound (executed angles are clipped to it)
    lookahead_m: float = 4.0  # pure-pursuit target distance along the lane centre
    # The expert of a car steered once per frame (the command `WorldEnv` reports: DAgger's labels, the
    # noise-free expert's drives) pursues a point at least this many frame intervals of travel ahead
    # (`frame_rate_command`); 0: `lookahead_m` alone, as the recorded driver, who steers continuously.
    expert_lookahead_frames: float = 1.5
    steering_lag_s: tuple[float, float] = (0.1, 0.25)  # actuator time constant
    driver_noise_rad: float = 0.02  # stationary std of the OU noise added to the command
    driver_noise_tau_s: float = 5.0  # its correlation time
    sim_dt_s: float = 0.02  # integration step (rounded to divide the frame interval)
    initial_offset_m: float = 0.3  # max |start offset| from the lane centre

    # Camera: a forward pinhole camera, pitched down, above the road.
    camera_height_m: float = 1.4
    camera_forward_m: float = 1.5  # ahead of the rear axle
    camera_pitch_deg: float = 7.0  # downwards
    horizontal_fov_deg: float = 90.0  # the camera's horizontal field of view
    max_range_m: float = 150.0  # the road is modelled this far ahead

    # Conditions, drawn per episode (uniformly from these lists).
    times_of_day: tuple[str, ...] = TIMES_OF_DAY
    weathers: tuple[str, ...] = WEATHERS  # clear, fog, rain: fog fades the far road, rain adds streaks and darkens
    camera_jitter_deg: float = 0.6  # per-frame pitch/yaw/roll std is up to this
    sensor_noise_levels: float = 2.0  # std of the per-pixel noise, in 0-255 intensity levels

    # Mirrored episodes: this fraction of the episodes is recorded left-right mirrored (frames flipped,
    # steering and every signed extra negated: a country that drives on the left), and their condition
    # gets a "_mirrored" suffix, so the condition partition puts them on silos of their own (0: none).
    mirrored_fraction: float = 0.0

    # Ground-truth extras: distances ahead (m, from the rear axle) of `curvature_ahead`.
    curvature_distances_m: tuple[float, ...] = (0.0, 4.0, 8.0, 12.0, 16.0, 24.0, 32.0)

    # a stored config without the key (older ltfed): its frame-rate expert pursued `lookahead_m` alone
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {"expert_lookahead_frames": 0.0}

    def __post_init__(self) -> None:
        # Normalise what a TOML/JSON config or numpy gives (lists, numpy scalars, ints for
        # floats) so equal configs hash to the same cache key.
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _normalise(getattr(self, f.name), f.default))
        validate_config(self)


def _normalise(value: Any, default: Any) -> Any:
    if isinstance(value, (list, tuple)):
        inner = default[0] if isinstance(default, tuple) and default else None
        return tuple(_normalise(v, inner) for v in value)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _fail(field: str, message: str) -> None:
    raise ConfigError(f"data.world.{field}: {message}")


def validate_config(config: WorldConfig) -> None:
    """Raise `ConfigError` naming the first field whose type or value is out of range."""
    ints = {"seed": 0, "n_episodes": 1, "frames_per_episode": 2, "height": 16, "width": 16}
    for name, low in ints.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(name, f"must be an integer, got {value!r}")
        check_at_least(f"data.world.{name}", value, low)
    positive = [
        "fps", "lane_width_m", "max_lateral_accel_mps2", "dash_length_m", "dash_gap_m", "wheelbase_m",
        "max_steering_rad", "lookahead_m", "driver_noise_tau_s", "sim_dt_s", "camera_height_m",
        "horizontal_fov_deg", "max_range_m",
    ]
    non_negative = ["driver_noise_rad", "initial_offset_m", "camera_forward_m", "camera_jitter_deg",
                    "sensor_noise_levels", "camera_pitch_deg", "mirrored_fraction", "expert_lookahead_frames"]
    for name in positive + non_negative:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            _fail(name, f"must be a finite number, got {value!r}")
        if name in positive:
            check_positive(f"data.world.{name}", value)
        check_at_least(f"data.world.{name}", value, 0)
    ranges = {
        "straight_length_m": 0.0, "curve_radius_m": 1e-9, "curve_angle_deg": 1e-9,
        "transition_length_m": 0.0, "speed_mps": 1e-9, "steering_lag_s": 1e-9,
    }
    for name, low in ranges.items():
        value = getattr(config, name)
        if (not isinstance(value, tuple) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            _fail(name, f"must be a (low, high) pair of numbers, got {value!r}")
        if not all(math.isfinite(v) for v in value):
            _fail(name, f"must be finite numbers, got {value!r}")
        if value[0] < low or value[1] < value[0]:
            _fail(name, f"needs {low} <= low <= high, got {value!r}")
    check_between("data.world.mirrored_fraction", config.mirrored_fraction, 0, 1, include_high=True)
    if config.fps * config.sim_dt_s > 1.0:
        _fail("sim_dt_s", f"must not exceed the frame interval 1/fps = {1 / config.fps:.4g} s")
    check_between("data.world.horizontal_fov_deg", config.horizontal_fov_deg, 0, 170, include_low=False)
    check_between("data.world.camera_pitch_deg", config.camera_pitch_deg, 0, 45)
    for name, allowed in (("times_of_day", TIMES_OF_DAY), ("weathers", WEATHERS)):
        value = getattr(config, name)
        if not isinstance(value, tuple) or not value or any(v not in allowed for v in value):
            _fail(name, f"must be a non-empty list drawn from {list(allowed)}, got {value!r}")
    dists = config.curvature_distances_m
    if (not isinstance(dists, tuple) or not dists
            or not all(isinstance(d, (int, float)) and not isinstance(d, bool) and 0 <= d <= 200 for d in dists)):
        _fail("curvature_distances_m", f"must be a non-empty list of distances in [0, 200] m, got {dists!r}")


# ----------------------------------------------------------------------------------------------
# Road geometry
# ----------------------------------------------------------------------------------------------

ROAD_DS_M = 0.25  # arc-length step of the sampled centreline


@dataclass
class Road:
    """A centreline sampled every `ROAD_DS_M` metres of arc length from s = 0."""

    curvature: np.ndarray  # (n,) 1/m, positive = turning left
    heading: np.ndarray  # (n,) rad
    x: np.ndarray  # (n,) m
    y: np.ndarray  # (n,) m

    def index(self, s: np.ndarray | float) -> np.ndarray:
        return np.clip(np.rint(np.asarray(s) / ROAD_DS_M).astype(np.int64), 0, len(self.x) - 1)


def make_road(length_m: float, speed_mps: float, config: WorldConfig, rng: np.random.Generator) -> Road:
    """Straights and curves with linear-curvature (clothoid) transitions, `length_m` long."""
    n = int(math.ceil(length_m / ROAD_DS_M)) + 1
    # The slowest sensible radius at this speed keeps the lateral acceleration plausible.
    r_low = max(config.curve_radius_m[0], speed_mps**2 / config.max_lateral_accel_mps2)
    r_high = max(config.curve_radius_m[1], r_low)
    knots_s, knots_k = [0.0], [0.0]
    s = float(rng.uniform(*config.straight_length_m)) * 0.5
    knots_s.append(s)
    knots_k.append(0.0)
    sign = float(rng.choice([-1.0, 1.0]))
    while s < length_m:
        # Alternate left/right more often than not: balanced steering and S-bends.
        sign = -sign if rng.random() < 0.7 else sign
        kappa = sign / rng.uniform(r_low, r_high)
        ramp = float(rng.uniform(*config.transition_length_m))
        arc = math.radians(rng.uniform(*config.curve_angle_deg)) / abs(kappa)
        s += ramp
        knots_s.append(s)
        knots_k.append(kappa)
        s += max(arc - ramp, ROAD_DS_M)  # the ramps' half-angles count towards the curve's angle
        knots_s.append(s)
        knots_k.append(kappa)
        s += ramp
        if rng.random() < 0.25:
            continue  # straight into the next curve (an S-bend through zero)
        knots_s.append(s)
        knots_k.append(0.0)
        s += float(rng.uniform(*config.straight_length_m))
        knots_s.append(s)
        knots_k.append(0.0)
    grid = np.arange(n) * ROAD_DS_M
    curvature = np.interp(grid, knots_s, knots_k)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * ROAD_DS_M)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ROAD_DS_M)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ROAD_DS_M)])
    return Road(curvature=curvature, heading=heading, x=x, y=y)


# ----------------------------------------------------------------------------------------------
# Vehicle and driver
# ----------------------------------------------------------------------------------------------


@dataclass
class Drive:
    """The car's state at each frame's capture instant."""

    s: np.ndarray  # arc length of the rear axle's projection on the centreline (m)
    offset: np.ndarray  # lateral offset of the rear axle from the road centreline (m, + left)
    heading_error: np.ndarray  # car heading - road heading (rad, + left)
    steering: np.ndarray  # actuator steering angle (rad, + left)
    command: np.ndarray  # pure-pursuit command before noise and lag (rad)


def pure_pursuit_command(road: Road, s: float, e: float, mu: float, config: WorldConfig,
                         lookahead_m: float | None = None) -> float:
    """The driver's command (rad, before noise and lag) at the rear-axle state (s, e, mu): pure pursuit of
    the right-hand lane centre `lookahead_m` (default: the config's) ahead in arc length, seen from the car."""
    last = len(road.x) - 1
    lane = -0.5 * config.lane_width_m  # right-hand lane centre, relative to the road centreline
    i = min(int(s / ROAD_DS_M + 0.5), last)
    ahead = config.lookahead_m if lookahead_m is None else lookahead_m
    j = min(int((s + ahead) / ROAD_DS_M + 0.5), last)
    th = road.heading[i]
    nx, ny = -math.sin(th), math.cos(th)
    px, py = road.x[i] + e * nx, road.y[i] + e * ny
    psi = th + mu
    thj = road.heading[j]
    tx = road.x[j] - lane * math.sin(thj) - px
    ty = road.y[j] + lane * math.cos(thj) - py
    c, sn = math.cos(psi), math.sin(psi)
    fx, fy = c * tx + sn * ty, -sn * tx + c * ty
    return math.atan2(2.0 * config.wheelbase_m * fy, fx * fx + fy * fy)  # = atan(2 L sin(alpha) / ld)


def frame_rate_command(road: Road, s: float, e: float, mu: float, speed_mps: float, config: WorldConfig) -> float:
    """The expert's command for a car whose angle is held for one frame interval: pure pursuit of a point at
    least `expert_lookahead_frames` frame intervals of travel ahead.

    Why: a pursuit point nearer than the distance covered while the command is held is passed before the
    next command, and the held angle overshoots. At 2 fps a car at 9 m/s covers 4.5 m per frame, beyond the
    4 m look-ahead, and the frame-rate pure pursuit weaves (`benchmarks/expert_lookahead.py`); at 10 fps the
    look-ahead is the recorded driver's."""
    ahead = max(config.lookahead_m, config.expert_lookahead_frames * speed_mps / config.fps)
    return pure_pursuit_command(road, s, e, mu, config, lookahead_m=ahead)


def bicycle_step(road: Road, s: float, e: float, mu: float, delta: float, speed: float, dt: float,
                 config: WorldConfig) -> tuple[float, float, float]:
    """One Euler step of the kinematic bicycle in road (Frenet) coordinates -> the next (s, e, mu)."""
    k = road.curvature[min(int(s / ROAD_DS_M + 0.5), len(road.x) - 1)]
    ds = speed * math.cos(mu) / (1.0 - k * e) * dt
    e_next = e + speed * math.sin(mu) * dt
    mu_next = mu + (speed * math.tan(delta) / config.wheelbase_m) * dt - k * ds
    return s + ds, e_next, mu_next


def substeps_per_frame(config: WorldConfig) -> tuple[int, float]:
    """(integration steps per frame, their length in s): `sim_dt_s` rounded to divide the frame interval."""
    substeps = max(1, int(round(1.0 / (config.fps * config.sim_dt_s))))
    return substeps, 1.0 / (config.fps * substeps)


def simulate_drive(road: Road, speed: float, lag_s: float, config: WorldConfig,
                   rng: np.random.Generator) -> Drive:
    """Integrate the bicycle model in road (Frenet) coordinates, recording once per frame."""
    n_frames = config.frames_per_episode
    substeps, dt = substeps_per_frame(config)
    lane = -0.5 * config.lane_width_m  # right-hand lane centre, relative to the road centreline
    max_steer = config.max_steering_rad
    noise_sigma = config.driver_noise_rad
    noise_decay = math.exp(-dt / config.driver_noise_tau_s)
    noise_kick = noise_sigma * math.sqrt(1.0 - noise_decay**2)
    lag_gain = 1.0 - math.exp(-dt / lag_s)
    kicks = rng.standard_normal(n_frames * substeps) * noise_kick

    s = 0.0
    e = lane + float(rng.uniform(-1.0, 1.0)) * config.initial_offset_m
    mu = float(rng.normal(0.0, 0.01))
    noise = float(rng.normal(0.0, noise_sigma))
    delta = 0.0
    out = np.zeros((5, n_frames))
    step = 0
    for frame in range(n_frames):
        for sub in range(substeps):
            command = pure_pursuit_command(road, s, e, mu, config)
            if sub == 0:
                out[:, frame] = (s, e, mu, delta, command)
            target = min(max(command + noise, -max_steer), max_steer)
            delta += lag_gain * (target - delta)
            noise = noise * noise_decay + kicks[step]
            step += 1
            s, e, mu = bicycle_step(road, s, e, mu, delta, speed, dt, config)
    return Drive(s=out[0], offset=out[1], heading_error=out[2], steering=out[3], command=out[4])


# ----------------------------------------------------------------------------------------------
# Conditions
# ----------------------------------------------------------------------------------------------

_SKY = {  # (zenith, horizon) RGB before lighting
    "day": ((95.0, 150.0, 225.0), (200.0, 218.0, 238.0)),
    "dusk": ((60.0, 70.0, 130.0), (240.0, 150.0, 95.0)),
    "night": ((4.0, 6.0, 16.0), (22.0, 26.0, 44.0)),
}
_TINT = {"day": (1.0, 1.0, 1.0), "dusk": (1.06, 0.9, 0.78), "night": (0.85, 0.9, 1.05)}
_FOG_COLOR = {"day": (205.0, 207.0, 212.0), "dusk": (160.0, 140.0, 130.0), "night": (34.0, 36.0, 42.0)}


def draw_conditions(config: WorldConfig, rng: np.random.Generator) -> dict[str, Any]:
    """One episode's light, weather and road style (JSON-serialisable)."""
    tod = str(config.times_of_day[int(rng.integers(len(config.times_of_day)))])
    weather = str(config.weathers[int(rng.integers(len(config.weathers)))])
    brightness = {"day": rng.uniform(0.85, 1.1), "dusk": rng.uniform(0.5, 0.7), "night": rng.uniform(0.12, 0.2)}[tod]
    fog = rng.uniform(0.4, 1.0) if weather == "fog" else 0.0
    rain = rng.uniform(0.3, 1.0) if weather == "rain" else 0.0
    # Distance (m) at which 63% of a surface's contrast is gone.
    visibility = 90.0 - 70.0 * fog if weather == "fog" else (160.0 - 60.0 * rain if weather == "rain" else 600.0)
    grey = rng.uniform(65.0, 125.0)
    road = np.clip(grey + rng.uniform(-8.0, 8.0, 3), 0, 255)
    if weather == "rain":
        road = road * 0.75  # wet asphalt is darker
    marking = (225.0, 185.0, 55.0) if rng.random() < 0.3 else (232.0, 232.0, 226.0)
    if rng.random() < 0.3:  # dirt / dry grass roadside
        ground = (rng.uniform(125, 160), rng.uniform(105, 130), rng.uniform(65, 90))
    else:
        ground = (rng.uniform(55, 95), rng.uniform(105, 145), rng.uniform(35, 65))
    shoulder = 0.5 * (np.asarray(ground) + np.array([150.0, 140.0, 120.0]))
    jitter = float(config.camera_jitter_deg * rng.uniform(0.3, 1.0))
    focal = 0.5 * config.width / math.tan(math.radians(config.horizontal_fov_deg) / 2)
    return {
        "condition": f"{tod}_{weather}",
        "time_of_day": tod,
        "weather": weather,
        "brightness": round(float(brightness), 4),
        "fog": round(float(fog), 4),
        "rain": round(float(rain), 4),
        "visibility_m": round(float(visibility), 2),
        "road_color": [int(round(v)) for v in road],
        "marking_color": [int(round(v)) for v in marking],
        "ground_color": [int(round(v)) for v in ground],
        "shoulder_color": [int(round(v)) for v in shoulder],
        "camera_jitter_deg": round(jitter, 4),
        "camera_jitter_px": round(math.radians(jitter) * focal, 4),
    }


# ----------------------------------------------------------------------------------------------
# Camera and rendering
# ----------------------------------------------------------------------------------------------

RENDER_DX_M = 0.25  # resolution of the per-frame road profile the pixels look up
RENDER_CHUNK = 64  # frames rendered per vectorised pass (keeps temporaries cache-sized)


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(n, 3, 3) camera-to-vehicle rotations: yaw left about z, pitch down about y, roll about x."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(yaw), np.zeros_like(yaw)
    rz = np.stack([np.stack([cy, -sy, zero], -1), np.stack([sy, cy, zero], -1), np.stack([zero, zero, one], -1)], -2)
    ry = np.stack([np.stack([cp, zero, sp], -1), np.stack([zero, one, zero], -1), np.stack([-sp, zero, cp], -1)], -2)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cr, -sr], -1), np.stack([zero, sr, cr], -1)], -2)
    return rz @ ry @ rx


def _band(x: np.ndarray, low: float, high: float, footprint: np.ndarray) -> np.ndarray:
    """Fraction of a pixel footprint [x - fp/2, x + fp/2] inside [low, high] (box-filter antialiasing)."""
    half = 0.5 * footprint
    return np.clip((np.minimum(high, x + half) - np.maximum(low, x - half)) / footprint, 0.0, 1.0)


def _dash_integral(s: np.ndarray, dash: float, period: float) -> np.ndarray:
    """Length of painted dash in [0, s] for dashes [k*period, k*period + dash)."""
    k = np.floor(s / period)
    return k * dash + np.minimum(s - k * period, dash)


def _road_profiles(road: Road, drive: Drive, cam_x: np.ndarray, cam_y: np.ndarray, psi: np.ndarray,
                   config: WorldConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame, the road centreline seen from the camera as a function of the distance ahead X.

    Returns (centre_y, cos_rel_heading, arc_length), each (n_frames, n_grid) on X = 0, dX, ...:
    the centreline's lateral position at X, the cosine of its heading relative to the car, and
    its arc length modulo the dash period. Where the road leaves the view (it turns back on
    itself) or ends, centre_y is far away so no road is drawn.
    """
    grid_s = np.arange(len(road.x)) * ROAD_DS_M
    ahead = np.arange(-4.0, config.max_range_m + 8.0, 0.5)
    s_k = drive.s[:, None] + ahead[None, :]
    # before its start the road goes on straight along its first heading: the camera of a car near s = 0 sees
    # road behind the start point too (clamped, those samples would coincide and no road would be drawn)
    before = np.minimum(s_k, 0.0)
    heading0 = road.heading[0]
    wx = np.interp(s_k, grid_s, road.x) + before * math.cos(heading0) - cam_x[:, None]
    wy = np.interp(s_k, grid_s, road.y) + before * math.sin(heading0) - cam_y[:, None]
    rel_heading = np.interp(s_k, grid_s, road.heading) - psi[:, None]
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    xk, yk = c * wx + s * wy, -s * wx + c * wy
    period = config.dash_length_m + config.dash_gap_m
    s_mod = np.mod(s_k, period)
    # Unwrap so it interpolates smoothly; _dash_integral is periodic, so any offset k*period is fine.
    s_mod = s_mod[:, :1] + (s_k - s_k[:, :1])
    xg = np.arange(0.0, config.max_range_m + RENDER_DX_M, RENDER_DX_M)
    n = len(drive.s)
    centre = np.full((n, len(xg)), 1e4, dtype=np.float32)
    cosr = np.ones((n, len(xg)), dtype=np.float32)
    arc = np.zeros((n, len(xg)), dtype=np.float32)
    increasing = np.diff(xk, axis=1) > 0
    n_valid = np.where(increasing.all(axis=1), xk.shape[1], np.argmin(increasing, axis=1) + 1)
    for f in range(n):
        m = int(n_valid[f])
        x_valid = xk[f, :m]
        inside = xg <= x_valid[-1]
        centre[f, inside] = np.interp(xg[inside], x_valid, yk[f, :m])
        cosr[f, inside] = np.interp(xg[inside], x_valid, np.cos(rel_heading[f, :m]))
        arc[f] = np.interp(xg, x_valid, s_mod[f, :m])
    return centre, cosr, arc


def _shade_ground(d: np.ndarray, centre: np.ndarray, cosr: np.ndarray, arc: np.ndarray, cond: dict[str, Any],
                  palette: np.ndarray, haze: np.ndarray, focal: float, config: WorldConfig) -> np.ndarray:
    """RGB (float) of the ground seen along unit rays d (frames, rows, cols, 3), lit and fogged."""
    cam_h = config.camera_height_m
    hw = config.lane_width_m  # two lanes: the road's half width is one lane width
    period = config.dash_length_m + config.dash_gap_m
    n_frames, n_grid = d.shape[0], centre.shape[1]
    t = cam_h / np.maximum(-d[..., 2], np.float32(1e-3))  # distance along the ray to the ground
    gx, gy = t * d[..., 0], t * d[..., 1]
    idx = gx * np.float32(1.0 / RENDER_DX_M)
    i0f = np.clip(np.floor(idx), 0, n_grid - 2)
    w = np.clip(idx - i0f, 0.0, 1.0)
    # Flat indices into the (frames, grid) profiles: frame f's grid cell i0 is f * n_grid + i0.
    i0 = i0f.astype(np.int32) + (np.arange(n_frames, dtype=np.int32) * n_grid)[:, None, None]
    c0 = centre.take(i0)
    cy = c0 + (centre.take(i0 + 1) - c0) * w
    lat = np.minimum(np.abs(gy - cy) * cosr.take(i0), np.float32(1e3))
    along = arc.take(i0) + w * np.float32(RENDER_DX_M)
    fw = np.maximum(t * np.float32(1.0 / focal), np.float32(1e-3))  # a pixel's width on the ground (m)
    fl = fw * t * np.float32(1.0 / cam_h)  # ... and its depth, stretched by the grazing angle
    # Off to the side, a pixel's depth also spans lateral distance (a line seen obliquely), so
    # widen the lateral footprint by it: thin lines fade smoothly instead of breaking into dots.
    fw = np.hypot(fw, fl * np.abs(gy) / np.maximum(gx, np.float32(0.5)))

    road_cov = np.clip((hw - lat) / fw + 0.5, 0.0, 1.0)
    shoulder_cov = _band(lat, hw, hw + 0.9, fw)
    dash_cov = (_dash_integral(along + 0.5 * fl, config.dash_length_m, period)
                - _dash_integral(along - 0.5 * fl, config.dash_length_m, period)) / fl
    mark_cov = np.minimum(_band(lat, hw - 0.3, hw - 0.15, fw) + _band(lat, -1.0, 0.075, fw) * dash_cov, 1.0)
    keep = 1.0 - mark_cov
    off_road = (1.0 - road_cov) * keep
    weights = np.stack([(1.0 - shoulder_cov) * off_road, shoulder_cov * off_road, road_cov * keep, mark_cov], -1)
    img = weights @ palette
    # Grass texture fixed to the world, faded out where a pixel covers more than its wavelength.
    tex = np.clip(1.0 - fl * np.float32(1 / 3.0), 0.0, 1.0) * np.sin(along * np.float32(6 * np.pi / period)
                                                                   + 1.3 * lat) * np.sin(1.9 * lat)
    light = 1.0 + np.float32(0.12) * tex * off_road
    if cond["time_of_day"] == "night":
        beam = np.exp(-t / 22.0) * np.exp(-np.square(gy / (0.45 * np.maximum(gx, 0.0) + 1.5)))
        light *= cond["brightness"] + 1.1 * beam
    else:
        light *= np.float32(cond["brightness"])
    fog = -np.expm1(-t / np.float32(cond["visibility_m"]))
    return img * (light * (1.0 - fog))[..., None] + haze * fog[..., None]


def render_episode(road: Road, drive: Drive, cond: dict[str, Any], config: WorldConfig,
                   rng: np.random.Generator) -> np.ndarray:
    """(n_frames, height, width, 3) uint8 frames of one episode."""
    n, h_img, w_img = len(drive.s), config.height, config.width
    grid_s = np.arange(len(road.x)) * ROAD_DS_M
    theta = np.interp(drive.s, grid_s, road.heading)
    psi = theta + drive.heading_error
    axle_x = np.interp(drive.s, grid_s, road.x) - drive.offset * np.sin(theta)
    axle_y = np.interp(drive.s, grid_s, road.y) + drive.offset * np.cos(theta)
    cam_x = axle_x + config.camera_forward_m * np.cos(psi)
    cam_y = axle_y + config.camera_forward_m * np.sin(psi)
    centre, cosr, arc = _road_profiles(road, drive, cam_x, cam_y, psi, config)

    # Camera jitter: smooth (AR(1)) per-frame pitch, yaw and roll.
    jit = np.zeros((n, 3))
    shocks = rng.standard_normal((n, 3)) * math.radians(cond["camera_jitter_deg"]) * math.sqrt(1 - 0.6**2)
    state = rng.standard_normal(3) * math.radians(cond["camera_jitter_deg"])
    for f in range(n):
        state = 0.6 * state + shocks[f]
        jit[f] = state
    rot = _rotation(jit[:, 1], math.radians(config.camera_pitch_deg) + jit[:, 0], jit[:, 2])

    focal = 0.5 * w_img / math.tan(math.radians(config.horizontal_fov_deg) / 2)
    u = (np.arange(w_img) + 0.5 - 0.5 * w_img) / focal
    v = (np.arange(h_img) + 0.5 - 0.5 * h_img) / focal
    rays = np.stack(np.broadcast_arrays(np.ones((h_img, 1)), -u[None, :], -v[:, None]), -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)

    tod, weather = cond["time_of_day"], cond["weather"]
    tint = np.array(_TINT[tod], dtype=np.float32)
    palette = np.array([cond["ground_color"], cond["shoulder_color"], cond["road_color"], cond["marking_color"]],
                       dtype=np.float32) * tint
    zenith, horizon = (np.array(c, dtype=np.float32) for c in _SKY[tod])
    haze = np.array(_FOG_COLOR[tod], dtype=np.float32) if weather != "clear" else horizon
    sky_fog = np.float32({"clear": 0.0, "fog": 0.5 + 0.45 * cond["fog"], "rain": 0.6}[weather])
    out = np.empty((n, h_img, w_img, 3), dtype=np.uint8)

    rays = rays.reshape(-1, 3).astype(np.float32)
    rot = rot.astype(np.float32)
    for a in range(0, n, RENDER_CHUNK):
        b = min(n, a + RENDER_CHUNK)
        d = np.matmul(rays, rot[a:b].transpose(0, 2, 1)).reshape(b - a, h_img, w_img, 3)
        dz = d[..., 2]
        ground = dz < -1e-3
        # Rows [0, r1) hold some sky, rows [r0, h) some ground (in some frame of the chunk).
        rows_ground = ground.any(axis=(0, 2))
        r0 = int(np.argmax(rows_ground)) if rows_ground.any() else h_img
        rows_sky = ~ground.all(axis=(0, 2))
        r1 = h_img - int(np.argmax(rows_sky[::-1])) if rows_sky.any() else 0
        img = np.empty((b - a, h_img, w_img, 3), dtype=np.float32)
        if r1 > 0:
            sky = horizon + (zenith - horizon) * np.clip(dz[:, :r1] / 0.45, 0.0, 1.0)[..., None]
            img[:, :r1] = sky + (haze - sky) * sky_fog
        if r0 < h_img:
            shaded = _shade_ground(d[:, r0:], centre[a:b], cosr[a:b], arc[a:b], cond, palette, haze, focal, config)
            if r1 > r0:  # rows where the horizon passes: pick per pixel
                shaded[:, : r1 - r0] = np.where(ground[:, r0:r1, :, None], shaded[:, : r1 - r0], img[:, r0:r1])
            img[:, r0:] = shaded
        noise = rng.standard_normal(ground.shape, dtype=np.float32) * np.float32(config.sensor_noise_levels)
        if weather == "rain":
            # Streaks: short bright vertical smears at random places, denser in heavier rain.
            streaks = np.zeros(ground.shape, dtype=np.float32)
            k = int(cond["rain"] * 0.06 * h_img * w_img)
            for length in range(4):
                fi = rng.integers(0, b - a, k * (b - a) // 4 + 1)
                ri = rng.integers(0, h_img - length, fi.shape[0]) + length
                ci = rng.integers(0, w_img, fi.shape[0])
                for dl in range(length + 1):
                    streaks[fi, ri - dl, ci] += 22.0
            noise += streaks + rng.standard_normal(ground.shape, dtype=np.float32) * np.float32(4.0 * cond["rain"])
        img += noise[..., None]
        out[a:b] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return out


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------


def _episode_rngs(config: WorldConfig, episode: int) -> list[np.random.Generator]:
    """(road, driver, conditions, render, mirror) generators of one episode; adding a child keeps the others."""
    seq = np.random.SeedSequence(entropy=config.seed, spawn_key=(episode,))
    return [np.random.default_rng(child) for child in seq.spawn(5)]


SIGNED_EXTRAS = ("curvature_ahead", "lateral_offset_m", "heading_error_rad", "driver_command_rad")


def mirror_episode(frames: np.ndarray, steering: np.ndarray, extras: dict[str, np.ndarray]) -> tuple:
    """The same drive seen in a mirror: columns reversed, every left-positive quantity negated."""
    mirrored = {k: (-v if k in SIGNED_EXTRAS else v) for k, v in extras.items()}
    return np.ascontiguousarray(frames[:, :, ::-1]), -steering, mirrored


@dataclass
class EpisodeScene:
    """What an episode is before anyone drives it: its road, car, conditions and random streams."""

    road: Road
    speed_mps: float
    steering_lag_s: float
    conditions: dict[str, Any]
    mirrored: bool  # recorded left-right mirrored (frames flipped, steering negated)
    driver_rng: np.random.Generator  # the recorded driver's start state and noise
    render_rng: np.random.Generator  # camera jitter and sensor noise


def episode_scene(config: WorldConfig, episode: int) -> EpisodeScene:
    """Episode `episode`'s scene; depends only on (config, episode)."""
    road_rng, driver_rng, cond_rng, render_rng, mirror_rng = _episode_rngs(config, episode)
    speed = float(driver_rng.uniform(*config.speed_mps))
    lag = float(driver_rng.uniform(*config.steering_lag_s))
    # Margin: on the inside of right curves the axle's arc-length rate exceeds the speed.
    length = 1.3 * config.frames_per_episode / config.fps * speed + config.max_range_m + 50.0
    road = make_road(length, speed, config, road_rng)
    cond = draw_conditions(config, cond_rng)
    cond.update(episode=int(episode), speed_mps=round(speed, 4), steering_lag_s=round(lag, 4))
    mirrored = bool(config.mirrored_fraction > 0 and mirror_rng.random() < config.mirrored_fraction)
    return EpisodeScene(road=road, speed_mps=speed, steering_lag_s=lag, conditions=cond, mirrored=mirrored,
                        driver_rng=driver_rng, render_rng=render_rng)


def render_view(scene: EpisodeScene, s: float, offset: float, heading_error: float,
                config: WorldConfig) -> np.ndarray:
    """The camera's frame (height, width, 3) uint8 with the rear axle at (s, offset, heading_error), as the
    episode records it (mirrored if the episode is); draws its jitter and noise from `scene.render_rng`."""
    at = Drive(s=np.array([s]), offset=np.array([offset]), heading_error=np.array([heading_error]),
               steering=np.zeros(1), command=np.zeros(1))
    frame = render_episode(scene.road, at, scene.conditions, config, scene.render_rng)[0]
    return np.ascontiguousarray(frame[:, ::-1]) if scene.mirrored else frame


def generate_episode(config: WorldConfig, episode: int) -> dict[str, Any]:
    """Frames, steering, extras and conditions of one episode; depends only on (config, episode)."""
    scene = episode_scene(config, episode)
    road, speed, cond = scene.road, scene.speed_mps, scene.conditions
    drive = simulate_drive(road, speed, scene.steering_lag_s, config, scene.driver_rng)
    frames = render_episode(road, drive, cond, config, scene.render_rng)
    n = config.frames_per_episode
    curv = np.stack([road.curvature[road.index(drive.s + d)] for d in config.curvature_distances_m], axis=1)
    extras = {
        "curvature_ahead": curv.astype(np.float32),
        "lateral_offset_m": (drive.offset + 0.5 * config.lane_width_m).astype(np.float32),
        "heading_error_rad": drive.heading_error.astype(np.float32),
        "driver_command_rad": drive.command.astype(np.float32),
        "speed_mps": np.full(n, speed, dtype=np.float32),
        "distance_m": drive.s.astype(np.float32),
    }
    steering = drive.steering.astype(np.float32)
    if scene.mirrored:
        frames, steering, extras = mirror_episode(frames, steering, extras)
        cond.update(mirrored=True, condition=f"{cond['condition']}_mirrored")
    return {"episode": episode, "frames": frames, "steering": steering, "extras": extras, "conditions": cond}


def generate_world(config: WorldConfig, *, workers: int | None = None, progress: bool = False) -> DrivingRecording:
    """Generate every episode (in parallel over processes) into one `DrivingRecording`.

    The result depends only on `config`: episode k is seeded from (config.seed, k), so `workers`
    changes the speed, never the data.
    """
    validate_config(config)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers: must be a positive integer, got {workers!r}")
    n_ep, per = config.n_episodes, config.frames_per_episode
    n = n_ep * per
    frames = np.empty((n, config.height, config.width, 3), dtype=np.uint8)
    steering = np.empty(n, dtype=np.float32)
    extras: dict[str, np.ndarray] = {}
    conditions: list[dict[str, Any]] = [{} for _ in range(n_ep)]

    def store(result: dict[str, Any]) -> None:
        k = result["episode"]
        sl = slice(k * per, (k + 1) * per)
        frames[sl] = result["frames"]
        steering[sl] = result["steering"]
        for key, value in result["extras"].items():
            if key not in extras:
                extras[key] = np.empty((n,) + value.shape[1:], dtype=value.dtype)
            extras[key][sl] = value
        conditions[k] = result["conditions"]

    bar = _progress_bar(n_ep, progress)
    try:
        if workers == 1 or n_ep == 1:
            for k in range(n_ep):
                store(generate_episode(config, k))
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=min(workers, n_ep)) as pool:
                futures = [pool.submit(generate_episode, config, k) for k in range(n_ep)]
                for future in as_completed(futures):
                    store(future.result())
                    bar.update(1)
    finally:
        bar.close()
    episode = np.repeat(np.arange(n_ep, dtype=np.int64), per)
    return DrivingRecording(frames=frames, steering_rad=steering, episode=episode, conditions=conditions,
                            extras=extras, name="world")


def _progress_bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="generating world", unit="episode", disable=not enabled)


# ----------------------------------------------------------------------------------------------
# Cache
# ----------------------------------------------------------------------------------------------


def world_cache_key(config: WorldConfig) -> str:
    """A stable 16-hex-digit hash of every config field and the generator version."""
    payload = json.dumps({"generator_version": GENERATOR_VERSION, "config": dataclasses.asdict(config)},
                         sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def load_or_generate_world(config: WorldConfig, cache_dir: str | Path, *, progress: bool = False) -> DrivingRecording:
    """The world for `config`, read from `cache_dir/world-<key>/` or generated and stored there.

    The cache is written to a temporary directory and renamed into place, so an interrupted run
    never leaves a partial cache behind. Frames come back as a read-only memory map.
    """
    validate_config(config)
    key = world_cache_key(config)
    cache_dir = Path(cache_dir)
    final = cache_dir / f"world-{key}"
    if not (final / "meta.json").is_file():
        world = generate_world(config, progress=progress)
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".world-{key}.tmp-", dir=cache_dir))
        try:
            _write_world(world, config, key, tmp)
            try:
                os.replace(tmp, final)
            except OSError:
                if not (final / "meta.json").is_file():  # not a concurrent writer winning the race
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return _read_world(final, key)


def _write_world(world: DrivingRecording, config: WorldConfig, key: str, directory: Path) -> None:
    np.save(directory / "frames.npy", world.frames)
    np.save(directory / "steering_rad.npy", world.steering_rad)
    np.save(directory / "episode.npy", world.episode)
    for name, value in world.extras.items():
        np.save(directory / f"extra_{name}.npy", value)
    meta = {
        "key": key,
        "generator_version": GENERATOR_VERSION,
        "config": dataclasses.asdict(config),
        "n_frames": world.n_frames,
        "extras": sorted(world.extras),
        "conditions": world.conditions,
    }
    # meta.json is written last: its presence marks a complete cache.
    (directory / "meta.json").write_text(json.dumps(meta, indent=1))


def _read_world(directory: Path, key: str) -> DrivingRecording:
    try:
        meta = json.loads((directory / "meta.json").read_text())
        frames = np.load(directory / "frames.npy", mmap_mode="r")
        steering = np.load(directory / "steering_rad.npy")
        episode = np.load(directory / "episode.npy")
        extras = {name: np.load(directory / f"extra_{name}.npy") for name in meta["extras"]}
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"{directory}: unreadable world cache ({exc}); delete the directory to regenerate it") from exc
    if meta.get("key") != key or frames.shape[0] != meta.get("n_frames"):
        raise DataError(f"{directory}: world cache does not match its config; delete the directory to regenerate it")
    return DrivingRecording(frames=frames, steering_rad=steering, episode=episode, conditions=meta["conditions"],
                            extras=extras, name=f"world-{key}")
