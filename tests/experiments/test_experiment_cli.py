"""`ltfed experiment` end to end: table2 on the tiny budget writes md/csv/json/png and resumes
(a rerun trains nothing; an interrupted cell is the only one re-run); decomposition; error exits."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from ltfed.cli import main
from ltfed.experiments import runner
from ltfed.experiments.presets import TABLE2
from ltfed.federated.topology import TOPOLOGY_DIR_ENV
from ltfed.models import ModelConfig, build
from ltfed.models.lttd import LTTDConfig

PNG = b"\x89PNG\r\n\x1a\n"


def run_cli(args: list[str]) -> tuple[int, str]:
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(args)
    return code, stdout.getvalue()


@pytest.fixture(scope="module")
def table2(tmp_path_factory):
    """`ltfed experiment table2 --budget tiny`: 9 cells on a 12 x 40-frame world (about 6 s)."""
    root = tmp_path_factory.mktemp("experiment")
    args = ["experiment", "table2", "--budget", "tiny", "--out", str(root / "table2"),
            "--set", f"data.cache_dir={json.dumps(str(root / 'cache'))}", "--no-progress"]
    code, stdout = run_cli(args)
    return SimpleNamespace(code=code, stdout=stdout, out=root / "table2", args=args)


def result_times(out: Path) -> dict[str, int]:
    return {str(p.parent): p.stat().st_mtime_ns for p in (out / "cells").glob("*/seed*/results.json")}


@pytest.mark.slow
def test_table2_writes_the_markdown_csv_json_and_plots(table2):
    assert table2.code == 0
    out = table2.out
    for name in ("table2.md", "table2.csv", "table2.json", "table2_rmse.png", "table2_params.png"):
        assert (out / name).is_file(), name
    for png in ("table2_rmse.png", "table2_params.png"):
        assert (out / png).read_bytes()[:8] == PNG
    markdown = (out / "table2.md").read_text()
    assert "Hardware:" in markdown and "--budget tiny" in markdown
    assert "RMSE (gt history)" in markdown and "RMSE (closed loop)" in markdown
    body = [line for line in markdown.splitlines() if line.startswith("| ") and "`" in line]
    assert len(body) == len(TABLE2.cells)
    for model in ("`lttd`", "`full_fusion`", "`constant`", "`previous_steering`", "`steering_ar`"):
        assert any(model in line for line in body), model
    rows = list(csv.DictReader(io.StringIO((out / "table2.csv").read_text())))
    assert [(r["row"], r["column"]) for r in rows] == [(c.row, c.column) for c in TABLE2.cells]
    result = json.loads((out / "table2.json").read_text())
    assert result["budget"] == "tiny" and result["seeds"] == [0] and len(result["ran"]) == len(TABLE2.cells)
    for row in result["rows"]:
        assert row["rmse_gt"]["mean"] > 0 and row["rmse_cl"]["mean"] > 0, row["cell"]
        assert Path(row["run_dirs"][0], "results.json").is_file()


@pytest.mark.slow
def test_a_rerun_trains_nothing_and_an_interrupted_cell_is_the_only_one_rerun(table2, monkeypatch):
    calls: list[str] = []
    real = runner.run_models

    def counting(run, **kwargs):
        calls.append(run.out_dir)
        return real(run, **kwargs)

    monkeypatch.setattr(runner, "run_models", counting)
    before = result_times(table2.out)

    code, stdout = run_cli(table2.args)

    assert code == 0 and calls == []
    assert result_times(table2.out) == before
    assert json.loads((table2.out / "table2.json").read_text())["ran"] == []

    # interrupt one cell: its results and its trained model are gone, its other files remain
    victim = table2.out / "cells" / "lttd-ours-all" / "seed0"
    (victim / "results.json").unlink()
    (victim / "lttd.safetensors").unlink()

    code, _ = run_cli(table2.args)

    assert code == 0 and calls == [str(victim.parent)]
    after = result_times(table2.out)
    assert after.pop(str(victim)) > before.pop(str(victim))
    assert after == before  # every other cell untouched


@pytest.mark.slow
def test_decomposition_writes_its_table_with_lttds_parameter_counts(tmp_path):
    code, stdout = run_cli(["experiment", "decomposition", "--out", str(tmp_path)])

    assert code == 0
    for name in ("decomposition.md", "decomposition.csv", "decomposition.json", "decomposition.png"):
        assert (tmp_path / name).is_file(), name
    rows = json.loads((tmp_path / "decomposition.json").read_text())["rows"]
    paper = next(r for r in rows if r["paper_setting"])
    report = build(ModelConfig(fusion=LTTDConfig(slices=32, joint_dim=1024, hidden_dim=256, **runner.PAPER_LAYOUT))
                   ).parameter_report()
    assert (paper["fusion"], paper["full_interaction"]) == (report["fusion"], report["full_interaction"])
    assert f"| {report['fusion']:,} | {report['full_interaction']:,} |" in (tmp_path / "decomposition.md").read_text()
    assert len({(r["R"], r["d_z"], r["h"]) for r in rows}) == len(rows) >= 6


def test_bad_arguments_exit_2_with_one_line_naming_the_field(tmp_path, capsys):
    assert main(["experiment", "table2", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["experiment", "table2", "--set", "train.bogus=1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "bogus" in err


def test_table3_without_the_topology_folder_exits_2_before_training(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(TOPOLOGY_DIR_ENV, raising=False)

    assert main(["experiment", "table3", "--out", str(tmp_path), "--no-progress"]) == 2

    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and TOPOLOGY_DIR_ENV in err
    assert not (tmp_path / "cells").exists()  # nothing was trained


@pytest.mark.slow
def test_two_jobs_give_the_one_job_table_and_log_each_cell(table2, tmp_path):
    """Worker processes run the same cells: the table's numbers agree with the one-job run's to the
    precision thread counts allow, and each cell's output is in its run directory."""
    args = ["experiment", "table2", "--budget", "tiny", "--out", str(tmp_path / "table2"), "--jobs", "2",
            "--set", f"data.cache_dir={json.dumps(str(table2.out.parent / 'cache'))}", "--no-progress"]
    code, stdout = run_cli(args)

    assert code == 0 and "queued for" in stdout and "done:" in stdout
    one, two = (json.loads((out / "table2.json").read_text()) for out in (table2.out, tmp_path / "table2"))
    rows_one = {r["cell"]: r for r in one["rows"]}
    for row in two["rows"]:
        assert row["rmse_gt"]["mean"] == pytest.approx(rows_one[row["cell"]]["rmse_gt"]["mean"], rel=1e-3), row["cell"]
    logs = list((tmp_path / "table2" / "cells").glob("*/seed*/log.txt"))
    assert len(logs) == len(TABLE2.cells) and all("test RMSE" in log.read_text() for log in logs)


def test_jobs_must_be_a_positive_integer(tmp_path, capsys):
    code = main(["experiment", "table2", "--budget", "tiny", "--jobs", "0", "--out", str(tmp_path)])

    assert code == 2 and "--jobs" in capsys.readouterr().err
