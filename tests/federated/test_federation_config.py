"""`FederationConfig` and its sections: what a federated run accepts and what it refuses, in one line."""

from __future__ import annotations

import pytest

from ltfed.config import from_dict, load_config, upgrade_stored
from ltfed.errors import ConfigError
from ltfed.federated.config import AvailabilityConfig, CostConfig, FederationConfig, SFLConfig, TransportConfig


def test_the_availability_section_loads_from_overrides_and_is_part_of_the_algorithm():
    fed = load_config(FederationConfig, overrides=["scenario=dfl", "availability.probability=0.7",
                                                   "availability.silo_compute_ms=[10, 20.5]"])
    assert fed.availability == AvailabilityConfig(probability=0.7, silo_compute_ms=(10.0, 20.5))
    assert fed.availability.drops_silos and not FederationConfig().availability.drops_silos
    assert fed.algorithm_keys()["availability"]["probability"] == 0.7  # a resumed run or a rank must agree on it
    assert FederationConfig().algorithm_keys() != fed.algorithm_keys()


def test_a_flat_availability_names_its_new_place():
    with pytest.raises(ConfigError, match="federation.availability is now federation.availability.probability"):
        from_dict(FederationConfig, {"availability": 0.7}, prefix="federation")
    assert upgrade_stored(FederationConfig, {"availability": 0.7}) == {"availability": {"probability": 0.7}}


@pytest.mark.parametrize("values, message", [
    ({"probability": 0.0}, r"availability.probability must be in \(0, 1\]"),
    ({"probability": 1.5}, r"availability.probability must be in \(0, 1\]"),
    ({"probability": 0.5, "trace": "up.csv"}, "trace .* or probability, not both"),
    ({"deadline_ms": -1.0}, "deadline_ms must be in"),
    ({"compute_spread": -0.1}, "compute_spread must be in"),
    ({"silo_compute_ms": (10.0, 0.0)}, r"silo_compute_ms\[1\] must be > 0 ms"),
])
def test_bad_availability_values_name_the_key(values, message):
    with pytest.raises(ConfigError, match=message):
        AvailabilityConfig(**values)


@pytest.mark.parametrize("make, message", [
    (lambda: FederationConfig(scenario="dfl", sfl=SFLConfig(algorithm="fedprox")), "fedprox is SFL's"),
    (lambda: FederationConfig(scenario="sfl", availability=AvailabilityConfig(deadline_ms=100.0)),
     "set federation.cost.compute_ms or federation.availability.silo_compute_ms"),
])
def test_what_a_federation_cannot_run_is_refused_with_one_line(make, message):
    with pytest.raises(ConfigError, match=message):
        make()


def test_a_deadline_with_a_fixed_compute_time_is_accepted():
    fed = FederationConfig(scenario="sfl", availability=AvailabilityConfig(deadline_ms=100.0),
                           cost=CostConfig(compute_ms=5.0))
    assert fed.availability.drops_silos
    assert FederationConfig(scenario="dfl", participation=0.5).participation == 0.5  # DFL: absent silos


def test_absent_silos_run_on_torch_distributed_too():
    distributed = TransportConfig(kind="distributed", drop_silent=True)
    fed = FederationConfig(scenario="dfl", availability=AvailabilityConfig(probability=0.9), transport=distributed)
    assert fed.availability.drops_silos and fed.transport.drop_silent
    assert FederationConfig(scenario="dfl", participation=0.5, transport=distributed).participation == 0.5
