"""Every class of bad input and fault in one table: each gives exit 2, one line on stderr (`ltfed: error: ...`)
that names what is wrong, no traceback, and leaves every file that was there before as it was, with no new run
folder beside them.

The classes are those a new user's robustness sweep found (bad seeds, names, files, certificates, graphs,
checkpoints, states and paths), including those that already passed then; the data readers' per-frame defects
have their own table (tests/data/test_bad_data.py), and the config keys their fuzz (test_config_fuzz.py)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from tiny import TINY_MODEL, TINY_WORLD, run_cli

from ltfed.run.folder import LOCK_FILE

TRAIN = ["train", *TINY_WORLD, *TINY_MODEL, "--set", "train.epochs=1", "--set", "train.runs_per_batch=4",
         "--set", "train.targets_per_run=8", "--no-progress", "--models", "lttd", "--out", "{tmp}/runs",
         "--name", "new", "--set", "data.cache_dir={tmp}/cache"]
DFL = ["--scenario", "dfl", "--topology", "synthetic:2", "--rounds", "2"]


@dataclass(frozen=True)
class Case:
    """argv with {tmp} (the test's folder) and {run} (a finished run copied there); `files`: what to write
    first, name -> bytes; `says`: a phrase the line must hold."""

    argv: list[str]
    says: str
    files: tuple[tuple[str, bytes], ...] = ()


CASES = {
    # seeds, names and config values
    "negative train seed": Case([*TRAIN, "--set", "train.seed=-1"], "train.seed must be >= 0"),
    "negative split seed": Case([*TRAIN, "--set", "data.split_seed=-1"], "data.split_seed must be >= 0"),
    "negative federation seed": Case([*TRAIN, *DFL, "--set", "federation.seed=-1"], "federation.seed must be >= 0"),
    "NaN speed": Case([*TRAIN, "--set", "data.world.speed_mps=[nan, 5.0]"], "data.world.speed_mps"),
    "non-UTF-8 TOML": Case([*TRAIN, "--config", "{tmp}/bad.toml"], "not UTF-8",
                           files=(("bad.toml", b"\xff\xfe[train]\nlr = 1\n"),)),
    "run name with a newline": Case([*TRAIN[:-4], "--name", "bad\nname", *TRAIN[-2:]], "is not a run name"),
    "run name too long": Case([*TRAIN[:-4], "--name", "a" * 300, *TRAIN[-2:]], "too long"),
    # federation inputs
    "empty topology": Case([*TRAIN, "--scenario", "dfl", "--topology", "synthetic:0"], "needs n >= 1 nodes"),
    "missing availability trace": Case([*TRAIN, *DFL, "--set", "federation.availability.trace={tmp}/nope.csv"],
                                       "nope.csv is not a file"),
    "availability trace of zeros": Case([*TRAIN, *DFL, "--set", "federation.availability.trace={tmp}/zeros.csv"],
                                        "no silo is ever up", files=(("zeros.csv", b"0 0\n0 0\n"),)),
    "cache folder that is a file": Case([*TRAIN, "--set", "data.cache_dir={tmp}/afile"], "is a file, not a folder",
                                        files=(("afile", b"x"),)),
    # flower files
    "negative key count": Case(["flower", "keys", "{tmp}/keys", "-1"], "at least 1"),
    "CA that is not a certificate": Case(["flower", "connection", "{tmp}/flwr", "home", "127.0.0.1:9093", "--ca",
                                          "{tmp}/ca.crt"], "not a PEM certificate",
                                         files=(("ca.crt", b"not a certificate\n"),)),
    # graphs and checkpoints
    "foreign ONNX file": Case(["eval", "{run}", "--backend", "onnxruntime", "--no-progress"],
                              "not a loadable ONNX model", files=(("runs/r/export/lttd.onnx", b"garbage"),)),
    "empty ONNX file": Case(["eval", "{run}", "--backend", "onnxruntime", "--no-progress"],
                            "not a loadable ONNX model", files=(("runs/r/export/lttd.onnx", b""),)),
    "empty ONNX file to drive": Case(["drive", "{run}", "--backend", "onnxruntime", "--episodes", "1",
                                      "--no-progress"], "not a loadable ONNX model",
                                     files=(("runs/r/export/lttd.onnx", b""),)),
    "export onto /proc": Case(["export", "{run}", "--out", "/proc/ltfed-export", "--no-progress"],
                              "cannot write there"),
    "garbage config.json": Case(["eval", "{run}", "--no-progress"], "config.json",
                                files=(("runs/r/config.json", b"{not json"),)),
    # data sources and paths
    "missing source": Case(["data", "inspect", "folder:{tmp}/nowhere", "--cache-dir", "{tmp}/cache"],
                           "no such file or folder"),
    "model larger than memory": Case(["params", "--set", "model.fusion.joint_dim=100000000000"],
                                     "more than this machine's"),
}


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != LOCK_FILE and "cache" not in p.relative_to(folder).parts}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("finished")
    argv = [a.replace("{tmp}", str(root)) for a in TRAIN]
    argv[argv.index("new")] = "r"
    code, out = run_cli(*argv)
    assert code == 0, out
    return root / "runs" / "r"


@pytest.mark.parametrize("name", list(CASES))
def test_every_bad_input_is_one_line_exit_2_and_touches_nothing(name, finished, tmp_path, capsys):
    case = CASES[name]
    shutil.copytree(finished, tmp_path / "runs" / "r")
    for relative, data in case.files:
        (tmp_path / relative).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / relative).write_bytes(data)
    before = snapshot(tmp_path)
    capsys.readouterr()
    code, _ = run_cli(*[a.replace("{tmp}", str(tmp_path)).replace("{run}", str(tmp_path / "runs" / "r"))
                        for a in case.argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("ltfed: error: ") and case.says in err[0], err
    assert snapshot(tmp_path) == before
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r"]  # no new run folder


def test_a_damaged_federation_state_is_refused_on_resume_in_one_line(tmp_path, capsys):
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    argv = [a.replace("{tmp}", str(tmp_path)) for a in TRAIN] + [*DFL, "--set",
                                                                  "federation.monitor.checkpoint_every=1"]
    code, out = run_cli(*argv)
    assert code == 0, out
    run = tmp_path / "runs" / "new"
    for finished_file in ("results.json", "lttd.safetensors", "lttd.json"):
        (run / finished_file).unlink()  # as a kill before the model finished leaves it
    state = run / "lttd.federation_state.safetensors"
    with safe_open(str(state), framework="np") as handle:
        metadata = handle.metadata()
    save_file({k: np.full_like(v, np.nan) if v.dtype.kind == "f" else v for k, v in load_file(str(state)).items()},
              str(state), metadata=metadata)  # every number NaN, as a diverged silo would leave it
    before = snapshot(tmp_path)
    capsys.readouterr()
    code, _ = run_cli("train", "--resume", str(run), "--no-progress")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "federation state is damaged" in err[0] and str(state) in err[0], err
    # the folder records the failed attempt (status.json, report.md, tensorboard); the run's data stay as they were
    bookkeeping = ("status.json", "report.md", "tensorboard")
    kept = {k: v for k, v in before.items() if not k.split("/")[2].startswith(bookkeeping)}
    assert {k: v for k, v in snapshot(tmp_path).items() if k in kept} == kept and "runs/new/config.json" in kept
    assert "failed" in (run / "status.json").read_text()
