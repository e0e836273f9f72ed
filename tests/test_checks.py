"""The validation helpers every config uses: one error naming the field, the value and what is valid."""

from __future__ import annotations

import math

import pytest

from ltfed.checks import check_at_least, check_between, check_choice, check_positive
from ltfed.errors import ConfigError


def test_a_choice_outside_the_valid_ones_names_the_field_and_lists_them():
    check_choice("train.optimizer", "adam", ("adam", "sgd"))
    with pytest.raises(ConfigError, match=r"train.optimizer: unknown 'lion'; valid: \['adam', 'sgd'\]"):
        check_choice("train.optimizer", "lion", ("adam", "sgd"))


@pytest.mark.parametrize("value", [0, -1, math.nan])
def test_at_least_refuses_smaller_values_and_nan(value):
    check_at_least("model.history_len", 1, 1)
    with pytest.raises(ConfigError, match=r"model.history_len must be >= 1 \(0: none\), got"):
        check_at_least("model.history_len", value, 1, note="(0: none)")


@pytest.mark.parametrize("value", [0.0, -1e-3, math.inf, math.nan])
def test_positive_refuses_zero_negatives_infinity_and_nan(value):
    check_positive("train.lr", 1e-3)
    with pytest.raises(ConfigError, match="train.lr must be > 0 seconds"):
        check_positive("train.lr", value, unit="seconds")


def test_between_includes_or_excludes_each_end_as_asked():
    check_between("p", 0.0, 0, 1)
    check_between("p", 1.0, 0, 1, include_high=True)
    with pytest.raises(ConfigError, match=r"p must be in \[0, 1\), got 1.0"):
        check_between("p", 1.0, 0, 1)
    with pytest.raises(ConfigError, match=r"p must be in \(0, 1\], got 0.0"):
        check_between("p", 0.0, 0, 1, include_low=False, include_high=True)
    with pytest.raises(ConfigError, match="got nan"):
        check_between("p", math.nan, 0, 1)


@pytest.mark.parametrize("override, field", [
    ("train.weight_decay=-5", "train.weight_decay"), ("train.lr=inf", "train.lr"),
    ("train.grad_clip=-1", "train.grad_clip"), ("train.warmup_steps=-1", "train.warmup_steps"),
    ("train.patience=-2", "train.patience"), ("train.augment_shift_px=-1", "train.augment_shift_px"),
    ("federation.monitor.checkpoint_every=-1", "federation.monitor.checkpoint_every"),
    ("federation.sfl.fedprox_mu=-0.1", "federation.sfl.fedprox_mu"),
])
def test_out_of_range_training_values_are_refused_naming_the_field(override, field):
    from ltfed.config import load_config
    from ltfed.run.config import RunConfig

    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(RunConfig, overrides=[override])
