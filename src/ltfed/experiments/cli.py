"""`ltfed experiment NAME [--budget small|medium|full] [--seeds N] [--jobs N] [--set KEY=VALUE] [--out DIR]
[--data KIND:PATH]`.

`register(subparsers)` adds the command to ltfed's parser; errors are `LtfedError`s, which the
main CLI turns into one line on stderr.
"""

from __future__ import annotations

import argparse

from ltfed.experiments.presets import BUDGETS, EXPERIMENTS


def cmd_experiment(args: argparse.Namespace) -> int:
    from ltfed.experiments.runner import run_experiment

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
                        "AR at 2 and 10 fps, CLL and DFL; decomposition: LTTD's parameters vs the full tensor")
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
                   "(ltfed-split | udacity | dronet | folder), for every cell")
    p.add_argument("--jobs", type=int, default=1, help="cells run at once, in worker processes sharing the cores "
                   "(default 1; each worker's output goes to its run directory's log.txt)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_experiment)
