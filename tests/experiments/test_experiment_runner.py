"""Aggregation over seeds, table rows and their formatting, resume bookkeeping, decomposition counts."""

from __future__ import annotations

import json

import math

import numpy as np
import pytest

from ltfed.errors import ConfigError
from ltfed.experiments.presets import TABLE2, Cell
from ltfed.experiments.report import cell_text, format_stat, markdown_table
from ltfed.experiments.runner import (PAPER_LAYOUT, CellRun, aggregate, decomposition_rows, finished_summary,
                                      plan, record_cell, table_row)
from ltfed.models import ModelConfig, build
from ltfed.models.lttd import LTTDConfig


def summary(rmse_gt: float, rmse_cl: float, params: int = 100, **extra) -> dict:
    return {"architecture": "lttd", "scenario": "dfl", "trainable_parameters": params,
            "test_ground_truth": {"rmse": rmse_gt, "mae": rmse_gt / 2, "n_samples": 10},
            "test_closed_loop": {"rmse": rmse_cl, "mae": rmse_cl / 2, "n_samples": 10},
            "latency": {"p50_ms": 1.0, "p90_ms": 2.0}, "train_seconds": 3.0, **extra}


def test_aggregate_is_the_mean_and_the_sample_std():
    stat = aggregate([1.0, 2.0, 3.0, 4.0])

    assert stat["mean"] == pytest.approx(2.5)
    assert stat["std"] == pytest.approx(math.sqrt(5 / 3))  # ddof = 1
    assert stat["n"] == 4 and stat["values"] == [1.0, 2.0, 3.0, 4.0]


def test_aggregate_of_one_value_has_no_std_and_missing_values_are_dropped():
    assert aggregate([0.5]) == {"mean": 0.5, "std": None, "n": 1, "values": [0.5]}
    assert aggregate([None, 2.0, float("nan"), 4.0])["mean"] == pytest.approx(3.0)
    assert aggregate([None])["mean"] is None


def test_a_table_row_aggregates_every_metric_over_the_seeds(tmp_path):
    cell = Cell("LTTD (ours)", "all", "lttd", "ring_dpasgd")
    runs = [r for r in plan(TABLE2, budget="tiny", seeds=2, out=tmp_path) if r.cell.id == "lttd-ours-all"]
    row = table_row(cell, runs, [summary(0.01, 0.03, cycle_time_ms=50.0), summary(0.02, 0.05, cycle_time_ms=70.0)])

    assert row["seeds"] == [0, 1] and row["reads_steering"] is True
    assert row["rmse_gt"]["mean"] == pytest.approx(0.015) and row["rmse_gt"]["std"] == pytest.approx(0.00707107)
    assert row["rmse_cl"]["mean"] == pytest.approx(0.04)
    assert row["cycle_time_ms"]["mean"] == pytest.approx(60.0)
    assert row["params"] == {"mean": 100.0, "std": 0.0, "n": 2, "values": [100.0, 100.0]}
    assert format_stat(row["rmse_gt"], 4) == "0.0150 ± 0.0071"
    assert format_stat(row["params"], 0) == "100"  # an integer's ± only where seeds differ
    assert "| LTTD (ours) | all | `lttd` | DPASGD, ring overlay | 0.0150 ± 0.0071 | 0.0400 ± 0.0141 |" in \
        markdown_table(TABLE2, [row])


def test_closed_loop_of_a_model_that_reads_no_steering_prints_as_equal(tmp_path):
    runs = [r for r in plan(TABLE2, budget="tiny", seeds=1, out=tmp_path) if r.cell.id == "lttd-ours-image_frames"]
    row = table_row(runs[0].cell, runs, [summary(0.01, 0.01)])

    assert row["reads_steering"] is False
    assert cell_text(row, "rmse_cl") == "=" and cell_text(row, "rmse_gt") == "0.0100"
    assert format_stat(aggregate([]), 4) == "-"


def test_a_run_directory_of_another_config_is_refused_naming_the_field(tmp_path):
    run = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path)[0]
    other = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path, overrides=["federation.rounds=7"])[0]
    run.run_dir.mkdir(parents=True)
    record_cell(run, "table2")

    assert finished_summary(run) is None  # same config, not finished
    with pytest.raises(ConfigError, match="federation.rounds: 2 -> 7"):
        finished_summary(CellRun(other.cell, other.seed, other.run))


def test_a_finished_cell_is_matched_whatever_device_and_cpu_heap_it_ran_with(tmp_path):
    run = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path)[0]
    elsewhere = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path,
                     overrides=["runtime.device=cpu", "runtime.cpu_heap=system"])[0]
    run.run_dir.mkdir(parents=True)
    record_cell(run, "table2")
    assert finished_summary(CellRun(elsewhere.cell, elsewhere.seed, elsewhere.run)) is None  # matched, unfinished


def test_a_cell_recorded_before_a_default_changed_is_matched_on_what_it_ran(tmp_path):
    """A cell.json written before `model.fusion.lag_embedding` existed ran before_activation: it matches that
    config and is refused for today's default, after_activation (a different model)."""
    today = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path)[0]
    before = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path,
                  overrides=["model.fusion.lag_embedding=before_activation"])[0]
    today.run_dir.mkdir(parents=True)
    record_cell(before, "table2")
    cell_file = before.run_dir / "cell.json"
    stored = json.loads(cell_file.read_text())
    del stored["config"]["model"]["fusion"]["lag_embedding"]
    cell_file.write_text(json.dumps(stored))

    assert finished_summary(CellRun(before.cell, before.seed, before.run)) is None  # matched, unfinished
    with pytest.raises(ConfigError, match='lag_embedding: "before_activation" -> "after_activation"'):
        finished_summary(CellRun(today.cell, today.seed, today.run))


def test_a_cell_recorded_before_a_key_existed_is_matched_with_todays_default_for_it(tmp_path):
    """A key added since a cell ran, with no stored default (`STORED_DEFAULTS`), means what today's default
    means: the cell is still the same run."""
    run = plan(TABLE2, budget="tiny", seeds=1, out=tmp_path)[0]
    run.run_dir.mkdir(parents=True)
    record_cell(run, "table2")
    cell_file = run.run_dir / "cell.json"
    stored = json.loads(cell_file.read_text())
    del stored["config"]["train"]["model_selection"]
    cell_file.write_text(json.dumps(stored))

    assert finished_summary(run) is None  # matched, unfinished


def test_decomposition_rows_are_lttds_parameter_report():
    rows = decomposition_rows(sweep=[(32, 1024, 256), (8, 128, 64)])

    for row in rows:
        config = ModelConfig(fusion=LTTDConfig(slices=row["R"], joint_dim=row["d_z"], hidden_dim=row["h"],
                                               **PAPER_LAYOUT))  # the paper's layout, as the sweep counts it
        report = build(config).parameter_report()  # the library defaults: 48x96 frames, as the world's
        for key in ("trainable", "fusion", "full_interaction", "decomposition_rate"):
            assert row[key] == report[key], key
    assert rows[0]["paper_setting"] and not rows[1]["paper_setting"]
    assert rows[0]["decomposition_rate"] > 1


def test_paired_differences_pair_each_row_with_lttd_seed_by_seed_in_its_column():
    from ltfed.experiments.report import paired_differences, paired_markdown

    def row(label, column, gt, cl, reads_steering=True, seeds=(0, 1, 2)):
        return {"row": label, "column": column, "seeds": list(seeds), "reads_steering": reads_steering,
                "rmse_gt": {"values": gt}, "rmse_cl": {"values": cl}}

    rows = [row("LTTD (ours)", "A", [0.010, 0.020, 0.030], [0.02, 0.03, 0.04]),
            row("GRU", "A", [0.012, 0.019, 0.033], [0.03, 0.03, 0.03]),
            row("Single", "A", [0.05, 0.05, 0.05], [], reads_steering=False),
            row("LTTD (ours)", "B", [0.1, 0.1, 0.1], [0.1, 0.1, 0.1]),
            row("GRU", "B", [0.2, 0.2, 0.2], [0.2, 0.2, 0.2])]

    out = {(d["row"], d["column"]): d for d in paired_differences(rows)}

    gru = out[("GRU", "A")]["rmse_gt"]
    assert gru["mean"] == pytest.approx(np.mean([0.002, -0.001, 0.003])) and gru["lttd_wins"] == 2 and gru["n"] == 3
    assert gru["std"] == pytest.approx(np.std([0.002, -0.001, 0.003], ddof=1))
    single = out[("Single", "A")]["rmse_cl"]  # reads no steering: its closed loop is its gt-history error
    assert single["mean"] == pytest.approx(np.mean([0.03, 0.02, 0.01])) and single["lttd_wins"] == 3
    assert out[("GRU", "B")]["rmse_gt"]["mean"] == pytest.approx(0.1)  # paired within its own column only
    assert ("LTTD (ours)", "A") not in out
    assert "| GRU | A | +0.0013 ± 0.0021 | 2/3 |" in paired_markdown(list(out.values()))
