"""ONNX export: one streaming step (`ltfed.deploy.step.StreamingStep`) as a graph a vehicle runs without ltfed or torch.

The graph's inputs are the new uint8 frame and the step's state, its outputs the steering angle (radians)
and the next state (names in `STEP_INPUTS` / `STEP_OUTPUTS`). Everything a runtime needs to drive it sits
in the model's metadata under the key `ltfed` (one JSON object, `EXPORT_FORMAT`): the frame size, the state
shapes, the steering statistics (already applied inside the graph: they are there to be read, not applied),
the model config and the ltfed version. `ltfed.deploy.runtime.OnnxStreamingPredictor` runs it with
onnxruntime and numpy alone.

Needs the `deploy` extra (`pip install 'ltfed[deploy]'`: onnx, onnxscript for torch's exporter, onnxruntime).
"""

from __future__ import annotations

import io
import logging
import warnings
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import torch

from ltfed import __version__
from ltfed.config import to_dict
from ltfed.deploy.graph import ExportError, require_deploy_extra, set_step_metadata
from ltfed.deploy.step import STEP_INPUTS, STEP_OUTPUTS, StreamingStep, initial_state, pooled_dim
from ltfed.errors import ConfigError
from ltfed.io import atomic_path, check_writable_folder
from ltfed.models import ModelConfig, SteeringModel

EXPORT_FORMAT = "ltfed-streaming-step"
EXPORT_FORMAT_VERSION = 1
# opset 18: what torch's exporter emits natively; onnxruntime >= 1.14 runs it
ONNX_OPSET = 18
FORMATS = ("onnx",)


def step_metadata(model: SteeringModel, config: ModelConfig, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a runtime needs beside the graph: shapes, statistics, the config, where it comes from."""
    hist = model.history_len
    return {
        "format": EXPORT_FORMAT, "format_version": EXPORT_FORMAT_VERSION, "ltfed_version": __version__,
        "model_name": config.name, "model": to_dict(config),
        "history_len": hist,
        "image_height": config.backbone.image_height, "image_width": config.backbone.image_width,
        "frame": "uint8 RGB (height, width, 3); scaled to [0, 1] inside the graph",
        "reads_images": model.uses_images, "reads_steering_history": model.uses_history_steering,
        "steering_mean": float(model.steering_mean), "steering_std": float(model.steering_std),
        "state": {"pooled": {"shape": [hist, pooled_dim(model)], "dtype": "float32"},
                  "steering": {"shape": [hist], "dtype": "float32", "note": "standardised"},
                  "valid": {"shape": [hist], "dtype": "bool"},
                  "own": {"shape": [hist], "dtype": "bool"}},
        "inputs": list(STEP_INPUTS), "outputs": list(STEP_OUTPUTS), "precision": "fp32",
        **(extra or {}),
    }


def example_inputs(model: SteeringModel, config: ModelConfig) -> tuple[torch.Tensor, ...]:
    """The step's inputs at a drive's start, in `STEP_INPUTS` order (a black frame, no history)."""
    frame = torch.zeros(config.backbone.image_height, config.backbone.image_width, 3, dtype=torch.uint8)
    state = initial_state(model)
    return (frame, *state.values(), torch.zeros(1), torch.zeros(1, dtype=torch.bool))


def export_onnx(model: SteeringModel, config: ModelConfig, path: str | Path, *,
                extra: dict[str, Any] | None = None) -> Path:
    """Write `model`'s streaming step to `path` (.onnx, atomically) with its metadata; returns the path."""
    require_deploy_extra("onnx", "onnxscript")
    import onnx

    path = Path(path)
    if path.suffix != ".onnx":
        raise ConfigError(f"--out: an ONNX file name ends in .onnx, got {path}")
    step = StreamingStep(model).eval()
    args = example_inputs(model, config)
    exporter_log = logging.getLogger("torch.onnx")  # it logs a warning per torchvision op it cannot register
    level = exporter_log.level
    with warnings.catch_warnings(), redirect_stdout(io.StringIO()), torch.no_grad():
        warnings.simplefilter("ignore")
        exporter_log.setLevel(logging.ERROR)
        try:
            program = torch.onnx.export(step, args, input_names=list(STEP_INPUTS), output_names=list(STEP_OUTPUTS),
                                        opset_version=ONNX_OPSET, dynamo=True, external_data=False, verbose=False)
        except Exception as error:  # the exporter raises many types; one line names the model and the cause
            raise ExportError(f"model {config.name!r} cannot be exported to ONNX: "
                              f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}") from None
        finally:
            exporter_log.setLevel(level)
    graph = program.model_proto
    names = [i.name for i in graph.graph.input]
    if names != list(STEP_INPUTS):  # an unused input (a model that reads no image) must stay an input
        raise ExportError(f"model {config.name!r}: the exported graph's inputs are {names}, "
                          f"expected {list(STEP_INPUTS)}")
    set_step_metadata(graph, step_metadata(model, config, extra))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        onnx.save_model(graph, str(tmp))
    return path


def export_dir(run_dir: str | Path) -> Path:
    """Where `ltfed export` writes a run's graphs by default: RUN_DIR/export/."""
    return Path(run_dir) / "export"


def exported_graph(run_dir: str | Path, model: str, precision: str = "fp32") -> Path:
    """RUN_DIR/export/<model>.onnx (fp32) or <model>.int8.onnx."""
    if precision not in ("fp32", "int8"):
        raise ConfigError(f"--precision: unknown precision {precision!r}; valid: ['fp32', 'int8']")
    return export_dir(run_dir) / (f"{model}.onnx" if precision == "fp32" else f"{model}.{precision}.onnx")


def require_exported(run_dir: str | Path, models: list[str], precision: str = "fp32") -> dict[str, Path]:
    """{model: graph path}; one line naming the first missing graph and the command that writes it."""
    paths = {m: exported_graph(run_dir, m, precision) for m in models}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        from ltfed.errors import CheckpointError

        hint = " --int8" if precision == "int8" else ""
        raise CheckpointError(f"{missing[0]} does not exist: export the run first (ltfed export {run_dir}{hint})")
    return paths


def select_checkpoints(run_dir: str | Path, models: list[str] | None = None) -> list[Path]:
    """The run's checkpoint stems, only those named in `models` if given (an unknown name is refused)."""
    from ltfed.checkpoint import checkpoint_stems
    from ltfed.errors import CheckpointError

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no config.json)")
    stems = checkpoint_stems(run_dir)
    if not stems:
        raise CheckpointError(f"{run_dir} holds no checkpoint (*.safetensors)")
    if models:
        available = {s.name: s for s in stems}
        unknown = [m for m in models if m not in available]
        if unknown:
            raise ConfigError(f"--model: {run_dir} has no model {unknown[0]!r}; it has {sorted(available)}")
        stems = [available[m] for m in models]
    return stems


def export_run(run_dir: str | Path, *, models: list[str] | None = None, out: str | Path | None = None,
               fmt: str = "onnx", int8_calibration=None) -> list[Path]:
    """Export the run's checkpoints (all, or `models`); `out`: a folder, or an .onnx file for one model.

    int8_calibration: a `DrivingRecording` (the run's training episodes) to also write each graph in INT8
    (`ltfed.deploy.quantize`) beside the fp32 one, as <model>.int8.onnx."""
    from ltfed.checkpoint import load_model

    if fmt not in FORMATS:
        raise ConfigError(f"--format: unknown format {fmt!r}; valid: {list(FORMATS)}")
    stems = select_checkpoints(run_dir, models)
    target = export_dir(run_dir) if out is None else Path(out)
    if target.suffix == ".onnx" and len(stems) != 1:
        raise ConfigError(f"--out {target}: a file holds one model; name it with --model (the run has "
                          f"{[s.name for s in stems]})")
    check_writable_folder(target.parent if target.suffix == ".onnx" else target, "--out")  # before any work
    written = []
    for stem in stems:
        model, config, meta = load_model(stem)
        path = target if target.suffix == ".onnx" else target / f"{stem.name}.onnx"
        written.append(export_onnx(model, config, path, extra={"checkpoint": stem.name,
                                                                "run_dir": str(Path(run_dir).resolve())}))
        if int8_calibration is not None:
            from ltfed.deploy.quantize import calibration_feeds, quantize_int8

            written.append(quantize_int8(path, path.with_name(path.name[: -len(".onnx")] + ".int8.onnx"),
                                         calibration_feeds(path, int8_calibration)))
    return written
