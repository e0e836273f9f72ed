"""Who takes part in a round: the silos an SFL round draws (`draw_participation`) and the silos that are up
(`draw_availability`, each independently)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def draw_participation(rng: np.random.Generator, n_silos: int, fraction: float) -> Tensor:
    """λ (n_silos,) bool for one SFL round: max(1, round(fraction · n_silos)) silos drawn from `rng`
    without replacement (the simulator and the Flower server both draw it this way)."""
    k = max(1, round(fraction * n_silos))
    participation = torch.zeros(n_silos, dtype=torch.bool)
    participation[torch.from_numpy(rng.choice(n_silos, size=k, replace=False))] = True
    return participation


def draw_availability(rng: np.random.Generator, n_silos: int, probability: float) -> Tensor:
    """up (n_silos,) bool: each silo is up independently with `probability`, from ONE `rng.random(n_silos)`
    draw; at probability 1 nothing is drawn, so a run where every silo is always up draws what it drew before."""
    if not 0 < probability <= 1:
        raise ValueError(f"availability probability must be in (0, 1], got {probability}")
    if probability == 1:
        return torch.ones(n_silos, dtype=torch.bool)
    return torch.from_numpy(rng.random(n_silos) < probability)
