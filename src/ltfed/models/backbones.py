"""Image backbones: (N, 3, H, W) frames in [0, 1] -> current-frame tokens and a pooled vector.

Every backbone is a `Backbone` with two children:

* `features`: the native network (conv stack, ViT encoder, MobileNetV2 `features`), the part
  that `BackboneConfig.weights` / `load_backbone_weights` fill and that `frozen` freezes;
* `head`: the output projection to `embed_dim` (plus, for the CNNs, the cell positional
  embedding and the global-token projection), trainable unless frozen without
  `train_projection`.

`forward` returns `(tokens, pooled)`: tokens (N, n_tokens, embed_dim) with the global token at
index 0 followed by one token per spatial cell / patch (row-major), and pooled == tokens[:, 0].

Backbones (`BACKBONES`, built with `build_backbone`):

* `compact_cnn`: a few conv3x3/stride-2-BN-ReLU blocks; fast on CPU; the default.
* `vit`: a small pre-norm Vision Transformer (the paper's choice); pooled = class token.
* `mobilenet_v2`: MobileNetV2 (Sandler et al. 2018) with torchvision's `features.*` key layout,
  meant to be used frozen with a user's ImageNet weights.
* `resnet8`: DroNet's ResNet-8 (Loquercio et al. 2018): conv5x5/2 + max-pool, then three strided
  pre-activation residual blocks of 32/64/128 channels (`resnet_channels`).
* `fadnet`: FADNet's network (Nguyen et al. 2022): an input layer normalisation, the ResNet-8 trunk,
  and one token per residual block (its global average pool) beside the final-map token; the
  `fadnet` steering model adds its accumulation/aggregation head (`ltfed.models.baselines`).

Single-frame baselines are steering models over these backbones (`ltfed.models`: `dronet` =
`resnet8` + the single-frame head, `mobilenet` = `mobilenet_v2` + it, `fadnet`), so every temporal
model can also run on DroNet's or FADNet's trunk.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ltfed.errors import CheckpointError, ConfigError
from ltfed.models.layers import (NORMS, ConvBNAct, GridTokenHead, PreActResidualBlock, TransformerBlock,
                                 conv_out_size)

__all__ = [
    "BACKBONES",
    "Backbone",
    "BackboneConfig",
    "CompactCNNBackbone",
    "FADNetBackbone",
    "InvertedResidual",
    "MobileNetV2Backbone",
    "ResNet8Backbone",
    "ResNetTrunk",
    "ViTBackbone",
    "ViTEncoder",
    "build_backbone",
    "load_backbone_weights",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# ----------------------------------------------------------------------------------------------
# Blocks
# ----------------------------------------------------------------------------------------------


def make_divisible(value: float, divisor: int = 8) -> int:
    """MobileNet channel rounding: nearest multiple of `divisor` (>= divisor), at most 10% below `value`."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


class InvertedResidual(nn.Module):
    """MobileNetV2 block: [1x1 expand-BN-ReLU6] -> 3x3 depthwise-BN-ReLU6 -> 1x1 linear-BN.

    (N, C_in, H, W) -> (N, C_out, ceil(H / stride), ceil(W / stride)); identity shortcut when
    stride == 1 and C_in == C_out. `self.conv` holds the layers in torchvision's order
    (t == 1 has no expansion layer), so its state-dict keys match torchvision's.
    """

    def __init__(self, *, in_channels: int, out_channels: int, stride: int, expand_ratio: int) -> None:
        super().__init__()
        hidden = int(round(in_channels * expand_ratio))
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(
                ConvBNAct(in_channels=in_channels, out_channels=hidden, kernel_size=1, activation=nn.ReLU6)
            )
        layers += [
            ConvBNAct(
                in_channels=hidden,
                out_channels=hidden,
                kernel_size=3,
                stride=stride,
                groups=hidden,
                activation=nn.ReLU6,
            ),
            nn.Conv2d(hidden, out_channels, 1, bias=False),
            nn.BatchNorm2d(out_channels),
        ]
        self.conv = nn.Sequential(*layers)
        self.use_residual = stride == 1 and in_channels == out_channels

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(x) if self.use_residual else self.conv(x)


class ViTEncoder(nn.Module):
    """Patch embedding + class token + positional embedding + pre-norm blocks + final LayerNorm.

    (N, 3, H, W) -> (N, 1 + (H / p) * (W / p), width); index 0 is the class token, then the
    patches in row-major order. H and W must be multiples of the patch size p.
    """

    def __init__(
        self,
        *,
        grid: tuple[int, int],
        patch_size: int,
        width: int,
        depth: int,
        heads: int,
        mlp_ratio: float,
    ) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, width, patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid[0] * grid[1], width))
        self.blocks = nn.Sequential(
            *(TransformerBlock(dim=width, heads=heads, mlp_ratio=mlp_ratio) for _ in range(depth))
        )
        self.norm = nn.LayerNorm(width)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for module in self.blocks.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> Tensor:
        patches = self.patch_embed(x).flatten(2).transpose(1, 2)  # (N, L, width)
        cls = self.cls_token.expand(x.shape[0], -1, -1)
        z = torch.cat([cls, patches], dim=1) + self.pos_embed
        return self.norm(self.blocks(z))


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackboneConfig:
    """Which backbone to build and how.

    name:             "compact_cnn" | "vit" | "mobilenet_v2" | "resnet8" | "fadnet" (any key of `BACKBONES`).
    embed_dim:        output token width d; a final linear projection maps the native width to it.
    frozen:           freeze the native network (`backbone.features`): requires_grad False and kept
                      in eval mode (BN statistics frozen) even when a parent calls `.train()`.
                      With `train_projection=False` (default) the output head is frozen too, so
                      the backbone has no trainable parameter at all.
    train_projection: only with frozen=True: keep `backbone.head` (output projection; for the CNNs
                      also the cell positional embedding and global-token projection) trainable.
                      The ViT's own positional embedding belongs to its encoder and is frozen.
                      No effect when frozen=False (everything trains).
    weights:          path to a .pt/.pth (torch.load(weights_only=True)) or .safetensors state dict
                      loaded at build time with `load_backbone_weights` (see its rules).
    image_height/width: input frame size; fixes the token grid and the positional embeddings.
    cnn_channels:     compact_cnn: output channels of each conv3x3/stride-2 block.
    cnn_norm:         compact_cnn, resnet8, fadnet: "batch" (BatchNorm) or "group" (GroupNorm: nothing
                      silo-specific to average, the better choice for federated training on non-IID silos).
    resnet_channels:  resnet8, fadnet: channels of each strided residual block; the stem has the first
                      entry's. (32, 64, 128) is DroNet's ResNet-8.
    vit_*:            vit: patch size (must divide the image size), depth, heads, width, MLP ratio.
    mobilenet_width_mult: mobilenet_v2: width multiplier (1.0 = the ImageNet model).
    """

    name: str = "compact_cnn"
    embed_dim: int = 64
    frozen: bool = False
    train_projection: bool = False
    weights: str | None = None
    image_height: int = 48
    image_width: int = 96
    cnn_channels: tuple[int, ...] = (24, 32, 48, 64)
    cnn_norm: str = "batch"
    resnet_channels: tuple[int, ...] = (32, 64, 128)
    vit_patch_size: int = 8  # vit: patch size in pixels (divides the image size)
    vit_depth: int = 4  # vit: transformer blocks
    vit_heads: int = 4  # vit: attention heads
    vit_width: int = 128  # vit: token width inside the blocks
    vit_mlp_ratio: float = 4.0  # vit: MLP width / token width
    mobilenet_width_mult: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ConfigError(f"backbone.name must be a string, got {self.name!r}")
        for name in ("embed_dim", "image_height", "image_width", "vit_patch_size", "vit_depth",
                     "vit_heads", "vit_width"):
            _require_positive_int(name, getattr(self, name))
        for name in ("frozen", "train_projection"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"backbone.{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("vit_mlp_ratio", "mobilenet_width_mult"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"backbone.{name} must be a positive number, got {value!r}")
        if isinstance(self.weights, os.PathLike):
            object.__setattr__(self, "weights", os.fspath(self.weights))
        if self.weights is not None and (not isinstance(self.weights, str) or not self.weights):
            raise ConfigError(f"backbone.weights must be a file path or None, got {self.weights!r}")
        if self.cnn_norm not in NORMS:
            raise ConfigError(f"backbone.cnn_norm: unknown {self.cnn_norm!r}; valid: {list(NORMS)}")
        for name in ("cnn_channels", "resnet_channels"):
            channels = getattr(self, name)
            if isinstance(channels, list):
                channels = tuple(channels)
                object.__setattr__(self, name, channels)
            if not isinstance(channels, tuple) or not channels:
                raise ConfigError(f"backbone.{name} must be a non-empty list of positive ints, got {channels!r}")
            for value in channels:
                _require_positive_int(name, value)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of every field (for config readers that reject unknown keys)."""
        return tuple(f.name for f in fields(cls))


def _require_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"backbone.{name} must be a positive integer, got {value!r}")


# ----------------------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------------------

# On the CPU a large batch of frames runs through the native network in chunks whose largest activation
# stays within this many bytes: the layers then work in the caches instead of streaming every activation
# through memory. Measured on 2 CPU cores (1 thread, frames per chunk -> ms per frame, eval
# mode): MobileNetV2 at 224x224, 96 -> 48.7, 8 -> 23.8, 2 -> 19.8 (its widest activation is 4.8 MB a
# frame); the compact CNN at 48x96, 336 -> 0.46, 64 -> 0.27, 16 -> 0.30 (110 KB a frame).
CHUNK_ACTIVATION_BYTES = 8 * 2**20


def largest_activation_bytes(network: nn.Module, image_size: tuple[int, int]) -> int:
    """The bytes of the largest output any submodule of `network` makes for one (3, H, W) float32 frame,
    found by running a copy on the meta device (no memory, no computation)."""
    largest = [0]

    def record(module: nn.Module, inputs: Any, output: Any) -> None:
        for tensor in output if isinstance(output, (tuple, list)) else (output,):
            if isinstance(tensor, Tensor):
                largest[0] = max(largest[0], tensor.numel() * 4)

    probe = copy.deepcopy(network).to("meta").eval()  # eval: a BatchNorm over one frame of 1x1 maps is fine
    hooks = [m.register_forward_hook(record) for m in probe.modules()]
    with torch.no_grad():
        probe(torch.empty(1, 3, *image_size, device="meta"))
    for hook in hooks:
        hook.remove()
    return largest[0]


class Backbone(nn.Module):
    """Base class: normalise -> `features` -> `head` -> (tokens, pooled).

    Attributes: config, out_dim (== config.embed_dim), n_tokens (1 global + one per cell/patch),
    grid ((rows, cols) of the spatial tokens; n_tokens == 1 + rows * cols).
    Class attributes a subclass sets: input_mean / input_std (per-channel normalisation applied
    to the [0, 1] input), ignored_weight_prefixes (weight-file keys dropped silently).
    """

    input_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    input_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    ignored_weight_prefixes: tuple[str, ...] = ()

    features: nn.Module
    head: nn.Module
    n_tokens: int
    grid: tuple[int, int]

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        self.out_dim = config.embed_dim
        self.image_size = (config.image_height, config.image_width)
        # Non-persistent: the state dict holds only learnt tensors (so torchvision keys match).
        # x_norm = (x - mean) / std, computed in one op as x * scale + shift.
        mean = torch.tensor(self.input_mean).view(1, 3, 1, 1)
        std = torch.tensor(self.input_std).view(1, 3, 1, 1)
        self.register_buffer("_scale", 1.0 / std, persistent=False)
        self.register_buffer("_shift", -mean / std, persistent=False)

    def _finalise(self) -> None:
        """Called at the end of a subclass constructor: load `config.weights`, apply `frozen`."""
        self.n_tokens = 1 + self.grid[0] * self.grid[1]
        self._chunk_frames: int | None = None  # found on the first batch that could be chunked
        if self.config.weights is not None:
            load_backbone_weights(self, self.config.weights)
        if self.config.frozen:
            self.features.requires_grad_(False)
            if not self.config.train_projection:
                self.head.requires_grad_(False)
            self.train(self.training)

    @property
    def chunk_frames(self) -> int:
        """Frames per chunk on the CPU (`CHUNK_ACTIVATION_BYTES` over the largest activation of one frame)."""
        if self._chunk_frames is None:
            largest = largest_activation_bytes(self.features, self.image_size)
            self._chunk_frames = max(1, CHUNK_ACTIVATION_BYTES // max(1, largest))
        return self._chunk_frames

    @chunk_frames.setter
    def chunk_frames(self, frames: int) -> None:
        self._chunk_frames = frames

    def train(self, mode: bool = True) -> Backbone:
        """Set the train/eval mode; a frozen native network always stays in eval mode."""
        super().train(mode)
        if self.config.frozen:
            self.features.eval()
            if not self.config.train_projection:
                self.head.eval()
                self.training = False
        return self

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """images (N, 3, H, W) float in [0, 1] -> (tokens (N, n_tokens, out_dim), pooled (N, out_dim)).

        tokens[:, 0] is the global token and pooled == tokens[:, 0].
        """
        if images.dim() != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != self.image_size:
            raise ValueError(
                f"expected images of shape (N, 3, {self.image_size[0]}, {self.image_size[1]}), "
                f"got {tuple(images.shape)}"
            )
        if not images.is_floating_point():
            raise ValueError(f"expected float images in [0, 1], got dtype {images.dtype}")
        if images.shape[0] > 1 and images.device.type == "cpu" and not self.features.training \
                and images.shape[0] > self.chunk_frames:
            # in eval mode (and frozen) every frame is computed alone, so chunks change nothing but the speed;
            # never in training mode, where BatchNorm's statistics are the whole batch's
            tokens = torch.cat([self._tokens(part) for part in images.split(self.chunk_frames)])
        else:
            tokens = self._tokens(images)
        return tokens, tokens[:, 0]

    def _tokens(self, images: Tensor) -> Tensor:
        return self.head(self.features(torch.addcmul(self._shift, images, self._scale)))


class CompactCNNBackbone(Backbone):
    """Fast CPU backbone: conv3x3/stride-2-BN-ReLU blocks (one per `cnn_channels` entry).

    At 48x96 with 4 blocks the final map is 3x6 -> 18 cell tokens + 1 global token. Cell token =
    linear(cell channels) + positional embedding; global token = linear(flattened final map).
    """

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__(config=config)
        blocks: list[nn.Module] = []
        in_channels, rows, cols = 3, config.image_height, config.image_width
        for out_channels in config.cnn_channels:
            blocks.append(ConvBNAct(in_channels=in_channels, out_channels=out_channels, stride=2,
                                    norm=config.cnn_norm))
            rows = conv_out_size(rows, kernel_size=3, stride=2, padding=1)
            cols = conv_out_size(cols, kernel_size=3, stride=2, padding=1)
            in_channels = out_channels
        self.features = nn.Sequential(*blocks)
        self.grid = (rows, cols)
        self.head = GridTokenHead(
            channels=in_channels, grid=self.grid, embed_dim=config.embed_dim, global_pool="flatten"
        )
        self._finalise()


class ViTBackbone(Backbone):
    """Small Vision Transformer: tokens = linear([class token, patch tokens]); pooled = class token.

    At 48x96 with patch 8: 6x12 = 72 patch tokens + 1 class token.
    """

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__(config=config)
        patch = config.vit_patch_size
        for name in ("image_height", "image_width"):
            if getattr(config, name) % patch != 0:
                raise ConfigError(
                    f"backbone.{name}={getattr(config, name)} is not divisible by "
                    f"backbone.vit_patch_size={patch}; pick sizes that are multiples of the patch size"
                )
        if config.vit_width % config.vit_heads != 0:
            raise ConfigError(
                f"backbone.vit_width={config.vit_width} is not divisible by "
                f"backbone.vit_heads={config.vit_heads}"
            )
        self.grid = (config.image_height // patch, config.image_width // patch)
        self.features = ViTEncoder(
            grid=self.grid,
            patch_size=patch,
            width=config.vit_width,
            depth=config.vit_depth,
            heads=config.vit_heads,
            mlp_ratio=config.vit_mlp_ratio,
        )
        self.head = nn.Linear(config.vit_width, config.embed_dim)
        self._finalise()


# (expansion t, output channels c, repeats n, first stride s): Table 2 of Sandler et al. 2018.
MOBILENET_V2_SETTINGS: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


class MobileNetV2Backbone(Backbone):
    """MobileNetV2 feature extractor (stride 32, 1280 channels at width 1.0) + grid token head.

    `features` matches torchvision's `MobileNetV2.features` module for module, so a torchvision
    state dict loads directly (its `classifier.*` keys are ignored). Input is normalised with
    ImageNet mean/std. At 48x96 the final map is 2x3 -> 6 cell tokens + 1 global token
    (average pooled, then projected).
    """

    input_mean = IMAGENET_MEAN
    input_std = IMAGENET_STD
    ignored_weight_prefixes = ("classifier.",)

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__(config=config)
        width_mult = config.mobilenet_width_mult
        in_channels = make_divisible(32 * width_mult)
        last_channels = make_divisible(1280 * max(1.0, width_mult))
        rows = conv_out_size(config.image_height, kernel_size=3, stride=2, padding=1)
        cols = conv_out_size(config.image_width, kernel_size=3, stride=2, padding=1)
        layers: list[nn.Module] = [
            ConvBNAct(in_channels=3, out_channels=in_channels, stride=2, activation=nn.ReLU6)
        ]
        for expand, channels, repeats, first_stride in MOBILENET_V2_SETTINGS:
            out_channels = make_divisible(channels * width_mult)
            for i in range(repeats):
                stride = first_stride if i == 0 else 1
                layers.append(
                    InvertedResidual(
                        in_channels=in_channels, out_channels=out_channels, stride=stride, expand_ratio=expand
                    )
                )
                rows = conv_out_size(rows, kernel_size=3, stride=stride, padding=1)
                cols = conv_out_size(cols, kernel_size=3, stride=stride, padding=1)
                in_channels = out_channels
        layers.append(
            ConvBNAct(in_channels=in_channels, out_channels=last_channels, kernel_size=1, activation=nn.ReLU6)
        )
        self.features = nn.Sequential(*layers)
        self.grid = (rows, cols)
        self.head = GridTokenHead(
            channels=last_channels, grid=self.grid, embed_dim=config.embed_dim, global_pool="mean"
        )
        self._finalise()


class ResNetTrunk(nn.Module):
    """DroNet's ResNet-8 trunk: conv5x5/2 -> max-pool 3x3/2 -> one strided `PreActResidualBlock` per
    `channels` entry -> ReLU.

    (N, 3, H, W) -> the final map (N, C_last, h, w), after the final ReLU; with `every_block`, the output
    of every residual block, a tuple of (N, C_b, h_b, w_b), the last one that map. At DroNet's 200x200 input:
    100 -> 49 -> 25 -> 13 -> 7, so the final map is 128 x 7 x 7 = 6272 values. (DroNet reads grayscale; here the
    stem takes RGB: 1,600 more parameters.)
    """

    def __init__(self, *, channels: tuple[int, ...], norm: str = "batch", every_block: bool = False) -> None:
        super().__init__()
        self.every_block = every_block
        self.stem = nn.Conv2d(3, channels[0], 5, 2, 2)
        self.pool = nn.MaxPool2d(3, 2)
        widths = (channels[0], *channels)
        self.blocks = nn.ModuleList(
            PreActResidualBlock(in_channels=a, out_channels=b, stride=2, norm=norm) for a, b in zip(widths, widths[1:])
        )
        self.channels = channels

    @staticmethod
    def output_sizes(size: int, n_blocks: int) -> list[int]:
        """Spatial size along one axis after each residual block."""
        size = conv_out_size(size, kernel_size=5, stride=2, padding=2)
        size = conv_out_size(size, kernel_size=3, stride=2, padding=0)
        sizes = []
        for _ in range(n_blocks):
            size = conv_out_size(size, kernel_size=3, stride=2, padding=1)
            sizes.append(size)
        return sizes

    def forward(self, x: Tensor) -> Tensor | tuple[Tensor, ...]:
        x = self.pool(self.stem(x))
        outputs = []
        for block in self.blocks:
            x = block(x)
            outputs.append(x)
        outputs[-1] = torch.relu(outputs[-1])
        return tuple(outputs) if self.every_block else outputs[-1]


def _resnet_grid(config: BackboneConfig) -> tuple[int, int]:
    """(rows, cols) of the trunk's final map; ConfigError for images too small for the stem and pool."""
    if min(config.image_height, config.image_width) < 5:  # the max-pool needs a 3x3 stem output
        raise ConfigError(f"backbone {config.name!r} needs images of at least 5x5 pixels, got "
                          f"{config.image_height}x{config.image_width}")
    n = len(config.resnet_channels)
    return (ResNetTrunk.output_sizes(config.image_height, n)[-1], ResNetTrunk.output_sizes(config.image_width, n)[-1])


class ResNet8Backbone(Backbone):
    """DroNet's ResNet-8 trunk + grid token head (global token = linear(flattened final map), as
    DroNet's fully connected layer reads it). At 48x96: final map 2x3 -> 6 cell tokens + 1 global."""

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__(config=config)
        self.grid = _resnet_grid(config)
        self.features = ResNetTrunk(channels=config.resnet_channels, norm=config.cnn_norm)
        self.head = GridTokenHead(channels=config.resnet_channels[-1], grid=self.grid, embed_dim=config.embed_dim,
                                  global_pool="flatten")
        self._finalise()


class FADNetFeatures(nn.Module):
    """FADNet's feature extractor: input layer normalisation, then the ResNet-8 trunk.

    (N, 3, H, W) -> every residual block's output. The normalisation standardises each image over
    (C, H, W) (GroupNorm with one group: a per-channel affine, 6 parameters), so silos whose
    cameras differ in exposure feed the trunk alike: FADNet's answer to per-silo input shift.
    """

    def __init__(self, *, channels: tuple[int, ...], norm: str) -> None:
        super().__init__()
        self.input_norm = nn.GroupNorm(1, 3)
        self.trunk = ResNetTrunk(channels=channels, norm=norm, every_block=True)

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        # frames arrive channels-last (`frames_to_tensor`); torch's CPU GroupNorm backward crashes on such
        # an input when it needs no gradient itself (seen with torch 2.13), so hand it a contiguous copy
        return self.trunk(self.input_norm(x.contiguous()))


class FADNetTokenHead(nn.Module):
    """Block outputs -> tokens (N, 1 + n_blocks, D): [ResBlock feature f_s, support features f_1..f_n].

    f_s = linear(flattened final map) (FADNet's FC layer after the residual blocks); f_h = linear(GAP of
    block h), the global average pool of each residual block brought to the common width D.
    """

    def __init__(self, *, channels: tuple[int, ...], final_grid: tuple[int, int], embed_dim: int) -> None:
        super().__init__()
        self.resblock_proj = nn.Linear(channels[-1] * final_grid[0] * final_grid[1], embed_dim)
        self.support_proj = nn.ModuleList(nn.Linear(c, embed_dim) for c in channels)

    def forward(self, maps: tuple[Tensor, ...]) -> Tensor:
        support = [proj(m.mean(dim=(2, 3))) for proj, m in zip(self.support_proj, maps)]
        return torch.stack([self.resblock_proj(maps[-1].flatten(1)), *support], dim=1)


class FADNetBackbone(Backbone):
    """FADNet (Nguyen et al. 2022): tokens = [f_s, f_1, ..., f_n] (`FADNetTokenHead`); pooled = f_s.

    The tokens are not spatial cells: `grid` is (1, n_blocks), one token per residual block.
    """

    def __init__(self, *, config: BackboneConfig) -> None:
        super().__init__(config=config)
        final_grid = _resnet_grid(config)
        self.grid = (1, len(config.resnet_channels))
        self.features = FADNetFeatures(channels=config.resnet_channels, norm=config.cnn_norm)
        self.head = FADNetTokenHead(channels=config.resnet_channels, final_grid=final_grid,
                                    embed_dim=config.embed_dim)
        self._finalise()


# ----------------------------------------------------------------------------------------------
# Registry, factory, weights
# ----------------------------------------------------------------------------------------------

BackboneBuilder = Callable[[BackboneConfig], Backbone]


def _build_compact_cnn(config: BackboneConfig) -> Backbone:
    return CompactCNNBackbone(config=config)


def _build_vit(config: BackboneConfig) -> Backbone:
    return ViTBackbone(config=config)


def _build_mobilenet_v2(config: BackboneConfig) -> Backbone:
    return MobileNetV2Backbone(config=config)


def _build_resnet8(config: BackboneConfig) -> Backbone:
    return ResNet8Backbone(config=config)


def _build_fadnet(config: BackboneConfig) -> Backbone:
    return FADNetBackbone(config=config)


BACKBONES: dict[str, BackboneBuilder] = {
    "compact_cnn": _build_compact_cnn,
    "vit": _build_vit,
    "mobilenet_v2": _build_mobilenet_v2,
    "resnet8": _build_resnet8,
    "fadnet": _build_fadnet,
}


def build_backbone(config: BackboneConfig) -> Backbone:
    """Build the backbone `config.name` (loading `config.weights`, applying `config.frozen`)."""
    if not isinstance(config, BackboneConfig):
        raise ConfigError(f"build_backbone expects a BackboneConfig, got {type(config).__name__}")
    builder = BACKBONES.get(config.name)
    if builder is None:
        raise ConfigError(
            f"unknown backbone.name {config.name!r}; valid names: {', '.join(sorted(BACKBONES))}"
        )
    return builder(config)


def load_backbone_weights(backbone: Backbone, path: str | Path) -> None:
    """Load a state dict from `path` (.safetensors, or .pt/.pth via torch.load(weights_only=True)).

    Key rules (anything else raises CheckpointError naming the keys at fault):
    * Keys are the backbone's own: `features.*` (native network) and `head.*` (projection).
      A file with no `features.`/`head.` key at all is taken as the native network's own state
      dict (e.g. `torchvision_model.features.state_dict()` saved alone) and read under `features.`.
    * Every `features.*` key must be present (BatchNorm `num_batches_tracked` may be absent).
    * `head.*` keys are all-or-nothing: absent leaves the head as initialised (native weights such
      as ImageNet MobileNetV2); present means every head key must be there (full round trip).
    * Keys under the backbone's `ignored_weight_prefixes` are dropped (mobilenet_v2:
      `classifier.`, torchvision's ImageNet classifier); any other unknown key is an error.
    * Shapes must match exactly (e.g. positional embeddings fix the image size).
    A {"state_dict": {...}} or {"model": {...}} wrapper in a .pt file is unwrapped.
    """
    path = Path(path).expanduser()
    state = _read_state_dict(path)
    own = backbone.state_dict()
    if not any(key.startswith(("features.", "head.")) for key in state):
        state = {f"features.{key}": value for key, value in state.items()}
    state = {
        key: value
        for key, value in state.items()
        if not (backbone.ignored_weight_prefixes and key.startswith(backbone.ignored_weight_prefixes))
    }
    feature_keys = {key for key in own if key.startswith("features.")}
    head_keys = set(own) - feature_keys
    required = feature_keys | (head_keys if head_keys & set(state) else set())
    missing = sorted(k for k in required - set(state) if not k.endswith(".num_batches_tracked"))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {_key_list(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {_key_list(unexpected)}")
        raise CheckpointError(
            f"{path}: weights do not match backbone {backbone.config.name!r}: " + "; ".join(parts)
        )
    mismatched = [
        f"{key}: file {tuple(value.shape)} vs model {tuple(own[key].shape)}"
        for key, value in state.items()
        if tuple(value.shape) != tuple(own[key].shape)
    ]
    if mismatched:
        raise CheckpointError(
            f"{path}: shape mismatch for {len(mismatched)} key(s) (check image size, widths and "
            f"embed_dim against the run that saved them): {_key_list(mismatched)}"
        )
    backbone.load_state_dict(state, strict=False)


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    """Read a flat {key: tensor} mapping from a .safetensors or torch file (CPU tensors)."""
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".safetensors":
            from safetensors.torch import load_file

            obj: Any = load_file(str(path), device="cpu")
        elif suffix in (".pt", ".pth", ".bin", ".ckpt"):
            obj = torch.load(path, map_location="cpu", weights_only=True)
        else:
            raise CheckpointError(
                f"{path}: unsupported weights format {suffix!r}; use .safetensors, .pt or .pth"
            )
    except CheckpointError:
        raise
    except Exception as exc:  # corrupt or foreign file: report it, keep the cause
        raise CheckpointError(f"{path}: cannot read weights ({type(exc).__name__}: {exc})") from exc
    if isinstance(obj, Mapping):
        for wrapper in ("state_dict", "model"):
            if isinstance(obj.get(wrapper), Mapping):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in obj.items()
    ):
        raise CheckpointError(f"{path}: expected a state dict (a mapping of names to tensors)")
    return dict(obj)


def _key_list(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... and {len(keys) - limit} more" if len(keys) > limit else "")
