"""The read-out of LTTD that only a measured history reaches, refitted in closed form.

LTTD with `model.fusion.history_provenance` has two linear read-outs on its fused features: one for histories
of measured angles (a recording's steering sensor) and one for histories of commanded angles (its own, driving).
DAgger trains the shared features on both; refitting the measured read-out by least squares on the recorded
frames afterwards gives back the recorded steering's fit without touching how the model drives.
"""

from __future__ import annotations

import torch

from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import load_runs, tile_runs, training_targets
from ltfed.devices import model_device
from ltfed.models.layers import least_squares
from ltfed.models.steering import SteeringModel


def readout_design_moments(model: SteeringModel, recording: DrivingRecording) -> tuple[torch.Tensor, torch.Tensor]:
    """(XᵀX, Xᵀy) float64 of the design X = [the measured-history read-out's inputs (`readout_inputs`), 1]
    against y = the standardised target less the highway's bias (shared with the own-history read-out, so not
    refitted), summed over `recording`'s training targets read with their recorded history."""
    targets = training_targets(recording)
    runs = tile_runs(recording, targets_per_run=64, targets=targets)
    gram = moment = None
    bias = model.highway.bias.detach().double() if getattr(model, "highway", None) is not None else 0.0
    device = model_device(model)
    for start in range(0, len(runs), 8):
        batch = load_runs(recording, runs[start:start + 8], history_len=model.history_len, targets_per_run=64,
                          with_images=model.uses_images, target_mask=targets).to(device)
        features, history = model.readout_inputs(batch)
        keep = batch.target_valid.flatten()
        design = torch.cat([features, history, torch.ones_like(features[:, :1])], dim=1)[keep].double().cpu()
        target = (model.standardise(batch.targets).flatten()[keep].double().cpu() - bias)
        gram = design.T @ design if gram is None else gram + design.T @ design
        moment = design.T @ target if moment is None else moment + design.T @ target
    return gram, moment


# the ridge of the read-out's refit, relative to the mean of XᵀX's diagonal: the features after the LayerNorm are
# correlated, and an unregularised solve would fit the training frames' noise
READOUT_RIDGE = 1e-3


def refit_measured_readout(model: SteeringModel, recordings: list[DrivingRecording]) -> bool:
    """Refit in closed form the read-out that only a measured history reaches (`has_measured_readout`), on
    `recordings` (recorded frames, their measured histories), from their summed `readout_design_moments`: the
    same fit whether the data are one recording or a federation's silos. The rest of the model, and so how it
    drives on its own history, is unchanged. Returns whether the model has such a read-out."""
    if not model.has_measured_readout:
        return False
    parts = [readout_design_moments(model, r) for r in recordings]
    gram, moment = sum(p[0] for p in parts), sum(p[1] for p in parts)
    ridge = READOUT_RIDGE * float(torch.diagonal(gram).mean())
    model.set_measured_readout(least_squares(gram, moment, ridge))
    return True
