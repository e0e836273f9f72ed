"""Run an exported streaming step (`ltfed export`) with onnxruntime and numpy: no torch, no rest of ltfed.

    predictor = OnnxStreamingPredictor("runs/demo/export/lttd.onnx")
    predictor.reset()                                   # a new drive
    angle = predictor.step(frame)                       # frame (height, width, 3) uint8, closed loop
    angle = predictor.step(frame, previous_steering_rad=measured)   # with the measured previous angle

The same interface as `ltfed.deploy.streaming.StreamingPredictor`. This module imports numpy, json and
onnxruntime only, so a vehicle can run it (or a copy of it) beside the .onnx file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

METADATA_KEY = "ltfed"  # the graph's metadata entry `ltfed export` writes (defined here: no torch needed)
DTYPES = {"float32": np.float32, "bool": np.bool_}


def _refused(message: str) -> Exception:
    """ltfed's CheckpointError (one line in the CLI), imported only when a graph is refused: a vehicle's runtime
    loads nothing of ltfed but this module."""
    from ltfed.errors import CheckpointError

    return CheckpointError(message)


class OnnxStreamingPredictor:
    """Feed frames in time order with `step`; `reset` at the start of each new drive."""

    def __init__(self, path: str | Path, *, threads: int | None = None,
                 providers: list[str] | None = None) -> None:
        """threads: onnxruntime's intra-op threads (None: its default); providers: e.g.
        ["CUDAExecutionProvider", "CPUExecutionProvider"] (default: the CPU)."""
        try:
            import onnxruntime
        except ImportError:
            raise ImportError("onnxruntime is not installed: pip install 'ltfed[deploy]' (or onnxruntime)") from None
        path = Path(path)
        if not path.is_file():
            raise _refused(f"exported model {path} does not exist (write it with `ltfed export RUN_DIR`)")
        options = onnxruntime.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(str(path), options,
                                                        providers=providers or ["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime's own error types (corrupt or foreign file)
            raise _refused(f"{path}: not a loadable ONNX model ({type(error).__name__}: "
                           f"{str(error).splitlines()[0] if str(error) else ''})") from None
        raw = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise _refused(f"{path}: no '{METADATA_KEY}' metadata: not a streaming step written by "
                           f"`ltfed export`")
        try:
            self.metadata: dict[str, Any] = json.loads(raw)
            self.history_len = int(self.metadata["history_len"])
            self.frame_shape = (int(self.metadata["image_height"]), int(self.metadata["image_width"]), 3)
            self._outputs = list(self.metadata["outputs"])
            self.reset()
        except (ValueError, KeyError, TypeError) as error:
            raise _refused(f"{path}: its '{METADATA_KEY}' metadata is not what `ltfed export` writes "
                           f"({type(error).__name__}: {error})") from None
        self.path = path

    def reset(self) -> None:
        """A new drive: no history."""
        self.state = {name: np.zeros(spec["shape"], DTYPES[spec["dtype"]])
                      for name, spec in self.metadata["state"].items()}

    def feeds(self, frame: np.ndarray, previous_steering_rad: float | None = None) -> dict[str, np.ndarray]:
        """The graph's inputs for this frame from the current state (what `step` runs; calibration reads it)."""
        frame = np.ascontiguousarray(frame)
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise ValueError(f"frame: expected uint8 {self.frame_shape} (the exported model's input), "
                             f"got {frame.dtype} {frame.shape}")
        return {"frame": frame, **self.state,
                "measured_previous_rad": np.array([previous_steering_rad or 0.0], np.float32),
                "has_measured_previous": np.array([previous_steering_rad is not None])}

    def step(self, frame: np.ndarray, previous_steering_rad: float | None = None) -> float:
        """frame (height, width, 3) uint8 -> predicted steering (rad) for this frame; `previous_steering_rad`:
        the steering measured at the previous frame (None: closed loop, the model's own prediction stays)."""
        angle, *state = self.session.run(self._outputs, self.feeds(frame, previous_steering_rad))
        self.state = dict(zip(self.state, state))
        return float(angle[0])
