"""Steering models behind one factory: `build(ModelConfig(name=...))`.

Registered names (`MODELS`):

    lttd               the paper's model: backbone + LTTD fusion (`model.fusion`)
    single_frame       current frame only: `model.backbone` tokens -> MLP (`model.head_hidden_dim`)
    dronet             single_frame on the `resnet8` backbone (DroNet-like ResNet-8)
    mobilenet          single_frame on the `mobilenet_v2` backbone (the paper's "MobileNet")
    fadnet             FADNet-like: the `fadnet` backbone + accumulation/aggregation head
    full_fusion        HPO-like fully parameterised multilinear fusion (`model.full_fusion`)
    concat_mlp         concatenated current tokens, previous pooled frames, previous steering -> MLP
    gru                GRU over (previous frame, previous steering), joined with the current frame
    constant           the training mean (closed form)
    previous_steering  the previous steering angle (closed form)
    steering_ar        linear autoregression on the previous steering angles (closed form)

Design: two factories, one per family. Image networks are backbones (`ltfed.models.backbones`,
picked by `model.backbone.name`); steering models are the heads over them (this registry).
A single-frame CNN from the literature is a backbone plus a head, so `dronet`, `mobilenet` and
`fadnet` are registered names whose backbone is fixed (`FIXED_BACKBONES`): `ModelConfig` sets
`backbone.name` to it, so a saved config says what was built, while the other backbone fields
(image size, width, freezing, normalisation) still apply. The same trunks serve every other
model too (e.g. `lttd` with `backbone.name = "resnet8"`). Config dataclasses, one per concern:
`BackboneConfig` (the image network), `LTTDConfig` (`lttd`'s fusion), `FullFusionConfig`
(`full_fusion`); the simple heads (`single_frame`, `dronet`, `mobilenet`, `concat_mlp`, `gru`)
share `head_hidden_dim`, and every trained head takes its dropout from `fusion.dropout`.
Closed-form models (`fitted_in_closed_form`) have no trainable parameter; `ltfed.train.loop`
fits them in one call instead of training them, in every scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

from ltfed.checks import check_at_least, check_choice
from ltfed.models.backbones import BackboneConfig, build_backbone
from ltfed.models.baselines import (ConcatMLPModel, ConstantModel, FADNetModel, FullFusionConfig, FullFusionModel,
                                    HistoryGRUModel, PreviousSteeringModel, SingleFrameModel,
                                    SteeringAutoregression)
from ltfed.models.lttd import LTTDConfig
from ltfed.models.steering import LTTDModel, SteeringModel

# models that are a fixed backbone plus a head: the backbone they always build
FIXED_BACKBONES: dict[str, str] = {"dronet": "resnet8", "mobilenet": "mobilenet_v2", "fadnet": "fadnet"}


@dataclass(frozen=True)
class ModelConfig:
    """Which model, and its parts. `fusion` is read by `lttd` (its `dropout` by every trained head),
    `full_fusion` by `full_fusion`, `head_hidden_dim` by `single_frame`, `dronet`, `mobilenet`,
    `concat_mlp` and `gru`. For `dronet`, `mobilenet` and `fadnet`, `backbone.name` is set to
    their fixed backbone (`FIXED_BACKBONES`)."""

    name: str = "lttd"  # the model (`ltfed.models.MODELS`): lttd | the baselines
    history_len: int = 5  # previous frames and steering angles the model reads (the paper's n)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    fusion: LTTDConfig = field(default_factory=LTTDConfig)
    head_hidden_dim: int = 128  # hidden width of single_frame's, dronet's, mobilenet's, concat_mlp's, gru's heads
    full_fusion: FullFusionConfig = field(default_factory=FullFusionConfig)

    def __post_init__(self) -> None:
        check_choice("model.name", self.name, sorted(MODELS))
        check_at_least("model.history_len", self.history_len, 1)
        check_at_least("model.head_hidden_dim", self.head_hidden_dim, 1)
        fixed = FIXED_BACKBONES.get(self.name)
        if fixed is not None and self.backbone.name != fixed:
            object.__setattr__(self, "backbone", replace(self.backbone, name=fixed))


def _lttd(config: ModelConfig) -> SteeringModel:
    return LTTDModel(backbone=build_backbone(config.backbone), fusion=config.fusion, history_len=config.history_len)


def _single_frame(config: ModelConfig) -> SteeringModel:
    return SingleFrameModel(backbone=build_backbone(config.backbone), history_len=config.history_len,
                            hidden_dim=config.head_hidden_dim, dropout=config.fusion.dropout)


def _fadnet(config: ModelConfig) -> SteeringModel:
    return FADNetModel(backbone=build_backbone(config.backbone), history_len=config.history_len,
                       dropout=config.fusion.dropout)


def _full_fusion(config: ModelConfig) -> SteeringModel:
    return FullFusionModel(backbone=build_backbone(config.backbone), config=config.full_fusion,
                           history_len=config.history_len, dropout=config.fusion.dropout)


def _concat_mlp(config: ModelConfig) -> SteeringModel:
    return ConcatMLPModel(backbone=build_backbone(config.backbone), history_len=config.history_len,
                          hidden_dim=config.head_hidden_dim, dropout=config.fusion.dropout)


def _gru(config: ModelConfig) -> SteeringModel:
    return HistoryGRUModel(backbone=build_backbone(config.backbone), history_len=config.history_len,
                           hidden_dim=config.head_hidden_dim, dropout=config.fusion.dropout)


def _constant(config: ModelConfig) -> SteeringModel:
    return ConstantModel(history_len=config.history_len)


def _previous_steering(config: ModelConfig) -> SteeringModel:
    return PreviousSteeringModel(history_len=config.history_len)


def _steering_ar(config: ModelConfig) -> SteeringModel:
    return SteeringAutoregression(history_len=config.history_len)


MODELS: dict[str, Callable[[ModelConfig], SteeringModel]] = {
    "lttd": _lttd,
    "single_frame": _single_frame,
    "dronet": _single_frame,  # on resnet8 (FIXED_BACKBONES)
    "mobilenet": _single_frame,  # on mobilenet_v2
    "fadnet": _fadnet,
    "full_fusion": _full_fusion,
    "concat_mlp": _concat_mlp,
    "gru": _gru,
    "constant": _constant,
    "previous_steering": _previous_steering,
    "steering_ar": _steering_ar,
}


def build(config: ModelConfig) -> SteeringModel:
    """A freshly initialised model for `config` (seed torch beforehand for a fixed init)."""
    return MODELS[config.name](config)


__all__ = ["FIXED_BACKBONES", "MODELS", "FullFusionConfig", "ModelConfig", "SteeringModel", "build"]
