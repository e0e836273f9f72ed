"""Overlays and their consensus matrices: the graph each builder promises and an A that mixes on it."""

from __future__ import annotations

import itertools
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import CycleTimeConfig, cycle_time_ms, pair_delays_ms
from ltfed.federated.overlays import (
    OVERLAYS, bottleneck_spanning_tree, build_overlay, greedy_matchings, laplacian, matcha_alpha,
    matcha_mixing_rate, metropolis_hastings, prim_mst, ring_matrix, second_eigenvalue_modulus, short_tour,
)
from ltfed.federated.topology import Topology, from_gml, gaia, nws, synthetic

EXODUS = Path(__file__).parents[3] / "shared" / "topologies" / "exodus.gml"  # test input only


@lru_cache(maxsize=None)
def topology(name: str) -> Topology:
    if name == "exodus":
        if not EXODUS.is_file():
            pytest.skip(f"reference topology {EXODUS} is not available")
        return from_gml(EXODUS)
    return {"gaia": gaia, "nws": nws}.get(name, lambda: synthetic(30, 5))()


@lru_cache(maxsize=None)
def overlay(name: str, topology_name: str):
    return build_overlay(name, topology(topology_name))


TOPOLOGY_NAMES = ["gaia", "nws", "synthetic30", "exodus"]


def is_spanning_tree(n: int, edges) -> bool:
    if len(edges) != n - 1:
        return False
    reached, frontier = {0}, [0]
    while frontier:
        u = frontier.pop()
        for i, j in edges:
            for a, b in ((i, j), (j, i)):
                if a == u and b not in reached:
                    reached.add(b)
                    frontier.append(b)
    return len(reached) == n


def spanning_trees(n: int):
    pairs = list(itertools.combinations(range(n), 2))
    return [tree for tree in itertools.combinations(pairs, n - 1) if is_spanning_tree(n, tree)]


def random_weights(n: int, seed: int) -> np.ndarray:
    upper = np.triu(np.random.default_rng(seed).uniform(1, 100, size=(n, n)), k=1)
    return upper + upper.T


# --- every overlay's consensus matrix ------------------------------------------------------------

@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_consensus_matrix_is_doubly_stochastic_and_mixes(name, topology_name):
    o = overlay(name, topology_name)
    n = topology(topology_name).n_nodes
    A = o.A
    assert A.shape == (n, n) == (o.n_nodes, o.n_nodes)
    np.testing.assert_allclose(A.sum(axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(A.sum(axis=0), 1, atol=1e-12)
    if name != "matcha":  # MATCHA's I - alpha L may weigh a busy silo's own model negatively
        assert (A >= 0).all()
    assert second_eigenvalue_modulus(A) < 1 - 1e-6 and 0 < o.spectral_gap() <= 1


@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_consensus_matrix_uses_only_overlay_arcs(name, topology_name):
    o = overlay(name, topology_name)
    receives = o.adjacency().T | np.eye(o.n_nodes, dtype=bool)  # A[i, j] needs the arc j -> i
    if name == "star":  # FedAvg: gather to the server and broadcast back, two hops
        receives = receives | ((receives.astype(int) @ receives.astype(int)) > 0)
    assert not A_outside(o.A, receives)


def A_outside(A: np.ndarray, allowed: np.ndarray) -> bool:
    return bool((np.abs(A[~allowed]) > 1e-12).any())


def test_metropolis_hastings_on_a_path():
    np.testing.assert_allclose(metropolis_hastings(3, [(0, 1), (1, 2)]),
                               [[2 / 3, 1 / 3, 0], [1 / 3, 1 / 3, 1 / 3], [0, 1 / 3, 2 / 3]])


def test_ring_matrix_averages_self_and_predecessor():
    A = ring_matrix([2, 0, 3, 1])
    assert A[0, 2] == A[0, 0] == A[3, 0] == A[1, 3] == A[2, 1] == 0.5
    np.testing.assert_allclose(A.sum(axis=0), 1)
    assert second_eigenvalue_modulus(A) == pytest.approx(np.cos(np.pi / 4))


# --- star, ring, complete --------------------------------------------------------------------------

@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
def test_star_server_has_the_least_maximum_delay(topology_name):
    o = overlay("star", topology_name)
    delays = pair_delays_ms(topology(topology_name), CycleTimeConfig())
    assert delays[o.server].max() == delays.max(axis=1).min()
    assert o.degrees()[o.server] == o.n_nodes - 1 and len(o.edges) == o.n_nodes - 1


@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
def test_ring_is_one_hamiltonian_cycle(topology_name):
    o = overlay("ring", topology_name)
    successor = dict(o.edges)
    assert len(o.edges) == o.n_nodes and o.directed
    assert sorted(successor) == sorted(successor.values()) == list(range(o.n_nodes))
    node, visited = 0, []
    for _ in range(o.n_nodes):
        visited.append(node)
        node = successor[node]
    assert node == 0 and sorted(visited) == list(range(o.n_nodes))


@pytest.mark.parametrize("seed", range(5))
def test_short_tour_is_2_opt_optimal_and_no_longer_than_the_identity_tour(seed):
    weights = random_weights(12, seed)
    tour = short_tour(weights)
    n = len(tour)
    length = sum(weights[tour[k - 1], tour[k]] for k in range(n))
    assert sorted(tour) == list(range(n))
    assert length <= sum(weights[k - 1, k] for k in range(n))
    for i, j in itertools.combinations(range(n), 2):
        flipped = tour[:i + 1] + tour[i + 1:j + 1][::-1] + tour[j + 1:]
        assert sum(weights[flipped[k - 1], flipped[k]] for k in range(n)) >= length - 1e-9


def test_complete_overlay_averages_exactly():
    o = overlay("complete", "gaia")
    assert len(o.edges) == 55 and np.allclose(o.A, 1 / 11) and o.spectral_gap() == pytest.approx(1)


# --- trees ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["mst", "mbst"])
@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
def test_trees_span_the_silos(name, topology_name):
    o = overlay(name, topology_name)
    assert is_spanning_tree(o.n_nodes, list(o.edges))


@pytest.mark.parametrize("seed", range(4))
def test_prim_is_minimal_against_all_spanning_trees(seed):
    weights = random_weights(6, seed)
    total = lambda tree: sum(weights[i, j] for i, j in tree)  # noqa: E731
    tree = prim_mst(weights)
    assert is_spanning_tree(6, tree)
    assert total(tree) == pytest.approx(min(total(t) for t in spanning_trees(6)))


@pytest.mark.parametrize("seed", range(4))
def test_bottleneck_tree_minimises_the_largest_edge(seed):
    weights = random_weights(5, seed)
    bottleneck = lambda tree: max(weights[i, j] for i, j in tree)  # noqa: E731
    trees = spanning_trees(5)
    assert bottleneck(bottleneck_spanning_tree(weights)) == min(bottleneck(t) for t in trees)
    path = bottleneck_spanning_tree(weights, max_degree=2)  # a Hamiltonian path: a heuristic
    assert is_spanning_tree(5, path) and np.bincount(np.ravel(path)).max() <= 2
    assert bottleneck(path) >= min(bottleneck(t) for t in trees if np.bincount(np.ravel(t)).max() <= 2)


@pytest.mark.parametrize("access_bps", [1e10, 1e9])
@pytest.mark.parametrize("topology_name", ["gaia", "nws", "synthetic30"])
def test_mbst_is_never_slower_than_mst_and_wins_on_slow_access_links(topology_name, access_bps):
    config = CycleTimeConfig(access_up_bps=access_bps, access_down_bps=access_bps)
    net = topology(topology_name)
    mst, mbst = (build_overlay(name, net, config) for name in ("mst", "mbst"))
    assert cycle_time_ms(net, mbst, config) <= cycle_time_ms(net, mst, config) + 1e-9
    assert np.bincount(np.ravel(mbst.edges)).max() <= mbst.info["max_degree"]
    if access_bps == 1e9 and topology_name == "nws":  # sharing a slow uplink penalises hubs
        assert cycle_time_ms(net, mbst, config) < 0.9 * cycle_time_ms(net, mst, config)


def test_mbst_with_a_fixed_degree_bound():
    o = build_overlay("mbst", gaia(), max_degree=2)
    assert o.info["max_degree"] == 2 and o.degrees().max() <= 2
    with pytest.raises(ConfigError, match="max_degree"):
        build_overlay("mbst", gaia(), max_degree=1)


# --- MATCHA ----------------------------------------------------------------------------------

@pytest.mark.parametrize("topology_name", TOPOLOGY_NAMES)
def test_matcha_matchings_are_disjoint_and_cover_the_base_graph(topology_name):
    o = overlay("matcha", topology_name)
    for matching in o.matchings:
        ends = np.ravel(matching)
        assert len(set(ends)) == len(ends)  # no silo in two edges of one matching
    covered = [e for m in o.matchings for e in m]
    assert sorted(covered) == sorted(o.edges) and len(set(covered)) == len(covered)
    assert sorted(o.edges) == sorted((min(l.u, l.v), max(l.u, l.v)) for l in topology(topology_name).links)
    assert (o.probabilities == 0.5).all() and o.info["rho"] < 1


def test_matcha_round_matrices_average_to_the_expected_matrix():
    o = overlay("matcha", "synthetic30")
    rng = np.random.default_rng(0)
    draws = [o.sample_matrix(r, rng) for r in range(4000)]
    for A_t in draws[:20]:
        np.testing.assert_allclose(A_t, A_t.T)
        np.testing.assert_allclose(A_t.sum(axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.mean(draws, axis=0), o.A, atol=0.02)


def test_matcha_rounds_are_reproducible_from_seed_and_round():
    o = build_overlay("matcha", nws(), seed=3)
    np.testing.assert_array_equal(o.sample_matrix(7), o.sample_matrix(7))
    assert any(not np.array_equal(o.sample_active(7), o.sample_active(r)) for r in range(8, 20))


def test_matcha_mixing_rate_matches_exact_enumeration_and_alpha_minimises_it():
    n, matchings = 5, greedy_matchings(5, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (0, 2)])
    p = np.array([0.5, 0.3, 0.8, 0.6][:len(matchings)])
    alpha, rho = matcha_alpha(n, matchings, p)
    expected = np.zeros((n, n))
    for mask in itertools.product([0, 1], repeat=len(matchings)):
        weight = np.prod([q if on else 1 - q for q, on in zip(p, mask)])
        W = np.eye(n) - alpha * laplacian(n, [e for on, m in zip(mask, matchings) if on for e in m])
        expected += weight * W.T @ W
    assert rho == pytest.approx(np.linalg.eigvalsh(expected - 1 / n).max())
    grid = [matcha_mixing_rate(n, matchings, p, a) for a in np.linspace(0.01, 1, 100)]
    assert rho <= min(grid) + 1e-9 and rho < 1


def test_matcha_on_the_complete_connectivity_graph():
    o = build_overlay("matcha", gaia(), base="complete", budget=0.3)
    assert len(o.edges) == 55 and (o.probabilities == 0.3).all()
    with pytest.raises(ConfigError, match="budget"):
        build_overlay("matcha", gaia(), budget=0)
    with pytest.raises(ConfigError, match="base"):
        build_overlay("matcha", gaia(), base="mesh")


# --- the registry -----------------------------------------------------------------------------

def test_unknown_overlays_and_options_are_config_errors():
    with pytest.raises(ConfigError) as error:
        build_overlay("hypercube", gaia())
    assert all(name in str(error.value) for name in OVERLAYS)
    with pytest.raises(ConfigError, match="budget"):
        build_overlay("ring", gaia(), budget=0.5)


@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_overlays_on_one_and_two_silos(name):
    for n in (1, 2):
        o = build_overlay(name, synthetic(n))
        np.testing.assert_allclose(o.A.sum(axis=1), 1)
        if n == 2:
            assert second_eigenvalue_modulus(o.A) < 1


def test_a_ring_is_re_formed_over_the_present_silos_in_its_tour_order():
    from ltfed.federated.overlays import ring_matrix, ring_over_present

    tour = [2, 0, 3, 1]  # 2 -> 0 -> 3 -> 1 -> 2
    everyone = np.ones(4, dtype=bool)
    assert np.array_equal(ring_over_present(tour, everyone), ring_matrix(tour))
    A = ring_over_present(tour, np.array([True, True, True, False]))  # silo 3 absent: 0 -> 1 directly
    expected = np.eye(4)
    expected[0, [0, 2]] = expected[1, [1, 0]] = expected[2, [2, 1]] = 0.5
    assert np.array_equal(A, expected) and np.allclose(A.sum(axis=1), 1)
    assert np.array_equal(ring_over_present(tour, np.array([False, True, False, False])), np.eye(4))  # alone


def test_the_rings_mixing_re_forms_it_each_round_and_other_overlays_mask_theirs():
    import torch

    from ltfed.federated.algorithms import mask_consensus
    from ltfed.federated.overlays import build_overlay, ring_over_present
    from ltfed.federated.rounds import Mixing
    from ltfed.federated.topology import load_topology

    topology = load_topology("synthetic:6")
    present = torch.tensor([True, False, True, True, False, True])
    ring = build_overlay("ring", topology)
    mixing = Mixing.of(ring)
    assert mixing.tour == tuple(ring.info["tour"])
    assert torch.equal(mixing.over_present(mixing.matrix, present),
                       torch.from_numpy(ring_over_present(ring.info["tour"], present.numpy())))
    mst = Mixing.of(build_overlay("mst", topology))
    assert mst.tour is None and torch.equal(mst.over_present(mst.matrix, present), mask_consensus(mst.matrix, present))
