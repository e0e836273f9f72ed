"""`ltfed export RUN_DIR [--model NAME] [--format onnx] [--out PATH]`: a run's models as streaming-step graphs."""

from __future__ import annotations


def cmd_export(args) -> int:
    from ltfed.deploy.export import export_run

    models = args.model.split(",") if args.model else None
    for path in export_run(args.run_dir, models=models, out=args.out, fmt=args.format):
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
    p.set_defaults(func=cmd_export)
