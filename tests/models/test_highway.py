"""LTTD's steering highway (`model.fusion.highway`): a closed-form autoregression the fusion learns a residual on."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ltfed.errors import ConfigError
from ltfed.models import build
from ltfed.models.baselines import SteeringAutoregression
from ltfed.models.lttd import LTTDConfig
from ltfed.train.evaluate import predict
from ltfed.train.loop import TrainConfig, fit_closed_form, history_design_moments, train_model


def _smooth_recording(recording_factory, lengths=(40, 30, 50), seed=0):
    """Random frames, steering an AR(2) process: the history explains most of it."""
    recording = recording_factory(list(lengths), seed=seed)
    rng = np.random.default_rng(seed)
    steering = np.zeros(recording.n_frames)
    for t in range(2, recording.n_frames):
        steering[t] = 1.6 * steering[t - 1] - 0.7 * steering[t - 2] + 0.02 * rng.normal()
    recording.steering_rad[:] = steering
    return recording


def _lttd(tiny_model_config, highway: str, seed: int = 0):
    config = replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, highway=highway))
    torch.manual_seed(seed)
    return build(config)


def _with_statistics(model, recording):
    model.set_steering_statistics(float(np.mean(recording.steering_rad)), float(np.std(recording.steering_rad)))
    return model


@pytest.mark.parametrize("history_mode", ["ground_truth", "closed_loop"])
@pytest.mark.parametrize("highway", ["ar", "ar_fixed"])
def test_lttd_with_the_highway_starts_exactly_at_the_steering_autoregression(tiny_model_config, recording_factory,
                                                                             highway, history_mode):
    recording = _smooth_recording(recording_factory)
    lttd = _with_statistics(_lttd(tiny_model_config, highway), recording)
    ar = _with_statistics(SteeringAutoregression(history_len=tiny_model_config.history_len), recording)

    fit_closed_form(lttd, [recording])
    fit_closed_form(ar, [recording])

    np.testing.assert_allclose(predict(lttd, recording, history_mode=history_mode),
                               predict(ar, recording, history_mode=history_mode), rtol=0, atol=1e-6)


def test_the_fit_from_silos_summed_moments_equals_the_fit_on_their_union(tiny_model_config, recording_factory):
    recording = _smooth_recording(recording_factory, lengths=(40, 30, 50, 20))
    silos = [recording.select_episodes(np.array([0, 2])), recording.select_episodes(np.array([1, 3]))]
    federated = _with_statistics(_lttd(tiny_model_config, "ar"), recording)
    central = _with_statistics(_lttd(tiny_model_config, "ar"), recording)

    fit_closed_form(federated, silos)
    fit_closed_form(central, [recording])

    torch.testing.assert_close(federated.highway.weights, central.highway.weights, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(federated.highway.bias, central.highway.bias, rtol=1e-5, atol=1e-7)
    gram, moment = history_design_moments(central, recording)
    assert gram[-1, -1].item() == recording.n_frames  # one design row per training target


def test_ar_fixed_keeps_the_fit_while_ar_trains_it(tiny_model_config, recording_factory):
    recording = _smooth_recording(recording_factory)
    config = TrainConfig(epochs=1, runs_per_batch=4, targets_per_run=8, warmup_steps=0)
    weights = {}
    for highway in ("ar", "ar_fixed"):
        model = _lttd(tiny_model_config, highway)
        train_model(model, recording, None, config, progress=False)
        reference = _with_statistics(SteeringAutoregression(history_len=model.history_len), recording)
        fit_closed_form(reference, [recording])
        weights[highway] = (model.highway.weights.detach().clone(), reference.highway.weights)
        assert any(p.requires_grad for p in model.highway.parameters()) == (highway == "ar")
    fixed, fit = weights["ar_fixed"]
    torch.testing.assert_close(fixed, fit)
    trained, fit = weights["ar"]
    assert not torch.allclose(trained, fit)


def test_without_the_highway_lttd_has_none(tiny_model_config):
    model = _lttd(tiny_model_config, "none")
    assert model.highway is None and not model.has_closed_form_part


@pytest.mark.parametrize("changes, field", [({"highway": "linear"}, "model.fusion.highway"),
                                            ({"highway": "ar", "inputs": "image+frames"}, "model.fusion.highway")])
def test_bad_highway_configs_name_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        LTTDConfig(hidden_dim=32, slices=4, **changes)
