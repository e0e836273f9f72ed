"""`ltfed train` on a run folder that already exists, is in use, or is resumed: nothing is lost or mixed.

Each test is one of the ways a careless or hurried user corrupted a run before (issue 13): two runs on
one name, a re-used name, a refused resume, a resume from elsewhere, a changed config on resume, a run
that fails or diverges, a garbage config.json."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from tiny import TINY_MODEL, TINY_WORLD, run_cli

from ltfed.run.folder import LOCK_FILE, RunFolder, read_status

TINY_TRAIN = [*TINY_WORLD, *TINY_MODEL, "--set", "train.epochs=1", "--set", "train.runs_per_batch=4",
              "--set", "train.targets_per_run=8", "--no-progress"]


def train(root: Path, *args: str, name: str = "tiny", models: str = "steering_ar") -> int:
    return run_cli("train", *TINY_TRAIN, "--set", f"data.cache_dir={root}/cache", "--out", str(root / "runs"),
                   "--name", name, "--models", models, *args)[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file's bytes (the lock file aside: its content is whoever opened the folder last)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != LOCK_FILE}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished run of the AR baseline (closed form: under a second)."""
    root = tmp_path_factory.mktemp("finished")
    assert train(root) == 0
    return root / "runs" / "tiny"


@pytest.fixture
def run_dir(finished, tmp_path) -> Path:
    """A private copy of the finished run, at tmp_path/runs/tiny."""
    copy = tmp_path / "runs" / "tiny"
    shutil.copytree(finished, copy)
    return copy


def test_a_finished_run_records_its_status(run_dir):
    status = read_status(run_dir)
    assert status["status"] == "finished" and "ltfed train" in status["command"]
    assert "Status: finished" in (run_dir / "report.md").read_text()


def test_a_second_run_on_a_name_in_use_fails_naming_the_holder_and_touches_nothing(run_dir, capsys):
    before = snapshot(run_dir)
    with RunFolder.open(run_dir, command="ltfed train --name tiny (the first)", mode="resume"):
        assert train(run_dir.parent.parent, "--overwrite") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is in use by pid" in err and "(the first)" in err
    assert snapshot(run_dir) == before


def test_re_using_a_name_is_refused_without_overwrite_and_the_old_run_stays_byte_for_byte(run_dir, capsys):
    before = snapshot(run_dir)
    assert train(run_dir.parent.parent, models="previous_steering") == 2
    assert "already holds a run" in capsys.readouterr().err and snapshot(run_dir) == before


def test_overwrite_with_bad_data_fails_before_writing_anything(run_dir, capsys):
    before = snapshot(run_dir)
    assert train(run_dir.parent.parent, "--overwrite", "--data", f"folder:{run_dir}/nowhere") == 2
    assert "nowhere" in capsys.readouterr().err
    assert snapshot(run_dir) == before  # the old run can still be evaluated


def test_an_overwrite_refused_after_it_started_gives_the_old_run_back_byte_for_byte(run_dir, capsys):
    before = snapshot(run_dir)
    code = train(run_dir.parent.parent, "--overwrite", "--scenario", "dfl", "--topology", "synthetic:2",
                 "--set", "federation.availability.trace=nope.csv", models="lttd")
    assert code == 2 and "nope.csv" in capsys.readouterr().err
    assert snapshot(run_dir) == before  # the old run as it was, not its config and status alone
    assert sorted(p.name for p in run_dir.parent.iterdir()) == ["tiny"]  # nothing else left behind


def test_overwrite_replaces_the_run(run_dir):
    assert train(run_dir.parent.parent, "--overwrite", models="previous_steering") == 0
    assert not (run_dir / "steering_ar.safetensors").exists() and (run_dir / "previous_steering.safetensors").exists()
    assert [row["model"] for row in json.loads((run_dir / "results.json").read_text())] == ["previous_steering"]


@pytest.mark.parametrize("change, named", [
    (["--set", "train.lr=0.5"], "train.lr: 0.001 -> 0.5"),
    (["--set", "model.fusion.hidden_dim=64"], "model.fusion.hidden_dim: 32 -> 64"),
    (["--local-steps", "3"], "federation.local_steps: 1 -> 3"),
    (["--set", "data.world.seed=9"], "data.world.seed: 0 -> 9"),
])
def test_a_resume_that_changes_the_training_is_refused_naming_the_key_and_writes_nothing(run_dir, capsys, change,
                                                                                          named):
    before = snapshot(run_dir)
    assert run_cli("train", "--resume", str(run_dir), "--no-progress", *change)[0] == 2
    err = capsys.readouterr().err
    assert named in err and len(err.strip().splitlines()) == 1
    assert snapshot(run_dir) == before  # so a plain resume is still accepted afterwards
    assert run_cli("train", "--resume", str(run_dir), "--no-progress")[0] == 0


def test_a_resume_may_change_how_the_process_allocates_memory(run_dir):
    assert run_cli("train", "--resume", str(run_dir), "--no-progress", "--set", "runtime.cpu_heap=system")[0] == 0


def test_resume_continues_the_folder_it_is_given_wherever_it_is_called_from(run_dir, tmp_path, monkeypatch):
    copy = tmp_path / "elsewhere" / "copy-of-tiny"
    shutil.copytree(run_dir, copy)
    before = snapshot(run_dir)
    monkeypatch.chdir(tmp_path / "elsewhere")
    code, out = run_cli("train", "--resume", "copy-of-tiny", "--no-progress")
    assert code == 0 and f"resuming {copy}" in out
    assert snapshot(run_dir) == before  # the original is not the one resumed
    assert read_status(copy)["command"].startswith("ltfed train --resume copy-of-tiny")
    assert json.loads((copy / "config.json").read_text())["out_dir"] == str(tmp_path / "elsewhere")


def test_resume_refuses_name_out_and_overwrite(run_dir, capsys):
    assert run_cli("train", "--resume", str(run_dir), "--name", "other")[0] == 2
    assert "in place" in capsys.readouterr().err


def test_a_run_that_fails_leaves_a_failure_marker_and_the_models_it_finished(tmp_path, monkeypatch):
    import ltfed.run.pipeline as pipeline

    real = pipeline.train_and_evaluate

    def second_one_fails(run, *a, **k):
        if run.model.name == "previous_steering":
            raise RuntimeError("out of memory")
        return real(run, *a, **k)

    monkeypatch.setattr(pipeline, "train_and_evaluate", second_one_fails)
    with pytest.raises(RuntimeError):
        train(tmp_path, models="steering_ar,previous_steering")
    run_dir = tmp_path / "runs" / "tiny"
    assert read_status(run_dir)["status"] == "failed" and read_status(run_dir)["error"] == "out of memory"
    report = (run_dir / "report.md").read_text()
    assert "Status: **failed**: out of memory" in report and "| steering_ar |" in report
    assert not (run_dir / "results.json").exists()  # its absence is what says "not finished"


def test_a_diverging_loss_stops_the_run_with_one_line_and_saves_no_model(tmp_path, capsys):
    assert train(tmp_path, "--set", "train.lr=1e30", "--set", "train.grad_clip=0", models="lttd") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "training diverged" in err and "train.lr" in err
    assert "nothing of lttd was saved" in err  # it diverged in its first epoch: no finite epoch to keep
    run_dir = tmp_path / "runs" / "tiny"
    assert not (run_dir / "lttd.safetensors").exists() and not (run_dir / "diverged").exists()
    assert read_status(run_dir)["status"] == "failed"


def test_a_loss_diverging_after_an_epoch_keeps_that_epochs_weights_apart_and_marked(tmp_path, capsys, monkeypatch):
    import ltfed.train.loop as loop
    from ltfed.checkpoint import checkpoint_stems, load_model
    from ltfed.run.folder import foreign_entries

    real = loop.check_finite_loss

    def diverges_in_epoch_2(loss, where, lr):  # a finite first epoch, then the loss turns NaN
        real(float("nan") if "epoch 2" in where else loss, where, lr)

    monkeypatch.setattr(loop, "check_finite_loss", diverges_in_epoch_2)
    assert train(tmp_path, "--set", "train.epochs=2", models="single_frame") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "training diverged" in err and "marked diverged" in err, err
    run_dir = tmp_path / "runs" / "tiny"
    model, _, meta = load_model(run_dir / "diverged" / "single_frame")  # finite weights (load_model checks)
    assert meta["last_finite_epoch"] == 1 and "training diverged" in meta["diverged"]
    assert not (run_dir / "single_frame.safetensors").exists() and checkpoint_stems(run_dir) == []
    assert foreign_entries(run_dir) == []  # ltfed's own: an --overwrite may replace this run


@pytest.mark.parametrize("loss", [float("nan"), float("inf"), 1e7])
def test_a_loss_that_exploded_without_turning_nan_stops_training_too(loss):
    from ltfed.errors import TrainingDiverged
    from ltfed.train.loop import check_finite_loss

    with pytest.raises(TrainingDiverged, match="training diverged"):
        check_finite_loss(loss, "epoch 1, step 9", 1e30)
    check_finite_loss(3.0, "epoch 1, step 9", 1e-3)  # an untrained model's loss is about 1


@pytest.mark.parametrize("garbage", [b"[1, 2]", b'{"data": 5}', b"\xff\xfe{", b"{not json", b'{"train": {"lr": "x"}}'])
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_a_garbage_config_json_is_one_line_naming_the_file(run_dir, capsys, garbage, command):
    (run_dir / "config.json").write_bytes(garbage)
    argv = ["eval", str(run_dir)] if command == "eval" else ["train", "--resume", str(run_dir)]
    assert run_cli(*argv, "--no-progress")[0] == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(run_dir / "config.json") in err


def test_export_and_drive_refuse_a_folder_a_run_is_still_writing(run_dir, capsys):
    with RunFolder.open(run_dir, command="ltfed train --resume (still running)", mode="resume"):
        assert run_cli("drive", str(run_dir), "--episodes", "1", "--no-progress")[0] == 2
        assert "(still running)" in capsys.readouterr().err
        assert run_cli("export", str(run_dir))[0] == 2
        assert "(still running)" in capsys.readouterr().err
    assert not (run_dir / "drive").exists() and not (run_dir / "export").exists()
    assert run_cli("drive", str(run_dir), "--episodes", "1", "--animation-frames", "0", "--no-progress")[0] == 0


@pytest.mark.parametrize("args, says", [
    (["--scenario", "dfl", "--topology", "synthetic:0"], "needs n >= 1 nodes"),
    (["--scenario", "dfl", "--topology", "synthetic:2", "--set", "federation.availability.trace=nope.csv"],
     "nope.csv is not a file"),
    (["--set", "data.cache_dir=CACHEFILE"], "is a file, not a folder"),
])
def test_a_refused_run_says_why_in_one_line_and_leaves_no_folder(tmp_path, capsys, args, says):
    (tmp_path / "cachefile").write_text("x")
    args = [a.replace("CACHEFILE", str(tmp_path / "cachefile")) for a in args]
    code, _ = run_cli("train", *TINY_TRAIN, "--out", str(tmp_path / "runs"), "--name", "r", "--models", "lttd", *args)
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "runs").exists()


def test_params_refuses_a_model_larger_than_memory_in_one_line(capsys):
    code, _ = run_cli("params", "--set", "model.fusion.joint_dim=100000000000")
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and "more than this machine's" in err[0], err


@pytest.mark.parametrize("env, says", [
    ({"RANK": "0", "WORLD_SIZE": "3", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"}, "3 processes were launched"),
    ({"RANK": "0", "WORLD_SIZE": "2", "MASTER_ADDR": "10.1.2.3", "MASTER_PORT": "29500"}, "10.1.2.3"),
])
def test_a_torchrun_launch_that_cannot_work_is_refused_before_any_folder(tmp_path, capsys, monkeypatch, env, says):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    code, _ = run_cli("train", *TINY_TRAIN, "--out", str(tmp_path / "runs"), "--name", "r", "--models", "lttd",
                      "--scenario", "dfl", "--topology", "synthetic:2",
                      "--set", "federation.transport.kind=distributed")
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "runs").exists()
