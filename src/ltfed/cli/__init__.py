"""The `ltfed` command line: demo, train, eval, export, params, topology: argument parsing over `ltfed.run.pipeline`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ltfed.cli.common import run_config_from_args
from ltfed.errors import ConfigError, LtfedError

# Nothing here imports torch at module level: `ltfed --help`, `ltfed topology show` and `ltfed flower
# certs` stay fast; each command imports what it runs.

DEMO_CONFIG = {
    # ~19k frames: small enough that the whole demo runs in a few minutes on 2 CPU cores
    "data": {"world": {"n_episodes": 48, "frames_per_episode": 400}},
    # a CPU-sized fusion (the library default is the paper's h=256, d_z=1024); LTTD reads which of its history
    # angles are its own (the provenance bits DAgger's rollouts record)
    "model": {"fusion": {"hidden_dim": 128, "joint_dim": 256, "history_provenance": True}},
    # behaviour cloning, then, for LTTD, DAgger against the world's expert in every silo (2 iterations; the
    # behaviour-cloned LTTD is kept beside it as lttd-bc): the demo shows what each does on the road
    "train": {"epochs": 4, "dagger": {"iterations": 2, "models": ["lttd"]}},
    # decentralised: DPASGD over a ring of the 11 Gaia regions, 1 local step per round, as many
    # rounds as 4 epochs of data (each silo's batch and lr: ltfed.federated.silo.silo_train_config);
    # the global model is scored on the validation (selection) and test episodes every 30 of the 150 rounds
    "federation": {"scenario": "dfl", "topology": "gaia", "dfl": {"overlay": "ring"}, "local_steps": 1,
                   "monitor": {"eval_every": 30}},
}
# LTTD, the GRU (the simple temporal head), a single-frame CNN on the same backbone, and the trivial baselines
# every table shows (the concat-MLP is in the experiments' tables: the demo's 5 minutes go to DAgger)
DEMO_MODELS = ("lttd", "gru", "single_frame", "steering_ar", "previous_steering", "constant")
# held-out episodes every demo model drives in closed loop (about 5 s per model and episode)
DEMO_DRIVE_EPISODES = 1


def cmd_demo(args) -> int:
    from ltfed.run.pipeline import run_models

    run = run_config_from_args(args, base={"name": "demo", "models": list(DEMO_MODELS), **DEMO_CONFIG})
    run_models(run, command="ltfed demo", progress=not args.no_progress, existing=existing(args))
    if run.data.source == "embedded":  # then every model drives the car through a held-out episode
        from ltfed.cli.common import writing_beside
        from ltfed.deploy.drive import drive_table
        from ltfed.io import write_text
        from ltfed.run.pipeline import drive_caption, drive_run

        run_dir = Path(run.out_dir) / run.name
        with writing_beside(str(run_dir), args):
            report = drive_run(run_dir, episodes=DEMO_DRIVE_EPISODES, progress=False)
            table = drive_table(report["drivers"])
            section = (f"\n## Closed-loop drive (`ltfed drive {run_dir} --episodes {DEMO_DRIVE_EPISODES}`)\n\n"
                       f"Each model steers the car by itself: the camera renders where the car is. "
                       f"{drive_caption(report)} Plot: drive/lateral_offset.png; animations: "
                       f"drive/<model>.gif.\n\n{table}\n")
            write_text(run_dir / "report.md", (run_dir / "report.md").read_text() + section)
        print(f"\nclosed-loop drive, test episode {report['episodes']}:\n{table}\nwrote {run_dir}/drive/")
    return 0


def existing(args) -> str:
    """What a run does with a run already in its folder (`run_models`' `existing`)."""
    return "resume" if getattr(args, "resume", None) else "overwrite" if args.overwrite else "new"


def cmd_train(args) -> int:
    base = None
    if args.resume:  # read_run_config: one CheckpointError for a folder without (valid) config.json
        from ltfed.config import to_dict
        from ltfed.run.ranks import read_resumed_config

        if args.name or args.out or args.overwrite:
            raise ConfigError("--resume RUN_DIR continues RUN_DIR in place: drop --name, --out and --overwrite")
        base = to_dict(read_resumed_config(args.resume))
    run = run_config_from_args(args, base=base)
    if args.resume:
        from ltfed.run.config import in_folder

        run = in_folder(run, args.resume)
    from ltfed.run.pipeline import run_models

    command = "ltfed " + " ".join(args.argv)
    if run.federation.transport.kind == "distributed":  # one torchrun rank per silo; rank 0 writes the run directory
        from ltfed.run.ranks import run_ranked

        return run_ranked(run, command=command, progress=not args.no_progress, existing=existing(args))
    run_models(run, command=command, progress=not args.no_progress, existing=existing(args))
    return 0


def cmd_eval(args) -> int:
    from ltfed.run.pipeline import evaluate_run

    mode = args.history.replace("-", "_")
    models = args.model.split(",") if args.model else None
    rows = evaluate_run(args.run_dir, history_mode=mode, progress=not args.no_progress, backend=args.backend,
                        models=models, precision=args.precision)
    for row in rows:
        print(f"{row['model']}: RMSE {row['rmse']:.6f}  MAE {row['mae']:.6f}  ({row['n_samples']} frames, "
              f"{mode} history, {row['backend']})")
    return 0


def cmd_params(args) -> int:
    from ltfed.config import to_dict
    from ltfed.models import build

    from ltfed.run.resources import model_bytes, physical_memory_bytes

    run = run_config_from_args(args)
    needed, largest = model_bytes(run.model)  # counted without allocating: a huge config is one line
    memory = physical_memory_bytes()
    if memory is not None and needed > memory:
        raise ConfigError(f"model {run.model.name}: {needed / 2**30:,.1f} GiB to build (largest parameter {largest}), "
                          f"more than this machine's {memory / 2**30:,.1f} GiB of memory")
    model = build(run.model)
    report = model.parameter_report()
    print(json.dumps({"model": to_dict(run.model), **report}, indent=2))
    return 0


def version_line() -> str:
    """"ltfed X (torch Y)": the versions a bug report needs, read from the installed metadata (no torch import)."""
    from importlib.metadata import PackageNotFoundError, version

    from ltfed import __version__

    try:
        torch_version = version("torch")
    except PackageNotFoundError:
        torch_version = "not installed"
    return f"ltfed {__version__} (torch {torch_version})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ltfed", description=__doc__)
    parser.add_argument("--version", action="version", version=version_line())
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p, run_options=True):
        p.add_argument("--config", help="TOML file with [data], [model], [train] sections")
        p.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a config value, e.g. --set train.lr=0.0005 (repeatable)")
        if run_options:
            p.add_argument("--name", help="run name: outputs go to <out>/<name>/")
            p.add_argument("--out", help="output folder (default runs)")
            p.add_argument("--no-progress", action="store_true", help="no progress bars")
            p.add_argument("--overwrite", action="store_true", help="replace the run already in <out>/<name>/ "
                           "(without it such a run is never touched)")

    p = sub.add_parser("demo", help="embedded world -> train LTTD and baselines -> table and report")
    common(p)
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("train", help="train a model (CLL, SFL or DFL) and evaluate it on held-out episodes")
    common(p)
    p.add_argument("--models", help="comma-separated model names to train in this run (default: model.name)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue an interrupted run from its saved state "
                   "(federated models resume mid-training; finished models are kept)")
    p.add_argument("--scenario", choices=["cll", "sfl", "dfl"], help="centralised, server-based or decentralised")
    p.add_argument("--topology", help="gaia | nws | exodus | PATH.gml | synthetic:N (federated scenarios)")
    p.add_argument("--overlay", help="dfl overlay: ring | mst | mbst | matcha | complete | star")
    p.add_argument("--rounds", type=int, help="communication rounds (default 0: as many as train.epochs of data)")
    p.add_argument("--local-steps", dest="local_steps", type=int, help="local steps u between aggregations")
    p.add_argument("--transport", choices=["simulator", "distributed"], help="dfl: simulate every silo in this "
                   "process, or run one torchrun rank per silo (docs/distributed.md)")
    p.add_argument("--data", metavar="KIND:PATH", help="real data instead of the embedded world: ltfed-split | "
                   "udacity | dronet | folder | rosbag | mcap | video | lerobot, e.g. folder:my_drives (sets "
                   "data.source)")
    p.add_argument("--windowing", choices=["sequence", "reference"],
                   help="sequence: samples inside true sequences (default); reference: the paper's code, 100-frame "
                   "chunks, training on every 5th frame, to compare with its numbers (sets data.windowing)")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("eval", help="re-evaluate a run's checkpoints on its test episodes")
    p.add_argument("run_dir")
    p.add_argument("--history", choices=["ground-truth", "closed-loop"], default="ground-truth",
                   help="previous steering from the recording, or from the model's own predictions")
    p.add_argument("--backend", choices=["torch", "onnxruntime"], default="torch",
                   help="torch: the checkpoints; onnxruntime: the graphs `ltfed export` wrote (RUN_DIR/export/), "
                        "streamed frame by frame as on the vehicle (needs the deploy extra)")
    p.add_argument("--model", help="comma-separated checkpoint names to evaluate (default: every one)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval)
    from ltfed.cli.deploy import add_precision, register as register_deploy

    add_precision(p)
    register_deploy(sub)
    from ltfed.cli.topology import register as register_topology

    register_topology(sub)
    from ltfed.cli.data import register as register_data

    register_data(sub)
    from ltfed.cli.experiments import register as register_experiment

    register_experiment(sub)
    from ltfed.cli.flower import register as register_flower

    register_flower(sub)
    p = sub.add_parser("params", help="trainable parameters versus the fully parameterised interaction")
    common(p, run_options=False)
    p.set_defaults(func=cmd_params)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except LtfedError as error:
        print(f"ltfed: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ltfed: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
