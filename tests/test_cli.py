"""The `ltfed` command line: params, error exits, and train -> eval end to end on a tiny world."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from ltfed.cli import main
from tiny import TINY_MODEL, TINY_WORLD

def _console_script() -> str:
    """The installed `ltfed` entry point of the interpreter running the tests."""
    beside = Path(sys.executable).with_name("ltfed")
    found = str(beside) if beside.is_file() else shutil.which("ltfed")
    assert found, "the ltfed console script is not installed"
    return found


# ------------------------------------------------------------------------------ params


def test_params_prints_the_parameter_report_as_json(capsys):
    code = main(["params", "--set", "model.backbone.image_height=16", "--set", "model.backbone.image_width=32",
                 *TINY_MODEL])

    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["model"]["name"] == "lttd" and report["model"]["fusion"]["joint_dim"] == 32
    for key in ("trainable", "fusion", "full_interaction", "decomposition_rate"):
        assert key in report
    assert report["trainable"] > report["fusion"] > 0
    assert report["decomposition_rate"] == pytest.approx(report["full_interaction"] / report["fusion"])
    assert report["decomposition_rate"] > 1  # the decomposition is smaller than the full interaction


def test_params_of_a_baseline_reports_its_trainable_count(capsys):
    code = main(["params", "--set", "model.name=single_frame", "--set", "model.backbone.image_height=16",
                 "--set", "model.backbone.image_width=32", *TINY_MODEL])

    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["model"]["name"] == "single_frame" and report["trainable"] > 0


# ------------------------------------------------------------------------------ errors


def test_a_bad_set_key_exits_2_with_one_line_naming_the_key(capsys):
    code = main(["params", "--set", "train.bogus_key=1"])

    captured = capsys.readouterr()
    assert code == 2
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("ltfed: error:") and "bogus_key" in lines[0] and "train" in lines[0]


def test_a_bad_set_value_exits_2_naming_the_field(capsys):
    code = main(["params", "--set", "train.lr=fast"])

    captured = capsys.readouterr()
    assert code == 2 and len(captured.err.splitlines()) == 1 and "train.lr" in captured.err


def test_eval_of_a_folder_without_config_exits_2_naming_the_folder(tmp_path, capsys):
    folder = tmp_path / "not_a_run"
    folder.mkdir()

    code = main(["eval", str(folder), "--no-progress"])

    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1 and str(folder) in lines[0] and "config.json" in lines[0]


def test_a_missing_config_file_exits_2(tmp_path, capsys):
    code = main(["params", "--config", str(tmp_path / "missing.toml")])

    assert code == 2 and "missing.toml" in capsys.readouterr().err


# ------------------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """One in-process `ltfed train` of LTTD and the AR baseline on a 6 x 40-frame world (about 5 s)."""
    root = tmp_path_factory.mktemp("cli")
    args = ["train", *TINY_WORLD, *TINY_MODEL,
            "--set", "train.epochs=1", "--set", "train.runs_per_batch=4", "--set", "train.targets_per_run=8",
            "--set", f"data.cache_dir={root}/cache",
            "--out", str(root / "runs"), "--name", "tiny", "--models", "lttd,steering_ar", "--no-progress"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(args)
    return SimpleNamespace(code=code, stdout=stdout.getvalue(), run_dir=root / "runs" / "tiny", args=args)


@pytest.mark.slow
def test_train_writes_a_complete_run_directory(trained_run):
    assert trained_run.code == 0
    assert "lttd: test RMSE" in trained_run.stdout and "steering_ar: test RMSE" in trained_run.stdout
    run_dir = trained_run.run_dir
    for name in ("config.json", "metrics.jsonl", "results.json", "report.md", "training_curves.png",
                 "test_episode.png", "lttd.safetensors", "lttd.json", "steering_ar.safetensors",
                 "steering_ar.json"):
        assert (run_dir / name).is_file(), name
    for png in ("training_curves.png", "test_episode.png"):
        assert (run_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(run_dir.glob(".*.tmp"))  # no temporary left behind by the atomic writes


@pytest.mark.slow
def test_train_records_the_effective_config_metrics_and_results(trained_run):
    run_dir = trained_run.run_dir
    config = json.loads((run_dir / "config.json").read_text())
    assert config["data"]["world"]["n_episodes"] == 6 and config["train"]["epochs"] == 1
    # the backbone is built for the data's frame size
    assert (config["model"]["backbone"]["image_height"], config["model"]["backbone"]["image_width"]) == (16, 32)
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [(m["model"], m["epoch"]) for m in metrics] == [("lttd", 1), ("steering_ar", 0)]
    results = json.loads((run_dir / "results.json").read_text())
    assert [r["model"] for r in results] == ["lttd", "steering_ar"]
    for row in results:
        assert row["test_ground_truth"]["rmse"] > 0 and row["test_closed_loop"]["rmse"] > 0
        assert row["test_ground_truth"]["n_samples"] == 40  # one test episode of 40 frames
    assert "parameter_report" in results[0]
    report = (run_dir / "report.md").read_text()
    assert "| lttd |" in report and "| steering_ar |" in report and "decomposition rate" in report


@pytest.mark.slow
def test_report_records_the_command_that_was_run(trained_run):
    report = (trained_run.run_dir / "report.md").read_text()

    assert "--models lttd,steering_ar" in report


@pytest.mark.slow
def test_installed_ltfed_eval_rescores_each_checkpoint(trained_run):
    """The one subprocess call: the installed console script, as a user runs it, closed loop."""
    results = json.loads((trained_run.run_dir / "results.json").read_text())
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    done = subprocess.run([_console_script(), "eval", str(trained_run.run_dir), "--history", "closed-loop",
                           "--no-progress"], capture_output=True, text=True, timeout=120, env=env)

    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    by_model = {line.split(":")[0]: line for line in lines}
    assert len(lines) == 2 and set(by_model) == {"lttd", "steering_ar"}
    for row in results:
        line = by_model[row["model"]]
        assert "closed_loop history" in line and "(40 frames" in line
        rmse = float(line.split("RMSE ")[1].split()[0])
        assert rmse == pytest.approx(row["test_closed_loop"]["rmse"], abs=1e-6)  # same checkpoint, same test split


# ------------------------------------------------------------------------------ demo


@pytest.mark.slow
def test_demo_trains_decentralised_on_gaia_and_reports_every_model(tmp_path, capsys):
    world = ["--set", "data.world.n_episodes=20", "--set", "data.world.frames_per_episode=20",
             "--set", "data.world.height=16", "--set", "data.world.width=32"]
    code = main(["demo", *TINY_MODEL, *world, "--set", "train.epochs=1", "--set", f"data.cache_dir={tmp_path}/cache",
                 "--out", str(tmp_path / "runs"), "--no-progress"])
    assert code == 0
    rows = json.loads((tmp_path / "runs" / "demo" / "results.json").read_text())
    # LTTD behaviour-cloned, then trained on by DAgger in every silo; the baselines behaviour-cloned
    assert [r["model"] for r in rows] == ["lttd-bc", "lttd", "gru", "single_frame", "steering_ar",
                                          "previous_steering", "constant"]
    trained = {r["model"]: r for r in rows if r["scenario"] == "dfl"}
    assert set(trained) == {"lttd-bc", "lttd", "gru", "single_frame"}
    assert trained["lttd"]["dagger_iterations"] == 2 and "dagger_history" not in trained["gru"]
    for row in trained.values():
        assert row["topology"] == "gaia" and row["silos"] == 11 and row["overlay"] == "ring"
        assert row["rounds"] >= 1 and row["cycle_time_ms"] > 0
    out = capsys.readouterr().out
    assert "| lttd | dfl |" in out
    # then each model drives a held-out episode in closed loop, beside the recorded driver and the expert
    drive = json.loads((tmp_path / "runs" / "demo" / "drive" / "drive.json").read_text())
    assert set(drive["drivers"]) == {"recorded driver", "noise-free expert", *(r["model"] for r in rows)}
    report = (tmp_path / "runs" / "demo" / "report.md").read_text()
    assert "| recorded driver |" in out and "Closed-loop drive" in report


def test_version_names_ltfed_and_torch(capsys):
    from importlib.metadata import version

    import ltfed
    from ltfed.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ltfed {ltfed.__version__} (torch {version('torch')})"


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["topology", "show", "gaia", "--plot", "{tmp}/ring.png"],
                                  ["flower", "certs", "{tmp}/certs"]])
def test_the_light_commands_never_import_torch(argv, tmp_path):
    """`ltfed --help`, `ltfed topology show` and `ltfed flower certs` answer without loading torch (seconds)."""
    import shutil
    import subprocess
    import sys

    if argv[0] == "flower" and shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    args = [a.format(tmp=tmp_path) for a in argv]
    code = ("import sys\nfrom ltfed.cli import main\ntry:\n    status = main(sys.argv[1:])\nexcept SystemExit as e:\n"
            "    status = e.code\nprint('torch' in sys.modules, 'flwr' in sys.modules, status)")
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert result.stdout.strip().splitlines()[-1] == "False False 0", result.stdout[-2000:] + result.stderr[-2000:]


def test_flower_keys_refuses_a_count_below_one_in_one_line(tmp_path, capsys):
    from tiny import run_cli

    code, _ = run_cli("flower", "keys", str(tmp_path / "keys"), "-1")
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and "at least 1" in err[0], err
    assert not (tmp_path / "keys").exists()
