"""`ltfed experiment NAME [--budget small|medium|full] [--seeds N] [--jobs N] [--set KEY=VALUE] [--out DIR]
[--data KIND:PATH]`.

`register(subparsers)` adds the command to ltfed's parser; errors are `LtfedError`s, which the
main CLI turns into one line on stderr.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from ltfed.errors import ConfigError
from ltfed.experiments.presets import BUDGETS, EXPERIMENTS, TABLES, budget_overrides

if TYPE_CHECKING:
    from ltfed.experiments.runner import ExperimentResult


def run_experiment(name: str, *, budget: str = "small", seeds: int | None = None, out: str | Path | None = None,
                   overrides: Sequence[str] = (), data: str | None = None, progress: bool = True,
                   command: str = "", jobs: int = 1) -> ExperimentResult:
    """`ltfed experiment NAME`: run (or resume) it and write its table, CSV, JSON and plots."""
    if name not in EXPERIMENTS:
        raise ConfigError(f"experiment: unknown {name!r}; valid: {list(EXPERIMENTS)}")
    if budget not in BUDGETS:
        budget_overrides(budget, name)  # raises, listing the budgets
    if seeds is not None and seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    from ltfed.experiments import report
    from ltfed.experiments.runner import ExperimentResult, decomposition_rows, default_out_dir, run_table

    if name == "decomposition":
        started = time.perf_counter()
        out_dir = Path(out) if out else default_out_dir(name, budget)
        rows = decomposition_rows(overrides=overrides, data=data)
        result = ExperimentResult(name, budget, out_dir, rows, seconds=time.perf_counter() - started)
        report.write_decomposition(result, command=command)
        return result
    result = run_table(TABLES[name], budget=budget, seeds=seeds, out=out, overrides=overrides, data=data,
                       progress=progress, command=command, jobs=jobs)
    report.write_table(TABLES[name], result, command=command)
    return result


def cmd_experiment(args: argparse.Namespace) -> int:
    argv = getattr(args, "argv", None) or ["experiment", args.name]
    run_experiment(args.name, budget=args.budget, seeds=args.seeds, out=args.out, overrides=args.set or [],
                   data=args.data, progress=not args.no_progress, command="ltfed " + " ".join(argv), jobs=args.jobs)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "experiment", help="the paper's tables (table1, table2, table3, decomposition) and the two-regime "
                           "comparison (regimes), with seeds, resumable",
        description="Run one of the paper's tables: every cell x seed is a run directory under "
                    "<out>/cells/ (a finished one is skipped on rerun, an interrupted one resumes); the table "
                    "is written as <out>/<name>.md, .csv, .json and PNG plots.")
    p.add_argument("name", choices=list(EXPERIMENTS),
                   help="table1: methods x {CLL, SFL, DFL}; table2: LTTD vs full fusion per input set; "
                        "table3: Gaia, NWS, Exodus; regimes: LTTD vs GRU, concat-MLP, single-frame and the steering "
                        "AR at 2 and 10 fps, CLL and DFL; driving: behaviour cloning vs DAgger, closed-loop test "
                        "drives at 2 and 10 fps; driving_dfl: the same trained decentralised (DPASGD on Gaia's ring); "
                        "recovery: behaviour cloning with recovery views and history noise (no expert); "
                        "decomposition: LTTD's parameters vs the full tensor")
    p.add_argument("--budget", default="small", choices=list(BUDGETS), metavar="small|medium|full",
                   help="small: minutes on a CPU (smoke run; small world and networks); medium: 3 seeds, the demo's "
                        "networks, the regimes table in about 22 minutes on 2 cores with --jobs 2; full: the "
                        "paper-like defaults "
                        "(default small)")
    p.add_argument("--seeds", type=int, help="seeds per cell (default: 1 for small, 3 for medium and full)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value in every cell, e.g. --set federation.topology=nws (repeatable)")
    p.add_argument("--out", help="experiment folder (default runs/experiments/<name>/<budget>)")
    p.add_argument("--data", metavar="KIND:PATH", help="real data instead of the embedded world "
                   "(ltfed-split | udacity | dronet | folder | rosbag | mcap | video | lerobot), for every cell")
    p.add_argument("--jobs", type=int, default=1, help="cells run at once, in worker processes sharing the cores "
                   "(default 1; each worker's output goes to its run directory's log.txt)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_experiment)
