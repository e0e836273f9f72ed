"""Any value of any type for any configuration key gives a run config or one line (ConfigError), never a
traceback: the keys of `RunConfig`, drawn by hypothesis, with NaN, infinities, huge and negative numbers,
strings, lists, tables and null, checked as `ltfed train` checks a config before it makes a run folder (a
key naming a file, such as `model.backbone.weights`, is refused as the missing file it names)."""

from __future__ import annotations

import dataclasses
import math
import typing

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ltfed.errors import LtfedError
from ltfed.run.pipeline import check_closed_loop_training
from ltfed.run.resources import check_fits
from ltfed.run.config import RunConfig


def leaf_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of the config dataclass `cls` whose value is not itself a config section."""
    hints = typing.get_type_hints(cls)
    keys = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            keys += leaf_keys(kind, f"{prefix}{f.name}.")
        else:
            keys.append(prefix + f.name)
    return keys


KEYS = leaf_keys(RunConfig)
SCALARS = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1, 2**31, 2**63, -(2**63), 10**30]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 1e30]),
    st.text(max_size=12),
    st.sampled_from(["", "auto", "none", "gaia", "lttd", "../..", "\n", "synthetic:0", "x" * 300]),
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=4), st.dictionaries(st.text(max_size=5), SCALARS, max_size=2))


def nested(key: str, value) -> dict:
    out: dict = {}
    node = out
    *sections, last = key.split(".")
    for part in sections:
        node = node.setdefault(part, {})
    node[last] = value
    return out


def test_the_fuzz_reaches_every_section_of_the_config():
    assert len(KEYS) > 100
    assert {k.split(".")[0] for k in KEYS} >= {"data", "model", "train", "federation", "drive", "name"}


@settings(max_examples=400, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(KEYS), VALUES), min_size=1, max_size=3))
def test_any_value_of_any_key_is_a_run_config_or_one_line(assignments):
    from ltfed.config import _merge, from_dict  # the merge `load_config` applies to a TOML file's tables

    values: dict = {}
    for key, value in assignments:
        values = _merge(values, nested(key, value))
    try:
        run = from_dict(RunConfig, values)
        check_closed_loop_training(run)
        check_fits(run)
    except LtfedError as error:  # what the command line prints as one line with exit 2 (a config, a file)
        message = str(error)
        assert message and "\n" not in message.strip(), message
        assert "Traceback" not in message

