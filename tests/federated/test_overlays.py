"""Overlays and their consensus matrices: the graph each builder promises and an A that mixes on it."""

from __future__ import annotations

import itertools
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

import ltfed.federated.overlays as overlays_module
from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import CycleTimeConfig, cycle_time_ms, pair_delays_ms
from ltfed.federated.overlays import (
    COMPLETE_UP_TO, DENSE_UP_TO, OVERLAYS, bottleneck_spanning_tree, build_overlay, candidate_pairs, greedy_matchings,
    laplacian, laplacian_extremes, matcha_alpha, matcha_mixing_rate, metropolis_hastings, overlay_cycle_time_ms,
    prim_mst, ring_matrix, second_eigenvalue_modulus, short_tour, sparse_bounded_tree, sparse_second_eigenvalue_modulus,
    sparse_tour,
)
from ltfed.federated.topology import Topology, UnionFind, from_gml, gaia, nws, synthetic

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


# --- at scale: sparse builders, lazy delays, no (n, n) delays ---------------------------------------
MID = 150  # a graph small enough for the dense path, large enough that the sparse one has real work


@lru_cache(maxsize=None)
def scale_topology(n: int) -> Topology:
    return synthetic(n, 7)


def spans(n: int, edges) -> bool:
    sets = UnionFind(n)
    return len(edges) == n - 1 and all(sets.union(i, j) for i, j in edges)


def test_candidate_delays_equal_the_dense_pair_delays_and_cover_every_link():
    net, config = scale_topology(MID), CycleTimeConfig()
    a, b, w = candidate_pairs(net, config)
    assert (a < b).all() and len(set(zip(a.tolist(), b.tolist()))) == len(a)
    np.testing.assert_allclose(w, pair_delays_ms(net, config)[a, b], rtol=1e-14)
    assert {(l.u, l.v) for l in net.links} <= set(zip(a.tolist(), b.tolist()))


@pytest.mark.parametrize("config", [CycleTimeConfig(), CycleTimeConfig(access_up_bps=1e9, access_down_bps=1e9)])
def test_sparse_mst_star_and_trees_are_the_dense_ones_on_a_mid_size_graph(config):
    net = scale_topology(MID)
    weights = pair_delays_ms(net, config)
    candidates = candidate_pairs(net, config)
    assert overlays_module._sparse_prim(MID, *candidates) == prim_mst(weights)
    dense_server = min(range(MID), key=lambda i: (weights[i].max(), weights[i].mean()))
    assert overlays_module._star_server(net, config) == dense_server
    for bound in (3, 4, MID):  # the greedy spans on the candidates alone here: the dense trees exactly
        assert sorted(sparse_bounded_tree(net, config, candidates, bound)) == sorted(
            bottleneck_spanning_tree(weights, bound))
    path = sparse_bounded_tree(net, config, candidates, 2)  # joined fragments: a Hamiltonian path
    assert spans(MID, path) and np.bincount(np.ravel(path)).max() <= 2


def test_sparse_tour_is_a_tour_nearly_as_short_as_the_dense_one():
    net, config = scale_topology(MID), CycleTimeConfig()
    weights = pair_delays_ms(net, config)
    length = lambda tour: sum(weights[tour[k - 1], tour[k]] for k in range(len(tour)))  # noqa: E731
    tour = sparse_tour(net, config)
    assert sorted(tour) == list(range(MID)) and tour[0] == 0
    assert length(tour) <= 1.1 * length(short_tour(weights))


@pytest.mark.parametrize("name", sorted(OVERLAYS))
def test_sparse_cycle_times_and_spectral_gaps_equal_the_dense_ones(name, monkeypatch):
    net, config = scale_topology(MID), CycleTimeConfig(access_up_bps=2e9, access_down_bps=2e9)
    o = build_overlay(name, net, config)  # the dense builders; then the sparse evaluation of the same overlay
    dense_time, dense_modulus = cycle_time_ms(net, o, config), second_eigenvalue_modulus(o.A)
    monkeypatch.setattr(overlays_module, "DENSE_UP_TO", 0)

    def dense(*args, **kwargs):
        raise AssertionError("the sparse evaluation fell back to the dense one")

    for fallback in ("cycle_time_ms", "static_cycle_time_ms", "second_eigenvalue_modulus"):
        monkeypatch.setattr(overlays_module, fallback, dense)
    assert overlay_cycle_time_ms(net, o, config) == pytest.approx(dense_time, rel=1e-9)
    assert sparse_second_eigenvalue_modulus(o) == pytest.approx(dense_modulus, rel=1e-6, abs=1e-12)


def test_laplacian_extremes_match_the_dense_eigenvalues_on_graphs_and_trees():
    net = scale_topology(300)  # above DENSE_SPECTRUM_UP_TO: Lanczos
    i, j = np.array([(l.u, l.v) for l in net.links]).T
    lap = laplacian(300, list(zip(i, j)))
    values = np.linalg.eigvalsh(lap)
    np.testing.assert_allclose(laplacian_extremes(300, i, j, np.ones(len(i))), (values[1], values[-1]), rtol=1e-4)
    tree = np.array(build_overlay("mst", net).edges)
    A = metropolis_hastings(300, [tuple(e) for e in tree])
    values = np.linalg.eigvalsh(np.eye(300) - A)  # a Metropolis-Hastings tree: mu_2 tiny, by exact solves
    got = laplacian_extremes(300, tree[:, 0], tree[:, 1], A[tree[:, 0], tree[:, 1]])
    np.testing.assert_allclose(got, (values[1], values[-1]), rtol=1e-6)


def test_sparse_matcha_finds_the_golden_section_alpha_in_closed_form():
    o = build_overlay("matcha", scale_topology(MID))
    alpha, rho, expected = overlays_module._sparse_matcha(MID, list(o.edges), 0.5)
    assert alpha == pytest.approx(o.alpha, abs=1e-4) and rho == pytest.approx(o.info["rho"], abs=1e-6)
    np.testing.assert_allclose(expected, o.A, atol=1e-4)


def test_metropolis_hastings_at_scale_equals_the_dense_construction(monkeypatch):
    n = DENSE_UP_TO + 50
    edges = list(build_overlay("mbst", scale_topology(n)).edges) + [(3, 4), (4, 3)]  # a repeat is one entry
    fast = metropolis_hastings(n, edges)
    monkeypatch.setattr(overlays_module, "DENSE_UP_TO", 10 ** 9)
    np.testing.assert_allclose(fast, metropolis_hastings(n, edges), rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["ring", "mst", "mbst"])
def test_overlays_on_2000_silos_are_valid(name):
    n, net = 2000, scale_topology(2000)
    o = build_overlay(name, net)
    degrees = o.degrees()
    if name == "ring":
        successor = dict(o.edges)
        assert sorted(successor) == sorted(successor.values()) == list(range(n))
        node, seen = 0, set()
        while node not in seen:
            seen.add(node)
            node = successor[node]
        assert len(seen) == n and (degrees == 2).all()
        tour = np.asarray(o.info["tour"])
        assert (o.A[tour, tour] == 0.5).all() and (o.A[tour, np.roll(tour, 1)] == 0.5).all()
    else:
        assert spans(n, o.edges) and degrees.min() >= 1
        links = {(l.u, l.v) for l in net.links}
        if name == "mst":  # the connectivity graph's MST uses underlay links only
            assert set(o.edges) <= links
        else:
            assert degrees.max() <= o.info["max_degree"]
        np.testing.assert_allclose(o.A.sum(axis=1), 1, atol=1e-12)
    config = CycleTimeConfig()
    assert config.local_ms < overlay_cycle_time_ms(net, o, config) < 100
    assert 0 < o.spectral_gap() < 1e-3  # thousands of silos on a ring or a tree mix slowly


def test_star_and_matcha_on_2000_silos():
    net, config = scale_topology(2000), CycleTimeConfig()
    star_overlay = build_overlay("star", net, config)
    assert star_overlay.spectral_gap() == 1.0 and star_overlay.degrees()[star_overlay.server] == 1999
    assert overlay_cycle_time_ms(net, star_overlay, config) > 1999 * config.model_bits / config.access_down_bps
    m = build_overlay("matcha", net, config)
    assert sorted(e for matching in m.matchings for e in matching) == sorted(m.edges)
    assert 0 < m.alpha < 1 and 0 < m.info["rho"] < 1 and 0 < m.spectral_gap() < 1
    assert config.local_ms < overlay_cycle_time_ms(net, m, config) < 200


def test_complete_is_refused_above_its_limit_in_one_line():
    net = synthetic(COMPLETE_UP_TO + 1)
    for name, options in (("complete", {}), ("matcha", {"base": "complete"})):
        with pytest.raises(ConfigError, match=f"built up to {COMPLETE_UP_TO} silos") as error:
            build_overlay(name, net, **options)
        assert "\n" not in str(error.value)
