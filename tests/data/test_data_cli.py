"""`ltfed data inspect|split` and `ltfed train --data KIND:PATH` on every format, end to end."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import realdata as rd
from tiny import TINY_MODEL

from ltfed.cli import main
from ltfed.data.readers import ReaderConfig, read_source

SET_TINY = ["--set", "image_height=16", "--set", "image_width=32"]


def run(args: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(args)
    return code, out.getvalue()


def inspect_json(source: str, tmp_path, *extra: str) -> dict:
    code, out = run(["data", "inspect", source, *SET_TINY, "--cache-dir", str(tmp_path / "cache"), "--json",
                     "--no-progress", *extra])
    assert code == 0
    return json.loads(out)


# ------------------------------------------------------------------------------ inspect


def test_inspect_reports_sequences_frames_steering_and_sizes(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=3, frames=12)
    info = inspect_json(f"folder:{root}", tmp_path)
    assert info["frames"] == 36 and info["sequences"] == 3 and info["silos"] == 0
    assert info["image_size"] == [16, 32] and info["source_sizes"] == {"40x30": 36}
    stats = info["groups"]["all"]
    steering = np.array([rd.angle(k, j) for k in range(3) for j in range(12)])
    assert stats["mean"] == pytest.approx(steering.mean(), abs=1e-6)
    assert stats["std"] == pytest.approx(steering.std(), abs=1e-6)
    assert (stats["min"], stats["max"]) == pytest.approx((steering.min(), steering.max()), abs=1e-6)
    assert stats["lag1_autocorrelation"] > 0.5  # pairs inside sequences only: a steady ramp
    assert info["problems"]["skipped"] == 0

    code, text = run(["data", "inspect", f"folder:{root}", *SET_TINY, "--cache-dir", str(tmp_path / "cache"),
                      "--no-progress"])
    assert code == 0 and "36 frames in 3 sequences" in text and "problems: none" in text and "lag-1" in text


def test_inspect_of_split_data_lists_silos_and_plots_each(tmp_path):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=1, test_seqs=1, frames=6)
    info = inspect_json(f"ltfed-split:{net}", tmp_path, "--plot", str(tmp_path / "plots"))
    assert info["silos"] == 3 and list(info["groups"]) == ["silo 0", "silo 1", "silo 2", "test"]
    assert all(g["frames"] == 6 and g["sequences"] == 1 for g in info["groups"].values())
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "inspect_silo0.png", "inspect_silo1.png", "inspect_silo2.png", "inspect_test.png"]
    assert (tmp_path / "plots" / "inspect_silo0.png").read_bytes()[:4] == b"\x89PNG"


def test_inspect_reports_problems_or_stops_with_one_line(tmp_path, capsys):
    root = rd.folder_dataset(tmp_path / "d", episodes=2, frames=6)
    (root / "ep0" / "f_002.png").write_bytes(b"not a png")
    rd.write_image(root / "ep1" / "f_001.png", 1, 1, mode="L")
    code, _ = run(["data", "inspect", f"folder:{root}", *SET_TINY, "--cache-dir", str(tmp_path / "cache"),
                   "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1 and "f_002.png" in err and "on_bad_frame=skip" in err
    info = inspect_json(f"folder:{root}", tmp_path, "--set", "on_bad_frame=skip")
    assert info["problems"]["skipped"] == 1 and info["problems"]["by_reason"] == {"corrupt": 1}
    assert info["problems"]["converted"] == {"L": 1} and info["sequences"] == 3


# ------------------------------------------------------------------------------ split


def test_split_writes_the_official_layout_that_reads_back(tmp_path):
    root = rd.folder_dataset(tmp_path / "d", episodes=8, frames=5, conditions=["day", "night", "rain", "fog"])
    code, out = run(["data", "split", f"folder:{root}", "--silos", "3", "--test-fraction", "0.25",
                     "--network", "mine", *SET_TINY])
    assert code == 0 and "3 silos" in out
    net = root / "mine_iros2025"
    assert sorted(p.name for p in (net / "train").iterdir()) == ["0.npz", "1.npz", "2.npz", "train.npz"]
    with np.load(net / "test" / "test.npz") as test:
        assert len(test["file_names"]) == 10 and not str(test["file_names"][0]).startswith("/")
    recording, _ = read_source(f"ltfed-split:{net}", ReaderConfig(image_height=16, image_width=32),
                               tmp_path / "cache")
    assert recording.n_frames == 40 and recording.n_episodes == 8  # every folder is one sequence again
    silos = {c["silo"] for c in recording.conditions if "silo" in c}
    assert silos == {0, 1, 2}
    for e, (a, b) in enumerate(recording.episode_bounds()):  # frames and steering still aligned
        k = int(recording.conditions[e]["condition"].removeprefix("ep"))
        np.testing.assert_allclose(recording.steering_rad[a:b], [rd.angle(k, j) for j in range(5)], atol=1e-6)
        assert abs(int(recording.frames[a, 8, 16, 1]) - rd.green(k)) <= 3
    assert json.loads((net / "split.json").read_text())["silos"][0]["silo"] == 0
    # overwriting needs --force, and stale silo files go
    code, _ = run(["data", "split", f"folder:{root}", "--silos", "2", "--network", "mine", *SET_TINY])
    assert code == 2
    code, _ = run(["data", "split", f"folder:{root}", "--topology", "synthetic:2", "--network", "mine",
                   "--scheme", "iid", "--force", *SET_TINY])
    assert code == 0 and sorted(p.name for p in (net / "train").iterdir()) == ["0.npz", "1.npz", "train.npz"]


def test_split_with_too_few_sequences_for_the_topology_is_one_error(tmp_path, capsys):
    root = rd.folder_dataset(tmp_path / "d", episodes=4, frames=3)
    code, _ = run(["data", "split", f"folder:{root}", "--topology", "gaia", *SET_TINY])
    err = capsys.readouterr().err
    assert code == 2 and "11 silos" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------------------ train on each format


def train(tmp_path, source: str, *extra: str) -> tuple[int, str]:
    return run(["train", "--data", source, *TINY_MODEL, "--set", "data.reader.image_height=16",
                "--set", "data.reader.image_width=32", "--set", "train.epochs=1",
                "--set", "train.runs_per_batch=2", "--set", "train.targets_per_run=8",
                "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path / "runs"), "--name", "real",
                "--models", "lttd", "--no-progress", *extra])


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["cll", "sfl", "dfl"])
@pytest.mark.parametrize("kind", ["folder", "udacity", "dronet"])
def test_train_on_each_format_in_every_scenario(tmp_path, kind, scenario):
    build = {"folder": lambda p: rd.folder_dataset(p, episodes=6, frames=10),
             "udacity": lambda p: rd.interpolated_dataset(p, drives=6, frames=10),
             "dronet": lambda p: rd.dronet_dataset(p, experiments=6, frames=10)}[kind]
    root = build(tmp_path / "data")
    federated = [] if scenario == "cll" else ["--topology", "synthetic:2", "--rounds", "1", "--local-steps", "1"]
    code, out = train(tmp_path, f"{kind}:{root}", "--scenario", scenario, *federated)
    assert code == 0, out
    assert "lttd: test RMSE" in out and "data: read" in out
    config = json.loads((tmp_path / "runs" / "real" / "config.json").read_text())
    assert config["data"]["source"] == f"{kind}:{root}"
    assert config["model"]["backbone"]["image_height"] == 16
    results = json.loads((tmp_path / "runs" / "real" / "results.json").read_text())[0]
    assert results["scenario"] == scenario and np.isfinite(results["test_ground_truth"]["rmse"])
    if scenario != "cll":
        assert results["silos"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["cll", "sfl", "dfl"])
def test_training_on_the_official_split_uses_its_silos(tmp_path, scenario):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=2, test_seqs=1, frames=10)
    code, out = train(tmp_path, f"ltfed-split:{net}", "--scenario", scenario, "--topology", "synthetic:3",
                      "--rounds", "1", "--local-steps", "1")
    assert code == 0, out
    results = json.loads((tmp_path / "runs" / "real" / "results.json").read_text())[0]
    assert results["scenario"] == scenario and np.isfinite(results["test_ground_truth"]["rmse"])
    metrics = [json.loads(line) for line in (tmp_path / "runs" / "real" / "metrics.jsonl").read_text().splitlines()]
    if scenario == "cll":
        assert [m["epoch"] for m in metrics] == [1]
    else:
        assert results["silos"] == 3
        assert [m["round"] for m in metrics] == [1]


def test_federated_training_with_a_topology_of_another_size_names_both_numbers(tmp_path, capsys):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=2, test_seqs=1, frames=4)
    code, _ = train(tmp_path, f"ltfed-split:{net}", "--scenario", "sfl", "--topology", "synthetic:4", "--rounds", "1")
    err = capsys.readouterr().err
    assert code == 2 and "3 silos" in err and "4 nodes" in err
