"""Cycle time: Karp's maximum cycle mean, the link model, and each overlay's round duration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ltfed.errors import ConfigError, DataError
from ltfed.federated.cycle_time import (
    CycleTimeConfig, Stragglers, arc_delays_ms, cycle_time_ms, latency_ms, matcha_round_times_ms, max_cycle_mean,
    path_bandwidth_bps, silo_link_ms,
)
from ltfed.federated.overlays import OVERLAYS, build_overlay
from ltfed.federated.topology import Link, Topology, gaia, synthetic

NO = np.nan  # no arc


def brute_force_max_cycle_mean(w: np.ndarray) -> float:
    """Enumerate every simple cycle (each once, from its smallest node)."""
    n, best = w.shape[0], -np.inf
    for size in range(1, n + 1):
        for nodes in itertools.permutations(range(n), size):
            if nodes[0] != min(nodes):
                continue
            arcs = [(nodes[k], nodes[(k + 1) % size]) for k in range(size)]
            if all(np.isfinite(w[a, b]) for a, b in arcs):
                best = max(best, sum(w[a, b] for a, b in arcs) / size)
    return best


def triangle(d01: float = 100.0, d12: float = 200.0, d02: float = 250.0) -> Topology:
    return Topology("triangle", ("a", "b", "c"), (Link(0, 1, d01), Link(1, 2, d12), Link(0, 2, d02)))


# --- Karp -----------------------------------------------------------------------------------------

def test_a_single_cycle_has_its_own_mean():
    w = np.full((3, 3), NO)
    w[0, 1], w[1, 2], w[2, 0] = 1.0, 2.0, 6.0
    assert max_cycle_mean(w) == pytest.approx(3.0)


def test_the_larger_of_two_cycles_wins_whatever_joins_them():
    w = np.full((5, 5), np.inf)  # inf also means "no arc"
    w[0, 1], w[1, 0] = 1.0, 3.0  # mean 2
    w[2, 3], w[3, 4], w[4, 2] = 5.0, 4.0, 6.0  # mean 5
    w[1, 2] = 100.0  # on no cycle: the graph is not strongly connected
    assert max_cycle_mean(w) == pytest.approx(5.0)
    w[3, 3] = 7.0  # a self-loop is a cycle of one arc
    assert max_cycle_mean(w) == pytest.approx(7.0)


def test_an_acyclic_graph_has_no_cycle_mean():
    w = np.full((3, 3), NO)
    w[0, 1], w[1, 2] = 1.0, 1.0
    with pytest.raises(DataError, match="no cycle"):
        max_cycle_mean(w)


@pytest.mark.parametrize("seed", range(40))
def test_karp_matches_brute_force_on_small_random_digraphs(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 6))
    w = np.where(rng.random((n, n)) < 0.5, rng.uniform(-5, 20, size=(n, n)), NO)
    w[rng.integers(n), rng.integers(n)] = rng.uniform(0, 20)  # at least one arc
    expected = brute_force_max_cycle_mean(w)
    if expected == -np.inf:
        with pytest.raises(DataError):
            max_cycle_mean(w)
    else:
        assert max_cycle_mean(w) == pytest.approx(expected)


# --- the link model ---------------------------------------------------------------------------------

def test_latency_and_bandwidth_follow_the_shortest_path():
    net = triangle(d02=400.0)  # 0-2 goes through 1: 300 km, 2 hops
    assert latency_ms(net)[0, 2] == pytest.approx(0.0085 * 300 + 4)
    assert path_bandwidth_bps(net, CycleTimeConfig())[0, 2] == pytest.approx(0.5e9)
    slow = Topology("slow", ("a", "b"), (Link(0, 1, 10.0, capacity_bps=2e8),))
    assert path_bandwidth_bps(slow, CycleTimeConfig(core_capacity_bps=None))[0, 1] == pytest.approx(2e8)


def test_arc_delay_takes_the_slowest_of_uplink_downlink_and_path():
    net = triangle()
    config = CycleTimeConfig(model_bits=1e9, compute_ms=5.0, access_up_bps=1e9, access_down_bps=4e9)
    delays = arc_delays_ms(net, [(0, 1), (0, 2), (1, 2)], config)
    # silo 0 sends twice over a 1 Gbit/s uplink: 2 s; the path (1 Gbit/s, 1 hop) would take 1 s
    assert delays[0, 1] == pytest.approx(5.0 + 0.0085 * 100 + 4 + 2000.0)
    assert delays[1, 2] == pytest.approx(5.0 + 0.0085 * 200 + 4 + 1000.0)
    assert np.isnan(delays[1, 0]) and (np.diag(delays) == 5.0).all()


# --- cycle times ---------------------------------------------------------------------------------------

def test_ring_on_three_silos_matches_hand_computation():
    config = CycleTimeConfig(model_bits=32e6, compute_ms=10.0)
    net = triangle()
    # each arc: 10 ms compute + 0.0085 d + 4 ms + 32e6 bits / 1 Gbit/s = 32 ms (the uplink's 3.2 ms is
    # faster); the ring is the only cycle longer than a self-loop: its mean arc
    expected = 10 + 4 + 32 + 0.0085 * (100 + 200 + 250) / 3
    assert cycle_time_ms(net, build_overlay("ring", net, config), config) == pytest.approx(expected)


def test_star_is_gather_then_broadcast():
    config = CycleTimeConfig(model_bits=32e6, compute_ms=10.0, access_down_bps=1e9, access_up_bps=1e9)
    net = triangle()
    star = build_overlay("star", net, config)
    assert star.server == 1  # 100 and 200 km away, versus 250 km for the others' farthest
    # gather: two models share the server's 1 Gbit/s downlink (64 ms); broadcast: its uplink (64 ms)
    expected = 10 + (0.0085 * 200 + 4 + 64) + (0.0085 * 200 + 4 + 64)
    assert cycle_time_ms(net, star, config) == pytest.approx(expected)


@pytest.mark.parametrize("name", ["mst", "mbst"])
def test_a_tree_runs_at_its_slowest_edge(name):
    net, config = gaia(), CycleTimeConfig()
    tree = build_overlay(name, net, config)
    delays = arc_delays_ms(net, tree.arcs(), config)
    slowest_two_cycle = max((delays[i, j] + delays[j, i]) / 2 for i, j in tree.edges)
    assert cycle_time_ms(net, tree, config) == pytest.approx(slowest_two_cycle)


@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_cycle_time_grows_with_model_size_compute_and_local_steps(name):
    net = synthetic(12, 2)
    overlay = build_overlay(name, net)
    time = lambda **kw: cycle_time_ms(net, overlay, CycleTimeConfig(**kw), rounds=30)  # noqa: E731
    assert time(model_bits=1e6) < time(model_bits=32e6) < time(model_bits=1e9)
    assert time(compute_ms=1) < time(compute_ms=10) < time(compute_ms=100)
    assert time(compute_ms=10, local_steps=3) == pytest.approx(time(compute_ms=30))


@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_a_lone_silo_runs_at_its_computation_time(name):
    net = synthetic(1)
    config = CycleTimeConfig(compute_ms=7.0, local_steps=2)
    assert cycle_time_ms(net, build_overlay(name, net, config), config) == pytest.approx(14.0)


def test_matcha_mean_lies_between_its_fastest_and_slowest_round():
    net, config = gaia(), CycleTimeConfig()
    overlay = build_overlay("matcha", net, config)
    rounds = matcha_round_times_ms(net, overlay, config, rounds=200, seed=1)
    mean = cycle_time_ms(net, overlay, config, rounds=200, seed=1)
    assert rounds.min() <= mean <= rounds.max() and rounds.min() < rounds.max()
    assert mean == pytest.approx(rounds.mean())
    assert rounds.min() >= config.local_ms


def test_overlays_rank_as_expected_on_gaia():
    net, config = gaia(), CycleTimeConfig(model_bits=32e6, compute_ms=10.0)
    times = {name: cycle_time_ms(net, build_overlay(name, net, config), config) for name in OVERLAYS}
    # the server waits for the farthest silo twice; a ring only pays its mean arc
    assert times["ring"] < times["mst"] <= times["matcha"] < times["star"]
    assert times["mbst"] <= times["mst"]


def test_bad_configs_are_config_errors():
    for bad in ({"model_bits": 0}, {"compute_ms": -1}, {"local_steps": 0}, {"access_up_bps": -1},
                {"core_capacity_bps": 0}):
        with pytest.raises(ConfigError):
            CycleTimeConfig(**bad)
    with pytest.raises(ConfigError, match="nodes"):
        cycle_time_ms(gaia(), build_overlay("ring", synthetic(5)), CycleTimeConfig())


# --- stragglers and a round deadline ---------------------------------------------------------------

def test_a_silos_link_time_is_its_slowest_out_arc_without_computation():
    config = CycleTimeConfig(model_bits=32e6, compute_ms=10.0)
    net = triangle()
    ring = build_overlay("ring", net, config)  # a directed tour: each silo sends to the next one
    assert sorted(ring.arcs()) == [(0, 1), (1, 2), (2, 0)]
    # 4 ms + 0.0085 ms/km d + 32 ms (the model over the path's 1 Gbit/s; the 10 Gbit/s access is faster)
    np.testing.assert_allclose(silo_link_ms(net, ring, config),
                               [4 + 0.0085 * 100 + 32, 4 + 0.0085 * 200 + 32, 4 + 0.0085 * 250 + 32])


def test_a_star_leafs_link_time_is_its_upload_to_the_server():
    config = CycleTimeConfig(model_bits=32e6, compute_ms=10.0, access_down_bps=1e9, access_up_bps=1e9)
    net = triangle()
    star = build_overlay("star", net, config)  # server 1; two uploads share its 1 Gbit/s downlink: 64 ms
    np.testing.assert_allclose(silo_link_ms(net, star, config), [4 + 0.0085 * 100 + 64, 0.0, 4 + 0.0085 * 200 + 64])


def test_without_spread_a_silo_arrives_after_its_own_steps_and_link_and_nothing_is_drawn():
    model = Stragglers(step_ms=np.array([10.0, 30.0]), link_ms=np.array([1.0, 2.0]), local_steps=3, deadline_ms=50.0)
    rng = np.random.default_rng(0)
    arrivals = model.arrivals_ms(rng)
    np.testing.assert_allclose(arrivals, [31.0, 92.0])
    assert rng.random() == np.random.default_rng(0).random()
    assert model.round_ms(arrivals) == 50.0  # silo 1 is late: the round waits the whole deadline
    assert model.round_ms(np.array([31.0, 40.0])) == 40.0  # all on time: until the last arrival


def test_the_compute_spread_is_a_lognormal_factor_per_silo_and_round():
    model = Stragglers(step_ms=np.full(4, 10.0), link_ms=np.zeros(4), local_steps=1, deadline_ms=1e9, spread=0.5)
    rng = np.random.default_rng(3)
    draws = np.stack([model.arrivals_ms(rng) for _ in range(4000)])  # (rounds, silos)
    expected = 10.0 * np.exp(0.5 * np.random.default_rng(3).standard_normal(4))
    np.testing.assert_allclose(draws[0], expected)
    assert abs(np.median(draws) - 10.0) < 0.3  # median: the silo's step time
    assert abs(np.log(draws / 10.0).std() - 0.5) < 0.02


def test_bad_straggler_inputs_are_config_errors():
    with pytest.raises(ConfigError, match="one step and one link time per silo"):
        Stragglers(step_ms=np.ones(3), link_ms=np.ones(2), local_steps=1, deadline_ms=10.0)
    with pytest.raises(ConfigError, match="step times must be finite and > 0"):
        Stragglers(step_ms=np.array([1.0, 0.0]), link_ms=np.ones(2), local_steps=1, deadline_ms=10.0)
    with pytest.raises(ConfigError, match="deadline_ms must be > 0"):
        Stragglers(step_ms=np.ones(2), link_ms=np.ones(2), local_steps=1, deadline_ms=0.0)
