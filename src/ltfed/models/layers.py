"""Small reusable layers: conv-BN-activation, pre-activation residual block, grid-to-token head,
pre-norm transformer block, and the baselines' fusion layers (FADNet's accumulation, the fully
parameterised multilinear interaction, a GRU over masked history).

Shapes use N = batch, C = channels, H/W = spatial size, L = sequence length, D = width.
"""

from __future__ import annotations

import math
import string
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def conv_out_size(size: int, *, kernel_size: int, stride: int, padding: int) -> int:
    """Spatial output size of a convolution along one axis (no dilation)."""
    return (size + 2 * padding - kernel_size) // stride + 1


class ConvBNAct(nn.Sequential):
    """Conv2d (no bias, 'same'-style padding) -> BatchNorm2d -> activation.

    (N, C_in, H, W) -> (N, C_out, ceil(H / stride), ceil(W / stride)) for odd kernels.
    The children are named `0` (conv), `1` (BN), `2` (activation), so state-dict keys read
    `<prefix>.0.weight`, `<prefix>.1.running_mean`, ... (torchvision's Conv2dNormActivation layout).
    """

    def __init__(
        self,
        *,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        groups: int = 1,
        activation: type[nn.Module] = nn.ReLU,
        norm: str = "batch",
    ) -> None:
        padding = (kernel_size - 1) // 2
        super().__init__(
            nn.Conv2d(
                in_channels, out_channels, kernel_size, stride, padding, groups=groups, bias=False
            ),
            make_norm(norm, out_channels),
            activation(inplace=True),
        )


NORMS = ("batch", "group")


def make_norm(kind: str, channels: int) -> nn.Module:
    """BatchNorm2d, or GroupNorm (groups of up to 8 channels): no running statistics, so nothing
    silo-specific to average in federated learning (BN statistics of non-IID silos do not average)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        groups = max(g for g in range(1, min(8, channels) + 1) if channels % g == 0)
        return nn.GroupNorm(groups, channels)
    raise ValueError(f"unknown norm {kind!r}; valid: {list(NORMS)}")


class GridTokenHead(nn.Module):
    """Turns a final feature map into tokens: [global token, one token per spatial cell].

    (N, C, h, w) -> (N, 1 + h * w, D). Cell tokens (row-major order) are a shared linear
    projection of the cell's C channels plus a learnable positional embedding, so each token
    knows where in the image it sits. The global token is a linear projection of either the
    flattened map (`global_pool="flatten"`, spatially aware) or its spatial mean
    (`global_pool="mean"`).
    """

    def __init__(
        self,
        *,
        channels: int,
        grid: tuple[int, int],
        embed_dim: int,
        global_pool: Literal["flatten", "mean"],
    ) -> None:
        super().__init__()
        if global_pool not in ("flatten", "mean"):
            raise ValueError(f"global_pool must be 'flatten' or 'mean', got {global_pool!r}")
        self.grid = grid
        self.global_pool = global_pool
        n_cells = grid[0] * grid[1]
        self.cell_proj = nn.Linear(channels, embed_dim)
        self.pos_embed = nn.Parameter(torch.zeros(1, n_cells, embed_dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        global_in = channels * n_cells if global_pool == "flatten" else channels
        self.global_proj = nn.Linear(global_in, embed_dim)

    def forward(self, fmap: Tensor) -> Tensor:
        """fmap (N, C, h, w) -> tokens (N, 1 + h * w, D)."""
        cells = self.cell_proj(fmap.flatten(2).transpose(1, 2)) + self.pos_embed
        pooled = fmap.flatten(1) if self.global_pool == "flatten" else fmap.mean(dim=(2, 3))
        return torch.cat([self.global_proj(pooled).unsqueeze(1), cells], dim=1)


class MultiHeadSelfAttention(nn.Module):
    """Multi-head self-attention with a fused QKV projection: (N, L, D) -> (N, L, D)."""

    def __init__(self, *, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"attention width {dim} is not divisible by heads={heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        n, length, dim = x.shape
        qkv = self.qkv(x).view(n, length, 3, self.heads, dim // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (N, heads, L, D / heads)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(n, length, dim))


class TransformerBlock(nn.Module):
    """Pre-norm encoder block: x + MHSA(LN(x)), then x + MLP(LN(x)) with GELU. (N, L, D) -> (N, L, D)."""

    def __init__(self, *, dim: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        hidden = int(round(dim * mlp_ratio))
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiHeadSelfAttention(dim=dim, heads=heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PreActResidualBlock(nn.Module):
    """DroNet's residual block (Loquercio et al. 2018): norm-ReLU-conv3x3/stride, norm-ReLU-conv3x3,
    plus a conv1x1/stride shortcut. (N, C_in, H, W) -> (N, C_out, ceil(H / stride), ceil(W / stride)).

    Convolutions keep their bias, as in DroNet, so the parameter count matches the original.
    """

    def __init__(self, *, in_channels: int, out_channels: int, stride: int = 2, norm: str = "batch") -> None:
        super().__init__()
        self.residual = nn.Sequential(
            make_norm(norm, in_channels), nn.ReLU(),
            nn.Conv2d(in_channels, out_channels, 3, stride, 1),
            make_norm(norm, out_channels), nn.ReLU(),
            nn.Conv2d(out_channels, out_channels, 3, 1, 1),
        )
        self.shortcut = nn.Conv2d(in_channels, out_channels, 1, stride)

    def forward(self, x: Tensor) -> Tensor:
        return self.shortcut(x) + self.residual(x)


class Accumulation(nn.Module):
    """FADNet's accumulation layer: a learnt weighted sum of n features, one scalar weight per input.

    (N, n, D) -> (N, D): f_c = sum_h w_h f_h. Unlike a fully connected layer it weighs whole
    features, not their entries, so it has only n parameters (initialised to 1 / n, the mean).
    """

    def __init__(self, n_inputs: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.full((n_inputs,), 1.0 / n_inputs))

    def forward(self, features: Tensor) -> Tensor:
        return torch.einsum("nhd,h->nd", features, self.weight)


class FullInteraction(nn.Module):
    """A fully parameterised multilinear map of L vectors (Tensor-Fusion style, `eq:hypothesis`).

    vectors: L tensors (N, p_l) -> z (N, d_z), z_d = sum_{i..} T_{i..d} u1_i u2_j ..., where
    u_l = [v_l, 1]: the appended 1 makes z also hold every lower-order (bi-, uni-linear, bias) term.
    T has prod_l (p_l + 1) * d_z parameters, `parameter_count(in_dims, out_dim)`.
    """

    def __init__(self, in_dims: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        if not 1 <= len(in_dims) <= 10:
            raise ValueError(f"FullInteraction takes 1 to 10 inputs, got {len(in_dims)}")
        sizes = [d + 1 for d in in_dims]
        fan_in = math.prod(sizes)
        self.tensor = nn.Parameter(torch.randn(*sizes, out_dim) / math.sqrt(fan_in))

    @staticmethod
    def parameter_count(in_dims: tuple[int, ...], out_dim: int) -> int:
        return math.prod(d + 1 for d in in_dims) * out_dim

    def forward(self, vectors: list[Tensor]) -> Tensor:
        axes = string.ascii_lowercase[:len(vectors)]  # one letter per input; "z" is the output axis
        augmented = [torch.cat([v, v.new_ones(v.shape[0], 1)], dim=1) for v in vectors]
        # contract the last input first: the largest intermediate is (N, p_1 .. p_{L-1}, d_z), never N x |T|
        out = torch.einsum(f"N{axes[-1]},{axes}z->N{axes[:-1]}z", augmented[-1], self.tensor)
        for position in range(len(vectors) - 2, -1, -1):
            kept = axes[:position + 1]
            out = torch.einsum(f"N{kept}z,N{axes[position]}->N{kept[:-1]}z", out, augmented[position])
        return out


class MaskedGRU(nn.Module):
    """A GRU over a sequence whose padded steps are skipped: (N, L, D_in), mask (N, L) -> (N, hidden).

    A padded step leaves the hidden state untouched, so padded inputs (and how many there are)
    never change the output; a sequence with no valid step returns the initial state (zeros).
    A GRUCell loop rather than nn.GRU + packing: L is a handful of history slots, and the loop
    also runs under torch.func.vmap (the batched federated engine).
    """

    def __init__(self, *, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.cell = nn.GRUCell(input_dim, hidden_dim)

    def forward(self, sequence: Tensor, mask: Tensor) -> Tensor:
        hidden = sequence.new_zeros(sequence.shape[0], self.hidden_dim)
        for t in range(sequence.shape[1]):
            hidden = torch.where(mask[:, t, None], self.cell(sequence[:, t], hidden), hidden)
        return hidden


def least_squares(gram: Tensor, moment: Tensor, ridge: float = 1e-6) -> Tensor:
    """Solution w of the ridge-regularised normal equations (XᵀX + ridge·I) w = Xᵀy, in float64.

    gram (k, k) = XᵀX and moment (k,) = Xᵀy are sums over samples, so the silos of a federation can
    each compute their own and the sum gives exactly the fit on all their data."""
    gram = gram.double()
    return torch.linalg.solve(gram + ridge * torch.eye(gram.shape[0], dtype=torch.float64), moment.double())


class SteeringHighway(nn.Module):
    """A linear autoregression on the standardised steering history: b + Σ_l a_l s_{t-l}.

    steering_history (N, L) standardised, padded slots already zero -> (N,). Added to a fusion
    head's output it is LSTNet's "highway": with `fit` at the closed-form least-squares solution
    and the head's output layer starting at zero, the model starts exactly where the
    autoregression ends and its network learns the residual the steering history cannot explain.
    `trainable=False` keeps the fit fixed (buffers-like parameters that no optimiser touches).
    """

    def __init__(self, history_len: int, *, trainable: bool = True, own_weights: bool = False) -> None:
        super().__init__()
        self.weights = nn.Parameter(torch.zeros(history_len), requires_grad=trainable)
        # (1,), not 0-d: every tensor of the model (and its optimiser state) then has a shape that
        # survives transports that cannot carry 0-d arrays (Flower's ArrayRecord)
        self.bias = nn.Parameter(torch.zeros(1), requires_grad=trainable)
        # separate weights for the slots that hold the model's own predictions (closed loop), starting at
        # zero and always trained: the least-squares fit extrapolates measured angles, and fed its own
        # predictions that extrapolation amplifies their errors
        self.own_weights = nn.Parameter(torch.zeros(history_len)) if own_weights else None

    def forward(self, steering_history: Tensor, own_mask: Tensor | None = None) -> Tensor:
        """own_mask (N, L) bool or None: the slots holding own predictions (read by `own_weights` only)."""
        if self.own_weights is None or own_mask is None:
            return steering_history @ self.weights + self.bias
        own = steering_history * own_mask
        return (steering_history - own) @ self.weights + own @ self.own_weights + self.bias

    @torch.no_grad()
    def fit(self, gram: Tensor, moment: Tensor, ridge: float = 1e-6) -> None:
        """Set the weights and bias from the design [history (L), 1]'s XᵀX (L+1, L+1) and Xᵀy (L+1,)."""
        solution = least_squares(gram, moment, ridge)
        self.weights.copy_(solution[:-1].to(self.weights.dtype))
        self.bias.copy_(solution[-1:].to(self.bias.dtype))
