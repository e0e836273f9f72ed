"""One way to say a config value is wrong: a `ConfigError` that names the field (`where`, e.g.
"train.lr"), what it got, and what would be valid. NaN never passes a range check."""

from __future__ import annotations

import math
from typing import Any, Iterable

from ltfed.errors import ConfigError


def check_choice(where: str, value: Any, valid: Iterable[Any]) -> None:
    """`value` must be one of `valid`: "where: unknown 'x'; valid: [...]"."""
    options = list(valid)
    if value not in options:
        raise ConfigError(f"{where}: unknown {value!r}; valid: {options}")


def check_at_least(where: str, value: float, minimum: float, *, note: str = "") -> None:
    """value >= minimum (and not NaN): "where must be >= minimum[ note], got value"."""
    if not value >= minimum:
        raise ConfigError(f"{where} must be >= {minimum}{f' {note}' if note else ''}, got {value}")


def check_positive(where: str, value: float, *, unit: str = "") -> None:
    """0 < value < inf: "where must be > 0[ unit], got value"."""
    if not 0 < value < math.inf:
        raise ConfigError(f"{where} must be > 0{f' {unit}' if unit else ''} (and finite), got {value}")


def check_between(where: str, value: float, low: float, high: float, *, include_low: bool = True,
                  include_high: bool = False) -> None:
    """value in the interval from low to high, each end included or not: "where must be in [low, high), got value"."""
    above = value >= low if include_low else value > low
    below = value <= high if include_high else value < high
    if not (above and below):
        interval = f"{'[' if include_low else '('}{low}, {high}{']' if include_high else ')'}"
        raise ConfigError(f"{where} must be in {interval}, got {value}")
