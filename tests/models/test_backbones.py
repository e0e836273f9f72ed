"""Backbones: shapes, gradients, freezing, weight files, config errors, MobileNetV2 architecture."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from ltfed.errors import CheckpointError, ConfigError
from ltfed.models.backbones import (
    BACKBONES,
    Backbone,
    BackboneConfig,
    build_backbone,
    load_backbone_weights,
)

NAMES = sorted(BACKBONES)
# Small knobs keep the tests fast; shapes/semantics do not depend on them.
SMALL = dict(cnn_channels=(8, 12, 16, 16), vit_depth=2, vit_width=32, vit_heads=4)
# (rows, cols) of the spatial-token grid for 48x96 and 64x128 inputs.
GRIDS = {
    "compact_cnn": {(48, 96): (3, 6), (64, 128): (4, 8)},
    "vit": {(48, 96): (6, 12), (64, 128): (8, 16)},
    "mobilenet_v2": {(48, 96): (2, 3), (64, 128): (2, 4)},
    "resnet8": {(48, 96): (2, 3), (64, 128): (2, 4)},
    "fadnet": {(48, 96): (1, 3), (64, 128): (1, 3)},  # one token per residual block, not spatial cells
}



def make(name: str, **overrides) -> Backbone:
    torch.manual_seed(0)
    small = {} if name == "mobilenet_v2" else SMALL
    return build_backbone(BackboneConfig(name=name, **{**small, **overrides}))


def images(n: int = 2, height: int = 48, width: int = 96) -> torch.Tensor:
    return torch.rand(n, 3, height, width, generator=torch.Generator().manual_seed(1))


def trainable(module: torch.nn.Module) -> list[torch.nn.Parameter]:
    return [p for p in module.parameters() if p.requires_grad]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("size", [(48, 96), (64, 128)])
def test_output_shapes_and_pooled_is_global_token(name: str, size: tuple[int, int]) -> None:
    backbone = make(name, embed_dim=24, image_height=size[0], image_width=size[1])
    rows, cols = GRIDS[name][size]
    assert backbone.grid == (rows, cols)
    assert backbone.n_tokens == 1 + rows * cols
    assert backbone.out_dim == 24
    tokens, pooled = backbone(images(3, *size))
    assert tokens.shape == (3, backbone.n_tokens, 24)
    assert pooled.shape == (3, 24)
    assert torch.equal(pooled, tokens[:, 0])
    assert torch.isfinite(tokens).all()


@pytest.mark.parametrize("name", NAMES)
def test_default_embed_dim_and_knobs(name: str) -> None:
    config = BackboneConfig(name=name)
    assert config.embed_dim == 64 and (config.image_height, config.image_width) == (48, 96)
    if name != "mobilenet_v2":  # the full-width MobileNetV2 is covered elsewhere
        backbone = build_backbone(config)
        tokens, _ = backbone(images())
        assert tokens.shape == (2, {"compact_cnn": 19, "vit": 73, "resnet8": 7, "fadnet": 4}[name], 64)


@pytest.mark.parametrize("name", NAMES)
def test_backward_reaches_every_trainable_parameter(name: str) -> None:
    backbone = make(name)
    backbone.train()
    tokens, pooled = backbone(images(4))
    (tokens.square().mean() + pooled.mean()).backward()
    params = dict(backbone.named_parameters())
    assert all(p.requires_grad for p in params.values())
    no_grad = [n for n, p in params.items() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not no_grad
    zero = [n for n, p in params.items() if p.grad.abs().sum() == 0]
    assert not zero


@pytest.mark.parametrize("name", NAMES)
def test_frozen_has_no_trainable_params_and_stays_in_eval(name: str) -> None:
    backbone = make(name, frozen=True)
    assert trainable(backbone) == []
    parent = torch.nn.Sequential(backbone)
    parent.train()
    assert not any(m.training for m in backbone.modules())
    x = images()
    tokens, _ = backbone(x)
    assert not tokens.requires_grad
    # BN statistics do not move in a training-mode forward.
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    backbone(x)
    assert all(torch.equal(before[k], v) for k, v in backbone.state_dict().items())


@pytest.mark.parametrize("name", NAMES)
def test_frozen_with_train_projection_trains_only_the_head(name: str) -> None:
    backbone = make(name, frozen=True, train_projection=True)
    head_params = set(map(id, backbone.head.parameters()))
    assert {id(p) for p in trainable(backbone)} == head_params
    backbone.train()
    assert not any(m.training for m in backbone.features.modules())
    assert backbone.head.training
    tokens, _ = backbone(images())
    tokens.square().mean().backward()
    assert all(p.grad is not None for p in backbone.head.parameters())
    assert all(p.grad is None for p in backbone.features.parameters())


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_weights_round_trip(name: str, suffix: str, tmp_path: Path) -> None:
    source = make(name)
    source.train()
    source(images(4))  # move BN running statistics away from their initial values
    source.eval()
    path = tmp_path / f"backbone{suffix}"
    state = {k: v.contiguous() for k, v in source.state_dict().items()}
    save_file(state, str(path)) if suffix == ".safetensors" else torch.save(state, path)

    torch.manual_seed(123)
    fresh = build_backbone(replace(source.config))
    x = images(2)
    assert not torch.allclose(fresh.eval()(x)[0], source(x)[0])
    load_backbone_weights(fresh, path)
    assert torch.equal(fresh.eval()(x)[0], source(x)[0])

    # Frozen parameters may take a different (equally exact) CPU kernel: compare to float tolerance.
    via_config = build_backbone(replace(source.config, weights=str(path), frozen=True))
    torch.testing.assert_close(via_config(x)[0], source(x)[0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_mismatched_weights_name_the_missing_keys(name: str, tmp_path: Path) -> None:
    state = make(name).state_dict()
    # num_batches_tracked may be absent from a weights file by design: drop real tensors
    dropped = sorted(k for k in state if k.startswith("features.") and not k.endswith(".num_batches_tracked"))[:2]
    for key in dropped:
        del state[key]
    state["features.not_a_layer.weight"] = torch.zeros(1)
    path = tmp_path / "bad.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    with pytest.raises(CheckpointError) as info:
        load_backbone_weights(make(name), path)
    message = str(info.value)
    assert "missing keys" in message and all(key in message for key in dropped)
    assert "unexpected keys" in message and "features.not_a_layer.weight" in message


def test_shape_mismatch_and_unreadable_files(tmp_path: Path) -> None:
    backbone = make("compact_cnn")
    other = make("compact_cnn", embed_dim=32)
    path = tmp_path / "other.pt"
    torch.save(other.state_dict(), path)
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_backbone_weights(backbone, path)
    with pytest.raises(CheckpointError, match="not found"):
        load_backbone_weights(backbone, tmp_path / "absent.pt")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_backbone_weights(backbone, junk)
    with pytest.raises(CheckpointError, match="unsupported"):
        (tmp_path / "w.npz").write_bytes(b"")
        load_backbone_weights(backbone, tmp_path / "w.npz")


def test_native_only_weights_leave_the_head_untouched(tmp_path: Path) -> None:
    source, target = make("compact_cnn"), make("compact_cnn", embed_dim=64)
    head_before = {k: v.clone() for k, v in target.head.state_dict().items()}
    path = tmp_path / "native.pt"
    torch.save(source.features.state_dict(), path)  # keys without the `features.` prefix
    load_backbone_weights(target, path)
    for key, value in source.features.state_dict().items():
        assert torch.equal(target.features.state_dict()[key], value)
    assert all(torch.equal(head_before[k], v) for k, v in target.head.state_dict().items())


def test_unknown_name_lists_valid_names() -> None:
    with pytest.raises(ConfigError) as info:
        build_backbone(BackboneConfig(name="resnet_9000"))
    assert all(name in str(info.value) for name in BACKBONES)


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(image_height=50), "image_height"),
        (dict(image_width=100), "image_width"),
        (dict(vit_width=30, vit_heads=4), "vit_width"),
    ],
)
def test_vit_rejects_incompatible_sizes(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        build_backbone(BackboneConfig(name="vit", **overrides))


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(embed_dim=0), "embed_dim"),
        (dict(frozen="yes"), "frozen"),
        (dict(cnn_channels=()), "cnn_channels"),
        (dict(mobilenet_width_mult=-1.0), "mobilenet_width_mult"),
        (dict(image_height=2.5), "image_height"),
    ],
)
def test_config_validation(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        BackboneConfig(**overrides)


def test_config_accepts_lists_from_config_files() -> None:
    assert BackboneConfig(cnn_channels=[8, 16]).cnn_channels == (8, 16)


def test_wrong_image_shape_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="48, 96"):
        make("compact_cnn")(images(1, 64, 128))


def test_mobilenet_v2_matches_torchvision_architecture() -> None:
    backbone = make("mobilenet_v2")
    n_features = sum(p.numel() for p in backbone.features.parameters())
    assert n_features == 2_223_872  # torchvision mobilenet_v2().features
    # torchvision's classifier is Dropout + Linear(1280, 1000): 3,504,872 in all.
    assert n_features + 1280 * 1000 + 1000 == 3_504_872
    keys = backbone.state_dict().keys()
    for key in (
        "features.0.0.weight",
        "features.0.1.running_var",
        "features.1.conv.0.0.weight",  # t=1 block: depthwise ConvBNReLU6 ...
        "features.1.conv.1.weight",  # ... 1x1 linear conv ...
        "features.1.conv.2.weight",  # ... BN
        "features.2.conv.0.0.weight",  # t=6 block: expand, depthwise, 1x1, BN
        "features.2.conv.1.0.weight",
        "features.2.conv.2.weight",
        "features.2.conv.3.running_mean",
        "features.17.conv.3.weight",
        "features.18.0.weight",
    ):
        assert key in keys
    assert backbone.features[18][0].out_channels == 1280
    assert len(backbone.features) == 19
    assert tuple(backbone.features[0][0].weight.shape) == (32, 3, 3, 3)
    assert not any(k.startswith("features.19") for k in keys)


def test_mobilenet_v2_loads_a_torchvision_style_state_dict(tmp_path: Path) -> None:
    source = make("mobilenet_v2")
    state = {k: v for k, v in source.features.state_dict().items()}
    tv_state = {f"features.{k}": v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    tv_state["classifier.1.weight"] = torch.zeros(1000, 1280)
    tv_state["classifier.1.bias"] = torch.zeros(1000)
    path = tmp_path / "mobilenet_v2_imagenet.pth"
    torch.save(tv_state, path)
    backbone = build_backbone(BackboneConfig(name="mobilenet_v2", weights=str(path), frozen=True))
    loaded = backbone.features.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items() if "num_batches" not in k)
    assert trainable(backbone) == []


def test_mobilenet_v2_width_multiplier() -> None:
    backbone = make("mobilenet_v2", mobilenet_width_mult=0.5)
    assert backbone.features[0][0].out_channels == 16
    assert backbone.features[18][0].out_channels == 1280  # last conv never narrows below 1280
    tokens, pooled = backbone(images())
    assert tokens.shape == (2, 7, 64) and torch.equal(pooled, tokens[:, 0])


def test_group_norm_compact_cnn_has_no_running_statistics():
    """cnn_norm="group": nothing silo-specific to average in federated learning."""
    backbone = build_backbone(BackboneConfig(cnn_norm="group"))
    assert not any("running" in name for name, _ in backbone.named_buffers())
    tokens, pooled = backbone(torch.rand(2, 3, 48, 96))
    assert tokens.shape == (2, backbone.n_tokens, 64) and torch.isfinite(tokens).all()
    with pytest.raises(ConfigError, match="cnn_norm"):
        BackboneConfig(cnn_norm="layer")


def test_a_large_batch_runs_in_chunks_of_bounded_activation_in_eval_mode_only(monkeypatch) -> None:
    from ltfed.models import backbones

    net = build_backbone(BackboneConfig(name="compact_cnn"))
    assert net.chunk_frames == backbones.CHUNK_ACTIVATION_BYTES // backbones.largest_activation_bytes(
        net.features, net.image_size)
    assert backbones.largest_activation_bytes(net.features, net.image_size) == 24 * 24 * 48 * 4  # the first block
    images = torch.rand(10, 3, *net.image_size)
    net.eval()
    whole = net(images)[0]
    net.chunk_frames = 3
    calls = []
    monkeypatch.setattr(net, "_tokens", lambda part, real=net._tokens: calls.append(len(part)) or real(part))
    torch.testing.assert_close(net(images)[0], whole, rtol=1e-5, atol=1e-6)
    assert calls == [3, 3, 3, 1]
    calls.clear()
    net.train()  # BatchNorm's batch statistics: one pass over the whole batch
    net(images)
    assert calls == [10]
