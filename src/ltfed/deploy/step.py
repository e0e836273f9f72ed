"""One streaming step as a pure function of tensors: the new frame and the state in, the angle and the next state out.

The state is what a vehicle keeps between frames, as explicit tensors (the way a stateful recurrent
network is exported), oldest slot first:
    pooled   (history_len, d) float32   the previous frames' pooled backbone features
    steering (history_len,)   float32   the previous steering angles, standardised
    valid    (history_len,)   bool      which slots hold a real previous frame (False at a drive's start)
    own      (history_len,)   bool      which angles are the model's own predictions rather than measured

`StreamingPredictor` (PyTorch) and the exported ONNX graph (`ltfed.deploy.export`) both run this one
module, so the two runtimes compute the same function by construction and a parity test compares numbers.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ltfed.contract import frames_to_tensor
from ltfed.models.steering import SteeringModel

STATE_NAMES = ("pooled", "steering", "valid", "own")
STEP_INPUTS = ("frame", *STATE_NAMES, "measured_previous_rad", "has_measured_previous")
STEP_OUTPUTS = ("steering_rad", *(f"next_{name}" for name in STATE_NAMES))


def pooled_dim(model: SteeringModel) -> int:
    """d of the `pooled` state: the backbone's feature size (1 for a model that reads no image: unused)."""
    backbone = model.image_backbone
    return backbone.out_dim if model.uses_images and backbone is not None else 1


def initial_state(model: SteeringModel, device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """The state at a drive's start: no history at all."""
    hist = model.history_len
    return {"pooled": torch.zeros(hist, pooled_dim(model), device=device),
            "steering": torch.zeros(hist, device=device),
            "valid": torch.zeros(hist, dtype=torch.bool, device=device),
            "own": torch.zeros(hist, dtype=torch.bool, device=device)}


def _push(buffer: Tensor, value: Tensor) -> Tensor:
    """Drop the oldest slot, append `value` (shape of one slot, leading axis 1) as the newest."""
    return torch.cat([buffer[1:], value], dim=0)


class StreamingStep(nn.Module):
    """`model` as one step of a drive (inference only: the model is put in eval mode)."""

    def __init__(self, model: SteeringModel) -> None:
        super().__init__()
        self.model = model.eval()

    def forward(self, frame: Tensor, pooled: Tensor, steering: Tensor, valid: Tensor, own: Tensor,
                measured_previous_rad: Tensor, has_measured_previous: Tensor) -> tuple[Tensor, ...]:
        """frame (height, width, 3) uint8, the state (module docstring), measured_previous_rad (1,) float32:
        the steering measured at the previous frame, used where has_measured_previous (1,) bool is True
        (otherwise the previous slot keeps the model's own prediction: closed loop)
        -> steering_rad (1,) float32 and the next state (`STEP_OUTPUTS`)."""
        model = self.model
        # a measured previous angle replaces the model's own prediction in the newest slot
        replace = has_measured_previous & valid[-1:]
        newest = torch.where(replace, model.standardise(measured_previous_rad), steering[-1:])
        steering = torch.cat([steering[:-1], newest])
        own = torch.cat([own[:-1], own[-1:] & ~replace])
        tokens = history_pooled = None
        current_pooled = pooled[-1:]  # models that read no image keep the (unused) buffer as it is
        if model.uses_images:
            tokens, current_pooled = model.encode(frames_to_tensor(frame)[None])
            if model.uses_history_frames:
                history_pooled = pooled[None]
        prediction = model.head(tokens, history_pooled, (steering * valid)[None], valid[None], (own & valid)[None])
        true = torch.ones(1, dtype=torch.bool, device=valid.device)
        return (model.to_radians(prediction), _push(pooled, current_pooled.to(pooled.dtype)),
                _push(steering, prediction.to(steering.dtype)), _push(valid, true), _push(own, true))
