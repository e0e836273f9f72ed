"""Fault injection: every long command killed (SIGKILL) at random points, then run again (or resumed) as a user
would, ends as an uninterrupted run does, and nothing an earlier command wrote is lost or left half-written.

Each command runs once uninterrupted in a subprocess (the reference, which also gives its duration), then is
killed at `KILLS` seeded random fractions of that duration; after each kill the run folder is resumed
(`ltfed train --resume`) where it holds a run, else the command is simply run again (export, experiment, data
split, which skip or replace what they finished). The kill may land anywhere: before the first file, between a
checkpoint and its JSON, inside an append. What is asserted holds wherever it lands."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tiny import TINY_MODEL, TINY_WORLD

KILLS = 2  # random kill points per command (each a fresh copy of the command)
RNG = np.random.default_rng(26)
TESTS = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _ltfed(*args: str, cwd: Path) -> list[str]:
    """The command line of `ltfed ARGS` in a fresh interpreter that knows the test suite's tiny budget."""
    boot = ("import sys; sys.path.insert(0, sys.argv[1]); from tiny import TINY_BUDGET; "
            "from ltfed.experiments.presets import BUDGETS; BUDGETS['tiny'] = TINY_BUDGET; "
            "from ltfed.cli import main; sys.exit(main(sys.argv[2:]))")
    return [sys.executable, "-c", boot, str(TESTS), *args]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(command: list[str], cwd: Path) -> tuple[int, str, float]:
    started = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=300)
    return done.returncode, done.stdout + done.stderr, time.perf_counter() - started


def _killed(command: list[str], cwd: Path, after_s: float) -> None:
    """Start `command`, SIGKILL it `after_s` seconds later (if it is still running)."""
    proc = subprocess.Popen(command, cwd=cwd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        proc.wait(timeout=after_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _kill_points(duration_s: float) -> list[float]:
    """Seeded random kill times within the reference run's duration (the interpreter's start included)."""
    return sorted(float(f) * duration_s for f in RNG.uniform(0.15, 0.95, size=KILLS))


def _rmses(run_dir: Path) -> dict[str, float]:
    rows = json.loads((run_dir / "results.json").read_text())
    return {r["model"]: r["test_ground_truth"]["rmse"] for r in rows}


TRAIN = [*TINY_WORLD, *TINY_MODEL, "--models", "single_frame,lttd", "--set", "train.runs_per_batch=4",
         "--set", "train.targets_per_run=8", "--no-progress"]
FEDERATED = ["--scenario", "dfl", "--topology", "synthetic:3", "--rounds", "6", "--local-steps", "1",
             "--set", "federation.monitor.checkpoint_every=1", "--set", "federation.monitor.eval_every=2"]


@pytest.mark.parametrize("scenario", ["cll", "dfl"])
def test_train_killed_anywhere_then_resumed_ends_as_the_uninterrupted_run(tmp_path, scenario):
    extra = FEDERATED if scenario == "dfl" else ["--set", "train.epochs=2"]
    args = ["train", *TRAIN, *extra, "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path)]
    code, out, duration = _run(_ltfed(*args, "--name", "reference", cwd=tmp_path), tmp_path)
    assert code == 0, out
    reference = _rmses(tmp_path / "reference")
    for k, after in enumerate(_kill_points(duration)):
        name = f"killed{k}"
        _killed(_ltfed(*args, "--name", name, cwd=tmp_path), tmp_path, after)
        run_dir = tmp_path / name
        again = (["train", "--resume", str(run_dir), "--no-progress"] if (run_dir / "config.json").is_file()
                 else [*args, "--name", name])
        code, out, _ = _run(_ltfed(*again, cwd=tmp_path), tmp_path)
        assert code == 0, f"killed after {after:.1f} s of {duration:.1f} s, then {again[:2]}: {out}"
        assert _rmses(run_dir) == reference  # bit for bit: every seed and state restored


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("run")
    code, out, _ = _run(_ltfed("train", *TRAIN, "--set", "train.epochs=1", "--set", f"data.cache_dir={root}/cache",
                               "--out", str(root), "--name", "r", cwd=root), root)
    assert code == 0, out
    return root / "r"


def _graph_answers(path: Path) -> list[float]:
    """What the exported streaming step steers on three fixed frames: a graph cut short does not load."""
    from ltfed.deploy.runtime import OnnxStreamingPredictor

    predictor = OnnxStreamingPredictor(path, threads=1)
    frames = np.random.default_rng(0).integers(0, 256, size=(3, *predictor.frame_shape), dtype=np.uint8)
    return [predictor.step(frame) for frame in frames]


def test_export_killed_anywhere_leaves_the_earlier_graphs_whole_and_a_rerun_writes_them_again(tmp_path,
                                                                                            trained_run):
    pytest.importorskip("onnxruntime")
    out = tmp_path / "export"
    args = ["export", str(trained_run), "--out", str(out), "--no-progress"]
    code, text, duration = _run(_ltfed(*args, cwd=tmp_path), tmp_path)
    assert code == 0, text
    graphs = sorted(out.glob("*.onnx"))
    assert [g.name for g in graphs] == ["lttd.onnx", "single_frame.onnx"]
    reference = {g.name: _graph_answers(g) for g in graphs}
    for after in _kill_points(duration):
        _killed(_ltfed(*args, cwd=tmp_path), tmp_path, after)
        # whatever the kill interrupted, each graph in the folder is a whole one (the old or the new)
        for graph in graphs:
            assert _graph_answers(graph) == reference[graph.name]
        code, text, _ = _run(_ltfed(*args, cwd=tmp_path), tmp_path)
        assert code == 0, text
        assert sorted(p.name for p in out.iterdir() if p.suffix == ".onnx") == [g.name for g in graphs]


def test_an_experiment_killed_anywhere_then_run_again_ends_with_the_uninterrupted_table(tmp_path):
    args = ["experiment", "table2", "--budget", "tiny", "--no-progress",
            "--set", f"data.cache_dir={tmp_path}/cache"]
    code, out, duration = _run(_ltfed(*args, "--out", str(tmp_path / "reference"), cwd=tmp_path), tmp_path)
    assert code == 0, out

    def table(folder: Path) -> list:
        rows = json.loads((folder / "table2.json").read_text())["rows"]
        return [(r["row"], r["column"], r["rmse_gt"]["values"], r["rmse_cl"]["values"], r["params"]["values"])
                for r in rows]

    for k, after in enumerate(_kill_points(duration)):
        folder = tmp_path / f"killed{k}"
        _killed(_ltfed(*args, "--out", str(folder), cwd=tmp_path), tmp_path, after)
        code, out, _ = _run(_ltfed(*args, "--out", str(folder), cwd=tmp_path), tmp_path)
        assert code == 0, f"killed after {after:.1f} s of {duration:.1f} s: {out}"
        assert table(folder) == table(tmp_path / "reference")


def test_a_data_split_killed_anywhere_then_run_again_writes_the_whole_split(tmp_path):
    sys.path.insert(0, str(TESTS / "data"))
    import realdata as rd

    root = rd.folder_dataset(tmp_path / "d", episodes=8, frames=5, conditions=["day", "night", "rain", "fog"])
    args = ["data", "split", f"folder:{root}", "--silos", "3", "--test-fraction", "0.25", "--set",
            "image_height=16", "--set", "image_width=32"]

    def split(network: str) -> dict[str, bytes]:
        folder = root / f"{network}_iros2025"
        return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

    code, out, duration = _run(_ltfed(*args, "--network", "reference", cwd=tmp_path), tmp_path)
    assert code == 0, out
    reference = split("reference")
    for k, after in enumerate(_kill_points(duration)):
        network = f"killed{k}"
        _killed(_ltfed(*args, "--network", network, cwd=tmp_path), tmp_path, after)
        code, out, _ = _run(_ltfed(*args, "--network", network, "--force", cwd=tmp_path), tmp_path)
        assert code == 0, f"killed after {after:.1f} s of {duration:.1f} s: {out}"
        assert split(network).keys() == reference.keys()
        for name, data in split(network).items():
            if name.endswith(".npz"):  # the arrays, not the zip's timestamps
                with np.load(root / f"{network}_iros2025" / name) as got, \
                        np.load(root / "reference_iros2025" / name) as want:
                    assert sorted(got.files) == sorted(want.files)
                    for key in want.files:
                        if key != "file_names":
                            np.testing.assert_array_equal(got[key], want[key])
