"""Lightweight Temporal Transformer Decomposition (LTTD): the paper's fusion network.

Read top-down: the tensor maths as plain functions, then the config, then the module.

Modalities (paper Sec. III; `M_l ∈ R^{n_l × d_l}`):
    frames    M1 (history_len × d1)  pooled feature vector of each previous frame
    steering  M2 (history_len × 1)   previous steering angles
    image     M3 (n_tokens × d3)     current-frame tokens (global token + spatial cells)

Each modality is first embedded to `hidden_dim` (h) by a one-layer ReLU MLP — the
per-modality projection; history slots add a learned lag embedding so a slot knows which
lag it holds. On the embedded modalities `E_l ∈ R^{n_l × h}`:

* attention map (`eq:tri_attmap_decomp`), one per glimpse:
      logit_ijk = Σ_r ⟦G_r; E1 W1r, E2 W2r, E3 W3r⟧_ijk,   G_r ∈ R^{p×p×p}, p = h / R,
  a softmax over all n1·n2·n3 triplets; padded history slots get weight exactly 0.
* joint representation (`eq:final_hypo`), summed over glimpses:
      z = Σ_ijk M_ijk (e1_i W_z1 ⊙ e2_j W_z2 ⊙ e3_k W_z3),   W_zl ∈ R^{h × d_z},
  a single-token modality's value multiplying the rest, the other axes contracted last modality first —
  the n1·n2·n3·d_z tensor is never formed.

With two modalities (the paper's Table II ablations) the same code is bilinear attention
(Proposition 1). `parameter_report` gives the trainable parameter count against the fully
parameterised interaction `T ∈ R^{dM1 × dM2 × dM3 × d_z}` (`eq:hypothesis`).
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ltfed.checks import check_at_least, check_between, check_choice
from ltfed.errors import ConfigError

MODALITIES = ("frames", "steering", "image")  # fixed order: M1, M2, M3
INPUT_SETS = {
    "all": ("frames", "steering", "image"),
    "image+frames": ("frames", "image"),
    "image+steering": ("steering", "image"),
}
HIGHWAYS = ("none", "ar", "ar_fixed")
IMAGE_TOKENS = ("all", "global")
HISTORY_TOKENS = ("per_step", "vector")
LAG_EMBEDDINGS = ("before_activation", "after_activation")


# --------------------------------------------------------------------------- tensor maths


def decomposed_logits(factors: list[Tensor], cores: Tensor) -> Tensor:
    """Attention logits of `eq:tri_attmap_decomp` for any number L of modalities, every glimpse at once.

    factors: L tensors (batch, glimpses, n_l, R, p_l) — the slices E_l W_lr of each modality.
    cores:   (glimpses, R, p_1, ..., p_L) — one Tucker core G_r per slice and glimpse.
    returns: (batch, glimpses, n_1, ..., n_L), summed over slices r.

    Contracts one modality at a time into the cores, the modality with the fewest tokens first (`contraction_order`),
    so the largest intermediate is (batch, glimpses, n_(1), ..., n_(L-1), R, p_(L)) over the L - 1 smallest n:
    never the (n_1 ... n_L, R, p_1 ... p_L) product. With the default layouts (one image token, the steering
    history as one vector, 5 history frames) the frames come last; with the frames first each sample would make a
    5 x R x p^2 intermediate and thousands of rank-1 products. The glimpses stay one tensor axis: slicing them
    apart makes every backward pass allocate and fill a zero gradient of the whole factor per glimpse.
    """
    sequence = contraction_order([f.shape[2] for f in factors])
    logits = _contract_in_order([factors[l] for l in sequence], cores.permute(0, 1, *[2 + l for l in sequence]))
    return logits.permute(0, 1, *[2 + sequence.index(l) for l in range(len(factors))])  # back to modality order


def contraction_order(token_counts: list[int]) -> list[int]:
    """The order `decomposed_logits` contracts the modalities in: fewest tokens first (n_l ascending, ties in
    modality order). Each step's intermediate holds the token axes contracted so far times R p of the rest, so
    the large n are best left to the end, where they meet a tensor that is already small."""
    return sorted(range(len(token_counts)), key=lambda l: token_counts[l])


def _contract_in_order(factors: list[Tensor], cores: Tensor) -> Tensor:
    """`decomposed_logits` with the modalities contracted in the order given: factors (batch, glimpses, n_l,
    R, p_l) and cores (glimpses, R, p_1, ..., p_L) in that order -> (batch, glimpses, n_1, ..., n_L)."""
    letters = string.ascii_lowercase.replace("b", "").replace("g", "").replace("r", "")
    token_axes, rank_axes = letters[: len(factors)], letters[len(factors): 2 * len(factors)]
    # partial: (batch, glimpses, n_1..n_l, R, p_{l+1}..p_L); start by folding the first modality into the cores
    partial = torch.einsum(f"bg{token_axes[0]}r{rank_axes[0]},gr{rank_axes}->bg{token_axes[0]}r{rank_axes[1:]}",
                           factors[0], cores)
    last = len(factors) - 1
    for l in range(1, len(factors)):
        kept, rest = token_axes[:l], rank_axes[l + 1:]
        n, p = token_axes[l], rank_axes[l]
        # the last step also sums the slices r: one (n_1..n_{L-1}, R p_L) x (R p_L, n_L) matmul per sample
        # and glimpse rather than batch * R tiny ones
        out = f"bg{kept}{n}" if l == last else f"bg{kept}{n}r{rest}"
        partial = torch.einsum(f"bg{kept}r{p}{rest},bg{n}r{p}->{out}", partial, factors[l])
    return partial


def reconstruct_interaction(cores: Tensor, projections: list[Tensor]) -> Tensor:
    """The full attention tensor T_M = Σ_r ⟦G_r; W_1r, ..., W_Lr⟧ (`eq:shorten_PARALIND`).

    cores: (R, p_1, ..., p_L); projections: L tensors (h_l, R, p_l).
    returns: (h_1, ..., h_L). For tests and inspection only: it is what the model avoids building.
    """
    letters = iter(string.ascii_lowercase.replace("r", ""))
    in_axes = [next(letters) for _ in projections]
    rank_axes = [next(letters) for _ in projections]
    inputs = [f"{h}r{p}" for h, p in zip(in_axes, rank_axes)]
    return torch.einsum(",".join(inputs + ["r" + "".join(rank_axes)]) + "->" + "".join(in_axes), *projections, cores)


def masked_triplet_softmax(logits: Tensor, masks: list[Tensor | None]) -> Tensor:
    """Softmax over all triplets (the last L axes) with invalid slots set to weight exactly 0.

    logits: (batch, ..., n_1, ..., n_L) — any axes between batch and the L token axes (glimpses)
    get their own softmax; masks: per modality a bool (batch, n_l) (True = valid) or None.
    A sample whose every triplet is masked (no history at all) gets an all-zero map.
    """
    n_axes = len(masks)
    lead = logits.dim() - 1 - n_axes  # axes between batch and the token axes
    valid = torch.ones((logits.shape[0],) + (1,) * lead + logits.shape[1 + lead:], dtype=torch.bool,
                       device=logits.device)
    for axis, mask in enumerate(masks):
        if mask is not None:
            shape = [mask.shape[0]] + [1] * (lead + n_axes)
            shape[1 + lead + axis] = mask.shape[1]
            valid = valid & mask.reshape(shape)
    filled = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
    weights = torch.softmax(filled.flatten(1 + lead), dim=-1).view_as(logits)
    any_valid = valid.flatten(1 + lead).any(dim=-1).to(logits.dtype)
    return weights * valid.to(logits.dtype) * any_valid.view(any_valid.shape + (1,) * n_axes)


def joint_representation(attention: Tensor, values: list[Tensor]) -> Tensor:
    """z = Σ_{i..} M_{i..} (v1_i ⊙ v2_j ⊙ ...) (`eq:final_hypo`) without the full product tensor.

    attention: (batch, n_1, ..., n_L); values: L tensors (batch, n_l, d_z) -> (batch, d_z).
    A modality with a single token (n_l = 1) leaves the sum, its value multiplying the
    result (z = (Σ M v_i ⊙ ...) ⊙ v_l); with the default layouts (one image token, the steering history as one
    vector) z = (Σ_i M_i v1_i) ⊙ v2 ⊙ v3, one (1 × n1) @ (n1 × d_z) product per sample instead of
    (batch, n1, n2, d_z) broadcast products.
    """
    single = [l for l, v in enumerate(values) if v.shape[1] == 1]
    if not single:
        return _contract_values(attention, values)
    kept = [l for l in range(len(values)) if l not in single]
    scale = values[single[0]][:, 0]  # (batch, d_z): the single-token values' product
    for l in single[1:]:
        scale = scale * values[l][:, 0]
    attention = attention.reshape(attention.shape[0], *[attention.shape[1 + l] for l in kept])
    if not kept:
        return attention.reshape(-1, 1) * scale
    if len(kept) == 1:
        return torch.bmm(attention.unsqueeze(1), values[kept[0]]).squeeze(1) * scale
    return _contract_values(attention, [values[l] for l in kept]) * scale


def _contract_values(attention: Tensor, values: list[Tensor]) -> Tensor:
    """`joint_representation` over every token axis. Contracts the last modality first: each step removes one
    token axis and keeps d_z, so the largest intermediate is (batch, n_1, ..., n_{L-1}, d_z)."""
    letters = string.ascii_lowercase.replace("b", "").replace("d", "")
    axes = letters[: len(values)]
    # first step: Σ_k M_{..k} v_k  ->  (batch, n_1, ..., n_{L-1}, d_z)
    partial = torch.einsum(f"b{axes},b{axes[-1]}d->b{axes[:-1]}d", attention, values[-1])
    for position in range(len(values) - 2, -1, -1):
        # broadcast multiply + sum: an einsum here becomes batch*d_z tiny matmuls, several times slower
        value = values[position].reshape(values[position].shape[0], *([1] * position), *values[position].shape[1:])
        partial = (partial * value).sum(dim=position + 1)
    return partial


def attend_empty_history(history_mask: Tensor) -> Tensor:
    """Let a sample with no history at all (an episode's first frame) attend its most recent slot.

    history_mask (batch, history_len) bool -> the same, with slot -1 valid where no slot was.
    The slot's content is zeroed, so its embedding is a learned "no history yet" vector and the
    prediction still depends on the current image (an all-masked map would make z = 0).
    """
    empty = ~history_mask.any(dim=1, keepdim=True)  # branch-free, so it also runs under torch.func.vmap
    last = torch.arange(history_mask.shape[1], device=history_mask.device) == history_mask.shape[1] - 1
    return history_mask | (empty & last)


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class LTTDConfig:
    """The fusion network's hyper-parameters (paper: R = 32, d_z = 1024)."""

    inputs: str = "all"  # "all" | "image+frames" | "image+steering" (Table II ablations)
    hidden_dim: int = 256  # h: each modality's embedding size
    slices: int = 32  # R: Tucker slices of the attention tensor; h must be divisible by R
    glimpses: int = 2  # independent attention maps, their joint representations summed
    joint_dim: int = 1024  # d_z
    dropout: float = 0.1  # dropout in the fusion and the head (also read by every trained baseline head)
    # W_z with a bias = appending a constant 1 to each embedded modality before the trilinear form
    # (as Tensor Fusion Networks do), so z also holds the unimodal and bimodal terms.
    affine_joint: bool = True
    # LayerNorm on z before the head: a product of three factors spans orders of magnitude, and
    # normalising it made training far faster on the demo world.
    normalize_joint: bool = True
    # a linear autoregression on the steering history added to the output (`SteeringHighway`, LSTNet's
    # highway): "ar" (fitted in closed form before training, the fusion's output layer starting at zero, so
    # training starts exactly at the autoregression; then trained with the rest) | "ar_fixed" (the same, but
    # the fit is kept fixed) | "none". It is what lets LTTD match the autoregression where the history
    # explains most of the variance (10 fps; docs/experiments.md "Making LTTD earn its place" measures each
    # choice). It reads the steering history, so an input set without it ("image+frames") has no highway.
    highway: str = "ar"
    # which current-frame tokens form M3: "global" (the global token alone, n3 = 1: a linear map of the whole
    # final feature map, so no spatial detail is lost, and attention runs over the history) | "all" (the
    # backbone's global token and spatial cells, the paper's layout). Attention spread over 19 cells dilutes
    # the global token (and "global" is 20 % faster; docs/experiments.md "Making LTTD earn its place" measures
    # each choice)
    image_tokens: str = "global"
    # how the steering history forms M2: "per_step" (n2 = history_len elements of one angle each) | "vector"
    # (n2 = 1 element holding the whole standardised history and its validity bits, d2 = 2·history_len).
    # Attention mixes the elements of a modality with positive weights that sum to one, so per step the
    # fusion can hardly form a signed combination such as an extrapolation 2·s_{t-1} - s_{t-2}; as one
    # vector, the embedding MLP forms any such combination directly (docs/experiments.md "Making LTTD earn its
    # place" measures each choice). "per_step" is the paper's layout.
    steering_tokens: str = "vector"
    # the same choice for the previous frames' pooled features M1: "per_step" (n1 = history_len elements of d
    # each) | "vector" (n1 = 1 element: every previous frame's features concatenated, d1 = history_len·d, so
    # differences between frames, the motion, are one linear map away; it helped at 2 fps with the paper's
    # layout otherwise, not at 10 fps, where closed loop got worse: docs/experiments.md "Making LTTD earn its
    # place" measures each choice)
    frame_tokens: str = "per_step"
    # whether M2 also says, per history slot, where the angle comes from: measured (a recording, the car's
    # steering sensor, lagging the command and noisy) or a command the car followed as given (its own earlier
    # prediction driving by itself; in DAgger's rollouts the expert's steps too), and the highway then
    # extrapolates measured angles only. Without it one network must serve both histories, and the
    # history-dominated regime forces a trade: trained on its own rollouts (`train.history_rollout_*`) LTTD
    # drives well but loses ground-truth accuracy to the AR, trained without them it extrapolates its own
    # errors in closed loop. Needs nothing at inference but the caller saying which angles it measured
    # (`StreamingPredictor.step`'s `previous_steering_rad`), but training on its own predictions
    # (`train.history_rollout_fraction` > 0; a run refuses it otherwise). False is the paper's layout.
    history_provenance: bool = False
    # where a history slot's learned lag embedding enters its element's embedding: "before_activation"
    # (E = ReLU(W m + b + lag)) | "after_activation" (E = ReLU(W m + b) + lag). After it, a frame's embedding
    # and its attention and joint projections are the same whichever slot holds it, so `LTTDModel` computes
    # them once per frame of a run (`LTTDFusion.frame_projections`) and adds each slot's lag terms to the
    # windows, instead of once per target and slot: 16 targets of history 5 share 21 frames, not 80
    # (`benchmarks/federated_rounds.py --compare-before` measures the speed, docs/experiments.md
    # "Making LTTD earn its place" the accuracy: the same over both regimes, 3 seeds). A stored config without
    # the key was written before this default and reads as "before_activation" (STORED_DEFAULTS)
    lag_embedding: str = "after_activation"

    # what a stored config (a run's config.json, a checkpoint) that lacks a key was written with, where today's
    # default differs: `ltfed.config.upgrade_stored` fills them in, so an old checkpoint keeps its meaning
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {"lag_embedding": "before_activation"}
    # keys that left the config, and why: a stored config drops them (`upgrade_stored`), a user's is told why
    RETIRED_KEYS: ClassVar[dict[str, str]] = {
        "contraction": "the fusion always contracts the modalities fewest tokens first (the same maths)"}

    def __post_init__(self) -> None:
        check_choice("model.fusion.inputs", self.inputs, sorted(INPUT_SETS))
        for name in ("hidden_dim", "slices", "glimpses", "joint_dim"):
            check_at_least(f"model.fusion.{name}", getattr(self, name), 1)
        if self.hidden_dim % self.slices:
            raise ConfigError(
                f"model.fusion.hidden_dim ({self.hidden_dim}) must be divisible by model.fusion.slices ({self.slices})"
            )
        check_between("model.fusion.dropout", self.dropout, 0, 1)
        for name in ("steering_tokens", "frame_tokens"):
            check_choice(f"model.fusion.{name}", getattr(self, name), HISTORY_TOKENS)
        check_choice("model.fusion.image_tokens", self.image_tokens, IMAGE_TOKENS)
        check_choice("model.fusion.highway", self.highway, HIGHWAYS)
        check_choice("model.fusion.lag_embedding", self.lag_embedding, LAG_EMBEDDINGS)

    @property
    def modalities(self) -> tuple[str, ...]:
        return INPUT_SETS[self.inputs]

    @property
    def uses_highway(self) -> bool:
        """Whether the model gets a highway: asked for, and the steering history is among the inputs."""
        return self.highway != "none" and "steering" in self.modalities


# --------------------------------------------------------------------------- model


class FrameProjections(NamedTuple):
    """What the fusion computes of each history frame before its slot is known (`lag_embedding` after the
    activation): its attention factor E W_a (..., glimpses·R·p) and its joint value E W_z (..., d_z), both
    without the slot's lag terms, and those lag terms: each slot's lag embedding through the same projections,
    lag W_a (history_len, glimpses·R·p) and lag W_z + b_z (history_len, d_z) (`LTTDFusion.frames_in_slots`
    adds them)."""

    factor: Tensor
    value: Tensor
    lag_factor: Tensor
    lag_value: Tensor


class LTTDFusion(nn.Module):
    """Unitary attention decoupling + PARALIND factorisation + Hadamard joint representation."""

    def __init__(self, config: LTTDConfig, *, frame_dim: int, token_dim: int, history_len: int) -> None:
        super().__init__()
        self.config = config
        self.history_len = history_len
        h, g, r = config.hidden_dim, config.glimpses, config.slices
        rank = h // r
        # the history modalities given as one vector each (n_l = 1) instead of one element per previous step
        self.vectors = {m for m, layout in (("frames", config.frame_tokens), ("steering", config.steering_tokens))
                        if layout == "vector"}
        # the steering's per-slot flags: validity (vector layout) and provenance (`history_provenance`)
        flags = int("steering" in self.vectors) + int(config.history_provenance)
        in_dims = {"frames": (frame_dim + 1) * history_len if "frames" in self.vectors else frame_dim,
                   "steering": (1 + flags) * history_len if "steering" in self.vectors else 1 + flags,
                   "image": token_dim}
        self.modalities = config.modalities
        self.embed = nn.ModuleDict({m: nn.Linear(in_dims[m], h) for m in self.modalities})
        # learned lag embedding of the history slots (oldest first); the image tokens carry
        # their own positional embedding from the backbone, a history vector its order.
        per_slot = [m for m in self.modalities if m != "image" and m not in self.vectors]
        self.lag_embedding = nn.ParameterDict({m: nn.Parameter(torch.zeros(history_len, h)) for m in per_slot})
        self.dropout = nn.Dropout(config.dropout)
        # attention side: per glimpse and modality, W_l = [W_l1 | ... | W_lR]  (h -> R * p)
        self.attention_proj = nn.ModuleDict({m: nn.Linear(h, g * r * rank, bias=False) for m in self.modalities})
        n = len(self.modalities)
        core_scale = 1.0 / math.sqrt(rank ** (n - 1))
        self.cores = nn.Parameter(torch.randn(g, r, *([rank] * n)) * core_scale)
        # joint side: W_zl (h -> d_z), shared by the glimpses
        self.joint_proj = nn.ModuleDict(
            {m: nn.Linear(h, config.joint_dim, bias=config.affine_joint) for m in self.modalities}
        )
        self.out_dim = config.joint_dim

    @torch.no_grad()
    def forget_provenance_input(self) -> None:
        """Zero the steering embedding's weights on the provenance bits (the last block of its input: the last
        history_len columns of the vector layout, the last column per step): the bits then change nothing."""
        if not self.config.history_provenance or "steering" not in self.embed:
            return
        weight = self.embed["steering"].weight  # (h, in)
        weight[:, -(self.history_len if "steering" in self.vectors else 1):] = 0.0

    def embed_modalities(
        self, frames: Tensor, steering: Tensor, tokens: Tensor, valid: Tensor | None = None,
        own: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Embedded modalities E_l, each (batch, n_l, h); valid (batch, history_len): the real history slots;
        own (batch, history_len): the slots holding the model's own predictions (read with `history_provenance`).
        frames None (they came as `FrameProjections`): the frames are left out of the result."""
        bits = torch.ones_like(steering) if valid is None else valid.to(steering.dtype)  # which slots are real
        provenance = []  # with `history_provenance`: 1 where the slot holds the model's own prediction
        if self.config.history_provenance:
            provenance.append(torch.zeros_like(steering) if own is None else (own & bits.bool()).to(steering.dtype))
        raw = {"frames": frames, "image": tokens}
        if "steering" in self.vectors:  # (batch, 1, (2 or 3) * history_len): the angles, validity[, provenance]
            raw["steering"] = torch.cat([steering, bits, *provenance], dim=-1).unsqueeze(1)
        else:  # (batch, history_len, 1 or 2): per slot the angle[, provenance]
            raw["steering"] = torch.stack([steering, *provenance], dim=-1)
        if "frames" in self.vectors:  # (batch, 1, history_len * (d + 1)): the frames and their validity
            raw["frames"] = torch.cat([frames.flatten(1), bits], dim=-1).unsqueeze(1)
        embedded = {}
        after = self.config.lag_embedding == "after_activation"
        for m in self.modalities:
            if raw[m] is None:  # the frames, given as `FrameProjections`
                continue
            x = self.embed[m](raw[m])
            lag = self.lag_embedding[m] if m in self.lag_embedding else None
            if lag is not None and not after:
                x = x + lag
            x = self.dropout(torch.relu(x))
            embedded[m] = x + lag if lag is not None and after else x
        return embedded

    @property
    def shares_frames(self) -> bool:
        """Whether a history frame's projections are the same in every slot (the frames per step, the lag added
        after the activation), so that `frame_projections` may compute them once per frame."""
        return self.config.lag_embedding == "after_activation" and "frames" in self.lag_embedding

    def frame_projections(self, frames: Tensor) -> FrameProjections:
        """frames (..., d1): pooled features of frames, zero where a position holds none -> each frame's
        attention factor (..., glimpses·R·p) and joint value (..., d_z) before its slot's lag terms, and the lag
        terms (only with `shares_frames`). Window the first two per target and pass them to `forward` as its
        `frames`.

        The lag embedding's rows go through each projection together with the frames' (one matrix product,
        split after): under the batched engine's vmap a second product would make a second per-silo weight
        gradient (K = history_len rows) and a sum of the two, (S, d_z, h) each."""
        e = self.dropout(torch.relu(self.embed["frames"](frames)))
        # F.linear, not the modules: a module called on a parameter trips torch's module tracker (FLOP
        # counting) under no_grad, where that input requires grad yet has no autograd node
        attention, joint = self.attention_proj["frames"], self.joint_proj["frames"]
        lag = self.lag_embedding["frames"]  # (history_len, h)
        rows = torch.cat([e.reshape(-1, e.shape[-1]), lag.to(e.dtype)])
        split = rows.shape[0] - lag.shape[0]
        factor, value = F.linear(rows, attention.weight), F.linear(rows, joint.weight)
        lag_value = value[split:] if joint.bias is None else value[split:] + joint.bias
        return FrameProjections(factor[:split].view(*e.shape[:-1], -1), value[:split].view(*e.shape[:-1], -1),
                                factor[split:], lag_value)

    def frames_in_slots(self, windows: FrameProjections) -> FrameProjections:
        """Windows (batch, history_len, ·) of `frame_projections` -> the projections of the embedded slots:
        (e + lag) W_a = e W_a + lag W_a and (e + lag) W_z + b_z = e W_z + (lag W_z + b_z)."""
        return windows._replace(factor=windows.factor + windows.lag_factor, value=windows.value + windows.lag_value)

    def attention(self, embedded: dict[str, Tensor], history_mask: Tensor | None) -> Tensor:
        """Attention maps (batch, glimpses, n_1, ..., n_L) over the present modalities."""
        return self.attention_maps({m: self.attention_proj[m](embedded[m]) for m in self.modalities}, history_mask)

    def attention_maps(self, projected: dict[str, Tensor], history_mask: Tensor | None) -> Tensor:
        """The maps from each modality's projection E_l W_l (batch, n_l, glimpses·R·p)."""
        g, r = self.config.glimpses, self.config.slices
        masks = [None if m == "image" or m in self.vectors else history_mask for m in self.modalities]
        factors = []  # per modality (batch, glimpses, n_l, R, p)
        for m in self.modalities:
            factors.append(projected[m].view(*projected[m].shape[:2], g, r, -1).transpose(1, 2))
        logits = decomposed_logits(factors, self.cores)
        return masked_triplet_softmax(logits, masks)

    def forward(self, frames: Tensor | FrameProjections, steering: Tensor, tokens: Tensor,
                history_mask: Tensor | None = None, own: Tensor | None = None) -> Tensor:
        """frames (batch, history_len, d1), or with `shares_frames` the windows (batch, history_len, ·) of their
        `frame_projections` (zero where a slot holds no frame), steering (batch, history_len), tokens (batch,
        n_tokens, d3), history_mask (batch, history_len) bool (True = real history), own (batch, history_len)
        bool or None (True = the model's own prediction, False or None = measured) -> z (batch, d_z)."""
        valid = history_mask
        given = frames if isinstance(frames, FrameProjections) else None
        if history_mask is not None:
            if given is None:
                frames = frames * history_mask[..., None]  # padded content never matters
            steering = steering * history_mask
            history_mask = attend_empty_history(history_mask)
        embedded = self.embed_modalities(None if given is not None else frames, steering, tokens, valid, own)
        projected = {m: self.attention_proj[m](x) for m, x in embedded.items()}
        values = {m: self.joint_proj[m](x) for m, x in embedded.items()}
        if given is not None:
            slots = self.frames_in_slots(given)
            projected["frames"], values["frames"] = slots.factor, slots.value
        maps = self.attention_maps(projected, history_mask)
        # W_z is shared by the glimpses, so Σ_g z_g = z(Σ_g M_g): one contraction instead of one per glimpse
        return joint_representation(maps.sum(dim=1), [values[m] for m in self.modalities])


def vectorised_sizes(*, frame_dim: int, token_dim: int, n_tokens: int, history_len: int) -> dict[str, int]:
    """dM_l = n_l·d_l, the length of each modality flattened to one vector."""
    return {"frames": history_len * frame_dim, "steering": history_len * 1, "image": n_tokens * token_dim}


def full_interaction_parameters(*, frame_dim: int, token_dim: int, n_tokens: int, history_len: int,
                                joint_dim: int, inputs: str = "all") -> int:
    """Parameters of the fully parameterised T ∈ R^{dM1 × dM2 × dM3 × d_z} (`eq:hypothesis`), dMl = n_l·d_l."""
    sizes = vectorised_sizes(frame_dim=frame_dim, token_dim=token_dim, n_tokens=n_tokens, history_len=history_len)
    count = joint_dim
    for m in INPUT_SETS[inputs]:
        count *= sizes[m]
    return count
