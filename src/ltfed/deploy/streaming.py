"""Streaming inference: one backbone pass per new frame.

A ring buffer keeps the pooled features and steering of the last `history_len` frames, so
each new frame costs one backbone pass plus the fusion head, instead of re-encoding all
`history_len + 1` frames as the paper's reference implementation does.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ltfed.contract import frames_to_tensor
from ltfed.models.steering import SteeringModel


class StreamingPredictor:
    """Feed frames in time order with `step`; `reset` at the start of each new drive."""

    def __init__(self, model: SteeringModel) -> None:
        """Puts `model` in eval mode (streaming is inference); buffers live on the model's device."""
        self.model = model.eval()
        self.device = model.steering_mean.device
        self.history_len = model.history_len
        self.reset()

    def reset(self) -> None:
        self._pooled: Tensor | None = None  # (history_len, d), oldest first
        self._steering = torch.zeros(1, self.history_len, device=self.device)  # standardised, oldest first
        self._mask = torch.zeros(1, self.history_len, dtype=torch.bool, device=self.device)
        self._own = torch.zeros(1, self.history_len, dtype=torch.bool, device=self.device)  # own predictions

    @torch.no_grad()
    def step(self, frame: np.ndarray | Tensor, previous_steering_rad: float | None = None) -> float:
        """frame (height, width, 3) uint8 -> predicted steering (rad) for this frame.

        `previous_steering_rad` is the steering measured at the previous frame (it replaces the
        model's own previous prediction in the history); `None` drives closed loop.
        """
        model = self.model
        if previous_steering_rad is not None and self._mask[0, -1]:
            self._steering[0, -1] = model.standardise(torch.tensor(float(previous_steering_rad), device=self.device))
            self._own[0, -1] = False
        tokens = pooled = None
        if model.uses_images:
            tokens, current_pooled = model.encode(frames_to_tensor(frame)[None].to(self.device))
            if self._pooled is None:
                self._pooled = current_pooled.new_zeros(self.history_len, current_pooled.shape[-1])
            if model.uses_history_frames:
                pooled = self._pooled[None]
        prediction = model.head(tokens, pooled, self._steering * self._mask, self._mask, self._own & self._mask)
        # push this frame into the ring buffer (roll: history_len is small, a copy is cheaper than index bookkeeping)
        if model.uses_images:
            self._pooled = torch.roll(self._pooled, -1, dims=0)
            self._pooled[-1] = current_pooled[0]
        self._steering = torch.roll(self._steering, -1, dims=1)
        self._steering[0, -1] = prediction[0]
        self._mask = torch.roll(self._mask, -1, dims=1)
        self._mask[0, -1] = True
        self._own = torch.roll(self._own, -1, dims=1)
        self._own[0, -1] = True  # until a measured angle replaces it
        return float(model.to_radians(prediction)[0])
