"""`video:` and `lerobot:` sources: videos written by PyAV's own encoder and LeRobot datasets written with pyarrow
read back frame for frame with their steering, and their bad input refused in one line naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from videos import write_lerobot, write_lerobot_v3, write_log, write_video

from ltfed.data.readers import ReaderConfig, read_source
from ltfed.data.world import WorldConfig, generate_world
from ltfed.errors import ConfigError, DataError

pytest.importorskip("av", reason="video sources need PyAV: pip install 'ltfed[video]'")
pytest.importorskip("pyarrow", reason="lerobot sources need pyarrow: pip install 'ltfed[video]'")

H, W = 16, 32


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldConfig(n_episodes=2, frames_per_episode=30, height=H, width=W, seed=4))


def read(source: str, tmp_path, **reader):
    return read_source(source, ReaderConfig(image_height=H, image_width=W, **reader), tmp_path / "cache")


def first(world, episode: int = 0):
    rows = world.episode == episode
    return world.frames[rows], world.steering_rad[rows].astype(np.float64)


# ------------------------------------------------------------------------------------- video + CSV


def test_a_video_and_its_steering_log_read_back_the_worlds_frames_and_steering(world, tmp_path):
    frames, angles = first(world)
    video = write_video(tmp_path / "drive.mp4", frames)
    write_log(tmp_path / "drive.csv", np.arange(len(frames)) / 15.0, angles)
    recording, report = read(f"video:{video}", tmp_path)
    assert np.array_equal(recording.frames, frames) and recording.n_episodes == 1
    np.testing.assert_allclose(recording.steering_rad, angles, atol=1e-7)
    assert report.sync[0]["kept"] == 30 and report.streams[0]["rate_hz"] == pytest.approx(15.0)
    again, report = read(f"video:{video}", tmp_path)
    assert report.decoded == 0 and np.array_equal(again.frames, frames)


def test_a_log_at_its_own_rate_and_offset_is_interpolated_onto_the_frames(world, tmp_path):
    frames, angles = first(world)
    video = write_video(tmp_path / "v" / "drive.mp4", frames)
    times = np.arange(0, len(frames) / 15.0, 1 / 50.0)  # 50 Hz, the log's clock 0.2 s behind the video's
    write_log(tmp_path / "v" / "steer.csv", times - 0.2, np.interp(times, np.arange(len(frames)) / 15.0, angles))
    recording, report = read(f"video:{video}?log=steer.csv&offset_s=0.2", tmp_path, sync_method="linear")
    assert recording.n_frames == 30 and np.array_equal(recording.frames, frames)  # the log spans every frame
    # between two rows 20 ms apart around a frame the interpolation errs by at most (20 / 4) / 66.7 of the
    # frame's second difference (the world's angle is linear between frames)
    second = np.abs(angles[:-2] - 2 * angles[1:-1] + angles[2:])
    error = np.abs(recording.steering_rad - angles)
    assert np.all(error[1:-1] <= 20 / 4 / (1000 / 15) * second + 1e-6) and error[0] < 1e-6
    assert report.sync[0]["tolerance_ms"] == 50


def test_a_video_shorter_than_its_log_and_a_bad_log_are_one_line_each(world, tmp_path):
    frames, angles = first(world)
    video = write_video(tmp_path / "drive.mp4", frames[:20])
    write_log(tmp_path / "drive.csv", np.arange(len(frames)) / 15.0, angles)
    with pytest.raises(DataError, match=r"drive\.mp4: the video ends at t = 1\.267 s but its log drive\.csv runs to "
                                        r"t = 1\.933 s: a video shorter than its log"):
        read(f"video:{video}", tmp_path)
    (tmp_path / "drive.csv").write_text("time,angle\n0,0.1\n")
    with pytest.raises(DataError, match=r"drive\.csv: the header lacks \['timestamp', 'steering'\] "
                                        r"\(it has \['time', 'angle'\]\)"):
        read(f"video:{video}", tmp_path)
    (tmp_path / "drive.csv").write_text("timestamp,steering\n0,0.1\n0.5,x\n")
    with pytest.raises(DataError, match=r"drive\.csv: row 3 is not 2 numbers"):
        read(f"video:{video}", tmp_path)
    (tmp_path / "drive.csv").write_text("timestamp,steering\n0.5,0.1\n0.2,0.1\n")
    with pytest.raises(DataError, match=r"drive\.csv: the timestamps go back at row 3"):
        read(f"video:{video}", tmp_path)
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    write_log(tmp_path / "broken.csv", np.zeros(1), np.zeros(1))
    with pytest.raises(DataError, match=r"broken\.mp4: cannot open this video"):
        read(f"video:{tmp_path / 'broken.mp4'}", tmp_path)
    with pytest.raises(ConfigError, match=r"unknown query key\(s\) \['camera'\]"):
        read(f"video:{video}?camera=x", tmp_path)


# ------------------------------------------------------------------------------------- LeRobot


def test_a_lerobot_dataset_reads_back_every_episode_with_its_task(world, tmp_path):
    root = write_lerobot(tmp_path / "ds", [first(world, 0), first(world, 1)])
    for steering in ("action[1]", "action.steering"):
        recording, report = read(f"lerobot:{root}?steering={steering}", tmp_path)
        assert recording.n_episodes == 2 and np.array_equal(recording.frames, world.frames)
        np.testing.assert_allclose(recording.steering_rad, world.steering_rad, atol=1e-7)
        assert [c["condition"] for c in recording.conditions] == ["episode_000000", "episode_000001"]
        assert [c["task"] for c in recording.conditions] == ["lap 0", "lap 1"] and len(report.sync) == 2
    recording, _ = read(f"lerobot:{root}?steering=action[1]&silos=task", tmp_path)
    assert [c["silo"] for c in recording.conditions] == [0, 1]


def test_a_lerobot_v3_dataset_finds_each_episode_inside_the_shared_video_and_table(world, tmp_path):
    root = write_lerobot_v3(tmp_path / "ds", [first(world, 0), first(world, 1)])
    recording, report = read(f"lerobot:{root}?steering=action.steering&silos=task", tmp_path)
    assert recording.n_episodes == 2 and np.array_equal(recording.frames, world.frames)
    np.testing.assert_allclose(recording.steering_rad, world.steering_rad, atol=1e-7)
    assert [(c["condition"], c["task"], c["frames"]) for c in recording.conditions] == [
        ("episode_000000", "lap 0", 30), ("episode_000001", "lap 1", 30)]
    assert [s["kept"] for s in report.sync] == [30, 30]


def test_a_lerobot_dataset_names_what_it_lacks_in_one_line(world, tmp_path):
    root = write_lerobot(tmp_path / "ds", [first(world, 0)])
    with pytest.raises(DataError, match=r"name the steering column \(steering=COLUMN, COLUMN\[i\] or COLUMN\.name\); "
                                        r"features: \['action', 'timestamp'"):
        read(f"lerobot:{root}", tmp_path)
    with pytest.raises(DataError, match=r"no column 'steer'; the table has \['action', 'timestamp'"):
        read(f"lerobot:{root}?steering=steer", tmp_path)
    with pytest.raises(DataError, match=r"action has 2 elements, no \[5\]"):
        read(f"lerobot:{root}?steering=action[5]", tmp_path)
    with pytest.raises(DataError, match=r"no video feature 'observation.images.rear'; the dataset has "
                                        r"\['observation.images.front'\]"):
        read(f"lerobot:{root}?steering=action[1]&camera=observation.images.rear", tmp_path)
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DataError, match=r"codebase_version 'v1.6' is not read"):
        read(f"lerobot:{root}?steering=action[1]", tmp_path)
    with pytest.raises(DataError, match=r"not a LeRobot dataset \(no meta/info.json\)"):
        read(f"lerobot:{tmp_path}?steering=action[1]", tmp_path)
