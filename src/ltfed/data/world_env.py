"""The embedded world as a Gymnasium environment: a car to steer, frame by frame, with an expert beside it.

`WorldEnv` drives one episode of a `WorldConfig` world at a time. The observation is the camera's frame,
rendered where the car actually is; the action is the front wheels' steering angle (rad, + left), held for one
frame interval (`ltfed.deploy.drive` explains why the angle is applied directly and not through the
actuator's lag). Every step's `info` carries what a lane-keeping study and DAgger need:

* `expert_action_rad`: the noise-free pure-pursuit command at the state the observation was rendered at for a
  car steered once per frame, the world's expert (`ltfed.data.world.frame_rate_command`: it looks at least
  `expert_lookahead_frames` frame intervals of travel ahead): what DAgger relabels a visited state with;
* `expert_actuator_rad`: what the recorded driver's wheels would show at this frame had its noise-free command
  driven them along this drive: the command at every integration step, through the episode's actuator lag,
  as `ltfed.data.world.simulate_drive` records the steering (0 at the episode's start, as there; the wheels
  are not reset by an intervention). It is the recorded steering's own meaning, so it labels rollouts in the
  same terms as the recording;
* `lateral_offset_m` (from the lane centre, + left) and `heading_error_rad` (+ left) of the rear axle, in the
  road's convention (not mirrored), `distance_m` along the road, `frame_index`;
* `intervention`: the step ended with the car more than `departure_offset_m` from the lane centre, and a
  safety driver put it back on the lane centre, aligned with the road (the episode goes on, as a test drive
  does; `terminate_on_departure=True` ends it instead). A driver with a history clears it then.

A mirrored episode is observed and steered mirrored: the frame is flipped, and the action and the expert's
command are in the frame's convention (the environment negates them on the road).

The reward (for reinforcement-learning users; DAgger and `ltfed drive` ignore it) is, per step,
`1 - (offset / departure_offset_m)**2` and `-DEPARTURE_PENALTY` at an intervention.

Any Gymnasium environment whose `info` reports `expert_action_rad` (and `intervention`, `distance_m`,
`lateral_offset_m`) can stand in for this one in `ltfed.train.dagger` and `ltfed.deploy.drive`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ltfed.data.world import (
    ROAD_DS_M, EpisodeScene, WorldConfig, bicycle_step, episode_scene, frame_rate_command, pure_pursuit_command,
    render_view, simulate_drive, substeps_per_frame,
)
from ltfed.errors import ConfigError

DEPARTURE_PENALTY = 10.0  # reward at an intervention


class WorldEnv(gymnasium.Env):
    """One episode of `world` per `reset`; `step(action)` with action (1,) float32 radians in the frame's
    convention (or a float).

    episodes: the episode ids `reset` draws from (with `self.np_random`, seeded by `reset(seed=...)`) when its
    options name none (default: all of the world's).
    departure_offset_m: a departure is the rear axle this far from the lane centre (None: half a lane).
    max_frames: frames per episode (None: the world's `frames_per_episode`); the episode is truncated after
    them (or earlier where the modelled road ends). More than the world's: the car starts where the recorded
    driver did and goes on along the same road, generated longer (the first frames are those of a drive of the
    recorded length).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, world: WorldConfig, *, episodes: list[int] | None = None,
                 departure_offset_m: float | None = None, max_frames: int | None = None,
                 terminate_on_departure: bool = False, render_mode: str | None = None) -> None:
        self.world = world
        self.episodes = list(range(world.n_episodes)) if episodes is None else [int(e) for e in episodes]
        if not self.episodes:
            raise ConfigError("WorldEnv: episodes is empty")
        limit = 0.5 * world.lane_width_m if departure_offset_m is None else float(departure_offset_m)
        if not limit > 0:
            raise ConfigError(f"departure_offset_m must be a positive distance, got {departure_offset_m!r}")
        self.departure_offset_m = limit
        self.max_frames = world.frames_per_episode if max_frames is None else int(max_frames)
        if self.max_frames < 1:
            raise ConfigError(f"max_frames must be at least 1, got {max_frames!r}")
        # the road is drawn as long as the drive needs; every other stream of the episode is length-independent
        self._scene_world = (world if self.max_frames <= world.frames_per_episode
                             else dataclasses.replace(world, frames_per_episode=self.max_frames))
        self.terminate_on_departure = terminate_on_departure
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, (world.height, world.width, 3), np.uint8)
        self.action_space = spaces.Box(-world.max_steering_rad, world.max_steering_rad, (1,), np.float32)
        self._substeps, self._dt = substeps_per_frame(world)
        self._lane = -0.5 * world.lane_width_m
        self.scene: EpisodeScene | None = None
        self._frame: np.ndarray | None = None

    # -- state ---------------------------------------------------------------------------------

    @property
    def sign(self) -> float:
        """-1 on a mirrored episode: the frame's left is the road's right."""
        return -1.0 if self.scene is not None and self.scene.mirrored else 1.0

    def recorded_start(self, episode: int) -> tuple[float, float]:
        """(offset from the lane centre (m), heading error (rad)) where the recorded driver starts episode `episode`."""
        scene = episode_scene(self.world, episode)
        drive = simulate_drive(scene.road, scene.speed_mps, scene.steering_lag_s, self.world, scene.driver_rng)
        return float(drive.offset[0]) - self._lane, float(drive.heading_error[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """options: `episode` (default: one of `episodes`, drawn), `offset_m` and `heading_rad` (the start, from
        the lane centre and the road's heading, road convention; default: where the recorded driver starts)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"episode", "offset_m", "heading_rad"})
        if unknown:
            raise ConfigError(f"WorldEnv.reset: unknown option(s) {unknown}; valid: episode, offset_m, heading_rad")
        if "episode" in options:
            episode = int(options["episode"])
            if not 0 <= episode < self.world.n_episodes:
                raise ConfigError(f"WorldEnv.reset: episode {episode} is not in the world's "
                                  f"0..{self.world.n_episodes - 1}")
        else:
            episode = self.episodes[int(self.np_random.integers(len(self.episodes)))]
        # a fresh scene: every driver of an episode sees the same camera jitter and sensor noise streams
        offset, heading = self.recorded_start(episode)
        self.scene = episode_scene(self._scene_world, episode)
        self.episode = episode
        offset = float(options.get("offset_m", offset))
        heading = float(options.get("heading_rad", heading))
        self.s, self.e, self.mu = 0.0, self._lane + offset, heading
        self.actuator = 0.0  # the noise-free recorded driver's wheels (`expert_actuator_rad`)
        self._lag_gain = 1.0 - math.exp(-self._dt / self.scene.steering_lag_s)
        self.frame_index = 0
        self._end_m = (len(self.scene.road.x) - 1) * ROAD_DS_M - self.world.max_range_m - 10.0
        return self._observe(intervention=False)

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("WorldEnv.step before reset")
        angle = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not math.isfinite(angle):
            raise ValueError(f"WorldEnv.step: the action is {angle}, not a finite angle")
        limit = self.world.max_steering_rad
        wheels = min(max(self.sign * angle, -limit), limit)
        for _ in range(self._substeps):
            command = pure_pursuit_command(self.scene.road, self.s, self.e, self.mu, self.world)
            self.actuator += self._lag_gain * (min(max(command, -limit), limit) - self.actuator)
            self.s, self.e, self.mu = bicycle_step(self.scene.road, self.s, self.e, self.mu, wheels,
                                                   self.scene.speed_mps, self._dt, self.world)
        offset = self.e - self._lane
        departed = abs(offset) > self.departure_offset_m
        reward = -DEPARTURE_PENALTY if departed else 1.0 - (offset / self.departure_offset_m) ** 2
        self.departed_at_m = self.s if departed else None
        if departed and not self.terminate_on_departure:
            self.e, self.mu = self._lane, 0.0  # the safety driver's correction
        self.frame_index += 1
        truncated = self.frame_index >= self.max_frames or self.s > self._end_m
        obs, info = self._observe(intervention=departed)
        return obs, float(reward), bool(departed and self.terminate_on_departure), bool(truncated), info

    def _observe(self, *, intervention: bool) -> tuple[np.ndarray, dict[str, Any]]:
        assert self.scene is not None
        self._frame = render_view(self.scene, self.s, self.e, self.mu, self.world)
        info = {"expert_action_rad": self.sign * frame_rate_command(self.scene.road, self.s, self.e, self.mu,
                                                                    self.scene.speed_mps, self.world),
                "expert_actuator_rad": self.sign * self.actuator,
                "lateral_offset_m": self.e - self._lane, "heading_error_rad": self.mu, "distance_m": self.s,
                "frame_index": self.frame_index, "episode": self.episode, "intervention": intervention,
                "mirrored": bool(self.scene.mirrored), "speed_mps": self.scene.speed_mps,
                "dt_s": 1.0 / self.world.fps}
        return self._frame, info

    def render(self):
        return self._frame
