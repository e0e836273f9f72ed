"""Baselines reported beside LTTD (paper Tables I–II), all `SteeringModel`s behind `ltfed.models.build`.

Single frame (read the current frame only):
    SingleFrameModel    backbone tokens -> MLP; with `resnet8` it is DroNet-like, with `mobilenet_v2`
                        the paper's "MobileNet"
    FADNetModel         FADNet's accumulation + aggregation head over the `fadnet` backbone's tokens
Temporal, fully parameterised:
    FullFusionModel     an HPO-like full multilinear interaction of the vectorised modalities
Temporal, simple:
    ConcatMLPModel      concatenation of current tokens, previous pooled frames, previous steering -> MLP
    HistoryGRUModel     a GRU over (previous pooled frame, previous steering), joined with the current frame
Trivial (`fitted_in_closed_form`: no gradient training; `steering_ar` is solved by one `fit` call):
    ConstantModel           the training mean
    PreviousSteeringModel   the previous steering angle
    SteeringAutoregression  linear autoregression on the previous steering angles

Every `head` takes standardised steering; padded history (before an episode starts) is zeroed,
i.e. it enters as the training mean, and padded frames as zero vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ltfed.errors import ConfigError
from ltfed.models.backbones import Backbone
from ltfed.models.layers import Accumulation, FullInteraction, MaskedGRU, SteeringHighway
from ltfed.models.lttd import INPUT_SETS, full_interaction_parameters, vectorised_sizes
from ltfed.models.steering import SteeringModel

# ---------------------------------------------------------------------------------------- single frame


class SingleFrameModel(SteeringModel):
    """Steering from the current frame alone (DroNet-style): backbone tokens, flattened -> MLP.

    `dronet` is this head on the `resnet8` backbone (DroNet's ResNet-8 trunk; DroNet's single fully
    connected layer on the flattened map becomes the backbone's global-token projection plus this
    MLP, and DroNet's collision output is dropped); `mobilenet` is it on `mobilenet_v2`.
    """

    def __init__(self, *, backbone: Backbone, history_len: int, hidden_dim: int = 128, dropout: float = 0.1) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        self.mlp = nn.Sequential(
            nn.Linear(backbone.out_dim * backbone.n_tokens, hidden_dim), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden_dim, 1),
        )

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        return self.mlp(tokens.flatten(1)).squeeze(-1)


class FADNetModel(SteeringModel):
    """FADNet (Nguyen et al. 2022, "Deep Federated Learning for Autonomous Driving"), a small faithful version.

    Matched: the input layer normalisation, the ResNet-8 trunk (conv + max-pool, three residual blocks),
    an FC layer on the final map giving the ResBlock feature f_s, a global average pool of every
    residual block, the Accumulation layer (learnt weights w ∈ R^n, f_c = Σ_h w_h f_h, n parameters),
    and the Aggregation: steering = mean(f_s ⊙ f_c), the mean of the Hadamard product.
    Simplified: the common width is `backbone.embed_dim` instead of 6,272, and each block's pooled
    vector reaches it through a linear layer (the paper does not say how its support features reach
    that width); the input is RGB instead of grayscale. The backbone part (`fadnet` backbone) makes
    the tokens [f_s, f_1, ..., f_n]; this head holds only the accumulation weights.
    """

    def __init__(self, *, backbone: Backbone, history_len: int, dropout: float = 0.1) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        self.accumulation = Accumulation(backbone.n_tokens - 1)
        self.dropout = nn.Dropout(dropout)

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        support = self.accumulation(tokens[:, 1:])  # f_c (B, d)
        return (self.dropout(tokens[:, 0]) * support).mean(dim=-1)


# ------------------------------------------------------------------------------ temporal: full fusion


@dataclass(frozen=True)
class FullFusionConfig:
    """The `full_fusion` baseline (HPO-like, the paper's Table II "full-parametrised network").

    Each modality is flattened to one vector (frames: history_len·d, steering: history_len,
    image: n_tokens·d), projected linearly to its width here, and all of them meet in one full
    multilinear tensor T of (frames_dim + 1)(steering_dim + 1)(image_dim + 1)·joint_dim parameters.
    With the widths equal to the flattened sizes this is the full interaction of `eq:hypothesis`;
    narrower widths are that tensor in Tucker form with a full core, which is what fits in memory.
    """

    inputs: str = "all"  # "all" | "image+frames" | "image+steering", as LTTD's model.fusion.inputs
    frames_dim: int = 16  # width the flattened previous frames are projected to
    steering_dim: int = 5  # width the previous steering angles are projected to
    image_dim: int = 32  # width the current image's tokens are projected to
    joint_dim: int = 256  # d_z

    def __post_init__(self) -> None:
        if self.inputs not in INPUT_SETS:
            raise ConfigError(f"model.full_fusion.inputs: unknown input set {self.inputs!r}; "
                              f"valid: {sorted(INPUT_SETS)}")
        for name in ("frames_dim", "steering_dim", "image_dim", "joint_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"model.full_fusion.{name} must be an integer >= 1, got {value!r}")

    @property
    def widths(self) -> dict[str, int]:
        return {"frames": self.frames_dim, "steering": self.steering_dim, "image": self.image_dim}


class FullFusionModel(SteeringModel):
    """Backbone -> vectorised modalities -> linear projections -> `FullInteraction` -> LayerNorm -> linear."""

    def __init__(self, *, backbone: Backbone, config: FullFusionConfig, history_len: int,
                 dropout: float = 0.1) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        self.config = config
        self.modalities = INPUT_SETS[config.inputs]
        self.uses_history_frames = "frames" in self.modalities
        self.uses_history_steering = "steering" in self.modalities
        sizes = self._sizes()
        self.project = nn.ModuleDict({m: nn.Linear(sizes[m], config.widths[m]) for m in self.modalities})
        self.interaction = FullInteraction(tuple(config.widths[m] for m in self.modalities), config.joint_dim)
        self.output = nn.Sequential(nn.LayerNorm(config.joint_dim), nn.Dropout(dropout),
                                    nn.Linear(config.joint_dim, 1))

    def _sizes(self) -> dict[str, int]:
        return vectorised_sizes(frame_dim=self.backbone.out_dim, token_dim=self.backbone.out_dim,
                                n_tokens=self.backbone.n_tokens, history_len=self.history_len)

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        vectors = {"image": tokens.flatten(1)}
        if self.uses_history_frames:
            vectors["frames"] = (history_pooled * history_mask[..., None]).flatten(1)
        if self.uses_history_steering:
            vectors["steering"] = steering_history * history_mask
        z = self.interaction([self.project[m](vectors[m]) for m in self.modalities])
        return self.output(z).squeeze(-1)

    def parameter_report(self) -> dict[str, float]:
        """Trainable parameters, this fusion's (projections, T, head), its tensor T alone, and the fully
        parameterised interaction without projections (what LTTD's `parameter_report` compares with)."""
        full = full_interaction_parameters(
            frame_dim=self.backbone.out_dim, token_dim=self.backbone.out_dim, n_tokens=self.backbone.n_tokens,
            history_len=self.history_len, joint_dim=self.config.joint_dim, inputs=self.config.inputs,
        )
        fusion = sum(p.numel() for part in (self.project, self.interaction, self.output) for p in part.parameters())
        return {
            "trainable": self.count_parameters(),
            "fusion": fusion,
            "interaction": self.interaction.tensor.numel(),
            "full_interaction": full,
            "decomposition_rate": full / fusion,
        }


# ----------------------------------------------------------------------------------- temporal: simple


class ConcatMLPModel(SteeringModel):
    """[current tokens (n_tokens·d), previous pooled frames (history_len·d), previous steering
    (history_len)] concatenated -> MLP."""

    uses_history_frames = True
    uses_history_steering = True

    def __init__(self, *, backbone: Backbone, history_len: int, hidden_dim: int = 128, dropout: float = 0.1) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        in_dim = backbone.out_dim * (backbone.n_tokens + history_len) + history_len
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden_dim, 1))

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        frames = (history_pooled * history_mask[..., None]).flatten(1)
        return self.mlp(torch.cat([tokens.flatten(1), frames, steering_history * history_mask], dim=1)).squeeze(-1)


class HistoryGRUModel(SteeringModel):
    """A GRU over the history, one step per previous frame: [pooled frame (d), steering (1)], oldest
    first, padded steps skipped (`MaskedGRU`); its last state and the current tokens -> MLP."""

    uses_history_frames = True
    uses_history_steering = True

    def __init__(self, *, backbone: Backbone, history_len: int, hidden_dim: int = 128, dropout: float = 0.1) -> None:
        super().__init__(history_len=history_len)
        self.backbone = backbone
        self.gru = MaskedGRU(input_dim=backbone.out_dim + 1, hidden_dim=hidden_dim)
        self.mlp = nn.Sequential(nn.Linear(hidden_dim + backbone.out_dim * backbone.n_tokens, hidden_dim), nn.ReLU(),
                                 nn.Dropout(dropout), nn.Linear(hidden_dim, 1))

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        steps = torch.cat([history_pooled, steering_history[..., None]], dim=-1)  # (B, history_len, d + 1)
        state = self.gru(steps, history_mask)
        return self.mlp(torch.cat([state, tokens.flatten(1)], dim=1)).squeeze(-1)


# ---------------------------------------------------------------------------------------------- trivial


class ConstantModel(SteeringModel):
    """The training mean for every frame: the RMSE floor of a model that learns nothing.

    No parameters: the mean is the steering statistics saved with every model
    (`set_steering_statistics`), so in standardised units the prediction is 0.
    """

    uses_images = False
    fitted_in_closed_form = True

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        return steering_history.new_zeros(steering_history.shape[0])


class PreviousSteeringModel(SteeringModel):
    """The previous steering angle (the training mean at an episode's first frame): how far plain
    persistence gets. In closed loop it repeats its own first prediction, the mean."""

    uses_images = False
    uses_history_steering = True
    fitted_in_closed_form = True

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        return steering_history[:, -1] * history_mask[:, -1]


class SteeringAutoregression(SteeringModel):
    """Linear autoregression on the previous steering angles alone, fitted by least squares.

    s_t ≈ b + Σ_l a_l s_{t-l}; padded history enters as the training mean (0 once standardised).
    It reads no image: it measures how much of the target the steering history alone explains.
    It is exactly the `SteeringHighway` that LTTD's `model.fusion.highway = "ar"` starts from.
    """

    uses_images = False
    uses_history_steering = True
    fitted_in_closed_form = True
    has_closed_form_part = True

    def __init__(self, *, history_len: int) -> None:
        super().__init__(history_len=history_len)
        self.highway = SteeringHighway(history_len, trainable=False)

    def head(self, tokens, history_pooled, steering_history, history_mask, own_mask=None):
        return self.highway(steering_history)

    def fit(self, gram: Tensor, moment: Tensor) -> None:
        self.highway.fit(gram, moment)
