"""The real-data readers: each format's layout, sequences, conditions, and every kind of bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import realdata as rd
from realdata import one_line_error

from ltfed.data.readers import READERS, ReaderConfig, parse_source, read_source
from ltfed.data.windows import run_indices, tile_runs
from ltfed.errors import ConfigError, DataError
from ltfed.federated.partition import partition_episodes
from ltfed.data.splits import DataConfig, split_episodes

TINY = ReaderConfig(image_height=16, image_width=32, workers=1)
SKIP = ReaderConfig(image_height=16, image_width=32, workers=1, on_bad_frame="skip")


def read(source: str, tmp_path: Path, config: ReaderConfig = TINY):
    return read_source(source, config, tmp_path / "cache")


# ------------------------------------------------------------------------------ sources and config


def test_parse_source_splits_kind_path_and_option():
    assert parse_source("ltfed-split:/data/x#carla") == ("ltfed-split", Path("/data/x"), "carla")
    assert parse_source("folder:rel/path") == ("folder", Path("rel/path"), "")


@pytest.mark.parametrize("source", ["nonsense:/x", "folder", "folder:", "/just/a/path"])
def test_an_unknown_source_is_a_config_error_listing_the_kinds(source):
    with pytest.raises(ConfigError) as excinfo:
        DataConfig(source=source)
    one_line_error(excinfo, "data.source", *READERS)


def test_data_config_keeps_embedded_and_accepts_reader_options():
    assert DataConfig().source == "embedded"
    reader = ReaderConfig(image_height=66, image_width=200)
    assert DataConfig(source="folder:/x", reader=reader).reader.image_width == 200
    with pytest.raises(ConfigError, match="on_bad_frame"):
        ReaderConfig(on_bad_frame="ignore")
    with pytest.raises(ConfigError, match="crop"):
        ReaderConfig(crop=(1, 2))


# ------------------------------------------------------------------------------ formats


def test_folder_frames_steering_and_order_stay_aligned(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=3, frames=12, conditions=["day", "night"])
    recording, report = read(f"folder:{root}", tmp_path)
    assert recording.frames.shape == (36, 16, 32, 3) and recording.n_episodes == 3
    assert report.frames == 36 and report.skipped == 0 and report.source_sizes == {"40x30": 36}
    for e, (a, b) in enumerate(recording.episode_bounds()):
        np.testing.assert_allclose(recording.steering_rad[a:b], [rd.angle(e, j) for j in range(12)], atol=1e-6)
        np.testing.assert_allclose(recording.frames[a:b, 8, 16, 0], [rd.red(j) for j in range(12)], atol=3)
        assert abs(int(recording.frames[a, 8, 16, 1]) - rd.green(e)) <= 3
    assert [c["condition"] for c in recording.conditions] == ["day", "night", "day"]
    assert all({"condition", "source", "group"} <= set(c) for c in recording.conditions)


def test_folder_timestamp_gap_starts_a_new_sequence(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=12, timestamps=True)
    rd.rewrite_csv(root / "ep0", lambda rows: [r[:2] + [str(float(r[2]) + (60 if i >= 7 else 0))]
                                               for i, r in enumerate(rows)])
    recording, _ = read(f"folder:{root}", tmp_path)
    assert [b - a for a, b in recording.episode_bounds()] == [7, 5]
    assert recording.conditions[0]["group"] == recording.conditions[1]["group"]  # one recorded sequence


def test_ltfed_split_defines_silos_and_the_test_split(tmp_path):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=2, test_seqs=2, frames=10)
    for source in (f"ltfed-split:{net.parent}", f"ltfed-split:{net}", f"ltfed-split:{net.parent}#carla"):
        recording, _ = read(source, tmp_path)
        assert recording.n_episodes == 8 and recording.n_frames == 80
    silos = [c.get("silo") for c in recording.conditions]
    splits = [c["split"] for c in recording.conditions]
    assert silos == [0, 0, 1, 1, 2, 2, None, None] and splits == ["train"] * 6 + ["test"] * 2
    assert recording.conditions[0]["condition"] == "images/seq0"
    # file-name order within each sequence, although silo files list them reversed
    a, b = recording.episode_bounds()[0]
    np.testing.assert_allclose(recording.steering_rad[a:b], [rd.angle(0, j) for j in range(10)], atol=1e-6)


def test_ltfed_split_with_several_networks_asks_which(tmp_path):
    rd.split_dataset(tmp_path / "root", network="carla", silos=1, seqs_per_silo=1, test_seqs=1, frames=4)
    rd.split_dataset(tmp_path / "root", network="gazebo", silos=1, seqs_per_silo=1, test_seqs=1, frames=4)
    with pytest.raises(DataError) as excinfo:
        read(f"ltfed-split:{tmp_path / 'root'}", tmp_path)
    one_line_error(excinfo, "carla", "gazebo", "#<network>")
    recording, _ = read_source(f"ltfed-split:{tmp_path / 'root'}", ReaderConfig(image_height=16, image_width=32,
                                                                                network="gazebo"), tmp_path / "c")
    assert recording.n_frames == 8


def test_ltfed_split_numeric_frame_gap_cuts_a_sequence_and_chunking_and_stride_apply(tmp_path):
    root = tmp_path / "root"
    names = [f"images/a/{j:05d}.jpg" for j in list(range(10)) + list(range(100, 110))]
    for j, name in enumerate(names):
        rd.write_image(root / name, 0, j)
    net = root / "x_iros2025"
    rd.write_npz(net / "train" / "0.npz", names, np.zeros(20))
    rd.write_npz(net / "test" / "test.npz", names[:4], np.zeros(4))
    recording, _ = read(f"ltfed-split:{net}", tmp_path)
    assert [b - a for a, b in recording.episode_bounds()] == [10, 10, 4]
    config = ReaderConfig(image_height=16, image_width=32, chunk_frames=4, train_frame_stride=2)
    recording, _ = read_source(f"ltfed-split:{net}", config, tmp_path / "cache")
    # train: chunks of 4 listed frames, then every 2nd; test: chunked, all frames
    assert [b - a for a, b in recording.episode_bounds()] == [2, 2, 1, 2, 2, 1, 4]


def test_udacity_interpolated_keeps_the_center_camera_sorted_by_time(tmp_path):
    root = rd.interpolated_dataset(tmp_path / "u", drives=2, frames=12, gap_at=8)
    recording, _ = read(f"udacity:{root}", tmp_path)
    assert [b - a for a, b in recording.episode_bounds()] == [8, 4, 8, 4]  # a 10 s gap cuts each drive
    assert {c["camera"] for c in recording.conditions} == {"center"}
    assert recording.conditions[0]["condition"] == "HMB_0"
    np.testing.assert_allclose(recording.steering_rad[:8], [rd.angle(0, j) for j in range(8)], atol=1e-6)
    np.testing.assert_allclose(recording.frames[:8, 8, 16, 0], [rd.red(j) for j in range(8)], atol=3)


def test_udacity_side_cameras_get_the_steering_correction_and_share_the_group(tmp_path):
    root = rd.interpolated_dataset(tmp_path / "u", drives=1, frames=6)
    config = ReaderConfig(image_height=16, image_width=32, udacity_cameras=("center", "left", "right"),
                          side_camera_correction_rad=0.1)
    recording, _ = read_source(f"udacity:{root}", config, tmp_path / "cache")
    by_camera = {c["camera"]: e for e, c in enumerate(recording.conditions)}
    bounds = recording.episode_bounds()
    steer = {cam: recording.steering_rad[slice(*bounds[e])] for cam, e in by_camera.items()}
    np.testing.assert_allclose(steer["left"], steer["center"] + 0.1, atol=1e-6)
    np.testing.assert_allclose(steer["right"], steer["center"] - 0.1, atol=1e-6)
    assert len({c["group"] for c in recording.conditions}) == 1


@pytest.mark.parametrize("header", [False, True])
def test_udacity_driving_log_scales_to_radians_and_finds_images_in_img(tmp_path, header):
    root = rd.driving_log_dataset(tmp_path / "s", frames=10, header=header, absolute=True)
    recording, _ = read(f"udacity:{root}", tmp_path)
    assert recording.n_frames == 10 and recording.n_episodes == 1
    expected = np.array([rd.angle(0, j) * 2 for j in range(10)]) * np.radians(25)
    np.testing.assert_allclose(recording.steering_rad, expected, atol=1e-6)


def test_dronet_reads_experiments_and_skips_collision_ones(tmp_path):
    root = rd.dronet_dataset(tmp_path / "dn", experiments=3, frames=10)
    recording, report = read(f"dronet:{root}", tmp_path)
    assert recording.n_episodes == 3 and recording.n_frames == 30
    assert [c["condition"] for c in recording.conditions] == ["exp_0", "exp_1", "exp_2"]
    assert any("collision" in note for note in report.notes)
    np.testing.assert_allclose(recording.steering_rad[10:20], [rd.angle(1, j) for j in range(10)], atol=1e-6)


def test_dronet_count_mismatch_names_both_counts(tmp_path):
    root = rd.dronet_dataset(tmp_path / "dn", experiments=1, frames=5, collision=False)
    (root / "exp_0" / "images" / "frame_00004.jpg").unlink()
    with pytest.raises(DataError) as excinfo:
        read(f"dronet:{root}", tmp_path)
    one_line_error(excinfo, "exp_0", "4 images", "5 steering")


# ------------------------------------------------------------------------------ bad input


def _break_frame(root: Path, how: str) -> Path:
    target = root / "ep1" / "f_004.png"
    if how == "missing":
        target.unlink()
    elif how == "corrupt":
        target.write_bytes(b"this is not an image at all" * 10)
    elif how == "truncated":
        data = target.read_bytes()
        target.write_bytes(data[: len(data) // 2])
    elif how == "wrong size":
        rd.write_image(target, 1, 4, size=(80, 60))
    elif how == "nan steering":
        rd.rewrite_csv(root / "ep1", lambda rows: [[r[0], "nan" if i == 4 else r[1]] for i, r in enumerate(rows)])
    elif how == "inf steering":
        rd.rewrite_csv(root / "ep1", lambda rows: [[r[0], "inf" if i == 4 else r[1]] for i, r in enumerate(rows)])
    elif how == "duplicate name":  # frame 4 names frame 3's image again
        rd.rewrite_csv(root / "ep1", lambda rows: [[rows[3][0] if i == 4 else r[0], r[1]] for i, r in enumerate(rows)])
        target = root / "ep1" / "f_003.png"
    return target


@pytest.mark.parametrize("how, needle", [("missing", "not found"), ("corrupt", "corrupt"), ("truncated", "truncated"),
                                         ("wrong size", "80x60"), ("nan steering", "nan"),
                                         ("inf steering", "inf"), ("duplicate name", "listed twice")])
def test_a_bad_frame_stops_with_one_error_or_is_skipped_and_counted(tmp_path, how, needle):
    root = rd.folder_dataset(tmp_path / "d", episodes=2, frames=10)
    target = _break_frame(root, how)
    with pytest.raises(DataError) as excinfo:
        read(f"folder:{root}", tmp_path)
    one_line_error(excinfo, str(target) if "steering" not in how else "f_004.png", needle, "on_bad_frame=skip")
    recording, report = read(f"folder:{root}", tmp_path, SKIP)
    assert report.skipped == 1 and recording.n_frames == 19
    # the sequence is cut at the dropped frame: 10 | 4 + 5
    assert [b - a for a, b in recording.episode_bounds()] == [10, 4, 5]
    assert len(report.examples) == 1 and needle in report.examples[0]
    assert not list((tmp_path / "cache").rglob("*.partial")) and not list((tmp_path / "cache").rglob("*.tmp"))


def test_windows_never_cross_a_cut_at_a_skipped_frame(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=20)
    (root / "ep0" / "f_009.png").unlink()
    recording, _ = read(f"folder:{root}", tmp_path, SKIP)
    bounds = recording.episode_bounds()
    assert [b - a for a, b in bounds] == [9, 10]
    index, valid = run_indices(tile_runs(recording, targets_per_run=4), history_len=3, targets_per_run=4)
    for row, ok in zip(index, valid):
        episodes = {int(recording.episode[i]) for i in row[ok]}
        assert len(episodes) == 1  # every window stays inside one sequence


@pytest.mark.parametrize("mode", ["L", "RGBA", "P"])
def test_grayscale_palette_and_rgba_are_converted_and_counted(tmp_path, mode):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=6)
    rd.write_image(root / "ep0" / "f_002.png", 0, 2, mode=mode)
    recording, report = read(f"folder:{root}", tmp_path)
    assert recording.n_frames == 6 and report.converted == {mode: 1}
    assert any("converted to RGB" in line for line in report.lines())


def test_non_monotonic_timestamps_are_a_bad_frame(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=8, timestamps=True)
    rd.rewrite_csv(root / "ep0", lambda rows: [r[:2] + ["0.05" if i == 5 else r[2]] for i, r in enumerate(rows)])
    with pytest.raises(DataError) as excinfo:
        read(f"folder:{root}", tmp_path)
    one_line_error(excinfo, "f_005.png", "time order")
    recording, report = read(f"folder:{root}", tmp_path, SKIP)
    assert report.skipped_by_reason == {"timestamp": 1} and [b - a for a, b in recording.episode_bounds()] == [5, 2]


def test_udacity_duplicate_timestamp_is_a_bad_frame(tmp_path):
    root = rd.interpolated_dataset(tmp_path / "u", drives=1, frames=6)
    csv_path = root / "HMB_0" / "interpolated.csv"
    lines = csv_path.read_text().splitlines()
    center = [line for line in lines if "center_camera" in line]
    csv_path.write_text("\n".join(lines + [center[0].replace("center/", "center/dup_")]) + "\n")
    rd.write_image(root / "HMB_0" / ("center/dup_" + center[0].split("center/")[1].split(",")[0]), 0, 0)
    with pytest.raises(DataError) as excinfo:
        read(f"udacity:{root}", tmp_path)
    one_line_error(excinfo, "repeats")


@pytest.mark.parametrize("problem, needles", [
    ("missing key", ("ground_truths", "missing")),
    ("length", ("5 entries", "(4,)")),
    ("empty silo", ("silo 1 is empty",)),
    ("escape", ("escapes the data root",)),
    ("absolute", ("escapes the data root",)),
])
def test_bad_split_files_stop_with_one_error(tmp_path, problem, needles):
    net = rd.split_dataset(tmp_path / "root", silos=2, seqs_per_silo=1, test_seqs=1, frames=5)
    names = [f"images/seq1/{j:05d}.jpg" for j in range(5)]
    if problem == "missing key":
        np.savez(net / "train" / "1.npz", file_names=np.asarray(names))
    elif problem == "length":
        rd.write_npz(net / "train" / "1.npz", names, np.zeros(4))
    elif problem == "empty silo":
        rd.write_npz(net / "train" / "1.npz", [], [])
    elif problem == "escape":
        rd.write_npz(net / "train" / "1.npz", ["../../outside.jpg"] + names[1:], np.zeros(5))
    else:
        rd.write_npz(net / "train" / "1.npz", ["/etc/passwd"] + names[1:], np.zeros(5))
    with pytest.raises(DataError) as excinfo:
        read(f"ltfed-split:{net}", tmp_path, SKIP)  # structural problems stop even with skip
    one_line_error(excinfo, "1.npz", *needles)


def test_a_silo_emptied_by_skipping_is_an_error(tmp_path):
    net = rd.split_dataset(tmp_path / "root", silos=2, seqs_per_silo=1, test_seqs=1, frames=3)
    for j in range(3):
        (net.parent / f"images/seq1/{j:05d}.jpg").unlink()
    with pytest.raises(DataError) as excinfo:
        read(f"ltfed-split:{net}", tmp_path, SKIP)
    one_line_error(excinfo, "silo(s) [1]")


# ------------------------------------------------------------------------------ splits and silos


def test_predefined_split_keeps_test_and_carves_validation_per_silo(tmp_path):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=3, test_seqs=2, frames=4)
    recording, _ = read(f"ltfed-split:{net}", tmp_path)
    splits = split_episodes(recording, DataConfig(source=f"ltfed-split:{net}", val_fraction=0.3))
    assert splits.test.n_episodes == 2 and {c["split"] for c in (recording.conditions[e] for e in
                                                                 splits.test.episode_ids())} == {"test"}
    assert splits.val.n_episodes == 3 and splits.train.n_episodes == 6  # one from each silo
    parts = partition_episodes(splits.train, 3)  # `condition` (the default) becomes `given`
    for silo, ids in enumerate(parts):
        assert {recording.conditions[e]["silo"] for e in ids.tolist()} == {silo} and len(ids) == 2
    with pytest.raises(ConfigError) as excinfo:
        partition_episodes(splits.train, 4)
    one_line_error(excinfo, "3 silos", "4 nodes")
    assert len(partition_episodes(splits.train, 2, scheme="iid")) == 2  # explicit re-partitioning still works


def test_random_split_of_real_data_keeps_groups_together(tmp_path):
    root = rd.interpolated_dataset(tmp_path / "u", drives=4, frames=6)
    config = ReaderConfig(image_height=16, image_width=32, udacity_cameras=("center", "left"))
    recording, _ = read_source(f"udacity:{root}", config, tmp_path / "cache")
    splits = split_episodes(recording, DataConfig(source=f"udacity:{root}", val_fraction=0.25, test_fraction=0.25))
    groups = [{recording.conditions[e]["group"] for e in part.episode_ids().tolist()}
              for part in (splits.train, splits.val, splits.test)]
    assert all(g for g in groups) and not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    assert splits.train.n_episodes + splits.val.n_episodes + splits.test.n_episodes == 8


def test_the_world_split_is_unchanged_by_real_data_support(recording_factory):
    recording = recording_factory([5] * 10)
    splits = split_episodes(recording, DataConfig())
    order = np.random.default_rng(0).permutation(recording.episode_ids())
    assert splits.test.episode_ids().tolist() == sorted(order[:2].tolist())
    assert splits.val.episode_ids().tolist() == sorted(order[2:3].tolist())
