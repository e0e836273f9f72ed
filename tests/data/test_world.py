"""The procedural driving world: shapes, determinism, statistics, geometry and the cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ltfed.data import world as world_module
from ltfed.data.world import WorldConfig, generate_world, load_or_generate_world, world_cache_key
from ltfed.errors import ConfigError, DataError

SMALL = WorldConfig(seed=1, n_episodes=4, frames_per_episode=200)
HISTORY = 5


@pytest.fixture(scope="module")
def small_world():
    return generate_world(SMALL, workers=2)


# ----------------------------------------------------------------------------------------------
# Shapes, determinism


def test_shapes_dtypes_and_episodes(small_world):
    n = SMALL.n_episodes * SMALL.frames_per_episode
    assert small_world.frames.shape == (n, SMALL.height, SMALL.width, 3)
    assert small_world.frames.dtype == np.uint8
    assert small_world.steering_rad.shape == (n,) and small_world.steering_rad.dtype == np.float32
    assert small_world.episode.dtype == np.int64
    assert small_world.episode_ids().tolist() == list(range(SMALL.n_episodes))
    assert small_world.episode_bounds() == [(k * 200, (k + 1) * 200) for k in range(SMALL.n_episodes)]
    ex = small_world.extras
    assert ex["curvature_ahead"].shape == (n, len(SMALL.curvature_distances_m))
    for key in ("lateral_offset_m", "heading_error_rad", "driver_command_rad", "speed_mps", "distance_m"):
        assert ex[key].shape == (n,), key
    assert all(np.isfinite(v).all() for v in ex.values())
    # Frames are not blank: sky, road and roadside differ.
    assert small_world.frames.std() > 20


def test_conditions_are_json_and_labelled(small_world):
    conds = small_world.conditions
    assert len(conds) == SMALL.n_episodes
    json.dumps(conds)
    for k, c in enumerate(conds):
        assert c["episode"] == k
        assert c["condition"] == f"{c['time_of_day']}_{c['weather']}"
        assert c["time_of_day"] in SMALL.times_of_day and c["weather"] in SMALL.weathers
        for key in ("brightness", "fog", "rain", "road_color", "marking_color", "camera_jitter_px"):
            assert key in c
    only = generate_world(WorldConfig(n_episodes=3, frames_per_episode=4, times_of_day=("night",),
                                      weathers=("fog",)), workers=1)
    assert {c["condition"] for c in only.conditions} == {"night_fog"}


def test_same_seed_same_world_different_seed_different_world(small_world):
    again = generate_world(SMALL, workers=2)
    assert np.array_equal(again.frames, small_world.frames)
    assert np.array_equal(again.steering_rad, small_world.steering_rad)
    other = generate_world(WorldConfig(seed=2, n_episodes=4, frames_per_episode=200), workers=2)
    assert not np.array_equal(other.steering_rad, small_world.steering_rad)
    assert not np.array_equal(other.frames, small_world.frames)


def test_workers_do_not_change_the_data(small_world):
    inline = generate_world(SMALL, workers=1)
    assert np.array_equal(inline.frames, small_world.frames)
    assert np.array_equal(inline.steering_rad, small_world.steering_rad)
    assert inline.conditions == small_world.conditions
    for key, value in small_world.extras.items():
        assert np.array_equal(inline.extras[key], value), key


# ----------------------------------------------------------------------------------------------
# Statistics


def test_mirrored_episodes_are_the_same_drives_seen_in_a_mirror():
    config = WorldConfig(seed=1, n_episodes=3, frames_per_episode=20)
    plain = generate_world(config, workers=1)
    mirrored = generate_world(WorldConfig(seed=1, n_episodes=3, frames_per_episode=20, mirrored_fraction=1.0),
                              workers=1)

    np.testing.assert_array_equal(mirrored.frames, plain.frames[:, :, ::-1])
    np.testing.assert_array_equal(mirrored.steering_rad, -plain.steering_rad)
    np.testing.assert_array_equal(mirrored.extras["curvature_ahead"], -plain.extras["curvature_ahead"])
    np.testing.assert_array_equal(mirrored.extras["speed_mps"], plain.extras["speed_mps"])
    for before, after in zip(plain.conditions, mirrored.conditions):
        assert after["condition"] == before["condition"] + "_mirrored" and after["mirrored"] is True
    half = generate_world(WorldConfig(seed=1, n_episodes=8, frames_per_episode=20, mirrored_fraction=0.5), workers=1)
    assert 0 < sum(c.get("mirrored", False) for c in half.conditions) < 8


def test_steering_statistics_and_staying_on_the_road(small_world):
    s = small_world.steering_rad
    assert 0.04 < s.std() < 0.3
    assert abs(s.mean()) < 0.25 * s.std()
    assert np.abs(s).max() <= SMALL.max_steering_rad + 1e-6
    assert (s > 0.05).mean() > 0.05 and (s < -0.05).mean() > 0.05  # both directions occur
    # The car stays well inside its lane (half a lane is 1.75 m).
    assert np.abs(small_world.extras["lateral_offset_m"]).max() < 1.0
    assert np.abs(small_world.extras["heading_error_rad"]).max() < 0.3


def _held_out_rmse(world, features) -> float:
    """Least squares with intercept on [previous HISTORY angles, features(t)]: fit on even
    episodes, RMSE on odd ones."""
    rows, targets, episodes = [], [], []
    for a, b in world.episode_bounds():
        s = world.steering_rad[a:b].astype(np.float64)
        n = b - a
        lags = [s[HISTORY - j - 1:n - j - 1] for j in range(HISTORY)]
        extra = [] if features is None else [features[a + HISTORY:b]]
        rows.append(np.column_stack(lags + extra + [np.ones(n - HISTORY)]))
        targets.append(s[HISTORY:])
        episodes.append(world.episode[a + HISTORY:b])
    x, y, ep = np.concatenate(rows), np.concatenate(targets), np.concatenate(episodes)
    train = ep % 2 == 0
    w, *_ = np.linalg.lstsq(x[train], y[train], rcond=None)
    return float(np.sqrt(np.mean((x[~train] @ w - y[~train]) ** 2)))


def _geometry(world) -> np.ndarray:
    ex = world.extras
    return np.column_stack([ex["curvature_ahead"], ex["lateral_offset_m"], ex["heading_error_rad"]])


def test_steering_history_alone_does_not_explain_the_target(small_world):
    ar = _held_out_rmse(small_world, None)
    assert ar >= 0.35 * small_world.steering_rad.std()


def test_frame_geometry_carries_information_the_history_lacks(small_world):
    ar = _held_out_rmse(small_world, None)
    with_geometry = _held_out_rmse(small_world, _geometry(small_world))
    assert with_geometry <= 0.6 * ar


# ----------------------------------------------------------------------------------------------
# Geometry seen in the pixels


def test_road_in_the_image_bends_with_the_curvature_and_steering_sign():
    cfg = WorldConfig(seed=3, n_episodes=4, frames_per_episode=200, times_of_day=("day",), weathers=("clear",),
                      camera_jitter_deg=0.0, sensor_noise_levels=0.0)
    w = generate_world(cfg, workers=2)
    cols = np.arange(cfg.width) + 0.5
    shifts = []
    for k, (a, b) in enumerate(w.episode_bounds()):
        c = w.conditions[k]
        frames = w.frames[a:b].astype(np.float32)
        road = np.asarray(c["road_color"]) * c["brightness"]
        mark = np.asarray(c["marking_color"]) * c["brightness"]
        mask = (np.linalg.norm(frames - road, axis=-1) < 25) | (np.linalg.norm(frames - mark, axis=-1) < 40)

        def centroid(rows: slice) -> np.ndarray:
            m = mask[:, rows].sum(axis=1)
            return (m * cols).sum(axis=1) / np.maximum(m.sum(axis=1), 1)

        # Rows 20-23 see the road ~10-30 m ahead, rows 40-47 ~2-4 m ahead.
        shifts.append(centroid(slice(20, 24)) - centroid(slice(40, 48)))
    shift = np.concatenate(shifts)  # columns; negative = the far road is LEFT of the near road
    far_curv = w.extras["curvature_ahead"][:, 2:6].mean(axis=1)  # 8-24 m ahead
    left, right = far_curv > 0.02, far_curv < -0.02
    assert left.sum() > 20 and right.sum() > 20
    assert np.median(shift[left]) < 0 < np.median(shift[right])
    assert np.corrcoef(shift, far_curv)[0, 1] < -0.5
    # The driver steers into the curve: left steering comes with a left-bending road picture,
    # and the steering follows the curvature under the car (0-8 m ahead).
    steer = w.steering_rad
    assert np.median(shift[steer > 0.06]) < np.median(shift[steer < -0.06])
    assert np.corrcoef(steer, w.extras["curvature_ahead"][:, :3].mean(axis=1))[0, 1] > 0.6


# ----------------------------------------------------------------------------------------------
# Cache


TINY = WorldConfig(seed=5, n_episodes=3, frames_per_episode=20)


def test_cache_is_written_once_and_reused(tmp_path: Path, monkeypatch):
    first = load_or_generate_world(TINY, tmp_path)
    folder = tmp_path / f"world-{world_cache_key(TINY)}"
    assert (folder / "meta.json").is_file() and (folder / "frames.npy").is_file()
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]  # no temp dir left behind

    def no_regeneration(*args, **kwargs):
        raise AssertionError("the cache should have been reused")

    monkeypatch.setattr(world_module, "generate_world", no_regeneration)
    second = load_or_generate_world(TINY, tmp_path)
    assert isinstance(second.frames, np.memmap)
    assert np.array_equal(np.asarray(second.frames), first.frames)
    assert np.array_equal(second.steering_rad, first.steering_rad)
    assert np.array_equal(second.episode, first.episode)
    assert second.conditions == first.conditions
    assert sorted(second.extras) == sorted(first.extras)
    for key, value in first.extras.items():
        assert np.array_equal(second.extras[key], value), key
    direct = generate_world(TINY, workers=1)
    assert np.array_equal(direct.frames, first.frames)


def test_interrupted_cache_write_leaves_nothing_behind(tmp_path: Path, monkeypatch):
    real_write = world_module._write_world

    def crash(world, config, key, directory):
        np.save(directory / "frames.npy", world.frames)
        raise KeyboardInterrupt

    monkeypatch.setattr(world_module, "_write_world", crash)
    with pytest.raises(KeyboardInterrupt):
        load_or_generate_world(TINY, tmp_path)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(world_module, "_write_world", real_write)
    world = load_or_generate_world(TINY, tmp_path)
    assert world.n_frames == TINY.n_episodes * TINY.frames_per_episode


def test_cache_key_is_stable_and_covers_every_field():
    assert world_cache_key(TINY) == world_cache_key(WorldConfig(seed=5, n_episodes=3, frames_per_episode=20))
    assert len(world_cache_key(TINY)) == 16
    keys = {world_cache_key(TINY)}
    for change in ({"seed": 6}, {"fps": 3.0}, {"lookahead_m": 5.0}, {"weathers": ("fog",)},
                   {"curvature_distances_m": (0.0, 10.0)}):
        keys.add(world_cache_key(WorldConfig(**{**TINY.__dict__, **change})))
    assert len(keys) == 6
    # Lists (as read from a TOML/JSON config) are the same config as tuples.
    assert world_cache_key(WorldConfig(speed_mps=[5.0, 10.0])) == world_cache_key(WorldConfig())


# ----------------------------------------------------------------------------------------------
# Config validation


@pytest.mark.parametrize(
    ("field", "value"),
    [("height", 8), ("width", 4), ("n_episodes", 0), ("frames_per_episode", 1), ("fps", 0.0), ("fps", -2.0),
     ("seed", -1), ("n_episodes", 2.5), ("speed_mps", (10.0, 5.0)), ("times_of_day", ("noon",)),
     ("weathers", ()), ("lookahead_m", float("nan")), ("curvature_distances_m", ()), ("mirrored_fraction", 1.5),
     ("mirrored_fraction", -0.1)],
)
def test_bad_config_raises_config_error_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        WorldConfig(**{field: value})


def test_bad_worker_count_raises_config_error():
    with pytest.raises(ConfigError, match="workers"):
        generate_world(TINY, workers=0)


@pytest.mark.parametrize("name", ["frames.npy", "steering_rad.npy", "episode.npy", "meta.json"])
def test_a_truncated_cache_file_is_refused_naming_the_cache_folder(tmp_path: Path, name):
    load_or_generate_world(TINY, tmp_path)
    folder = tmp_path / f"world-{world_cache_key(TINY)}"
    data = (folder / name).read_bytes()
    (folder / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as excinfo:
        load_or_generate_world(TINY, tmp_path)
    message = str(excinfo.value)
    assert "\n" not in message and f"{folder}: unreadable world cache" in message and "delete the directory" in message


@pytest.mark.parametrize("s", [0.0, 2.0])
def test_the_camera_sees_where_the_car_is_in_the_first_metres_too(s):
    """Near an episode's start the camera's view reaches behind the start point: the road is drawn there, so
    the first frames show the car's lateral offset and heading as every later frame does."""
    from ltfed.data.world import episode_scene, render_view

    config = WorldConfig(n_episodes=2, frames_per_episode=10, camera_jitter_deg=0.0, sensor_noise_levels=0.0)
    scene = episode_scene(config, 1)
    centred = render_view(scene, s, -0.5 * config.lane_width_m, 0.0, config).astype(float)
    offset = render_view(scene, s, -0.5 * config.lane_width_m + 0.5, 0.0, config).astype(float)
    turned = render_view(scene, s, -0.5 * config.lane_width_m, 0.1, config).astype(float)
    assert np.abs(centred - offset).mean() > 1.0 and np.abs(centred - turned).mean() > 1.0
