"""Server-based FL (SFL): FedAvg (`eq:aggr_model`, with participation λ_i ∈ {0, 1} and optional data-size
weights), robust aggregation (median, trimmed mean), and FedProx's proximal term."""

from __future__ import annotations

import math

import torch
from ltfed.federated.algorithms.stacking import (
    StackedState,
    broadcast,
    is_mixable,
    n_silos_of,
)
from torch import Tensor


def aggregation_coefficients(n_silos: int, weights: Tensor | None = None,
                             participation: Tensor | None = None) -> Tensor:
    """c_i = λ_i w_i / Σ_j λ_j w_j, `(S,)` float64; raises ValueError if no silo contributes."""
    w = torch.ones(n_silos, dtype=torch.float64) if weights is None else torch.as_tensor(weights).double()
    lam = torch.ones(n_silos, dtype=torch.bool) if participation is None else torch.as_tensor(participation).bool()
    if w.shape != (n_silos,) or lam.shape != (n_silos,):
        raise ValueError(f"weights and participation must have shape ({n_silos},), "
                         f"got {tuple(w.shape)} and {tuple(lam.shape)}")
    if not torch.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"weights must be finite and non-negative, got {w.tolist()}")
    c = torch.where(lam, w, torch.zeros_like(w))
    total = c.sum()
    if total <= 0:
        raise ValueError("no silo contributes to the aggregate: participation is all-zero "
                         f"({lam.int().tolist()}) or the participating silos' weights are zero")
    return c / total


def fedavg(stacked: StackedState, weights: Tensor | None = None,
           participation: Tensor | None = None) -> dict[str, Tensor]:
    """The global model θ = Σ_i λ_i w_i θ_i / Σ_i λ_i w_i (`eq:aggr_model`): `name -> (*shape)`.

    weights:       `(S,)` non-negative, e.g. each silo's number of samples; None = equal (the paper).
    participation: `(S,)` bool λ_i; None = every silo. Non-participating silos are dropped before
                   the sum, so their values (even NaN) have no influence; so are silos of weight 0.
    Integer/bool entries: the maximum over the contributing silos.
    """
    n = n_silos_of(stacked)
    c = aggregation_coefficients(n, weights, participation)
    index = torch.nonzero(c > 0).squeeze(1)  # drop silos with λ_i w_i = 0 before summing: 0 · NaN is NaN
    c = c[index]
    out = {}
    for name, value in stacked.items():
        chosen = value[index.to(value.device)]
        if is_mixable(value):
            out[name] = torch.tensordot(c.to(dtype=value.dtype, device=value.device), chosen, dims=1)  # (k,)·(k, ...)
        else:
            out[name] = chosen.amax(dim=0)
    return out


def robust_average(stacked: StackedState, participation: Tensor | None = None, *, method: str = "median",
                   trim_fraction: float = 0.1) -> dict[str, Tensor]:
    """A global model `name -> (*shape)` that a few poisoned silos cannot drag: coordinate by coordinate
    over the k participating silos, the median (the mean of the two middle values for even k; robust
    to ⌊(k−1)/2⌋ arbitrary silos) or the trimmed mean (the mean after dropping the t = ⌊trim_fraction·k⌋
    lowest and highest values; robust to t). Silos are unweighted. Integer/bool entries: the maximum."""
    n = n_silos_of(stacked)
    lam = torch.ones(n, dtype=torch.bool) if participation is None else torch.as_tensor(participation).bool()
    index = torch.nonzero(lam).squeeze(1)
    k = len(index)
    if k == 0:
        raise ValueError("no silo contributes to the aggregate: participation is all-zero")
    if method not in ("median", "trimmed_mean"):
        raise ValueError(f"method must be median or trimmed_mean, got {method!r}")
    trim = int(math.floor(trim_fraction * k)) if method == "trimmed_mean" else 0
    if k - 2 * trim < 1:
        raise ValueError(f"trim_fraction {trim_fraction} drops every one of the {k} silos")
    out = {}
    for name, value in stacked.items():
        chosen = value[index.to(value.device)]
        if not is_mixable(value):
            out[name] = chosen.amax(dim=0)
        elif method == "median":
            ordered = chosen.sort(dim=0).values
            out[name] = (ordered[(k - 1) // 2] + ordered[k // 2]) / 2
        else:
            out[name] = chosen.sort(dim=0).values[trim:k - trim].mean(dim=0)
    return out




def fedavg_round(stacked: StackedState, weights: Tensor | None = None,
                 participation: Tensor | None = None) -> StackedState:
    """One server round: aggregate with `fedavg`, then send the global model to EVERY silo.

    Non-participating silos also receive the new global model (standard FedAvg: a silo that
    skipped a round restarts from the current global model next time), but have no influence on it.
    """
    return broadcast(fedavg(stacked, weights, participation), n_silos_of(stacked))


def _prox_pairs(params: dict[str, Tensor], global_params: dict[str, Tensor]):
    for name, value in params.items():
        if not is_mixable(value):
            continue
        if name not in global_params:
            raise ValueError(f"global_params has no entry {name!r}")
        yield name, value, global_params[name].detach()


def fedprox_gradient(params: dict[str, Tensor], global_params: dict[str, Tensor],
                     mu: float) -> dict[str, Tensor]:
    """∇ of FedProx's proximal term: μ (θ − θ_global), to add to the local gradient.

    `params` may be one silo's `(*shape)` or stacked `(S, *shape)`; `global_params` is `(*shape)`
    (broadcast over silos) or the same shape as `params`. Integer entries are skipped.
    """
    return {name: mu * (value.detach() - g) for name, value, g in _prox_pairs(params, global_params)}


def fedprox_penalty(params: dict[str, Tensor], global_params: dict[str, Tensor], mu: float) -> Tensor:
    """FedProx's proximal term μ/2 ||θ − θ_global||², a differentiable scalar.

    With stacked `params` it is the sum of the silos' penalties, so its gradient with respect to
    silo i's parameters is silo i's own `fedprox_gradient`.
    """
    terms = [((value - g) ** 2).sum() for _, value, g in _prox_pairs(params, global_params)]
    device = next(iter(params.values())).device if params else None
    total = torch.stack(terms).sum() if terms else torch.zeros((), device=device)
    return 0.5 * mu * total
