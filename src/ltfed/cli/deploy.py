"""`ltfed export RUN_DIR [--model NAME] [--format onnx] [--out PATH]`: a run's models as streaming-step graphs;
`ltfed drive RUN_DIR [--model NAME] [--episodes N] [--backend torch|onnxruntime]`: closed-loop driving."""

from __future__ import annotations


def cmd_export(args) -> int:
    from ltfed.cli.common import writing_beside
    from ltfed.deploy.export import export_run

    models = args.model.split(",") if args.model else None
    calibration = None
    with writing_beside(args.run_dir, args):
        if args.int8:
            from ltfed.deploy.export import select_checkpoints
            from ltfed.run.config import run_splits

            select_checkpoints(args.run_dir, models)  # a wrong folder or name fails before the data are loaded
            calibration = run_splits(args.run_dir, progress=not args.no_progress, windowed=False)[1].train
        for path in export_run(args.run_dir, models=models, out=args.out, fmt=args.format,
                               int8_calibration=calibration):
            print(f"wrote {path}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="export a run's models as ONNX streaming steps (frame + state in, angle + state out)",
        description="Write each checkpoint of RUN_DIR (or --model) as one ONNX graph of a streaming step, with "
                    "everything a vehicle needs in its metadata; run it with onnxruntime and numpy "
                    "(ltfed.deploy.runtime) or score it with `ltfed eval RUN_DIR --backend onnxruntime`.")
    p.add_argument("run_dir")
    p.add_argument("--model", help="comma-separated checkpoint names (default: every model of the run)")
    p.add_argument("--format", default="onnx", choices=["onnx"], help="graph format (default onnx)")
    p.add_argument("--out", help="folder for <model>.onnx, or an .onnx file with one --model "
                                 "(default RUN_DIR/export/)")
    p.add_argument("--int8", action="store_true", help="also write <model>.int8.onnx: INT8 static quantisation "
                   "calibrated on the run's training episodes (onnxruntime's QDQ, per-channel weights)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_export)
    register_drive(subparsers)


def cmd_drive(args) -> int:
    from ltfed.cli.common import writing_beside
    from ltfed.run.pipeline import drive_run

    models = args.model.split(",") if args.model else None
    with writing_beside(args.run_dir, args):
        report = drive_run(args.run_dir, models=models, episodes=args.episodes, backend=args.backend, out=args.out,
                           animation_frames=args.animation_frames, progress=not args.no_progress,
                           precision=args.precision, departure_offset_m=args.departure_offset)
    from ltfed.deploy.drive import drive_table

    print(drive_table(report["drivers"]))
    return 0


def add_precision(p) -> None:
    p.add_argument("--precision", choices=["fp32", "bf16", "int8"], default="fp32",
                   help="torch: fp32 or bf16 (autocast); onnxruntime: the fp32 graph or the INT8 one "
                        "(`ltfed export --int8`)")


def register_drive(subparsers) -> None:
    p = subparsers.add_parser(
        "drive", help="let a run's models steer the embedded world's car (closed-loop driving, lane keeping)",
        description="Each model steers the car through held-out test episodes: the camera renders where the car "
                    "is, the bicycle model integrates the predicted steering; lane departures are counted (and "
                    "the car put back on the lane centre). Writes RUN_DIR/drive/: drive.json, drive.md, "
                    "lateral_offset.png and one GIF per driver.")
    p.add_argument("run_dir")
    p.add_argument("--model", help="comma-separated checkpoint names (default: every model of the run)")
    p.add_argument("--episodes", type=int, default=2, help="test episodes to drive (default 2)")
    p.add_argument("--backend", choices=["torch", "onnxruntime"], default="torch",
                   help="torch: the checkpoints; onnxruntime: the graphs `ltfed export` wrote")
    add_precision(p)
    p.add_argument("--departure-offset", dest="departure_offset", type=float, metavar="METRES",
                   help="a lane departure is the rear axle this far from the lane centre (default: half a lane)")
    p.add_argument("--out", help="output folder (default RUN_DIR/drive)")
    p.add_argument("--animation-frames", dest="animation_frames", type=int, default=120,
                   help="frames of the first episode in each GIF (0: no animation; default 120)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_drive)
