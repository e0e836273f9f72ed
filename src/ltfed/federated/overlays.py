"""Overlays: who exchanges models with whom, and the consensus matrix `A` each silo mixes with.

Overlays are designed over the *connectivity graph* (Marfoq et al., NeurIPS 2020): any silo can
reach any other along the underlay's shortest path, so the candidates are all pairs, weighted by
the pair's delay at degree 1 (`cycle_time.pair_delays_ms`: latency + the slowest of uplink,
downlink and path bandwidth for one model). MATCHA instead works on a base graph (the underlay by
default), as in Wang et al. (2019).

Mixing convention: `A[i, j]` is the weight silo i gives to the model it receives from silo j, so a
round's mixing is `params_new = A @ params` (stacked over silos); `A[i, j] > 0` needs the arc j -> i.

| overlay  | graph                                            | A                                    |
|----------|--------------------------------------------------|--------------------------------------|
| star     | server (the silo of least max delay) + leaves    | J = 11^T / n (FedAvg, gather+broadcast) |
| ring     | directed Hamiltonian tour, nearest neighbour + 2-opt | (Adj + I) / 2: self and predecessor |
| mst      | Prim's minimum spanning tree                     | Metropolis-Hastings                  |
| mbst     | bottleneck spanning tree, best degree bound (below) | Metropolis-Hastings               |
| matcha   | base graph split into matchings, each active w.p. p | A_t = I - alpha L_t (E[A_t] stored) |
| complete | all pairs                                        | J                                    |

Why Metropolis-Hastings (A_ij = 1 / (1 + max(d_i, d_j)) on edges, the diagonal takes the rest):
it is symmetric, doubly stochastic and non-negative with a positive diagonal (so it mixes on every
connected overlay), and each silo needs only its neighbours' degrees, with no SDP solver in the core
(the optimal FMMC/FDLA weights of Xiao & Boyd would need one).

The star's A is J, not a matrix supported on the star's edges: a FedAvg round (gather to the server,
average, broadcast) is, for the silos, exactly one mixing with J.

At scale. Up to `DENSE_UP_TO` silos the builders design on the (n, n) pair-delay matrix, which needs the
underlay's all-pairs shortest paths (n Dijkstras, cubic in n overall). Above, they never form it: each
silo's stopped Dijkstra gives the exact delays to its underlay neighbours and nearest silos (the
candidate pairs), and the builders work on those, asking for any other pair's delay only when they need
it (`benchmarks/topology_scale.py` times both). The MST is then the same tree (the delay along a
shortest path is never below that of its links, so the connectivity graph's MST uses links only); the
star's server is the same silo (eccentricities bounded from a few full searches); the ring, the
degree-bounded trees and MATCHA's alpha come from the same rules on the candidates (a tour joined from
greedy fragments, MATCHA's alpha and rho from the base Laplacian's extreme eigenvalues by Lanczos).
`overlay_cycle_time_ms` and `Overlay.spectral_gap` follow the same split. `complete` (and MATCHA on the
complete base) is refused above `COMPLETE_UP_TO` silos.
"""

from __future__ import annotations

import heapq
import inspect
import math
import mmap
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import (
    LATENCY_BASE_MS, LATENCY_MS_PER_KM, CycleTimeConfig, cycle_time_ms, pair_delays_ms,
    static_cycle_time_ms,
)
from ltfed.federated.topology import ShortestPaths, Topology, UnionFind, prim_mst

Edge = tuple[int, int]

# Up to this many silos the builders design on the dense (n, n) pair delays (all-pairs shortest paths),
# and spectral gaps and cycle times are computed densely: every real topology, with unchanged results.
DENSE_UP_TO = 200
# `complete` (and MATCHA over the complete base) link every pair of silos: n (n - 1) / 2 links and a cycle
# time that needs every pair's shortest path. Above this many silos they are refused in one line rather
# than built lazily: what a user asking for exact averaging at that scale wants is the star (FedAvg, the
# same A = J over n - 1 links), and a listing of millions of links answers nothing.
COMPLETE_UP_TO = 500
CANDIDATES_AT_LEAST = 8  # above DENSE_UP_TO, each silo's nearest silos considered besides its underlay links
JOIN_CANDIDATES = 2  # joining fragments: how many nearest free silos of other fragments each free silo tries
LOOKUP_SETTLES = 1000  # the ring's 2-opt looks a long arc's new partners up among its end's nearest silos


# --- consensus matrices ---------------------------------------------------------------------

def _sparse_zeros(n: int) -> np.ndarray:
    """(n, n) float zeros in anonymous memory the kernel hands out page by page on first write (numpy's
    own buffers of this size ask for huge pages, so writing one entry per row zeroes the whole matrix):
    a consensus matrix with a few entries per row at 10,000 silos touches megabytes, not 800 MB."""
    if n <= DENSE_UP_TO:
        return np.zeros((n, n))
    return np.frombuffer(mmap.mmap(-1, n * n * 8), dtype=np.float64).reshape(n, n)


def metropolis_hastings(n: int, edges: list[Edge]) -> np.ndarray:
    """A (n, n): 1 / (1 + max(d_i, d_j)) on each undirected edge, the diagonal fills rows to 1 (above
    `DENSE_UP_TO` silos from the edges' weights rather than dense row sums: equal up to rounding)."""
    if n > DENSE_UP_TO and edges:
        ends = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        degree = np.bincount(ends.ravel(), minlength=n)
        i, j = np.unique(np.sort(ends, axis=1), axis=0).T  # an edge listed twice is one entry, as below
        weight = 1.0 / (1 + np.maximum(degree[i], degree[j]))
        matrix = _sparse_zeros(n)
        matrix[i, j] = matrix[j, i] = weight
        matrix[np.arange(n), np.arange(n)] = 1.0 - np.bincount(i, weight, n) - np.bincount(j, weight, n)
        return matrix
    degree = np.zeros(n, dtype=np.int64)
    for i, j in edges:
        degree[i] += 1
        degree[j] += 1
    matrix = np.zeros((n, n))
    for i, j in edges:
        matrix[i, j] = matrix[j, i] = 1.0 / (1 + max(degree[i], degree[j]))
    np.fill_diagonal(matrix, 1.0 - matrix.sum(axis=1))
    return matrix


def ring_matrix(tour: list[int]) -> np.ndarray:
    """A (n, n) for the directed ring tour[0] -> tour[1] -> ... -> tour[0]: each silo averages its
    own model and its predecessor's, A = (Adj + I) / 2 (doubly stochastic: one in-arc, one out-arc)."""
    n = len(tour)
    matrix = np.eye(n) if n <= DENSE_UP_TO else _sparse_zeros(n)
    if n > DENSE_UP_TO:
        matrix[np.arange(n), np.arange(n)] = 1.0
    if n > 1:
        for k, node in enumerate(tour):
            predecessor = tour[k - 1]
            matrix[node, node] = 0.5
            matrix[node, predecessor] += 0.5
    return matrix


def ring_over_present(tour: list[int], present: np.ndarray) -> np.ndarray:
    """A (n, n) of the ring re-formed over the present silos, in the tour's order (each present silo
    mixes with its nearest present predecessor, as a gossip ring routes around a departed member);
    an absent silo's row is e_i (it keeps its model)."""
    present = np.asarray(present, dtype=bool)
    kept = [node for node in tour if present[node]]
    matrix = np.eye(len(tour))
    if len(kept) > 1:
        for k, node in enumerate(kept):
            matrix[node, node] = 0.5
            matrix[node, kept[k - 1]] = 0.5
    return matrix


def second_eigenvalue_modulus(matrix: np.ndarray) -> float:
    """The largest |eigenvalue| of A - J: the contraction factor of consensus with a doubly
    stochastic A (0 for J, 1 for a disconnected overlay)."""
    n = matrix.shape[0]
    if n == 1:
        return 0.0
    return float(np.abs(np.linalg.eigvals(matrix - np.full((n, n), 1.0 / n))).max())


def laplacian(n: int, edges: list[Edge]) -> np.ndarray:
    """L (n, n) = D - Adj of an undirected graph."""
    lap = np.zeros((n, n))
    for i, j in edges:
        lap[i, j] -= 1
        lap[j, i] -= 1
        lap[i, i] += 1
        lap[j, j] += 1
    return lap


# --- graph algorithms on a dense weight matrix ------------------------------------------------

def _tour_length(weights: np.ndarray, tour: list[int]) -> float:
    return float(sum(weights[tour[k - 1], tour[k]] for k in range(len(tour))))


ALL_STARTS_UP_TO = 100  # nearest-neighbour tours from every start up to this many sites (every real topology)
SAMPLED_STARTS = 16  # above it, from this many evenly spaced starts: all n starts cost O(n^3)


def short_tour(weights: np.ndarray) -> list[int]:
    """A short Hamiltonian tour over symmetric weights (n, n): the best nearest-neighbour tour over
    all starts (`ALL_STARTS_UP_TO` sites; above, `SAMPLED_STARTS` evenly spaced ones), then 2-opt moves
    until none shortens it."""
    n = weights.shape[0]
    if n <= 3:
        return list(range(n))
    best: list[int] = []
    starts = range(n) if n <= ALL_STARTS_UP_TO else np.linspace(0, n - 1, SAMPLED_STARTS).astype(int).tolist()
    for start in starts:
        tour, seen = [start], np.zeros(n, dtype=bool)
        seen[start] = True
        for _ in range(n - 1):
            nxt = int(np.argmin(np.where(seen, np.inf, weights[tour[-1]])))
            tour.append(nxt)
            seen[nxt] = True
        if not best or _tour_length(weights, tour) < _tour_length(weights, best):
            best = tour
    tour = best
    improved = True
    while improved:
        improved = False
        for i in range(n - 1):
            # replace arcs (a, b) and (c, d) by (a, c) and (b, d), reversing tour[i+1..j]
            a, b = tour[i], tour[i + 1]
            js = np.arange(i + 2, n if i > 0 else n - 1)
            if js.size == 0:
                continue
            c, d = np.asarray(tour)[js], np.asarray(tour)[(js + 1) % n]
            gain = weights[a, b] + weights[c, d] - weights[a, c] - weights[b, d]
            k = int(np.argmax(gain))
            if gain[k] > 1e-9 * max(1.0, weights[a, b]):
                j = int(js[k])
                tour[i + 1:j + 1] = tour[i + 1:j + 1][::-1]
                improved = True
    return tour


def bottleneck_spanning_tree(weights: np.ndarray, max_degree: int | None = None) -> list[Edge]:
    """A spanning tree of the complete graph with weights (n, n), of small bottleneck (largest
    edge weight), each node with at most `max_degree` tree edges.

    Kruskal's order, skipping an edge that would close a cycle or exceed a degree bound. Without a
    bound this is Kruskal's MST, which is also a minimum bottleneck spanning tree (exact). With a
    bound it is a greedy heuristic (the exact problem is NP-hard: max_degree=2 is a Hamiltonian
    path); on a complete graph it always spans for max_degree >= 2.
    """
    n = weights.shape[0]
    if max_degree is not None and max_degree < 2 and n > 2:
        raise ConfigError(f"mbst: max_degree must be >= 2 to span {n} silos, got {max_degree}")
    bound = n if max_degree is None else max_degree
    iu, ju = np.triu_indices(n, k=1)
    order = np.argsort(weights[iu, ju], kind="stable")
    sets = UnionFind(n)
    degree = [0] * n
    edges: list[Edge] = []
    for k in order:
        i, j = int(iu[k]), int(ju[k])
        if degree[i] >= bound or degree[j] >= bound or not sets.union(i, j):
            continue
        degree[i] += 1
        degree[j] += 1
        edges.append((i, j))
        if len(edges) == n - 1:
            break
    assert len(edges) == n - 1, "a degree-bounded greedy tree spans a complete graph when bound >= 2"
    return edges


def greedy_matchings(n: int, edges: list[Edge]) -> list[list[Edge]]:
    """Split undirected edges into disjoint matchings by greedy edge colouring (highest-degree
    edges first, each the smallest colour free at both ends; at most 2*maxdeg - 1 matchings)."""
    degree = np.zeros(n, dtype=np.int64)
    for i, j in edges:
        degree[i] += 1
        degree[j] += 1
    used: list[set[int]] = [set() for _ in range(n)]
    colours: list[list[Edge]] = []
    for i, j in sorted(edges, key=lambda e: (-(degree[e[0]] + degree[e[1]]), e)):
        colour = 0
        while colour in used[i] or colour in used[j]:
            colour += 1
        if colour == len(colours):
            colours.append([])
        colours[colour].append((i, j))
        used[i].add(colour)
        used[j].add(colour)
    return colours


def _matcha_moments(n: int, matchings: list[list[Edge]],
                    probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Lbar, Q) (n, n) each: E[L_t] = sum_k p_k L_k and E[L_t^2] = Lbar^2 + 2 sum_k p_k (1 - p_k) L_k.

    With independent activations B_k ~ Bernoulli(p_k), the cross terms of E[L_t^2] are p_k p_l L_k L_l
    and the square terms p_k L_k^2 = 2 p_k L_k (a matching's Laplacian satisfies L_k^2 = 2 L_k).
    """
    mean, spread = np.zeros((n, n)), np.zeros((n, n))
    for p, matching in zip(probabilities, matchings):
        lap = laplacian(n, matching)
        mean += p * lap
        spread += 2 * p * (1 - p) * lap
    return mean, mean @ mean + spread


def _mixing_rate(mean: np.ndarray, quad: np.ndarray, alpha: float) -> float:
    n = mean.shape[0]
    second = np.eye(n) - 2 * alpha * mean + alpha ** 2 * quad  # E[W^T W], W = I - alpha L_t
    return float(np.linalg.eigvalsh(second - np.full((n, n), 1.0 / n)).max())


def matcha_mixing_rate(n: int, matchings: list[list[Edge]], probabilities: np.ndarray,
                       alpha: float) -> float:
    """rho(alpha) = ||E[W^T W] - J||_2 for W = I - alpha sum_k B_k L_k, B_k ~ Bernoulli(p_k)
    independent: the mean-square contraction of consensus per round (Wang et al.)."""
    return _mixing_rate(*_matcha_moments(n, matchings, probabilities), alpha)


def matcha_alpha(n: int, matchings: list[list[Edge]], probabilities: np.ndarray, *,
                 tolerance: float = 1e-5) -> tuple[float, float]:
    """(alpha, rho): the alpha in [0, 1] minimising rho(alpha), by golden-section search.

    rho is the largest eigenvalue of a matrix quadratic in alpha with a PSD alpha^2 term, hence
    convex in alpha: golden section finds its minimum. alpha <= 1 suffices since a lone active
    matching's W = I - alpha L_k has eigenvalue 1 - 2 alpha.
    """
    mean, quad = _matcha_moments(n, matchings, probabilities)
    rate = lambda alpha: _mixing_rate(mean, quad, alpha)  # noqa: E731
    lo, hi = 0.0, 1.0
    ratio = (math.sqrt(5) - 1) / 2
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = rate(a), rate(b)
    while hi - lo > tolerance:
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = rate(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = rate(b)
    alpha = (lo + hi) / 2
    return alpha, rate(alpha)


# --- the overlay ----------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Overlay:
    """A communication graph over `n_nodes` silos and its consensus matrix A (n, n).

    edges: undirected pairs (i < j), or arcs (i -> j, i sends to j) when `directed`.
    server: the star's server. matchings / probabilities / alpha: MATCHA's decomposition of its
    base graph (`edges`), each matching's activation probability and the mixing step; A is then
    E[A_t]. info: builder details (e.g. the MBST's degree bound, MATCHA's rho).
    """

    name: str
    n_nodes: int
    edges: tuple[Edge, ...]
    A: np.ndarray
    directed: bool = False
    server: int | None = None
    matchings: tuple[tuple[Edge, ...], ...] = ()
    probabilities: np.ndarray | None = None
    alpha: float | None = None
    seed: int = 0
    info: dict[str, Any] = field(default_factory=dict)

    def arcs(self) -> list[Edge]:
        """Directed arcs (i, j): silo i sends its model to silo j; an undirected edge is two arcs."""
        if self.directed:
            return list(self.edges)
        return [(i, j) for i, j in self.edges] + [(j, i) for i, j in self.edges]

    def adjacency(self) -> np.ndarray:
        """(n, n) bool: [i, j] is True for an arc i -> j (symmetric when undirected)."""
        adj = np.zeros((self.n_nodes, self.n_nodes), dtype=bool)
        for i, j in self.arcs():
            adj[i, j] = True
        return adj

    def degrees(self) -> np.ndarray:
        """(n,) int: distinct neighbours of each silo, ignoring direction (no (n, n) adjacency)."""
        if not self.edges:
            return np.zeros(self.n_nodes, dtype=np.int64)
        pairs = np.unique(np.sort(np.asarray(self.edges, dtype=np.int64), axis=1), axis=0)
        loops = pairs[pairs[:, 0] == pairs[:, 1], 0]  # a silo is its own neighbour once
        return np.bincount(pairs.ravel(), minlength=self.n_nodes) - np.bincount(loops, minlength=self.n_nodes)

    def spectral_gap(self) -> float:
        """1 - |second eigenvalue| of A (of E[A_t] for MATCHA; see info['rho'] for its mean-square
        per-round rate). Above `DENSE_UP_TO` silos without the dense eigenvalues
        (`sparse_second_eigenvalue_modulus`)."""
        if self.n_nodes <= DENSE_UP_TO:
            return 1.0 - second_eigenvalue_modulus(self.A)
        return 1.0 - sparse_second_eigenvalue_modulus(self)

    def sample_active(self, round_index: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """(K,) bool: which MATCHA matchings are active in this round. Without `rng` the draw is
        a function of (seed, round_index), so every silo can derive the same round locally."""
        if not self.matchings:
            return np.zeros(0, dtype=bool)
        if rng is None:
            rng = np.random.default_rng([self.seed, round_index])
        assert self.probabilities is not None
        return rng.random(len(self.matchings)) < self.probabilities

    def active_edges(self, active: np.ndarray) -> list[Edge]:
        """Undirected edges of the active matchings (all edges for a static overlay)."""
        if not self.matchings:
            return list(self.edges)
        return [e for on, matching in zip(active, self.matchings) if on for e in matching]

    def matrix_for(self, active: np.ndarray) -> np.ndarray:
        """A_t (n, n) = I - alpha L_t for the active matchings (A itself for a static overlay)."""
        if not self.matchings:
            return self.A
        assert self.alpha is not None
        return np.eye(self.n_nodes) - self.alpha * laplacian(self.n_nodes, self.active_edges(active))

    def sample_matrix(self, round_index: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """The consensus matrix (n, n) of this round: A for static overlays, a sampled A_t for MATCHA."""
        return self.matrix_for(self.sample_active(round_index, rng))


# --- builders -------------------------------------------------------------------------------

def _config(config: CycleTimeConfig | None) -> CycleTimeConfig:
    return config if config is not None else CycleTimeConfig()


def star(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """Server-based FedAvg: the server is the silo with the least maximum (then mean) delay."""
    n = topology.n_nodes
    if n > DENSE_UP_TO:
        server = _star_server(topology, _config(config))
    else:
        weights = pair_delays_ms(topology, _config(config))
        server = min(range(n), key=lambda i: (weights[i].max(), weights[i].mean()))
    edges = tuple((min(i, server), max(i, server)) for i in range(n) if i != server)
    return Overlay("star", n, edges, np.full((n, n), 1.0 / n), server=server)


def ring(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """A directed ring along a short tour of the pair delays (Marfoq's RING); above `DENSE_UP_TO` silos
    the tour joins greedy fragments of candidate pairs (`sparse_tour`)."""
    n = topology.n_nodes
    if n > DENSE_UP_TO:
        tour = sparse_tour(topology, _config(config))
    else:
        tour = short_tour(pair_delays_ms(topology, _config(config)))
    arcs = tuple((tour[k], tour[(k + 1) % n]) for k in range(n)) if n > 1 else ()
    return Overlay("ring", n, arcs, ring_matrix(tour), directed=True, info={"tour": tour})


def mst(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """Prim's minimum spanning tree of the pair delays (optimal among overlays when the core, not
    the access links, is the bottleneck: Marfoq et al., Prop. 3.3)."""
    n = topology.n_nodes
    if n > DENSE_UP_TO:
        edges = _sparse_prim(n, *candidate_pairs(topology, _config(config)))
    else:
        edges = prim_mst(pair_delays_ms(topology, _config(config)))
    return Overlay("mst", n, tuple(edges), metropolis_hastings(n, edges))


def mbst(topology: Topology, config: CycleTimeConfig | None = None, *,
         max_degree: int | None = None) -> Overlay:
    """Marfoq's delta-MBST: for each degree bound delta = 2..n-1, a bottleneck spanning tree of
    the pair delays with degrees <= delta; keep the tree of least cycle time (by Karp, with the
    access-link sharing that high degrees cost). `max_degree` fixes delta instead. Above `DENSE_UP_TO`
    silos the trees come from the candidate pairs (`sparse_bounded_tree`) and a tree's cycle time is its
    slowest two-cycle (a bidirected tree has no other cycles)."""
    config = _config(config)
    n = topology.n_nodes
    if n <= 2:
        edges = [(0, 1)] if n == 2 else []
        return Overlay("mbst", n, tuple(edges), metropolis_hastings(n, edges), info={"max_degree": n - 1})
    if n > DENSE_UP_TO:
        if max_degree is not None and max_degree < 2:
            raise ConfigError(f"mbst: max_degree must be >= 2 to span {n} silos, got {max_degree}")
        a, b, paths = _candidate_paths(topology, config)
        candidates, known = (a, b, pair_delays_of(paths, config)), {}
        _remember(known, a, b, paths)
        tree = lambda bound: sparse_bounded_tree(topology, config, candidates, bound, known)  # noqa: E731
        cycle = lambda edges: _sparse_static_cycle_time_ms(topology, edges, config, directed=False,  # noqa: E731
                                                           known=known)
    else:
        weights = pair_delays_ms(topology, config)
        tree = lambda bound: bottleneck_spanning_tree(weights, bound)  # noqa: E731
        cycle = lambda edges: static_cycle_time_ms(topology, edges + [(j, i) for i, j in edges], config)  # noqa: E731
    bounds = [max_degree] if max_degree is not None else range(2, n)
    best: tuple[float, int, list[Edge]] | None = None
    for bound in bounds:
        edges = tree(bound)
        time_ms = cycle(edges)
        if best is None or time_ms < best[0] - 1e-9:
            best = (time_ms, bound, edges)
        if np.bincount(np.ravel(edges), minlength=n).max() < bound:
            break  # the bound no longer binds: larger bounds give this same tree
    assert best is not None
    _, bound, edges = best
    return Overlay("mbst", n, tuple(edges), metropolis_hastings(n, edges), info={"max_degree": bound})


def matcha(topology: Topology, config: CycleTimeConfig | None = None, *, budget: float = 0.5,
           base: str = "underlay", seed: int = 0) -> Overlay:
    """MATCHA (Wang et al., 2019): the base graph's edges split into matchings by greedy edge
    colouring; each round activates each matching independently with probability p_k and mixes with
    A_t = I - alpha L_t.

    budget C_b in (0, 1]: the expected fraction of matchings active per round. We use the uniform
    p_k = C_b (Wang et al. optimise p_k for algebraic connectivity; uniform meets the same budget).
    alpha minimises rho = ||E[W^T W] - J||_2 (`matcha_alpha`). base: "underlay" (the topology's
    links) or "complete" (the connectivity graph). A_t may have negative diagonal entries; it is
    symmetric with rows summing to 1, which is what consensus needs. Above `DENSE_UP_TO` silos alpha and
    rho come in closed form from the base Laplacian's extreme eigenvalues (`_sparse_matcha`).
    """
    del config  # MATCHA's design does not depend on delays
    if not 0 < budget <= 1:
        raise ConfigError(f"matcha: budget must be in (0, 1], got {budget}")
    n = topology.n_nodes
    if base == "underlay":
        edges = sorted({(min(l.u, l.v), max(l.u, l.v)) for l in topology.links})
    elif base == "complete":
        _refuse_complete("matcha over the complete base", n, "use base='underlay' (the topology's links)")
        edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    else:
        raise ConfigError(f"matcha: base must be 'underlay' or 'complete', got {base!r}")
    matchings = greedy_matchings(n, edges)
    probabilities = np.full(len(matchings), float(budget))
    if n > DENSE_UP_TO:
        alpha, rho, expected = _sparse_matcha(n, edges, float(budget))
    else:
        alpha, rho = matcha_alpha(n, matchings, probabilities) if matchings else (0.0, 0.0)
        expected = np.eye(n) - alpha * _matcha_moments(n, matchings, probabilities)[0]  # E[A_t]
    return Overlay("matcha", n, tuple(edges), expected, matchings=tuple(tuple(m) for m in matchings),
                   probabilities=probabilities, alpha=alpha, seed=seed,
                   info={"budget": budget, "base": base, "rho": rho})


def complete(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """Every silo talks to every other; A = J (exact averaging each round). Up to `COMPLETE_UP_TO` silos."""
    n = topology.n_nodes
    _refuse_complete("complete", n, f"use the star for exact averaging (the same A = J over {n - 1} links)")
    edges = tuple((i, j) for i in range(n) for j in range(i + 1, n))
    return Overlay("complete", n, edges, np.full((n, n), 1.0 / n))


# --- at scale: candidate pairs and lazy delays ------------------------------------------------

def _refuse_complete(what: str, n: int, instead: str) -> None:
    """One line naming the limit (see `COMPLETE_UP_TO`) and what to use instead."""
    if n > COMPLETE_UP_TO:
        raise ConfigError(f"{what}: {n} silos would need {n * (n - 1) // 2:,} links and every pair's shortest "
                          f"path; it is built up to {COMPLETE_UP_TO} silos (COMPLETE_UP_TO): {instead}")


def _bandwidth_bps(paths: ShortestPaths, config: CycleTimeConfig) -> np.ndarray:
    """(m,) path bandwidth A_ij of pairs, as `cycle_time.path_bandwidth_bps`."""
    core = paths.bottleneck_bps if config.core_capacity_bps is None else config.core_capacity_bps
    with np.errstate(divide="ignore"):
        return np.where(paths.hops > 0, core / np.maximum(paths.hops, 1), np.inf)


def _latency_ms(paths: ShortestPaths) -> np.ndarray:
    """(m,) path latency of pairs, as `cycle_time.latency_ms` (0 for a silo and itself)."""
    return np.where(paths.hops > 0, LATENCY_MS_PER_KM * paths.distance_km + LATENCY_BASE_MS, 0.0)


def pair_delays_of(paths: ShortestPaths, config: CycleTimeConfig) -> np.ndarray:
    """(m,) `pair_delays_ms` of pairs whose paths (m,) are given (e.g. by `Topology.paths_between`)."""
    bits = config.model_bits
    transfer_s = np.maximum(bits / _bandwidth_bps(paths, config),
                            max(bits / config.access_up_bps, bits / config.access_down_bps))
    return np.where(paths.hops > 0, _latency_ms(paths) + 1000.0 * transfer_s, 0.0)


def _arc_delays_of(paths: ShortestPaths, config: CycleTimeConfig, out_degree: np.ndarray,
                   in_degree: np.ndarray) -> np.ndarray:
    """(m,) `cycle_time.arc_delays_ms` of arcs i -> j with paths (m,), out_degree[k] of i and in_degree[k] of j."""
    bits = config.model_bits
    transfer_s = np.maximum.reduce([out_degree * bits / config.access_up_bps, in_degree * bits / config.access_down_bps,
                                    bits / _bandwidth_bps(paths, config)])
    return config.local_ms + _latency_ms(paths) + 1000.0 * transfer_s


def _found_paths(topology: Topology, config: CycleTimeConfig, src: list[int], dst: list[int],
                 dist: list[float], hops: list[int]) -> tuple[np.ndarray, np.ndarray, ShortestPaths]:
    """Searched pairs as (a, b, paths) with a < b. The bottleneck is the links' one capacity when they
    share it, searched again (both directions) where the delays need it (core_capacity_bps None) and the
    capacities differ, and left at inf where the delays do not use it."""
    s, t = np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)
    a, b = np.minimum(s, t), np.maximum(s, t)
    uniform = topology.uniform_capacity_bps
    if config.core_capacity_bps is None and uniform is None:
        return a, b, topology.paths_between(a, b)
    bottleneck = np.full(len(a), uniform if uniform is not None else np.inf)
    return a, b, ShortestPaths(np.asarray(dist, dtype=np.float64), np.asarray(hops, dtype=np.int64), bottleneck)


def _linked(topology: Topology) -> list[list[int]]:
    linked: list[list[int]] = [[] for _ in range(topology.n_nodes)]
    for link in topology.links:
        linked[link.u].append(link.v)
        linked[link.v].append(link.u)
    return linked


PairPaths = dict[Edge, tuple[float, int, float]]  # (i, j), i < j -> (distance_km, hops, bottleneck_bps)


def _remember(known: PairPaths | None, a: np.ndarray, b: np.ndarray, paths: ShortestPaths) -> None:
    if known is not None:
        known.update(zip(zip(a.tolist(), b.tolist()), zip(paths.distance_km.tolist(), paths.hops.tolist(),
                                                          paths.bottleneck_bps.tolist())))


def _paths_for(topology: Topology, src: np.ndarray, dst: np.ndarray, known: PairPaths | None) -> ShortestPaths:
    """(m,) paths of the pairs (src, dst): from `known` (either direction) where it has them, else searched."""
    if not known:
        return topology.paths_between(src, dst)
    rows = [known.get((i, j) if i < j else (j, i)) for i, j in zip(src.tolist(), dst.tolist())]
    missing = [k for k, row in enumerate(rows) if row is None]
    if missing:
        found = topology.paths_between(src[missing], dst[missing])
        for k, d, h, c in zip(missing, found.distance_km.tolist(), found.hops.tolist(), found.bottleneck_bps.tolist()):
            rows[k] = (d, h, c)
    values = np.array(rows, dtype=np.float64).reshape(-1, 3)
    return ShortestPaths(values[:, 0], values[:, 1].astype(np.int64), values[:, 2])


def _candidate_paths(topology: Topology, config: CycleTimeConfig,
                     at_least: int = CANDIDATES_AT_LEAST) -> tuple[np.ndarray, np.ndarray, ShortestPaths]:
    """`candidate_pairs`' pairs (a, b) and their paths (m,)."""
    linked = _linked(topology)
    src: list[int] = []
    dst: list[int] = []
    dist: list[float] = []
    hops: list[int] = []
    for u in range(topology.n_nodes):
        for v, (d, h, _) in topology.search(u, linked[u], settle=at_least + 1).items():
            if v != u:
                src.append(u)
                dst.append(v)
                dist.append(d)
                hops.append(h)
    a, b, paths = _found_paths(topology, config, src, dst, dist, hops)
    _, first = np.unique(a * topology.n_nodes + b, return_index=True)
    first.sort()
    return a[first], b[first], ShortestPaths(paths.distance_km[first], paths.hops[first], paths.bottleneck_bps[first])


def candidate_pairs(topology: Topology, config: CycleTimeConfig, *,
                    at_least: int = CANDIDATES_AT_LEAST) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, delay), (m,) each with a < b, each pair once: the pairs joined by an underlay link and each
    silo's `at_least` nearest silos (by path distance), with their exact `pair_delays_ms`.

    One Dijkstra per silo, stopped once its link neighbours and `at_least` silos are settled (the pair's
    delay comes from the search of its first silo that found it).
    """
    a, b, paths = _candidate_paths(topology, config, at_least)
    return a, b, pair_delays_of(paths, config)


def _sparse_prim(n: int, a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> list[Edge]:
    """`prim_mst` over the candidate pairs (a, b, weight) only: the same tree when they hold the
    connectivity graph's MST and weights are distinct (every pair missing is heavier than each edge of
    a path of candidates joining its ends, so it is on no MST)."""
    neighbours: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for i, j, w in zip(a.tolist(), b.tolist(), weight.tolist()):
        neighbours[i].append((w, j))
        neighbours[j].append((w, i))
    in_tree = [False] * n
    best, parent = [math.inf] * n, [0] * n
    heap: list[tuple[float, int]] = []
    edges: list[Edge] = []
    v = 0
    for _ in range(n - 1):
        in_tree[v] = True
        for w, x in neighbours[v]:
            if not in_tree[x] and w < best[x]:
                best[x], parent[x] = w, v
                heapq.heappush(heap, (w, x))
        while in_tree[heap[0][1]]:
            heapq.heappop(heap)
        v = heapq.heappop(heap)[1]
        edges.append((min(v, parent[v]), max(v, parent[v])))
    return edges


def _greedy_add(n: int, a: np.ndarray, b: np.ndarray, weight: np.ndarray, bound: int, sets: UnionFind,
                degree: list[int], edges: list[Edge]) -> None:
    """Kruskal's order over candidate pairs (ties by (a, b), as `bottleneck_spanning_tree`), skipping a
    pair that would close a cycle or exceed the degree bound."""
    order = np.lexsort((b, a, weight))
    for i, j in zip(a[order].tolist(), b[order].tolist()):
        if len(edges) == n - 1:
            return
        if degree[i] >= bound or degree[j] >= bound or not sets.union(i, j):
            continue
        degree[i] += 1
        degree[j] += 1
        edges.append((i, j))


def _join_fragments(topology: Topology, config: CycleTimeConfig, bound: int, sets: UnionFind,
                    degree: list[int], edges: list[Edge], known: PairPaths | None = None) -> dict[Edge, float]:
    """Join a degree-bounded forest into a spanning tree: in rounds, each silo with a free degree outside
    the largest tree searches for its `JOIN_CANDIDATES` nearest free silos of other trees, and those pairs
    are added in Kruskal's order. Each round adds at least its lightest pair; a tree always has a free
    silo (a leaf, bound >= 2), so the rounds end with one tree. Returns the delays of the pairs tried
    (and adds their paths to `known`)."""
    n = topology.n_nodes
    tried: dict[Edge, float] = {}
    while len(edges) < n - 1:
        roots = [sets.find(v) for v in range(n)]
        sizes: dict[int, int] = {}
        for r in roots:
            sizes[r] = sizes.get(r, 0) + 1
        largest = max(sizes, key=lambda r: (sizes[r], -r))
        src: list[int] = []
        dst: list[int] = []
        dist: list[float] = []
        hops: list[int] = []
        for u in range(n):
            if degree[u] >= bound or roots[u] == largest:
                continue
            home, hits = roots[u], []

            def until(v: int, home: int = home, hits: list[int] = hits) -> bool:
                if degree[v] < bound and roots[v] != home:
                    hits.append(v)
                return len(hits) >= JOIN_CANDIDATES

            found = topology.search(u, until=until)
            for v in hits:
                src.append(u)
                dst.append(v)
                dist.append(found[v][0])
                hops.append(found[v][1])
        a, b, paths = _found_paths(topology, config, src, dst, dist, hops)
        _remember(known, a, b, paths)
        delays = pair_delays_of(paths, config)
        tried.update(zip(zip(a.tolist(), b.tolist()), delays.tolist()))
        _greedy_add(n, a, b, delays, bound, sets, degree, edges)
    return tried


def sparse_bounded_tree(topology: Topology, config: CycleTimeConfig,
                        candidates: tuple[np.ndarray, np.ndarray, np.ndarray], bound: int,
                        known: PairPaths | None = None) -> list[Edge]:
    """`bottleneck_spanning_tree` above `DENSE_UP_TO` silos: Kruskal's order over the candidate pairs
    (a, b, delay) with each silo's degree <= bound, then the fragments joined (`_join_fragments`, which
    adds the paths it searched to `known`)."""
    return _bounded_tree(topology, config, candidates, bound, known)[0]


def _bounded_tree(topology: Topology, config: CycleTimeConfig, candidates: tuple[np.ndarray, np.ndarray, np.ndarray],
                  bound: int, known: PairPaths | None = None) -> tuple[list[Edge], dict[Edge, float]]:
    n = topology.n_nodes
    sets, degree, edges = UnionFind(n), [0] * n, []
    _greedy_add(n, *candidates, bound, sets, degree, edges)
    return edges, _join_fragments(topology, config, bound, sets, degree, edges, known)


def sparse_tour(topology: Topology, config: CycleTimeConfig,
                candidates: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> list[int]:
    """`short_tour` without the (n, n) delays: the degree-2 greedy path over candidate pairs
    (`sparse_bounded_tree` with bound 2) closed into a tour, then 2-opt moves between candidate pairs
    (`_two_opt`) until none shortens it; from silo 0."""
    n = topology.n_nodes
    if n <= 3:
        return list(range(n))
    candidates = candidates if candidates is not None else candidate_pairs(topology, config)
    path_edges, known = _bounded_tree(topology, config, candidates, 2)
    ends: list[list[int]] = [[] for _ in range(n)]
    for i, j in path_edges:
        ends[i].append(j)
        ends[j].append(i)
    node = min(v for v in range(n) if len(ends[v]) == 1)
    path, previous = [node], -1
    for _ in range(n - 1):
        node, previous = next(v for v in ends[node] if v != previous), node
        path.append(node)
    a, b, w = candidates
    known.update(zip(zip(a.tolist(), b.tolist()), w.tolist()))
    first, last = min(path[0], path[-1]), max(path[0], path[-1])
    known[(first, last)] = float(pair_delays_of(topology.paths_between([first], [last]), config)[0])

    def delays_from(source: int, targets: list[int]) -> list[float | None]:
        found = topology.search(source, targets, limit=LOOKUP_SETTLES)
        reached = [t for t in targets if t in found]
        _, _, paths = _found_paths(topology, config, [source] * len(reached), reached,
                                   [found[t][0] for t in reached], [found[t][1] for t in reached])
        delays = dict(zip(reached, pair_delays_of(paths, config).tolist()))
        return [delays.get(t) for t in targets]

    tour = _two_opt(path, known, set(zip(a.tolist(), b.tolist())), delays_from)
    start = tour.index(0)
    return tour[start:] + tour[:start]


def _two_opt(tour: list[int], known: dict[Edge, float], near: set[Edge],
             delays_from: Callable[[int, list[int]], list[float | None]]) -> list[int]:
    """2-opt with neighbour lists: replace arcs (a, b), (c, d) by (a, c), (b, d) when that shortens the
    tour, c among a's `near` partners (pairs (i, j), i < j), nearest first, until no silo has an improving
    move. `known` maps pairs (i < j) to delays and holds every arc of `tour`; a missing (b, d) is looked up
    only when (a, b) is not a near pair (a join's long arc: one search from b, `delays_from(b, ds)`, None
    for a pair it did not reach), so long arcs slide shorter while the rest stays on known pairs."""
    n = len(tour)
    partners: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for i, j in near:
        w = known[(i, j)]
        partners[i].append((w, j))
        partners[j].append((w, i))
    for entries in partners:
        entries.sort()
    order = np.asarray(tour, dtype=np.int64)
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(n)

    def delay(u: int, v: int) -> float | None:
        return known.get((u, v) if u < v else (v, u))

    def reverse(i: int, j: int) -> None:
        """Reverse the tour between positions i and j (going forward, both included), or the rest of
        the tour instead when shorter: the same cycle either way."""
        length = (j - i) % n + 1
        if 2 * length > n:
            i, j, length = (j + 1) % n, (i - 1) % n, n - length
        at = (i + np.arange(length)) % n
        order[at] = order[at[::-1]]
        position[order[at]] = at

    looked: set[Edge] = set()  # pairs looked up, found or not
    queue, queued = list(range(n - 1, -1, -1)), [True] * n
    while queue:
        a = queue.pop()
        queued[a] = False
        for forward in (True, False):
            step = 1 if forward else -1
            b = int(order[(position[a] + step) % n])
            ab = delay(a, b)
            assert ab is not None
            if (min(a, b), max(a, b)) not in near:
                missing = []
                for ac, c in partners[a]:
                    if ac >= ab:
                        break
                    d = int(order[(position[c] + step) % n])
                    if d != b and (min(b, d), max(b, d)) not in looked and delay(b, d) is None:
                        missing.append(d)
                for d, bd in zip(missing, delays_from(b, missing) if missing else []):
                    looked.add((min(b, d), max(b, d)))
                    if bd is not None:
                        known[(min(b, d), max(b, d))] = bd
            move = None
            for ac, c in partners[a]:
                if ac >= ab:
                    break
                d = int(order[(position[c] + step) % n])
                if c == b or d == a:
                    continue
                bd, cd = delay(b, d), delay(c, d)
                if bd is not None and cd is not None and ab + cd - ac - bd > 1e-9 * ab:
                    move = (c, d)
                    break
            if move is None:
                continue
            c, d = move
            # forward: a b ... c d -> a c ... b d; backward: d c ... b a -> d b ... c a
            reverse(int(position[b]), int(position[c])) if forward else reverse(int(position[c]), int(position[b]))
            for v in (a, b, c, d):
                if not queued[v]:
                    queued[v] = True
                    queue.append(v)
            break
    return order.tolist()


STAR_SWEEPS = 4  # full searches from peripheral silos that bound every silo's eccentricity from below


def _row_paths(topology: Topology, source: int, config: CycleTimeConfig) -> ShortestPaths:
    """(n,) paths from `source` to every silo, by one full search."""
    n = topology.n_nodes
    found = topology.search(source)
    nodes = np.fromiter(found, dtype=np.int64, count=n)
    values = np.array(list(found.values()))
    dist, hops = np.empty(n), np.empty(n, dtype=np.int64)
    dist[nodes], hops[nodes] = values[:, 0], values[:, 1]
    uniform = topology.uniform_capacity_bps
    if config.core_capacity_bps is None and uniform is None:
        bottleneck = topology.paths_between(np.full(n, source), np.arange(n)).bottleneck_bps
    else:
        bottleneck = np.where(np.arange(n) == source, np.inf, uniform if uniform is not None else np.inf)
    return ShortestPaths(dist, hops, bottleneck)


def _star_server(topology: Topology, config: CycleTimeConfig) -> int:
    """The silo of least (max, mean) pair delay, as `star` chooses it, by a few full searches.

    Each searched silo's row gives its own (max, mean) and, for every other silo, a lower bound on its
    max (its delay to the searched one). Peripheral silos first, then the silo of least lower bound,
    until no unsearched silo's bound is below the best max: the same silo as over the full matrix.
    """
    n = topology.n_nodes
    lower = np.zeros(n)
    exact: dict[int, tuple[float, float]] = {}

    def visit(source: int) -> np.ndarray:
        row = pair_delays_of(_row_paths(topology, source, config), config)
        exact[source] = (float(row.max()), float(row.mean()))
        np.maximum(lower, row, out=lower)
        return row

    source = 0
    for _ in range(STAR_SWEEPS):
        source = int(np.argmax(visit(source)))
        if source in exact:
            break
    searched = np.zeros(n, dtype=bool)
    while True:
        searched[list(exact)] = True
        best_max = min(value[0] for value in exact.values())
        bounds = np.where(searched, np.inf, lower)
        candidate = int(np.argmin(bounds))
        # a row's delays come from the other end's search: allow for rounding in the bound
        if bounds[candidate] > best_max * (1 + 1e-9):
            break
        farthest = int(np.argmax(visit(candidate)))
        if farthest not in exact:  # where the candidate's max is, its neighbours' maxima likely are too
            visit(farthest)
    return min(exact, key=lambda c: (exact[c][0], exact[c][1], c))


# --- at scale: spectra ---------------------------------------------------------------------------

LANCZOS_STEPS = 800  # at most this many Lanczos steps per extreme eigenvalue
LANCZOS_RTOL = 1e-4  # stop when the extreme Ritz value moves less than this (relative) as the steps double


def _extreme_ritz(matvec: Callable[[np.ndarray], np.ndarray], n: int, *, largest: bool, project: bool = True,
                  seed: int = 0) -> float:
    """The largest (or smallest) eigenvalue of a symmetric operator by Lanczos, on the vectors orthogonal
    to the constant one when `project`, with the step count doubling from 25 until the value moves less
    than `LANCZOS_RTOL` (no reorthogonalisation: extreme Ritz values still converge, spurious copies of
    them are harmless; use it for n well above the steps)."""
    rng = np.random.default_rng(seed)
    q = rng.standard_normal(n)
    if project:
        q -= q.mean()
    q /= np.linalg.norm(q)
    previous_q, beta = np.zeros(n), 0.0
    alphas: list[float] = []
    betas: list[float] = []
    steps, check, last = min(n - 1, LANCZOS_STEPS), 25, math.nan
    for k in range(1, steps + 1):
        v = matvec(q)
        if project:
            v -= v.mean()
        alpha = float(q @ v)
        v -= alpha * q + beta * previous_q
        alphas.append(alpha)
        beta = float(np.linalg.norm(v))
        exhausted = beta <= 1e-12 * max(1.0, abs(alpha))  # an invariant subspace: the Ritz values are exact
        if k == min(check, steps) or exhausted:
            check *= 2
            value = _tridiagonal_extreme(alphas, betas, largest=largest)
            if exhausted or abs(value - last) <= LANCZOS_RTOL * abs(value):
                return value
            last = value
        betas.append(beta)
        previous_q, q = q, v / beta
    return last


def _tridiagonal_extreme(diagonal: list[float], off: list[float], *, largest: bool) -> float:
    """The largest (or smallest) eigenvalue of the symmetric tridiagonal matrix with `diagonal` (k,) and
    `off` (k - 1,), by bisection on Sturm counts inside the Gershgorin interval (O(k) per count)."""
    k = len(diagonal)
    radius = [(abs(off[r - 1]) if r > 0 else 0.0) + (abs(off[r]) if r < k - 1 else 0.0) for r in range(k)]
    lo = min(d - r for d, r in zip(diagonal, radius))
    hi = max(d + r for d, r in zip(diagonal, radius))
    squares = [b * b for b in off]
    scale = max(abs(lo), abs(hi), 1e-300)

    def below(x: float) -> int:
        """How many eigenvalues are below x: the negative pivots of T - x I."""
        count, pivot = 0, 1.0
        for r in range(k):
            pivot = diagonal[r] - x - (squares[r - 1] / pivot if r > 0 else 0.0)
            if pivot == 0.0:
                pivot = 1e-300 * scale
            count += pivot < 0
        return count

    while hi - lo > 1e-13 * scale:
        middle = (lo + hi) / 2
        if largest:  # all k eigenvalues below middle: it is above the largest
            lo, hi = (lo, middle) if below(middle) == k else (middle, hi)
        else:  # any eigenvalue below middle: it is above the smallest
            lo, hi = (lo, middle) if below(middle) >= 1 else (middle, hi)
    return (lo + hi) / 2


def _tree_solver(n: int, i: np.ndarray, j: np.ndarray, weight: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """x = L^+ b for the weighted Laplacian of a spanning tree, b orthogonal to the constant: the subtree
    sums of b are the currents through the edges, x_child = x_parent + current / weight (O(n))."""
    neighbours: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for u, v, w in zip(i.tolist(), j.tolist(), weight.tolist()):
        neighbours[u].append((v, w))
        neighbours[v].append((u, w))
    order, parent, up = [0], [-1] * n, [0.0] * n
    parent[0] = 0
    for u in order:  # breadth first: `order` grows while it is read
        for v, w in neighbours[u]:
            if parent[v] < 0:
                parent[v], up[v] = u, w
                order.append(v)
    children = order[1:]

    def solve(b: np.ndarray) -> np.ndarray:
        current = b.tolist()
        for v in reversed(children):
            current[parent[v]] += current[v]
        x = [0.0] * n
        for v in children:
            x[v] = x[parent[v]] + current[v] / up[v]
        out = np.asarray(x)
        return out - out.mean()

    return solve


DENSE_SPECTRUM_UP_TO = 100  # `laplacian_extremes` by dense eigenvalues up to this many nodes, by Lanczos above


def laplacian_extremes(n: int, i: np.ndarray, j: np.ndarray, weight: np.ndarray) -> tuple[float, float]:
    """(mu_2, mu_max): the smallest non-zero and the largest eigenvalue of the weighted Laplacian
    sum_e weight_e (e_i - e_j)(e_i - e_j)^T of a connected graph, edges (i, j) (m,) each.

    Dense eigenvalues up to `DENSE_SPECTRUM_UP_TO` nodes; above, Lanczos: mu_max directly, mu_2 as the
    smallest eigenvalue of L + mu_max J (the constant vector moved to mu_max, so no null space to creep
    back) or, on a spanning tree, as 1 / the largest of L's pseudo-inverse (exact O(n) solves), which
    converges in a few dozen steps where L's own bottom would need thousands.
    """
    i, j, weight = np.asarray(i), np.asarray(j), np.asarray(weight, dtype=np.float64)
    degree = np.bincount(i, weight, n) + np.bincount(j, weight, n)
    if n <= DENSE_SPECTRUM_UP_TO:
        lap = np.diag(degree)
        np.add.at(lap, (i, j), -weight)
        np.add.at(lap, (j, i), -weight)
        values = np.linalg.eigvalsh(lap)
        return float(values[1]), float(values[-1])

    def matvec(x: np.ndarray) -> np.ndarray:
        return degree * x - np.bincount(i, weight * x[j], n) - np.bincount(j, weight * x[i], n)

    top = _extreme_ritz(matvec, n, largest=True)
    if len(i) == n - 1:
        return 1.0 / _extreme_ritz(_tree_solver(n, i, j, weight), n, largest=True), top
    return _extreme_ritz(lambda x: matvec(x) + top * x.mean(), n, largest=False, project=False), top


def _sparse_matcha(n: int, edges: list[Edge], budget: float) -> tuple[float, float, np.ndarray]:
    """(alpha, rho, E[A_t]) of MATCHA with the uniform p_k = budget, from the base Laplacian's extreme
    eigenvalues: then E[W^T W] = I - 2 alpha p L + alpha^2 (p^2 L^2 + 2 p (1 - p) L), a polynomial in L,
    so rho(alpha) = max(f(mu_2), f(mu_max)) (f convex in mu), minimised in closed form."""
    i, j = np.asarray(edges, dtype=np.int64).T
    mu2, top = laplacian_extremes(n, i, j, np.ones(len(i)))
    p = budget

    def f(alpha: float, mu: float) -> float:
        return 1 - 2 * alpha * p * mu + alpha ** 2 * (p * p * mu * mu + 2 * p * (1 - p) * mu)

    # f(mu_2) falls until 1 / (p mu_2 + 2 (1 - p)); f(mu_max) exceeds it beyond the two curves' crossing
    alpha = min(1.0, 1 / (p * mu2 + 2 * (1 - p)), 2 / (p * (mu2 + top) + 2 * (1 - p)))
    rho = max(0.0, f(alpha, mu2), f(alpha, top))
    expected = _sparse_zeros(n)
    expected[i, j] = expected[j, i] = alpha * p
    degree = np.bincount(np.concatenate([i, j]), minlength=n)
    expected[np.arange(n), np.arange(n)] = 1 - alpha * p * degree
    return alpha, rho, expected


def sparse_second_eigenvalue_modulus(overlay: Overlay) -> float:
    """`second_eigenvalue_modulus(overlay.A)` without the dense eigenvalues, from the overlay's structure:
    0 for J (star, complete); cos(pi / n) for the ring's (I + P) / 2 (P the tour's cyclic shift); for a
    symmetric A with rows summing to 1 supported on undirected edges (Metropolis-Hastings, MATCHA's E[A_t]),
    max(|1 - mu_2|, |1 - mu_max|) of the Laplacian I - A (`laplacian_extremes`). Anything else: dense."""
    n, A = overlay.n_nodes, overlay.A
    if n == 1:
        return 0.0
    if overlay.server is not None or overlay.name == "complete":
        if np.all(A == 1.0 / n):
            return 0.0
    elif overlay.directed and "tour" in overlay.info:
        tour = np.asarray(overlay.info["tour"], dtype=np.int64)
        if (len(tour) == n and np.all(A[tour, tour] == 0.5) and np.all(A[tour, np.roll(tour, 1)] == 0.5)):
            return abs(math.cos(math.pi / n))
    elif not overlay.directed and overlay.edges:
        i, j = np.asarray(overlay.edges, dtype=np.int64).T
        weight = A[i, j]
        rows = np.diagonal(A) + np.bincount(i, weight, n) + np.bincount(j, weight, n)
        if np.array_equal(weight, A[j, i]) and np.allclose(rows, 1.0, rtol=0, atol=1e-9):
            mu2, top = laplacian_extremes(n, i, j, weight)
            return max(abs(1 - mu2), abs(1 - top))
    return second_eigenvalue_modulus(A)


# --- at scale: cycle times ----------------------------------------------------------------------

def _sparse_static_cycle_time_ms(topology: Topology, edges: list[Edge], config: CycleTimeConfig, *,
                                 directed: bool, known: PairPaths | None = None) -> float:
    """`static_cycle_time_ms` of the overlay's edges (arcs when directed) without the (n, n) delays, where
    the cycles are known: a digraph whose silos have one out-arc each (a ring) has its own cycles, a
    bidirected graph with symmetric delays has its slowest arc as a two-cycle (no cycle's mean exceeds
    its slowest arc), a bidirected tree only two-cycles. Other digraphs: Karp on the dense matrix. Pairs
    in `known` are not searched again."""
    n, local = topology.n_nodes, config.local_ms
    if not edges:
        return local
    src, dst = np.asarray(edges, dtype=np.int64).T
    paths = _paths_for(topology, src, dst, known)
    if directed:
        out_degree, in_degree = np.bincount(src, minlength=n), np.bincount(dst, minlength=n)
        if out_degree.max() <= 1:
            delays = _arc_delays_of(paths, config, out_degree[src], in_degree[dst])
            successor, delay = dict(zip(src.tolist(), range(len(src)))), delays.tolist()
            best, state = local, [0] * n  # 0: unseen, 1: on the current walk, 2: done
            for start in range(n):
                walk, node = [], start
                while node in successor and state[node] == 0:
                    state[node] = 1
                    walk.append(node)
                    node = int(dst[successor[node]])
                if node in successor and state[node] == 1:  # the walk closed a cycle at `node`
                    cycle = walk[walk.index(node):]
                    best = max(best, sum(delay[successor[v]] for v in cycle) / len(cycle))
                for v in walk:
                    state[v] = 2
            return best
        return static_cycle_time_ms(topology, edges, config)
    degree = np.bincount(np.concatenate([src, dst]), minlength=n)
    forward = _arc_delays_of(paths, config, degree[src], degree[dst])
    backward = _arc_delays_of(paths, config, degree[dst], degree[src])
    sets = UnionFind(n)
    forest = all(sets.union(int(i), int(j)) for i, j in zip(src, dst))
    symmetric = np.abs(forward - backward).max() <= 1e-9 * max(forward.max(), backward.max())
    if forest or symmetric:
        return max(local, float(((forward + backward) / 2).max()))
    return static_cycle_time_ms(topology, list(edges) + [(j, i) for i, j in edges], config)


def overlay_cycle_time_ms(topology: Topology, overlay: Overlay, config: CycleTimeConfig, *,
                          rounds: int = 100, seed: int = 0) -> float:
    """`cycle_time.cycle_time_ms`, which it calls up to `DENSE_UP_TO` silos; above, the same model
    without the (n, n) delays: a pair's delay from one search of its ends (equal to the matrix's up to
    rounding), the star from its server's search, MATCHA's sampled rounds over its base graph's pairs,
    static overlays by `_sparse_static_cycle_time_ms`."""
    n = topology.n_nodes
    if overlay.n_nodes != n or n <= DENSE_UP_TO:
        return cycle_time_ms(topology, overlay, config, rounds=rounds, seed=seed)
    local = config.local_ms
    if overlay.server is not None:
        paths = _row_paths(topology, overlay.server, config)
        leaves = np.arange(n) != overlay.server
        paths = ShortestPaths(paths.distance_km[leaves], paths.hops[leaves], paths.bottleneck_bps[leaves])
        one, many = np.ones(n - 1), np.full(n - 1, n - 1)
        up = _arc_delays_of(paths, config, one, many)
        down = _arc_delays_of(paths, config, many, one)
        return float(local + (up.max() - local) + (down.max() - local))
    if overlay.matchings:
        if rounds < 1:
            raise ConfigError(f"cycle time: rounds must be >= 1, got {rounds}")
        index = {edge: k for k, edge in enumerate(overlay.edges)}
        src, dst = np.asarray(overlay.edges, dtype=np.int64).T
        paths = topology.paths_between(src, dst)
        members = [np.array([index[e] for e in matching], dtype=np.int64) for matching in overlay.matchings]
        rng = np.random.default_rng(seed)
        times = np.empty(rounds)
        for r in range(rounds):
            active = overlay.sample_active(r, rng)
            chosen = [m for on, m in zip(active, members) if on]
            if not chosen:
                times[r] = local
                continue
            k = np.concatenate(chosen)
            degree = np.bincount(np.concatenate([src[k], dst[k]]), minlength=n)
            some = ShortestPaths(paths.distance_km[k], paths.hops[k], paths.bottleneck_bps[k])
            forward = _arc_delays_of(some, config, degree[src[k]], degree[dst[k]])
            backward = _arc_delays_of(some, config, degree[dst[k]], degree[src[k]])
            times[r] = max(local, float(forward.max()), float(backward.max()))
        return float(times.mean())
    return _sparse_static_cycle_time_ms(topology, list(overlay.edges), config, directed=overlay.directed)


# --- registry -------------------------------------------------------------------------------

OVERLAYS: dict[str, Callable[..., Overlay]] = {
    "star": star, "ring": ring, "mst": mst, "mbst": mbst, "matcha": matcha, "complete": complete,
}


def build_overlay(name: str, topology: Topology, config: CycleTimeConfig | None = None,
                  **options: Any) -> Overlay:
    """The overlay `name` over `topology`; `config` gives the delays it is designed on (default
    `CycleTimeConfig()`); `options` go to the builder (mbst: max_degree; matcha: budget, base, seed)."""
    if name not in OVERLAYS:
        raise ConfigError(f"unknown overlay {name!r}: use one of {sorted(OVERLAYS)}")
    builder = OVERLAYS[name]
    accepted = [p.name for p in inspect.signature(builder).parameters.values()
                if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(f"overlay {name!r} has no option {unknown}; its options: {accepted or 'none'}")
    return builder(topology, config, **options)
