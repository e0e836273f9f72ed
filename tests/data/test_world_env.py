"""The embedded world as a Gymnasium environment: the frame is rendered where the car is, the expert's command
in `info` is pure pursuit at exactly that state (looking far enough ahead for a car steered once per frame),
a departure is corrected (or ends the episode), and a mirrored
episode is steered mirrored."""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np
import pytest

from ltfed.data.world import (
    WorldConfig, bicycle_step, episode_scene, frame_rate_command, pure_pursuit_command, render_view,
    substeps_per_frame,
)
from ltfed.data.world_env import WorldEnv
from ltfed.errors import ConfigError

WORLD = WorldConfig(seed=5, n_episodes=3, frames_per_episode=50, height=24, width=48, fps=5.0)
STILL = dataclasses.replace(WORLD, camera_jitter_deg=0.0, sensor_noise_levels=0.0, weathers=("clear",))


def test_it_passes_gymnasiums_own_environment_checks():
    from gymnasium.utils.env_checker import check_env

    env = WorldEnv(WORLD)
    check_env(env, skip_render_check=True)
    assert isinstance(env, gymnasium.Env)
    assert env.observation_space.shape == (24, 48, 3) and env.action_space.shape == (1,)


def _integrate(scene, state, angle, world):
    substeps, dt = substeps_per_frame(world)
    s, e, mu = state
    for _ in range(substeps):
        s, e, mu = bicycle_step(scene.road, s, e, mu, angle, scene.speed_mps, dt, world)
    return s, e, mu


@pytest.mark.parametrize("mirrored", [False, True])
def test_the_frame_and_the_experts_command_are_those_of_the_state_the_car_is_in(mirrored):
    world = dataclasses.replace(STILL, mirrored_fraction=1.0 if mirrored else 0.0)
    env = WorldEnv(world)
    lane = -0.5 * world.lane_width_m
    frame, info = env.reset(options={"episode": 1, "offset_m": 0.4, "heading_rad": -0.03})
    scene = episode_scene(world, 1)
    sign = -1.0 if mirrored else 1.0
    state = (0.0, lane + 0.4, -0.03)
    for angle in (0.05, -0.02, 0.1, 0.0):
        # what the frame shows and what the expert says are computed here from the state alone
        assert np.abs(frame.astype(int) - render_view(scene, *state, world).astype(int)).max() == 0
        expert = frame_rate_command(scene.road, *state, scene.speed_mps, world)
        assert info["expert_action_rad"] == pytest.approx(sign * expert, abs=1e-12)
        assert info["lateral_offset_m"] == pytest.approx(state[1] - lane)
        assert info["heading_error_rad"] == pytest.approx(state[2])
        frame, _, _, _, info = env.step(np.array([angle], dtype=np.float32))
        # the action is in the frame's convention: a mirrored episode turns the other way on the road
        state = _integrate(scene, state, sign * float(np.float32(angle)), world)
        assert info["distance_m"] == pytest.approx(state[0])


def test_the_actuator_label_is_the_noise_free_command_through_the_episodes_lag_along_the_drive():
    import math

    env = WorldEnv(STILL)
    _, info = env.reset(options={"episode": 2})
    scene = episode_scene(STILL, 2)
    substeps, dt = substeps_per_frame(STILL)
    gain = 1.0 - math.exp(-dt / scene.steering_lag_s)
    lane = -0.5 * STILL.lane_width_m
    state, wheels = (0.0, lane + info["lateral_offset_m"], info["heading_error_rad"]), 0.0
    assert info["expert_actuator_rad"] == 0.0  # as the recording's first frame: the wheels start straight
    for angle in (0.02, 0.0, -0.04, 0.01, 0.03):
        _, _, _, _, info = env.step(angle)
        for _ in range(substeps):  # the recorded driver's actuator, fed the command at each step of this drive
            command = pure_pursuit_command(scene.road, *state, STILL)
            wheels += gain * (min(max(command, -STILL.max_steering_rad), STILL.max_steering_rad) - wheels)
            state = _integrate_one(scene, state, angle, dt, STILL)
        assert info["expert_actuator_rad"] == pytest.approx(wheels, abs=1e-12)


def _integrate_one(scene, state, angle, dt, world):
    return bicycle_step(scene.road, *state, angle, scene.speed_mps, dt, world)


def test_a_departure_is_corrected_and_the_drive_goes_on_unless_asked_to_end():
    env = WorldEnv(WORLD)
    env.reset(options={"episode": 0})
    interventions, steps, truncated = 0, 0, False
    while not truncated:
        _, reward, terminated, truncated, info = env.step(0.3)  # a hard left: off the lane within seconds
        steps += 1
        assert not terminated
        if info["intervention"]:
            interventions += 1
            assert reward < 0 and info["lateral_offset_m"] == 0.0 and info["heading_error_rad"] == 0.0
        assert abs(info["lateral_offset_m"]) <= env.departure_offset_m
    assert interventions >= 2 and steps == WORLD.frames_per_episode

    ending = WorldEnv(WORLD, terminate_on_departure=True)
    ending.reset(options={"episode": 0})
    for _ in range(WORLD.frames_per_episode):
        _, _, terminated, _, info = ending.step(0.3)
        if terminated:
            break
    assert terminated and info["intervention"] and abs(info["lateral_offset_m"]) > ending.departure_offset_m


def test_the_noise_free_expert_keeps_its_lane_and_resets_are_reproducible():
    env = WorldEnv(WORLD)
    for episode in range(WORLD.n_episodes):
        frame, info = env.reset(options={"episode": episode})
        again, _ = WorldEnv(WORLD).reset(options={"episode": episode})
        np.testing.assert_array_equal(frame, again)  # same jitter and noise streams for every driver
        truncated = False
        while not truncated:
            _, _, _, truncated, info = env.step(info["expert_action_rad"])
            assert not info["intervention"] and abs(info["lateral_offset_m"]) < 0.5


def test_bad_options_and_actions_are_refused_with_one_line():
    env = WorldEnv(WORLD)
    with pytest.raises(ConfigError, match="unknown option"):
        env.reset(options={"lane": 2})
    with pytest.raises(ConfigError, match="episode 7"):
        env.reset(options={"episode": 7})
    env.reset()
    with pytest.raises(ValueError, match="finite"):
        env.step(float("nan"))
    with pytest.raises(ConfigError, match="departure_offset_m"):
        WorldEnv(WORLD, departure_offset_m=0.0)


def _expert_drive(world, episode, expert_lookahead_frames):
    """(mean |heading error|, max |offset|) of the frame-rate expert driving `episode` alone."""
    env = WorldEnv(dataclasses.replace(world, expert_lookahead_frames=expert_lookahead_frames))
    _, info = env.reset(options={"episode": episode})
    headings, offsets, truncated = [], [], False
    while not truncated:
        _, _, _, truncated, info = env.step(info["expert_action_rad"])
        headings.append(abs(info["heading_error_rad"]))
        offsets.append(abs(info["lateral_offset_m"]))
    return float(np.mean(headings)), max(offsets)


def test_at_2_fps_the_expert_looks_a_frames_travel_ahead_and_does_not_weave():
    # a fast car at 2 fps covers 4.75 m per frame, more than the 4 m look-ahead of the recorded driver
    fast = WorldConfig(seed=1, n_episodes=1, frames_per_episode=120, height=24, width=48, fps=2.0,
                       speed_mps=(9.5, 9.5))
    road, off_centre = episode_scene(fast, 0).road, (0.0, -1.45, 0.02)
    assert abs(frame_rate_command(road, *off_centre, 9.5, fast)) < 0.5 * abs(
        pure_pursuit_command(road, *off_centre, fast))  # a farther point: a gentler correction
    weaving_heading, _ = _expert_drive(fast, 0, 0.0)
    heading, max_offset = _expert_drive(fast, 0, fast.expert_lookahead_frames)
    assert weaving_heading > 0.1  # the held angle overshoots the near pursuit point, frame after frame
    assert heading < 0.02 and max_offset < 0.5
    # at 10 fps a frame's travel is under a metre: the expert pursues the recorded driver's look-ahead
    smooth = dataclasses.replace(fast, fps=10.0)
    state = (3.0, -1.6, 0.01)
    assert frame_rate_command(episode_scene(smooth, 0).road, *state, 9.5, smooth) == pure_pursuit_command(
        episode_scene(smooth, 0).road, *state, smooth)
