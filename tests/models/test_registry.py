"""Every registered model (tiny sizes): builds, trains or fits, round-trips, streams, federates;
plus what each baseline is supposed to do (DroNet's block structure, FADNet's head, the full
fusion's parameter count, the GRU's masking, the trivial baselines' exact predictions)."""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from ltfed.data.windows import RunBatch
from tiny import TINY_MODEL, TINY_WORLD

from ltfed.checkpoint import load_model, save_model
from ltfed.config import from_dict, to_dict
from ltfed.deploy.streaming import StreamingPredictor
from ltfed.errors import ConfigError
from ltfed.models import FIXED_BACKBONES, MODELS, ModelConfig, build
from ltfed.models.backbones import BackboneConfig, ResNetTrunk, build_backbone
from ltfed.models.baselines import FullFusionConfig
from ltfed.models.layers import FullInteraction, PreActResidualBlock
from ltfed.models.lttd import full_interaction_parameters
from ltfed.train.evaluate import predict
from ltfed.train.loop import TrainConfig, train_model

NAMES = sorted(MODELS)
TRAIN = TrainConfig(epochs=1, runs_per_batch=2, targets_per_run=8, warmup_steps=0, augment_shift_px=0)


def runs_batch(model, runs: int = 3, targets: int = 4, seed: int = 0):
    """images (runs, H + targets, 3, 16, 32), steering (rad) and valid with padding in the first run."""
    g = torch.Generator().manual_seed(seed)
    length = model.history_len + targets
    images = torch.rand(runs, length, 3, 16, 32, generator=g)
    steering = 0.2 * torch.randn(runs, length, generator=g)
    valid = torch.ones(runs, length, dtype=torch.bool)
    valid[0, :2] = False  # an episode that starts inside the history window
    return images * valid[..., None, None, None], steering * valid, valid


# --------------------------------------------------------------------------------------- every model


@pytest.mark.parametrize("name", NAMES)
def test_forward_shape_finite_and_backward_reaches_every_trainable_parameter(model_factory, name):
    model = model_factory(name).train()
    images, steering, valid = runs_batch(model)

    # one run rolled out (its own predictions as history), so weights that read only own history are reached too
    batch = RunBatch(images if model.uses_images else None, steering, valid, model.history_len,
                     rollout=torch.tensor([True, False, False]))
    pred = model.forward_batch(batch)

    assert pred.shape == (3, 4) and torch.isfinite(pred).all()
    trainable = [(k, p) for k, p in model.named_parameters() if p.requires_grad]
    if model.fitted_in_closed_form:
        assert not trainable and not pred.requires_grad  # nothing for gradient descent to do
        return
    assert trainable
    model.standardise(pred).pow(2).mean().backward()
    for key, p in trainable:
        assert p.grad is not None and torch.isfinite(p.grad).all(), key
    assert all(p.grad.abs().sum() > 0 for k, p in trainable if not k.startswith("backbone.")), \
        [k for k, p in trainable if not k.startswith("backbone.") and p.grad.abs().sum() == 0]


@pytest.mark.parametrize("name", NAMES)
def test_train_save_load_and_stream(model_factory, tiny_model_config, recording_factory, tmp_path, name):
    """train_model (or the closed-form fit) -> checkpoint -> identical predictions; streaming = batch."""
    train, test = recording_factory([20, 20], seed=1), recording_factory([9, 6], seed=2)
    model = model_factory(name)
    result = train_model(model, train, test, TRAIN, progress=False)
    assert math.isfinite(result.history[-1]["val_rmse"])
    config = replace(tiny_model_config, name=name)

    save_model(model, config, tmp_path / name)
    loaded, loaded_config, _ = load_model(tmp_path / name)

    assert loaded_config == config
    for mode in ("ground_truth", "closed_loop"):
        np.testing.assert_array_equal(predict(loaded, test, history_mode=mode), predict(model, test, history_mode=mode))
    stream = StreamingPredictor(loaded)
    streamed = []
    for a, b in test.episode_bounds():
        stream.reset()
        streamed += [stream.step(test.frames[t], previous_steering_rad=float(test.steering_rad[t - 1]) if t > a
                                 else None) for t in range(a, b)]
    np.testing.assert_allclose(streamed, predict(model, test), rtol=1e-5, atol=1e-6)


def test_an_unknown_model_name_lists_the_valid_ones():
    with pytest.raises(ConfigError) as error:
        ModelConfig(name="resnet50")
    assert all(name in str(error.value) for name in NAMES)


@pytest.mark.parametrize("name, backbone", sorted(FIXED_BACKBONES.items()))
def test_models_with_a_fixed_backbone_record_it_in_their_config(name, backbone):
    config = ModelConfig(name=name, backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=8))
    assert config.backbone.name == backbone and config.backbone.embed_dim == 8
    assert from_dict(ModelConfig, to_dict(config)) == config
    assert replace(ModelConfig(), name=name).backbone.name == backbone  # also when a run switches models


# ------------------------------------------------------------------------------------ single frame


def test_resnet8_has_dronets_structure_and_parameter_count_at_dronets_input_size():
    """Loquercio et al. 2018: 200x200 input, conv5x5/2 + max-pool, three residual blocks of 32/64/128
    channels (stride 2, 1x1 shortcut), a 128x7x7 = 6272 final map, "3.2e5 parameters" in total."""
    backbone = build_backbone(BackboneConfig(name="resnet8", image_height=200, image_width=200))
    trunk = backbone.features
    assert isinstance(trunk, ResNetTrunk) and trunk.stem.kernel_size == (5, 5) and trunk.stem.stride == (2, 2)
    blocks = list(trunk.blocks)
    assert len(blocks) == 3 and all(isinstance(b, PreActResidualBlock) for b in blocks)
    assert [b.shortcut.out_channels for b in blocks] == [32, 64, 128]
    assert all(b.shortcut.kernel_size == (1, 1) and b.shortcut.stride == (2, 2) for b in blocks)
    with torch.no_grad():
        final = trunk(torch.rand(1, 3, 200, 200))
    assert final.shape == (1, 128, 7, 7) and final[0].numel() == 6272
    assert backbone.grid == (7, 7) and backbone.n_tokens == 50
    dronet_grayscale_trunk = 308_384  # stem 832 + blocks 19,680 + 57,728 + 230,144
    rgb_stem_extra = 2 * 5 * 5 * 32
    assert sum(p.numel() for p in trunk.parameters()) == dronet_grayscale_trunk + rgb_stem_extra
    assert dronet_grayscale_trunk + 2 * (6272 + 1) == 320_930  # + steering and collision heads ≈ 3.2e5


def test_dronet_and_mobilenet_are_the_single_frame_head_on_their_backbones(tiny_model_config):
    for name, backbone in (("dronet", "resnet8"), ("mobilenet", "mobilenet_v2")):
        torch.manual_seed(0)
        model = build(replace(tiny_model_config, name=name))
        torch.manual_seed(0)
        same = build(replace(tiny_model_config, name="single_frame",
                             backbone=replace(tiny_model_config.backbone, name=backbone)))
        assert type(model) is type(same) and model.state_dict().keys() == same.state_dict().keys()
        assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), same.state_dict().values()))


def test_fadnet_steers_by_the_mean_of_resblock_feature_times_accumulated_support(model_factory):
    model = model_factory("fadnet")
    images = torch.rand(4, 3, 16, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.accumulation.weight.copy_(torch.tensor([0.5, -1.0, 2.0]))
        tokens, _ = model.encode(images)
        out = model.head(tokens, None, torch.zeros(4, 3), torch.ones(4, 3, dtype=torch.bool))
    assert tokens.shape[1] == 1 + 3  # f_s and one support feature per residual block
    f_s, f = tokens[:, 0], tokens[:, 1:]
    expected = (f_s * (0.5 * f[:, 0] - 1.0 * f[:, 1] + 2.0 * f[:, 2])).mean(dim=1)
    torch.testing.assert_close(out, expected)
    assert sum(p.numel() for p in model.accumulation.parameters()) == 3


def test_fadnets_input_normalisation_makes_it_blind_to_exposure(model_factory):
    """The input layer normalisation: a silo whose camera is darker (a * image + b) gets the same steering."""
    model = model_factory("fadnet")
    images = torch.rand(4, 3, 16, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        bright, dark = (model.head(model.encode(x)[0], None, torch.zeros(4, 3), torch.ones(4, 3, dtype=torch.bool))
                        for x in (images, 0.4 * images + 0.1))
    torch.testing.assert_close(bright, dark, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------- full fusion


@pytest.mark.parametrize("inputs", ["all", "image+frames", "image+steering"])
def test_full_fusion_parameter_count_equals_its_formula(tiny_model_config, inputs):
    config = replace(tiny_model_config, name="full_fusion",
                     full_fusion=FullFusionConfig(inputs=inputs, frames_dim=4, steering_dim=3, image_dim=6,
                                                  joint_dim=16))
    model = build(config)
    d, n_tokens, hist = model.backbone.out_dim, model.backbone.n_tokens, config.history_len
    sizes = {"frames": hist * d, "steering": hist, "image": n_tokens * d}
    widths = {"frames": 4, "steering": 3, "image": 6}
    used = {"all": ("frames", "steering", "image"), "image+frames": ("frames", "image"),
            "image+steering": ("steering", "image")}[inputs]
    projections = sum(sizes[m] * widths[m] + widths[m] for m in used)
    tensor = math.prod(widths[m] + 1 for m in used) * 16
    head = 2 * 16 + 16 + 1  # LayerNorm + linear
    report = model.parameter_report()
    assert report["interaction"] == tensor
    assert report["fusion"] == projections + tensor + head
    assert report["trainable"] == model.count_parameters() == (
        projections + tensor + head + sum(p.numel() for p in model.backbone.parameters()))
    assert report["full_interaction"] == full_interaction_parameters(
        frame_dim=d, token_dim=d, n_tokens=n_tokens, history_len=hist, joint_dim=16, inputs=inputs)
    assert model.uses_history_frames == ("frames" in used) and model.uses_history_steering == ("steering" in used)


def test_full_interaction_is_the_explicit_multilinear_sum_over_augmented_inputs():
    torch.manual_seed(0)
    layer = FullInteraction((3, 2, 4), 5)
    a, b, c = torch.randn(6, 3), torch.randn(6, 2), torch.randn(6, 4)
    one = torch.ones(6, 1)
    explicit = torch.einsum("ni,nj,nk,ijkd->nd", torch.cat([a, one], 1), torch.cat([b, one], 1),
                            torch.cat([c, one], 1), layer.tensor)
    torch.testing.assert_close(layer([a, b, c]), explicit)
    assert layer.tensor.numel() == FullInteraction.parameter_count((3, 2, 4), 5) == 4 * 3 * 5 * 5
    bilinear = FullInteraction((3, 4), 5)
    torch.testing.assert_close(bilinear([a, c]), torch.einsum("ni,nk,ikd->nd", torch.cat([a, one], 1),
                                                              torch.cat([c, one], 1), bilinear.tensor))


# ------------------------------------------------------------------------------ temporal: simple


def head_inputs(model, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(batch, model.backbone.n_tokens, model.backbone.out_dim, generator=g)
    frames = torch.randn(batch, model.history_len, model.backbone.out_dim, generator=g)
    steering = torch.randn(batch, model.history_len, generator=g)
    mask = torch.ones(batch, model.history_len, dtype=torch.bool)
    mask[:, 0] = False  # the oldest slot is padding
    return tokens, frames, steering, mask


@pytest.mark.parametrize("name", ["gru", "concat_mlp", "full_fusion"])
def test_temporal_heads_read_real_history_and_ignore_padded_history(model_factory, name):
    model = model_factory(name)
    tokens, frames, steering, mask = head_inputs(model)
    with torch.no_grad():
        base = model.head(tokens, frames, steering, mask)
        padded_changed = model.head(tokens, frames + 5.0 * ~mask[..., None], steering + 3.0 * ~mask, mask)
        steering_changed = model.head(tokens, frames, steering + 1.0 * mask, mask)
        frames_changed = model.head(tokens, frames + 1.0 * mask[..., None], steering, mask)
    torch.testing.assert_close(padded_changed, base, rtol=0, atol=0)
    assert not torch.allclose(steering_changed, base, atol=1e-5)
    assert not torch.allclose(frames_changed, base, atol=1e-5)


def test_gru_skips_padded_steps_entirely(model_factory):
    """A padded step leaves the GRU state as it was: with no history at all the state is the initial one."""
    model = model_factory("gru")
    tokens, frames, steering, _ = head_inputs(model)
    none = torch.zeros(2, model.history_len, dtype=torch.bool)
    with torch.no_grad():
        state = model.gru(torch.cat([frames, steering[..., None]], -1), none)
        a = model.head(tokens, frames, steering, none)
        b = model.head(tokens, torch.randn_like(frames), torch.randn_like(steering), none)
    assert torch.equal(state, torch.zeros_like(state))
    torch.testing.assert_close(a, b, rtol=0, atol=0)


# ------------------------------------------------------------------------------------------ trivial


def test_previous_steering_returns_exactly_the_previous_value(model_factory, tiny_recording):
    model = model_factory("previous_steering")
    truth = tiny_recording.steering_rad
    pred = predict(model, tiny_recording)
    for a, b in tiny_recording.episode_bounds():
        assert pred[a] == pytest.approx(float(model.steering_mean), abs=1e-7)  # no previous frame yet
        np.testing.assert_allclose(pred[a + 1:b], truth[a:b - 1], rtol=0, atol=1e-7)
    np.testing.assert_allclose(predict(model, tiny_recording, history_mode="closed_loop"),
                               float(model.steering_mean), rtol=0, atol=1e-7)  # it repeats its own first guess


def test_constant_returns_the_training_mean(model_factory, recording_factory, tiny_recording):
    train = recording_factory([15, 10], seed=3)
    model = model_factory("constant")
    train_model(model, train, None, TRAIN, progress=False)
    for mode in ("ground_truth", "closed_loop"):
        np.testing.assert_allclose(predict(model, tiny_recording, history_mode=mode), np.mean(train.steering_rad),
                                   rtol=0, atol=1e-7)


# ------------------------------------------------------------------------------------------ federated


def test_every_trained_model_federates_and_both_engines_agree(tiny_model_config, recording_factory):
    """2 silos, 1 round of DFL on cached features of a frozen backbone: the batched (vmap) engine gives the
    loop engine's parameters for every gradient-trained model (the GRU included)."""
    from ltfed.data.features import encode_recording
    from ltfed.federated.config import FederationConfig, MonitorConfig
    from ltfed.federated.engines import resolve_engine
    from ltfed.federated.rounds import Mixing
    from ltfed.federated.simulator import run_federation

    silos = [recording_factory([12, 10], seed=s) for s in range(2)]
    train = replace(TRAIN, optimizer="adam", lr=1e-2, augment_flip=False)
    for name in NAMES:
        config = replace(tiny_model_config, name=name, backbone=replace(tiny_model_config.backbone, frozen=True),
                         fusion=replace(tiny_model_config.fusion, dropout=0.0))
        torch.manual_seed(0)
        template = build(config)
        if template.fitted_in_closed_form:
            continue  # fitted, not federated (the pipeline fits them in every scenario: see the CLI test)
        assert resolve_engine(FederationConfig(), template) == "batched", name
        features = [encode_recording(template, s) for s in silos] if template.uses_images else None
        finals = {}
        for engine in ("loop", "batched"):
            fed = FederationConfig(scenario="dfl", rounds=1, local_steps=2, engine=engine,
                                   monitor=MonitorConfig(checkpoint_every=0))
            model = run_federation(copy.deepcopy(template), silos, silos[1], fed, train,
                                   mixing=Mixing(matrix=torch.full((2, 2), 0.5)), features=features, progress=False)
            finals[engine] = model.state_dict()
        for key in finals["loop"]:
            torch.testing.assert_close(finals["batched"][key], finals["loop"][key], rtol=1e-4, atol=1e-5,
                                       msg=f"{name}: {key}")
        moved = [k for k, p in template.named_parameters() if p.requires_grad
                 and not torch.equal(finals["loop"][k], template.state_dict()[k])]
        assert moved, name


@pytest.mark.slow
def test_every_model_trains_in_one_federated_cli_run(model_factory, tmp_path):
    """`ltfed train --scenario sfl` over every registered model, 2 silos, 1 round: trained models are
    federated, closed-form ones fitted, all evaluated and saved."""
    from ltfed.cli import main

    args = ["train", *TINY_WORLD, *TINY_MODEL, "--set", "model.backbone.resnet_channels=[8, 8, 16]",
            "--set", "model.backbone.mobilenet_width_mult=0.25", "--set", "model.full_fusion.joint_dim=16",
            "--set", "data.world.n_episodes=8", "--set", "train.runs_per_batch=2", "--set", "train.targets_per_run=8",
            "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path), "--name", "all",
            "--models", ",".join(NAMES), "--scenario", "sfl", "--topology", "synthetic:2", "--rounds", "1",
            "--local-steps", "1", "--no-progress"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(args) == 0
    results = {r["model"]: r for r in json.loads((tmp_path / "all" / "results.json").read_text())}
    assert sorted(results) == NAMES
    for name, row in results.items():
        assert math.isfinite(row["test_ground_truth"]["rmse"]) and (tmp_path / "all" / f"{name}.safetensors").is_file()
        assert row["scenario"] == ("closed form" if model_factory(name).fitted_in_closed_form else "sfl"), name
