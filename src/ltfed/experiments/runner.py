"""Run a table's cells over seeds, resumably, and aggregate them (mean ± std over the seeds).

Layout under the experiment folder `out` (default `runs/experiments/<name>/<budget>/`):

    cells/<cell id>/seed<S>/   one `pipeline.run_models` run directory per cell and seed, plus
                               `cell.json` (the cell and its resolved config)
    <name>.md .csv .json .png  the table (`ltfed.experiments.report`)

A run directory with `results.json` is finished and is read back, not re-run; one without is
resumed by `run_models(existing="resume")` (finished models are kept, federated ones continue from
their last saved round). A run directory whose `cell.json` holds another config is an error,
so a table never mixes settings.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ltfed.config import differences, from_dict, load_config, to_dict, upgrade_stored
from ltfed.errors import ConfigError
from ltfed.experiments.presets import (BUDGETS, DECOMPOSITION_SWEEP, METHODS, METRICS, Cell,
                                       Table, budget_overrides)
from ltfed.io import write_json
from ltfed.data.splits import DataConfig, load_recording
from ltfed.run.pipeline import run_models
from ltfed.run.resources import check_fits
from ltfed.run.config import RunConfig

CELL_FILE = "cell.json"
# LTTD's token layout as the paper describes it (the library defaults read one global image token and the
# steering history as one vector: `ltfed.models.lttd.LTTDConfig`)
PAPER_LAYOUT = {"image_tokens": "all", "steering_tokens": "per_step", "frame_tokens": "per_step",
                "history_provenance": False}
RESULTS_FILE = "results.json"  # written last by run_models: its presence means the run finished


@dataclass
class CellRun:
    """One cell at one seed: the resolved config and its run directory."""

    cell: Cell
    seed: int
    run: RunConfig

    @property
    def run_dir(self) -> Path:
        return Path(self.run.out_dir) / self.run.name


@dataclass
class ExperimentResult:
    name: str
    budget: str
    out_dir: Path
    rows: list[dict[str, Any]]
    ran: list[Path] = field(default_factory=list)  # run directories trained (or resumed) by this call
    reused: list[Path] = field(default_factory=list)  # finished ones read back
    seconds: float = 0.0


# ----------------------------------------------------------------------------- config resolution


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """{"a.b.c": v} -> {"a": {"b": {"c": v}}} (later keys win)."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        *parents, last = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return out


def default_out_dir(name: str, budget: str) -> Path:
    return Path("runs") / "experiments" / name / budget


def resolve_cell(cell: Cell, *, table: str, budget: str, overrides: Sequence[str] = (),
                 data: str | None = None) -> RunConfig:
    """The cell's RunConfig before seeding: budget, then the cell, then `--set` and `--data`."""
    base = nest({**budget_overrides(budget, table), **cell.config_overrides()})
    extra = list(overrides) + ([f"data.source={json.dumps(data)}"] if data else [])
    return load_config(RunConfig, None, extra, base=base)


def plan(table: Table, *, budget: str, seeds: int, out: Path, overrides: Sequence[str] = (),
         data: str | None = None) -> list[CellRun]:
    """Every (cell, seed) of `table`, resolved and checked before anything is trained.

    Seed k (0-based) sets train.seed, federation.seed, data.world.seed and data.split_seed to the
    resolved values + k, so `--set train.seed=10 --seeds 3` runs seeds 10, 11, 12, each on its own
    world and split: a ranking that holds over the seeds holds over test sets, not one test set.
    """
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    runs = []
    for cell in table.cells:
        run = resolve_cell(cell, table=table.name, budget=budget, overrides=overrides, data=data)
        check_feasible(run, cell)
        for k in range(seeds):
            world = replace(run.data.world, seed=run.data.world.seed + k)
            seeded = replace(run, name=f"seed{run.train.seed + k}", out_dir=str(out / "cells" / cell.id),
                             data=replace(run.data, world=world, split_seed=run.data.split_seed + k),
                             train=replace(run.train, seed=run.train.seed + k),
                             federation=replace(run.federation, seed=run.federation.seed + k))
            runs.append(CellRun(cell, run.train.seed + k, seeded))
    return runs


def check_feasible(run: RunConfig, cell: Cell) -> None:
    """Fail before training anything: the topology must load (Exodus needs $LTFED_TOPOLOGY_DIR) and the
    run must fit the machine (`ltfed.run.resources.check_fits`: on the embedded world, one train episode per
    silo at least)."""
    try:
        check_fits(run)
    except ConfigError as error:
        raise ConfigError(f"{error} (cell {cell.row!r} / {cell.column!r})") from None


# ----------------------------------------------------------------------------- resume bookkeeping


def _comparable(run: RunConfig) -> dict[str, Any]:
    """The config a finished run is matched on: everything but where it is written and where and how it
    computed (its `runtime`: numbers agree to rounding)."""
    values = to_dict(run)
    for key in ("name", "out_dir", "runtime"):
        values.pop(key)
    return values


def finished_summary(cell_run: CellRun) -> dict[str, Any] | None:
    """The summary of a finished run (None if it has not finished); ConfigError if its directory holds
    a run of another config."""
    run_dir = cell_run.run_dir
    cell_path = run_dir / CELL_FILE
    if cell_path.is_file():
        # in today's terms: a key the cell predates reads as the default it had (`upgrade_stored`), else today's
        recorded = json.loads(cell_path.read_text())["config"]
        stored = _comparable(from_dict(RunConfig, upgrade_stored(RunConfig, recorded)))
        diff = differences(json.loads(json.dumps(stored)), json.loads(json.dumps(_comparable(cell_run.run))))
        if diff:
            raise ConfigError(f"{run_dir} was run with another config ({diff[0]}); pass --out to write the "
                              f"experiment elsewhere, or delete that folder to re-run it")
    results = run_dir / RESULTS_FILE
    if not (cell_path.is_file() and results.is_file()):
        return None
    return cell_row(json.loads(results.read_text()), cell_run.run)


def cell_row(rows: list[dict[str, Any]], run: RunConfig) -> dict[str, Any]:
    """A cell's summary among its run's rows: the row of the cell's model (a DAgger run also keeps its
    behaviour-cloned model's row, `<model>-bc`, before it)."""
    return next((row for row in rows if row.get("model") == run.model.name), rows[-1])


def record_cell(cell_run: CellRun, experiment: str) -> None:
    """Write `cell.json` (the cell and the config its run directory is matched on)."""
    write_json(cell_run.run_dir / CELL_FILE, {"experiment": experiment, "row": cell_run.cell.row,
                                              "column": cell_run.cell.column, "seed": cell_run.seed,
                                              "config": _comparable(cell_run.run)})


def _run_cell(cell_run: CellRun, *, experiment: str, command: str, progress: bool) -> dict[str, Any]:
    cell_run.run_dir.mkdir(parents=True, exist_ok=True)
    record_cell(cell_run, experiment)
    return cell_row(run_models(cell_run.run, command=command, progress=progress, existing="resume"), cell_run.run)


# ----------------------------------------------------------------------------- aggregation


def aggregate(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean and sample standard deviation (ddof = 1; None for one value) of the non-missing values."""
    kept = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not kept:
        return {"mean": None, "std": None, "n": 0, "values": []}
    std = float(np.std(kept, ddof=1)) if len(kept) > 1 else None
    return {"mean": float(np.mean(kept)), "std": std, "n": len(kept), "values": kept}


def metric_value(summary: dict[str, Any], key: str) -> float | None:
    node: Any = summary
    for part in METRICS[key][1]:
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return float(node)


def reads_steering(run: RunConfig) -> bool:
    """Whether the cell's model reads previous steering (so closed-loop testing differs)."""
    from ltfed.models import build

    return bool(build(run.model).uses_history_steering)


def table_row(cell: Cell, cell_runs: list[CellRun], summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """One output row: the cell's labels and every metric aggregated over its seeds."""
    first = summaries[0]
    return {
        "row": cell.row, "column": cell.column, "cell": cell.id,
        "model": first.get("architecture", cell.model),
        "federation": METHODS[cell.method].label if first.get("scenario") != "closed form" else "closed form",
        "scenario": first.get("scenario"), "topology": first.get("topology"),
        "reads_steering": reads_steering(cell_runs[0].run),
        "seeds": [r.seed for r in cell_runs],
        "run_dirs": [str(r.run_dir) for r in cell_runs],
        **{key: aggregate([metric_value(s, key) for s in summaries]) for key in METRICS},
    }


# ----------------------------------------------------------------------------- the experiments


def _cell_in_worker(cell_run: CellRun, experiment: str, command: str, threads: int) -> dict[str, Any]:
    """`_run_cell` in a worker process with `threads` torch threads; its printed output goes to log.txt."""
    import contextlib
    import io

    import torch

    torch.set_num_threads(threads)
    output = io.StringIO()
    with contextlib.redirect_stdout(output):
        summary = _run_cell(cell_run, experiment=experiment, command=command, progress=False)
    (cell_run.run_dir / "log.txt").write_text(output.getvalue())
    return summary


def _run_parallel(table: Table, todo: list[tuple[int, CellRun]], total: int, *, jobs: int, command: str,
                  summaries_by_index: dict[int, dict[str, Any]]) -> None:
    """Run the unfinished cells `jobs` at a time in spawned worker processes (each with cores / jobs torch
    threads); every world is generated (or read from the cache) here first, so no two workers build one."""
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context


    seen: set[str] = set()
    for _, cell_run in todo:
        key = json.dumps(to_dict(cell_run.run.data), sort_keys=True)
        if key not in seen:
            seen.add(key)
            load_recording(cell_run.run.data, progress=False)
    threads = max(1, (os.cpu_count() or 1) // jobs)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = {}
        for i, cell_run in todo:
            print(f"[{i}/{total}] {table.name}: {cell_run.cell.row} / {cell_run.cell.column}, seed {cell_run.seed}: "
                  f"queued for {cell_run.run_dir}", flush=True)
            futures[pool.submit(_cell_in_worker, cell_run, table.name, command, threads)] = (i, cell_run)
        for future in as_completed(futures):
            i, cell_run = futures[future]
            summary = future.result()
            summaries_by_index[i] = summary
            gt = summary.get("test_ground_truth", {}).get("rmse")
            print(f"[{i}/{total}] done: {cell_run.cell.row} / {cell_run.cell.column}, seed {cell_run.seed}"
                  + (f": test RMSE {gt:.4f}" if gt is not None else ""), flush=True)


def run_table(table: Table, *, budget: str = "small", seeds: int | None = None, out: str | Path | None = None,
              overrides: Sequence[str] = (), data: str | None = None, progress: bool = True,
              command: str = "", jobs: int = 1) -> ExperimentResult:
    """Train (or read back) every cell × seed of `table`; returns the aggregated rows.

    jobs > 1 runs that many cells at once in worker processes (each with cpu_count / jobs torch threads;
    a run's numbers can differ from a one-job run's in the last digits, as thread counts change the
    order of floating-point sums); each worker's output goes to its run directory's log.txt."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs must be a positive integer, got {jobs!r}")
    started = time.perf_counter()
    seeds = BUDGETS[budget].seeds if seeds is None and budget in BUDGETS else seeds
    out_dir = Path(out) if out else default_out_dir(table.name, budget)
    cell_runs = plan(table, budget=budget, seeds=seeds or 1, out=out_dir, overrides=overrides, data=data)
    result = ExperimentResult(table.name, budget, out_dir, rows=[])
    finished = [finished_summary(r) for r in cell_runs]  # a folder of another config fails before any training
    by_index: dict[int, dict[str, Any]] = {}
    todo = []
    for i, (cell_run, summary) in enumerate(zip(cell_runs, finished), 1):
        cell = cell_run.cell
        where = f"[{i}/{len(cell_runs)}] {table.name}: {cell.row} / {cell.column}, seed {cell_run.seed}"
        if summary is not None:
            print(f"{where}: finished before, read from {cell_run.run_dir}", flush=True)
            result.reused.append(cell_run.run_dir)
            by_index[i] = summary
        elif jobs == 1:
            print(f"{where}: running in {cell_run.run_dir}", flush=True)
            by_index[i] = _run_cell(cell_run, experiment=table.name, command=command, progress=progress)
            result.ran.append(cell_run.run_dir)
        else:
            todo.append((i, cell_run))
    if todo:
        _run_parallel(table, todo, len(cell_runs), jobs=jobs, command=command, summaries_by_index=by_index)
        result.ran.extend(cell_run.run_dir for _, cell_run in todo)
    summaries: dict[str, list[dict[str, Any]]] = {}
    for i, cell_run in enumerate(cell_runs, 1):
        summaries.setdefault(cell_run.cell.id, []).append(by_index[i])
    for cell in table.cells:
        runs = [r for r in cell_runs if r.cell.id == cell.id]
        result.rows.append(table_row(cell, runs, summaries[cell.id]))
    result.seconds = time.perf_counter() - started
    return result


def decomposition_rows(*, overrides: Sequence[str] = (), data: str | None = None,
                       sweep: Sequence[tuple[int, int, int]] = DECOMPOSITION_SWEEP) -> list[dict[str, Any]]:
    """LTTD's `parameter_report()` for each (R, d_z, h) of `sweep`; nothing is trained.

    The backbone is built for the data's frame size: the world's, or `data.reader`'s for real data.
    The fusion reads the paper's layout (`PAPER_LAYOUT`: every previous step and every image token an
    element of its modality), which is what the paper's 5.9 billion are counted on; `overrides` may change it.
    """
    from ltfed.models import build

    rows = []
    for slices, joint_dim, hidden_dim in sweep:
        sets = [*(f"model.fusion.{k}={json.dumps(v)}" for k, v in PAPER_LAYOUT.items()), *overrides,
                *([f"data.source={json.dumps(data)}"] if data else []), "model.name=lttd",
                f"model.fusion.slices={slices}", f"model.fusion.joint_dim={joint_dim}",
                f"model.fusion.hidden_dim={hidden_dim}"]
        run = load_config(RunConfig, None, sets)
        size = _frame_size(run.data)
        model_config = replace(run.model, backbone=replace(run.model.backbone, image_height=size[0],
                                                           image_width=size[1]))
        report = build(model_config).parameter_report()
        rows.append({"R": slices, "d_z": joint_dim, "h": hidden_dim,
                     "paper_setting": (slices, joint_dim, hidden_dim) == DECOMPOSITION_SWEEP[0],
                     "image_size": list(size), "embed_dim": run.model.backbone.embed_dim,
                     "history_len": run.model.history_len, "inputs": run.model.fusion.inputs,
                     "image_tokens": run.model.fusion.image_tokens, "steering_tokens": run.model.fusion.steering_tokens,
                     **report})
    return rows


def _frame_size(data: DataConfig) -> tuple[int, int]:
    if data.source == "embedded":
        return data.world.height, data.world.width
    return data.reader.image_height, data.reader.image_width


__all__ = ["CellRun", "ExperimentResult", "aggregate", "decomposition_rows", "plan",
           "run_table", "table_row"]
