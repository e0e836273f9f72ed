"""Streaming inference: one backbone pass per new frame.

A ring buffer keeps the pooled features and steering of the last `history_len` frames, so
each new frame costs one backbone pass plus the fusion head, instead of re-encoding all
`history_len + 1` frames as the paper's reference implementation does. The step itself is
`ltfed.deploy.step.StreamingStep`, the same module the ONNX export traces.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ltfed.deploy.step import StreamingStep, initial_state
from ltfed.devices import autocast
from ltfed.devices import compiled as compiled_where_possible
from ltfed.models.steering import SteeringModel

class StreamingPredictor:
    """Feed frames in time order with `step`; `reset` at the start of each new drive."""

    def __init__(self, model: SteeringModel, *, precision: str = "fp32", compiled: bool = False) -> None:
        """Puts `model` in eval mode (streaming is inference); buffers live on the model's device;
        precision "bf16" runs each step under bfloat16 autocast (`autocast`); compiled: the step through
        `torch.compile` (it compiles at the first frame; without a working compiler, e.g. no C++ compiler on the
        CPU, one warning and the eager step)."""
        self.model = model.eval()
        self.device = model.steering_mean.device
        autocast(precision, self.device)  # refuses an unknown precision now, not at the first frame
        self.precision = precision
        self.history_len = model.history_len
        step = StreamingStep(model)
        self._step = compiled_where_possible(step, "on" if compiled else "off", self.device, "the streaming step",
                                             field="StreamingPredictor(compiled=True)")
        self.reset()

    def reset(self) -> None:
        self.state = initial_state(self.model, self.device)

    @torch.no_grad()
    def step(self, frame: np.ndarray | Tensor, previous_steering_rad: float | None = None) -> float:
        """frame (height, width, 3) uint8 -> predicted steering (rad) for this frame.

        `previous_steering_rad` is the steering measured at the previous frame (it replaces the
        model's own previous prediction in the history); `None` drives closed loop.
        """
        frame = torch.as_tensor(np.asarray(frame) if not isinstance(frame, Tensor) else frame, device=self.device)
        measured = torch.tensor([0.0 if previous_steering_rad is None else float(previous_steering_rad)],
                                device=self.device)
        has_measured = torch.tensor([previous_steering_rad is not None], device=self.device)
        with autocast(self.precision, self.device):
            angle, *state = self._step(frame, **self.state, measured_previous_rad=measured,
                                       has_measured_previous=has_measured)
        # the state keeps its dtypes (autocast may hand back bfloat16 features)
        self.state = {name: value.to(self.state[name].dtype) for name, value in zip(self.state, state)}
        return float(angle[0])


def stream_recording(predictor, recording, *, history_mode: str = "ground_truth") -> np.ndarray:
    """Drive every episode of `recording` with `predictor` (a `StreamingPredictor` or anything with its
    `reset`/`step`), from each episode's first frame -> (n_frames,) radians in storage order.

    history_mode "ground_truth" passes the recorded previous angle at each step; "closed_loop" passes
    none, so the model's own predictions fill its history."""
    if history_mode not in ("ground_truth", "closed_loop"):
        raise ValueError(f"history_mode must be 'ground_truth' or 'closed_loop', got {history_mode!r}")
    out = np.zeros(recording.n_frames, dtype=np.float32)
    for a, b in recording.episode_bounds():
        predictor.reset()
        for t in range(a, b):
            measured = float(recording.steering_rad[t - 1]) if history_mode == "ground_truth" and t > a else None
            out[t] = predictor.step(recording.frames[t], previous_steering_rad=measured)
    return out
