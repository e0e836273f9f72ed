"""INT8 post-training quantisation of an exported streaming step (onnxruntime's static quantisation).

Calibration runs the fp32 graph along training drives (the measured history, from each drive's first frame,
so the empty-history states are among them) and records every step's inputs; onnxruntime's MinMax
calibrator then fixes the activation ranges. Choices, named: QDQ format, uint8 activations and per-channel
int8 weights (the pairing onnxruntime's x86 kernels are fastest with); only convolutions and matrix
products (`QUANTIZED_OPS`, where the FLOPs are) on the image path (the nodes that depend on the frame)
are quantised: quantising every operator type onnxruntime supports costs far more accuracy, most of it
in the element-wise products of the joint representation (docs/driving.md "On the vehicle" measures both). The
steering arithmetic (the autoregressive highway, the steering embedding, the state) stays fp32.
The metadata is the fp32 graph's plus `"precision": "int8"` and the calibration size.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ltfed.data.recording import DrivingRecording
from ltfed.deploy.graph import read_step_metadata, require_deploy_extra, set_step_metadata
from ltfed.deploy.runtime import OnnxStreamingPredictor
from ltfed.io import atomic_path

PRECISIONS = ("fp32", "int8")
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")


def calibration_feeds(fp32_path: str | Path, recording: DrivingRecording, *, episodes: int = 8,
                      frames_per_episode: int = 64) -> list[dict[str, np.ndarray]]:
    """Step inputs along the first `frames_per_episode` frames of up to `episodes` drives of `recording`,
    spread evenly over its episodes, with the measured previous angle (as the training data have it)."""
    predictor = OnnxStreamingPredictor(fp32_path)
    bounds = recording.episode_bounds()
    chosen = sorted({bounds[i] for i in np.linspace(0, len(bounds) - 1, min(episodes, len(bounds))).astype(int)})
    feeds = []
    for a, b in chosen:
        predictor.reset()
        for t in range(a, min(b, a + frames_per_episode)):
            measured = float(recording.steering_rad[t - 1]) if t > a else None
            feeds.append(predictor.feeds(recording.frames[t], measured))
            predictor.step(recording.frames[t], measured)
    return feeds


def nodes_reading(graph, input_name: str) -> list[str]:
    """Names of the graph's nodes that depend (directly or through others) on the input `input_name`."""
    reached, names = {input_name}, []
    for node in graph.node:  # ONNX graphs are stored in topological order
        if any(name in reached for name in node.input):
            reached.update(node.output)
            if node.name:
                names.append(node.name)
    return names


def quantize_int8(fp32_path: str | Path, out_path: str | Path, feeds: list[dict[str, np.ndarray]]) -> Path:
    """Write the INT8 graph of `fp32_path` to `out_path` (atomically), calibrated on `feeds`."""
    require_deploy_extra("onnx", "onnxruntime")
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    if not feeds:
        raise ValueError("INT8 calibration needs at least one step's inputs")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._items = iter(feeds)

        def get_next(self):
            return next(self._items, None)

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    model = onnx.load(str(fp32_path))
    metadata, graph = read_step_metadata(model), model.graph
    image_path = set(nodes_reading(graph, "frame"))
    excluded = [node.name for node in graph.node if node.name and node.name not in image_path]
    root = logging.getLogger()  # the quantiser logs a pre-processing hint on the root logger
    level = root.level
    with atomic_path(out_path) as tmp:
        root.setLevel(logging.ERROR)
        try:
            quantize_static(str(fp32_path), str(tmp), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=list(QUANTIZED_OPS), nodes_to_exclude=excluded)
        finally:
            root.setLevel(level)
        quantized = onnx.load(str(tmp))
        set_step_metadata(quantized, {**metadata, "precision": "int8", "calibration_steps": len(feeds)})
        onnx.save_model(quantized, str(tmp))
    return out_path
