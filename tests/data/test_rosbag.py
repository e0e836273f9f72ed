"""`rosbag:` and `mcap:` sources: recordings written by rosbags' own writers from the embedded world read back frame
for frame, each frame given the steering at its time, the streams described, and every bad recording refused in
one line naming the file (and the time)."""

from __future__ import annotations

import numpy as np
import pytest
from bags import Schedule, write_bag

from ltfed.data.readers import ReaderConfig, read_source
from ltfed.data.readers.timesync import steering_angle_rad, synchronise
from ltfed.data.world import WorldConfig, generate_world
from ltfed.errors import ConfigError, DataError

pytest.importorskip("rosbags", reason="rosbag sources need rosbags: pip install 'ltfed[ros]'")

H, W = 16, 32
READER = ReaderConfig(image_height=H, image_width=W)


@pytest.fixture(scope="module")
def world():
    """One episode of 45 frames (3 s of camera at 15 Hz)."""
    return generate_world(WorldConfig(n_episodes=1, frames_per_episode=45, height=H, width=W, seed=3))


def read(source: str, tmp_path, **reader):
    return read_source(source, ReaderConfig(image_height=H, image_width=W, **reader), tmp_path / "cache")


# ------------------------------------------------------------------------------------- frame for frame


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "ros1"])
def test_a_bag_of_every_storage_reads_back_the_worlds_frames_and_steering(world, tmp_path, storage):
    path = tmp_path / ("drive.bag" if storage == "ros1" else "drive")
    drive = "float" if storage == "ros1" else "ackermann"  # ROS 1: a std_msgs/Float64 steering, no header
    write_bag(path, world.frames, world.steering_rad, storage=storage, drive=drive,
              schedule=Schedule(steering_hz=50.0, jitter_ms=3.0))
    steering = {} if drive == "ackermann" else {"steering": "/drive.data"}
    query = "&".join(f"{k}={v}" for k, v in steering.items())
    recording, report = read(f"rosbag:{path}" + (f"?{query}" if query else ""), tmp_path)
    assert recording.n_frames == 45 and recording.n_episodes == 1
    assert np.array_equal(recording.frames, world.frames)
    np.testing.assert_array_equal(recording.steering_rad, world.steering_rad)  # nearest: the message at the frame
    assert report.sync[0]["kept"] == 45 and report.sync[0]["dropped"] == 0
    rates = {s["name"].split()[-1]: s["rate_hz"] for s in report.streams}
    assert rates["/camera/image"] == pytest.approx(15.0, rel=1e-3) and rates["/drive"] > 50  # 50 Hz + the exact ones
    again, report = read(f"rosbag:{path}" + (f"?{query}" if query else ""), tmp_path)
    assert report.decoded == 0 and np.array_equal(again.frames, recording.frames)  # decoded once


def test_a_bare_mcap_file_is_an_mcap_source(world, tmp_path):
    folder = write_bag(tmp_path / "bag", world.frames, world.steering_rad, storage="mcap")
    mcap = next(folder.glob("*.mcap"))
    recording, _ = read(f"mcap:{mcap}?camera=/camera/image&steering=/drive.drive.steering_angle", tmp_path)
    assert np.array_equal(recording.frames, world.frames)
    with pytest.raises(DataError, match=r"an mcap: source is a .mcap file"):
        read(f"mcap:{folder / 'metadata.yaml'}", tmp_path)


def test_an_mcap_file_written_by_foxglove_s_mcap_library_reads_back_the_worlds_frames(world, tmp_path):
    pytest.importorskip("mcap_ros2", reason="the test writes the MCAP with mcap-ros2-support")
    from bags import write_mcap

    path = write_mcap(tmp_path / "drive.mcap", world.frames, world.steering_rad,
                      schedule=Schedule(steering_hz=50.0, jitter_ms=3.0))
    recording, report = read(f"mcap:{path}", tmp_path)
    assert np.array_equal(recording.frames, world.frames)
    np.testing.assert_array_equal(recording.steering_rad, world.steering_rad)
    assert report.sync[0]["dropped"] == 0


@pytest.mark.parametrize("encoding, compressed", [("bgr8", ""), ("rgb8", "png")])
def test_bgr_and_compressed_images_are_read_as_the_frames_they_hold(world, tmp_path, encoding, compressed):
    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad, encoding=encoding, compressed=compressed)
    recording, _ = read(f"rosbag:{path}", tmp_path)
    assert np.array_equal(recording.frames, world.frames)


def test_a_folder_of_bags_is_one_source_with_each_bag_its_own_condition(world, tmp_path):
    for name, part in (("monday", slice(0, 20)), ("tuesday", slice(20, 45))):
        write_bag(tmp_path / "drives" / name, world.frames[part], world.steering_rad[part])
    recording, report = read(f"rosbag:{tmp_path / 'drives'}", tmp_path)
    assert recording.n_episodes == 2 and [c["condition"] for c in recording.conditions] == ["monday", "tuesday"]
    assert np.array_equal(recording.frames, world.frames) and len(report.sync) == 2


# ------------------------------------------------------------------------------------- time synchronisation


def test_camera_at_15_hz_and_steering_at_50_hz_with_jitter_are_paired_by_time(world, tmp_path):
    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad,
                     schedule=Schedule(exact_steering=False, steering_hz=50.0, jitter_ms=4.0))
    linear, report = read(f"rosbag:{path}", tmp_path, sync_method="linear")
    nearest, _ = read(f"rosbag:{path}", tmp_path, sync_method="nearest")
    # linear extrapolates nothing: the first frame comes before the first message, the last after the last one
    assert linear.n_frames == 43 and np.array_equal(linear.frames, world.frames[1:44])
    # the messages sample the world's angle, linear between frames: interpolated back between two messages a and b
    # apart (a + b <= 20 ms + 2 x 4 ms of jitter) around a frame, the angle errs by ab / (a + b) times the change
    # of slope there, at most (28 / 4) / 66.7 of the frame's second difference
    angles = world.steering_rad.astype(np.float64)
    bound = 28 / 4 / (1000 / 15) * np.abs(angles[:-2] - 2 * angles[1:-1] + angles[2:])
    assert np.all(np.abs(linear.steering_rad - angles[1:44]) <= bound + 1e-6)
    assert nearest.n_frames == 45  # the nearest message, up to 14 ms away: further off than the interpolation
    assert np.abs(nearest.steering_rad - angles).mean() > np.abs(linear.steering_rad - angles[1:44]).mean()
    stream = {s["name"].split()[-1]: s for s in report.streams}
    assert stream["/drive"]["rate_hz"] == pytest.approx(50.0, rel=0.02) and stream["/drive"]["jitter_ms"] > 1.0


def test_frames_in_a_gap_of_the_steering_topic_are_dropped_counted_and_cut_the_episode(world, tmp_path):
    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad,
                     schedule=Schedule(exact_steering=False, steering_hz=50.0, drop_steering_s=(1.0, 2.0)))
    recording, report = read(f"rosbag:{path}", tmp_path, sync_tolerance_ms=30.0)
    camera = (np.arange(45) / 15.0)
    # no steering message within 30 ms: the frames from 1.0 + 0.03 s to 2.0 - 0.03 s (and none outside)
    expected = int(((camera > 1.03) & (camera < 1.97)).sum())
    assert report.sync[0]["dropped"] == expected == 14 and recording.n_frames == 45 - expected
    assert recording.n_episodes == 2  # the gap cuts the drive: a history never spans it
    assert "14 dropped" in "\n".join(report.lines())


def test_a_camera_pause_longer_than_the_episode_gap_starts_a_new_episode(world, tmp_path):
    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad, schedule=Schedule(camera_pause_after=19))
    recording, report = read(f"rosbag:{path}", tmp_path)
    assert recording.n_episodes == 2 and [c["frames"] for c in recording.conditions] == [20, 25]
    assert report.streams[0]["gaps"] == 1 and report.streams[0]["longest_gap_ms"] > 3000
    recording, _ = read(f"rosbag:{path}", tmp_path, episode_gap_s=5.0)
    assert recording.n_episodes == 1


def test_synchronise_takes_the_nearest_or_the_interpolated_value_within_the_tolerance_only():
    frames = np.array([0, 100, 200, 300], dtype=np.int64)
    times = np.array([10, 90, 190, 205], dtype=np.int64)
    values = np.array([1.0, 2.0, 3.0, 4.0])
    nearest, kept, report = synchronise(frames, times, values, method="nearest", tolerance_ns=15)
    assert kept.tolist() == [True, True, True, False] and nearest[:3].tolist() == [1.0, 2.0, 4.0]
    linear, kept, _ = synchronise(frames, times, values, method="linear", tolerance_ns=15)
    # frame 0: no message before it (nothing is extrapolated); 100: 90 and 190 is 90 away; 200: 190 and 205
    assert kept.tolist() == [False, False, True, False] and linear[2] == pytest.approx(3.0 + 10 / 15)
    assert report.dropped == 1 and report.start_offset_ms == pytest.approx(10 / 1e6)


def test_steering_in_other_units_is_converted_by_the_named_formulas():
    values = np.array([0.3, -0.6])
    assert steering_angle_rad(values, "steering_wheel_rad", steering_ratio=15.0, wheelbase_m=2.7) == pytest.approx(
        values / 15.0)
    assert steering_angle_rad(np.array([0.1]), "curvature", steering_ratio=15.0, wheelbase_m=2.5)[0] == pytest.approx(
        np.arctan(0.25))
    yaw = steering_angle_rad(np.array([0.2, 0.2]), "yaw_rate", steering_ratio=15.0, wheelbase_m=2.5,
                             speed_mps=np.array([5.0, 0.1]), min_speed_mps=0.5)
    assert yaw[0] == pytest.approx(np.arctan(2.5 * 0.2 / 5.0)) and np.isnan(yaw[1])  # standing: undefined


def test_a_twist_yaw_rate_becomes_the_front_wheel_angle_at_the_messages_speed(world, tmp_path):
    speed = 6.0
    yaw_rate = np.tan(world.steering_rad.astype(np.float64)) * speed / 2.7
    path = write_bag(tmp_path / "bag", world.frames, yaw_rate, drive="twist", speed=speed)
    recording, _ = read(f"rosbag:{path}?steering=/drive.angular.z", tmp_path, steering_unit="yaw_rate")
    np.testing.assert_allclose(recording.steering_rad, world.steering_rad, atol=1e-6)


# ------------------------------------------------------------------------------------- bad recordings


def test_a_topic_the_bag_lacks_is_one_line_listing_the_topics_it_has(world, tmp_path):
    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad)
    with pytest.raises(DataError, match=r"no topic /front; the recording has /camera/image \(sensor_msgs/msg/Image, "
                                        r"45 messages\), /drive \(ackermann_msgs/msg/AckermannDriveStamped"):
        read(f"rosbag:{path}?camera=/front", tmp_path)
    with pytest.raises(DataError, match=r"topic /drive is ackermann_msgs/msg/AckermannDriveStamped, not an image"):
        read(f"rosbag:{path}?camera=/drive", tmp_path)
    with pytest.raises(DataError, match=r"has no field 'steer' .*its fields: \['steering_angle', "):
        read(f"rosbag:{path}?steering=/drive.drive.steer", tmp_path)
    with pytest.raises(ConfigError, match=r"unknown query key\(s\) \['topic'\]; valid: \['camera', 'steering', "):
        read(f"rosbag:{path}?topic=/x", tmp_path)


def test_a_steering_angle_out_of_range_names_the_file_and_the_time(world, tmp_path):
    angles = world.steering_rad.copy()
    angles[30] = 2.0
    path = write_bag(tmp_path / "bag", world.frames, angles)
    with pytest.raises(DataError, match=r"bag at t = 2\.000 s: steering \+2\.000 rad is beyond "
                                        r"data\.reader\.max_steering_rad = 1"):
        read(f"rosbag:{path}", tmp_path)
    recording, report = read(f"rosbag:{path}", tmp_path, on_bad_frame="skip")
    assert recording.n_frames == 44 and report.skipped_by_reason == {"steering": 1} and recording.n_episodes == 2


def test_camera_timestamps_that_go_back_and_steering_that_goes_back_are_refused_naming_the_time(world, tmp_path):
    camera = Schedule().camera_ns(45)
    camera[10] = camera[8]
    path = write_bag(tmp_path / "cam", world.frames, world.steering_rad, camera_ns=camera)
    with pytest.raises(DataError, match=r"cam at t = 0\.533 s: camera timestamp does not increase"):
        read(f"rosbag:{path}", tmp_path)
    recording, report = read(f"rosbag:{path}", tmp_path, on_bad_frame="skip")
    assert report.skipped_by_reason == {"timestamp": 1}


def test_a_truncated_recording_is_one_line_naming_it(world, tmp_path):
    path = write_bag(tmp_path / "drive.bag", world.frames, world.steering_rad, storage="ros1", drive="float")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"drive\.bag: cannot read"):
        read(f"rosbag:{path}?steering=/drive.data", tmp_path)
    with pytest.raises(DataError, match=r"not found"):
        read(f"rosbag:{tmp_path / 'nope'}", tmp_path)



# ------------------------------------------------------------------------------------- the command line


def test_data_inspect_reports_each_topics_rate_jitter_gaps_and_the_synchronisation(world, tmp_path):
    import json

    from test_data_cli import inspect_json, run

    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad,
                     schedule=Schedule(exact_steering=False, steering_hz=50.0, jitter_ms=2.0,
                                       drop_steering_s=(1.0, 2.0)))
    info = inspect_json(f"rosbag:{path}", tmp_path)
    assert info["frames"] == 45 - info["sync"][0]["dropped"] and info["sync"][0]["method"] == "nearest"
    assert [s["name"] for s in info["streams"]] == ["bag /camera/image", "bag /drive"]
    assert info["streams"][1]["gaps"] == 1 and info["problems"]["skipped"] == 0
    code, out = run(["data", "inspect", f"rosbag:{path}", "--set", "image_height=16", "--set", "image_width=32",
                     "--cache-dir", str(tmp_path / "cache"), "--no-progress"])
    assert code == 0 and "streams:\n  bag /camera/image: 45 messages at 15.00 Hz" in out
    assert "frames kept" in out and json.dumps(info)  # JSON-ready




def test_silos_come_from_the_folders_or_from_a_mapping_file(world, tmp_path):
    import json

    from ltfed.federated.partition import GIVEN, partition_episodes, resolve_scheme

    for car, day, part in (("car_a", "mon", slice(0, 15)), ("car_a", "tue", slice(15, 30)),
                           ("car_b", "mon", slice(30, 45))):
        write_bag(tmp_path / "fleet" / car / day, world.frames[part], world.steering_rad[part])
    recording, _ = read(f"rosbag:{tmp_path / 'fleet'}?silos=folder", tmp_path)
    assert [(c["condition"], c["silo"]) for c in recording.conditions] == [
        ("car_a/mon", 0), ("car_a/tue", 0), ("car_b/mon", 1)]
    assert resolve_scheme(recording, "condition") == GIVEN
    assert [p.tolist() for p in partition_episodes(recording, 2)] == [[0, 1], [2]]
    (tmp_path / "fleet" / "silos.json").write_text(json.dumps({"car_a/mon": 1, "car_a/tue": 0, "car_b/mon": 0}))
    recording, _ = read(f"rosbag:{tmp_path / 'fleet'}?silos=silos.json", tmp_path)
    assert [c["silo"] for c in recording.conditions] == [1, 0, 0]
    (tmp_path / "fleet" / "silos.csv").write_text("recording,silo\ncar_a/mon,0\n")
    with pytest.raises(DataError, match=r"silos\.csv: names no silo for car_a/tue and 1 more recording"):
        read(f"rosbag:{tmp_path / 'fleet'}?silos=silos.csv", tmp_path)
    write_bag(tmp_path / "flat" / "one", world.frames, world.steering_rad)
    with pytest.raises(DataError, match=r"silos=folder needs every recording inside a folder"):
        read(f"rosbag:{tmp_path / 'flat'}?silos=folder", tmp_path)


def test_silos_come_from_a_metadata_key_every_bag_carries(world, tmp_path):
    for name, vehicle, part in (("a", "car_7", slice(0, 15)), ("b", "car_3", slice(15, 30)),
                                ("c", "car_7", slice(30, 45))):
        write_bag(tmp_path / "fleet" / name, world.frames[part], world.steering_rad[part],
                  custom_data={"vehicle": vehicle, "weather": "rain"})
    recording, _ = read(f"rosbag:{tmp_path / 'fleet'}?silos=vehicle", tmp_path)
    assert [(c["vehicle"], c["silo"]) for c in recording.conditions] == [("car_7", 1), ("car_3", 0), ("car_7", 1)]
    with pytest.raises(DataError, match=r"silos=driver: a has no 'driver' \(silos=folder, a \.json or \.csv mapping, "
                                        r"or a metadata key the recordings carry: \['vehicle', 'weather'\]"):
        read(f"rosbag:{tmp_path / 'fleet'}?silos=driver", tmp_path)



def test_a_read_interrupted_while_caching_resumes_at_its_first_unrecorded_chunk(world, tmp_path, monkeypatch):
    import ltfed.data.readers.decode as decode
    import ltfed.data.readers.streams as streams

    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad)
    monkeypatch.setattr(decode, "CHUNK_FRAMES", 8)
    real_fit, calls = streams._fit, []

    def dying_fit(args):
        calls.append(1)
        if len(calls) == 20:  # during the third chunk: two are recorded
            raise KeyboardInterrupt
        return real_fit(args)

    monkeypatch.setattr(streams, "_fit", dying_fit)
    with pytest.raises(KeyboardInterrupt):
        read(f"rosbag:{path}", tmp_path, workers=1)
    monkeypatch.setattr(streams, "_fit", real_fit)
    recording, report = read(f"rosbag:{path}", tmp_path, workers=1)
    assert report.decoded == 45 - 16 and np.array_equal(recording.frames, world.frames)
    assert not list((tmp_path / "cache").glob("*/chunks"))  # a complete cache keeps no chunk records


def test_data_split_refuses_a_bag_in_one_line_pointing_at_training_on_it(world, tmp_path, capsys):
    from test_data_cli import run

    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad)
    code, _ = run(["data", "split", f"rosbag:{path}", "--silos", "2", "--set", "image_height=16",
                   "--set", "image_width=32"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and f"train on it directly: --data rosbag:{path}" in err


def test_a_bag_folder_rewritten_in_place_is_decoded_again(world, tmp_path):
    import os

    path = write_bag(tmp_path / "bag", world.frames, world.steering_rad)
    read(f"rosbag:{path}", tmp_path)
    storage = next(path.glob("*.db3"))
    folder_stat = os.stat(path)
    data = bytearray(storage.read_bytes())
    storage.write_bytes(bytes(data))  # the same bytes, a new mtime: the folder's own stat does not change
    os.utime(storage, ns=(folder_stat.st_atime_ns, folder_stat.st_mtime_ns + 10**9))
    assert os.stat(path).st_mtime_ns == folder_stat.st_mtime_ns
    _, report = read(f"rosbag:{path}", tmp_path)
    assert report.decoded == 45
