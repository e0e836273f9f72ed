"""LTTD's options beyond the paper: the steering highway (`model.fusion.highway`, a closed-form autoregression
the fusion learns a residual on) and how the image and the steering history become tokens."""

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


def _lttd(tiny_model_config, highway: str, seed: int = 0, **fusion):
    config = replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, highway=highway, **fusion))
    torch.manual_seed(seed)
    return build(config)


def _with_statistics(model, recording):
    model.set_steering_statistics(float(np.mean(recording.steering_rad)), float(np.std(recording.steering_rad)))
    return model


@pytest.mark.parametrize("provenance", [True, False])
@pytest.mark.parametrize("highway", ["ar", "ar_fixed"])
def test_lttd_with_the_highway_starts_exactly_at_the_steering_autoregression(tiny_model_config, recording_factory,
                                                                             highway, provenance):
    recording = _smooth_recording(recording_factory)
    lttd = _with_statistics(_lttd(tiny_model_config, highway, history_provenance=provenance), recording)
    ar = _with_statistics(SteeringAutoregression(history_len=tiny_model_config.history_len), recording)

    fit_closed_form(lttd, [recording])
    fit_closed_form(ar, [recording])

    np.testing.assert_allclose(predict(lttd, recording), predict(ar, recording), rtol=0, atol=1e-6)
    if not provenance:  # the highway extrapolates whatever history it reads, its own predictions too
        np.testing.assert_allclose(predict(lttd, recording, history_mode="closed_loop"),
                                   predict(ar, recording, history_mode="closed_loop"), rtol=0, atol=1e-6)


def test_provenance_needs_training_on_the_models_own_predictions():
    from ltfed.config import load_config
    from ltfed.run.config import RunConfig

    with pytest.raises(ConfigError, match="train.history_rollout_fraction"):
        load_config(RunConfig, None, ["model.fusion.history_provenance=true"])
    load_config(RunConfig, None, ["model.fusion.history_provenance=true", "train.history_rollout_fraction=0.5"])
    load_config(RunConfig, None, ["model.fusion.history_provenance=true", "train.dagger.iterations=2"])  # rollouts
    load_config(RunConfig, None, ["model.fusion.history_provenance=true", "models=['gru']"])  # reads no provenance


def test_with_provenance_the_highway_never_extrapolates_the_models_own_predictions(tiny_model_config,
                                                                                  recording_factory):
    recording = _smooth_recording(recording_factory)
    lttd = _with_statistics(_lttd(tiny_model_config, "ar", history_provenance=True), recording)
    fit_closed_form(lttd, [recording])

    closed_loop = predict(lttd, recording, history_mode="closed_loop")

    # untrained, the fusion adds nothing: fed its own predictions the model is the fit's intercept alone,
    # where without provenance it would follow the autoregression's extrapolation of them
    intercept = float(lttd.to_radians(lttd.highway.bias.detach())[0])
    np.testing.assert_allclose(closed_loop, intercept, rtol=0, atol=1e-6)
    assert np.abs(lttd.highway.weights.detach().numpy()).sum() > 1.0  # a real extrapolation it is kept from


def _provenance_model_and_inputs(tiny_model_config, batch: int):
    """A seeded LTTD reading provenance, and random head inputs (tokens, pooled, steering, all slots valid)."""
    torch.manual_seed(0)
    model = build(replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, history_provenance=True))).eval()
    hist = model.history_len
    tokens = torch.randn(batch, model.backbone.n_tokens, model.backbone.out_dim)
    pooled, steering = torch.randn(batch, hist, model.backbone.out_dim), torch.randn(batch, hist)
    return model, tokens, pooled, steering, torch.ones(batch, hist, dtype=torch.bool)


def test_the_fusion_reads_where_each_angle_comes_from(tiny_model_config):
    model, tokens, pooled, steering, valid = _provenance_model_and_inputs(tiny_model_config, 4)
    torch.nn.init.normal_(model.output[-1].weight)  # an untrained output layer is zero: give the fusion a voice

    measured = model.fusion(pooled, steering, tokens[:, :1], valid)
    own = model.fusion(pooled, steering, tokens[:, :1], valid, valid)

    assert torch.equal(model.fusion(pooled, steering, tokens[:, :1], valid, ~valid), measured)
    assert not torch.allclose(own, measured)
    torch.manual_seed(0)
    blind = build(tiny_model_config).eval()  # the default: no provenance
    torch.testing.assert_close(blind.head(tokens, pooled, steering, valid, valid),
                               blind.head(tokens, pooled, steering, valid))


def test_with_provenance_measured_and_own_histories_have_their_own_output_layers(tiny_model_config):
    model, tokens, pooled, steering, valid = _provenance_model_and_inputs(tiny_model_config, 3)
    hist = model.history_len
    half = torch.zeros(3, hist, dtype=torch.bool)
    half[:, hist // 2:] = True
    measured_before = model.head(tokens, pooled, steering, valid, ~valid)
    own_before = model.head(tokens, pooled, steering, valid, valid)

    with torch.no_grad():  # what training on its own rollouts may do to the own-history output layer
        model.own_output.weight.normal_()
        model.own_output.bias.fill_(3.0)

    # a measured history never reads the own-history layer, so learning to drive cannot move it ...
    torch.testing.assert_close(model.head(tokens, pooled, steering, valid, ~valid), measured_before)
    torch.testing.assert_close(model.head(tokens, pooled, steering, valid), measured_before)
    # ... a history of its own predictions reads it alone, and a mixed one blends by the share of own slots
    own = model.head(tokens, pooled, steering, valid, valid)
    assert not torch.allclose(own, own_before)
    z = model.fusion(pooled, steering, tokens[:, :1], valid, half)
    features = model.output[:-1](z)
    share = half.sum(1) / hist
    expected = ((1 - share) * model.output[-1](features).squeeze(-1) + share * model.own_output(features).squeeze(-1)
                + model.highway(steering, half))
    torch.testing.assert_close(model.head(tokens, pooled, steering, valid, half), expected)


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
        fitted = (model.highway.weights, model.highway.bias)  # own_weights (own predictions) always train
        assert all(p.requires_grad == (highway == "ar") for p in fitted)
    fixed, fit = weights["ar_fixed"]
    torch.testing.assert_close(fixed, fit)
    trained, fit = weights["ar"]
    assert not torch.allclose(trained, fit)


def test_without_the_highway_lttd_has_none(tiny_model_config):
    model = _lttd(tiny_model_config, "none")
    assert model.highway is None and not model.has_closed_form_part


def test_an_unknown_highway_names_the_field():
    with pytest.raises(ConfigError, match="model.fusion.highway"):
        LTTDConfig(hidden_dim=32, slices=4, highway="linear")


def test_an_input_set_without_the_steering_history_has_no_highway(tiny_model_config):
    model = _options(tiny_model_config, highway="ar", inputs="image+frames")
    assert model.highway is None and not model.has_closed_form_part and not model.uses_history_steering


def _options(tiny_model_config, **changes):
    torch.manual_seed(0)
    return build(replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, **changes))).eval()


def _head_inputs(model, batch=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    d, n = model.backbone.out_dim, model.backbone.n_tokens
    tokens = torch.randn(batch, n, d, generator=g)
    pooled = torch.randn(batch, model.history_len, d, generator=g)
    steering = torch.randn(batch, model.history_len, generator=g)
    mask = torch.ones(batch, model.history_len, dtype=torch.bool)
    mask[0, :2] = False  # a sample near its episode's start
    mask[1] = False  # an episode's first frame: no history at all
    return tokens, pooled, steering * mask, mask


def test_global_image_tokens_read_the_global_token_alone(tiny_model_config):
    model = _options(tiny_model_config, image_tokens="global")
    tokens, pooled, steering, mask = _head_inputs(model)
    changed = tokens.clone()
    changed[:, 1:] = torch.randn_like(changed[:, 1:])  # every spatial cell

    torch.testing.assert_close(model.head(changed, pooled, steering, mask), model.head(tokens, pooled, steering, mask))
    assert model.image_token_count == 1 and model.parameter_report()["full_interaction"] < \
        _options(tiny_model_config, image_tokens="all").parameter_report()["full_interaction"]


@pytest.mark.parametrize("modality", ["steering", "frames"])
def test_a_history_vector_ignores_padded_slots_and_still_reads_every_real_one(tiny_model_config, modality):
    layout = {"steering": {"steering_tokens": "vector"}, "frames": {"frame_tokens": "vector"}}[modality]
    model = _options(tiny_model_config, **layout)
    tokens, pooled, steering, mask = _head_inputs(model)
    history = {"steering": steering, "frames": pooled}[modality]
    padded = history.clone()
    padded[0, :2] = 5.0  # garbage where there is no history
    padded[1] = -3.0
    inputs = {"steering": steering, "frames": pooled}

    def fusion(**replaced):
        return model.fusion(replaced.get("frames", pooled), replaced.get("steering", steering), tokens, mask)

    torch.testing.assert_close(fusion(**{modality: padded}), fusion())
    for slot in range(model.history_len):  # each real slot moves the joint representation
        moved = inputs[modality].clone()
        moved[2:, slot] += 0.5
        assert not torch.allclose(fusion(**{modality: moved})[2:], fusion()[2:]), slot


def test_bad_token_layouts_name_the_field():
    for field in ("image_tokens", "steering_tokens", "frame_tokens"):
        with pytest.raises(ConfigError, match=f"model.fusion.{field}"):
            LTTDConfig(hidden_dim=32, slices=4, **{field: "patches"})


def _perturbed(model, seed=1):
    """The model with every parameter moved off its initialisation (the highway starts the output at 0)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.3 * torch.randn(parameter.shape, generator=g))
    return model


def _runs(model, runs=3, length=12, seed=0):
    """A batch of runs: tokens (runs, length, n, d) zero where invalid, steering, valid (runs, length) with
    an episode start inside run 0 and padding at the end of run 2."""
    g = torch.Generator().manual_seed(seed)
    valid = torch.ones(runs, length, dtype=torch.bool)
    valid[0, :3] = False
    valid[2, 8:] = False
    tokens = torch.randn(runs, length, model.backbone.n_tokens, model.backbone.out_dim, generator=g)
    return tokens * valid[..., None, None], torch.randn(runs, length, generator=g) * valid, valid


def _per_target(model, tokens, steering, valid):
    """forward_tokens' predictions computed target by target from history windows (the streaming path)."""
    from ltfed.contract import history_windows

    hist = model.history_len
    pooled = history_windows(tokens[:, :, 0], hist).flatten(0, 1)
    mask = history_windows(valid, hist).flatten(0, 1)
    history = history_windows(model.standardise(steering) * valid, hist).flatten(0, 1)
    out = model.head(tokens[:, hist:].flatten(0, 1), pooled, history, mask)
    return model.to_radians(out).view(tokens.shape[0], -1)


@pytest.mark.parametrize("lag_embedding", ["before_activation", "after_activation"])
def test_each_frame_projected_once_per_run_equals_projecting_every_slot(tiny_model_config, lag_embedding):
    """With the lag added after the activation, a batch of runs projects each frame once and windows the
    projections; the predictions are the per-target ones (as a vehicle streams), padding and episode starts
    included. Before the activation there is nothing to share and both paths are the same code."""
    model = _perturbed(_options(tiny_model_config, lag_embedding=lag_embedding))
    assert model.fusion.shares_frames == (lag_embedding == "after_activation")
    tokens, steering, valid = _runs(model)
    with torch.no_grad():
        torch.testing.assert_close(model.forward_tokens(tokens, steering, valid),
                                   _per_target(model, tokens, steering, valid), rtol=1e-5, atol=1e-6)


def test_the_lag_embedding_enters_before_or_after_the_activation(tiny_model_config):
    before = _options(tiny_model_config, lag_embedding="before_activation", frame_tokens="per_step")
    after = _options(tiny_model_config, lag_embedding="after_activation", frame_tokens="per_step")
    after.load_state_dict(before.state_dict())
    with torch.no_grad():
        before.fusion.lag_embedding["frames"].normal_()
        after.fusion.lag_embedding["frames"].copy_(before.fusion.lag_embedding["frames"])
    tokens, pooled, steering, mask = _head_inputs(before)
    fusion = after.fusion
    linear = fusion.embed["frames"](pooled)
    lag = fusion.lag_embedding["frames"]
    torch.testing.assert_close(before.fusion.embed_modalities(pooled, steering, tokens)["frames"],
                               torch.relu(linear + lag))
    torch.testing.assert_close(fusion.embed_modalities(pooled, steering, tokens)["frames"], torch.relu(linear) + lag)
    assert not after.fusion.shares_frames or after.fusion.config.frame_tokens == "per_step"
    vector = _options(tiny_model_config, lag_embedding="after_activation", frame_tokens="vector")
    assert not vector.fusion.shares_frames  # one element holds every frame: no slot to share
    with pytest.raises(ConfigError, match="model.fusion.lag_embedding"):
        LTTDConfig(hidden_dim=32, slices=4, lag_embedding="inside")


def test_shared_frame_projections_train_every_parameter_of_the_frames(tiny_model_config):
    model = _perturbed(_options(tiny_model_config, lag_embedding="after_activation")).train()
    tokens, steering, valid = _runs(model)
    model.forward_tokens(tokens, steering, valid).pow(2).sum().backward()
    fusion = model.fusion
    for parameter in (fusion.embed["frames"].weight, fusion.lag_embedding["frames"],
                      fusion.attention_proj["frames"].weight, fusion.joint_proj["frames"].weight,
                      fusion.joint_proj["frames"].bias):
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0


@pytest.mark.parametrize("steering_tokens", ["vector", "per_step"])
def test_own_from_measured_makes_an_own_history_read_as_a_measured_one(tiny_model_config, recording_factory,
                                                                       steering_tokens):
    """A behaviour-cloned LTTD with provenance bits never saw its own history: before DAgger it reads one as it
    reads a measured one, so it drives as behaviour cloning taught it (untouched it drives like a constant)."""
    recording = _smooth_recording(recording_factory)
    lttd = _with_statistics(_lttd(tiny_model_config, "ar", history_provenance=True, steering_tokens=steering_tokens),
                            recording)
    fit_closed_form(lttd, [recording])
    with torch.no_grad():  # a fusion output that behaviour cloning moved away from zero
        torch.nn.init.normal_(lttd.output[-1].weight, std=0.1)
    measured = predict(lttd, recording)
    closed_before = predict(lttd, recording, history_mode="closed_loop")
    lttd.own_from_measured()
    np.testing.assert_allclose(predict(lttd, recording), measured, rtol=0, atol=1e-7)  # measured: unchanged
    closed_after = predict(lttd, recording, history_mode="closed_loop")
    assert not np.allclose(closed_after, closed_before, atol=1e-6)  # it no longer falls back to the mean
    # its closed loop is its measured-history rule fed its own predictions: each step's prediction equals what
    # it predicts with those same angles marked measured
    own = torch.ones(1, tiny_model_config.history_len, dtype=torch.bool)
    history = torch.linspace(-0.5, 0.5, tiny_model_config.history_len)[None]
    valid = torch.ones_like(own)
    tokens, _ = lttd.encode(torch.rand(1, 3, 16, 32))
    pooled = torch.rand(1, tiny_model_config.history_len, lttd.backbone.out_dim)
    with torch.no_grad():
        as_own = lttd.head(tokens, pooled, history, valid, own)
        as_measured = lttd.head(tokens, pooled, history, valid, torch.zeros_like(own))
    torch.testing.assert_close(as_own, as_measured)
