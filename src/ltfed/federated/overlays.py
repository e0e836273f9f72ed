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
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import CycleTimeConfig, pair_delays_ms, static_cycle_time_ms
from ltfed.federated.topology import Topology, UnionFind, prim_mst

Edge = tuple[int, int]


# --- consensus matrices ---------------------------------------------------------------------

def metropolis_hastings(n: int, edges: list[Edge]) -> np.ndarray:
    """A (n, n): 1 / (1 + max(d_i, d_j)) on each undirected edge, the diagonal fills rows to 1."""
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
    matrix = np.eye(n)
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
        """(n,) int: distinct neighbours of each silo, ignoring direction."""
        adj = self.adjacency()
        return (adj | adj.T).sum(axis=1)

    def spectral_gap(self) -> float:
        """1 - |second eigenvalue| of A (of E[A_t] for MATCHA; see info['rho'] for its mean-square
        per-round rate)."""
        return 1.0 - second_eigenvalue_modulus(self.A)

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
    weights = pair_delays_ms(topology, _config(config))
    server = min(range(n), key=lambda i: (weights[i].max(), weights[i].mean()))
    edges = tuple((min(i, server), max(i, server)) for i in range(n) if i != server)
    return Overlay("star", n, edges, np.full((n, n), 1.0 / n), server=server)


def ring(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """A directed ring along a short tour of the pair delays (Marfoq's RING)."""
    n = topology.n_nodes
    tour = short_tour(pair_delays_ms(topology, _config(config)))
    arcs = tuple((tour[k], tour[(k + 1) % n]) for k in range(n)) if n > 1 else ()
    return Overlay("ring", n, arcs, ring_matrix(tour), directed=True, info={"tour": tour})


def mst(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """Prim's minimum spanning tree of the pair delays (optimal among overlays when the core, not
    the access links, is the bottleneck: Marfoq et al., Prop. 3.3)."""
    n = topology.n_nodes
    edges = prim_mst(pair_delays_ms(topology, _config(config)))
    return Overlay("mst", n, tuple(edges), metropolis_hastings(n, edges))


def mbst(topology: Topology, config: CycleTimeConfig | None = None, *,
         max_degree: int | None = None) -> Overlay:
    """Marfoq's delta-MBST: for each degree bound delta = 2..n-1, a bottleneck spanning tree of
    the pair delays with degrees <= delta; keep the tree of least cycle time (by Karp, with the
    access-link sharing that high degrees cost). `max_degree` fixes delta instead."""
    config = _config(config)
    n = topology.n_nodes
    weights = pair_delays_ms(topology, config)
    if n <= 2:
        edges = [(0, 1)] if n == 2 else []
        return Overlay("mbst", n, tuple(edges), metropolis_hastings(n, edges), info={"max_degree": n - 1})
    bounds = [max_degree] if max_degree is not None else range(2, n)
    best: tuple[float, int, list[Edge]] | None = None
    for bound in bounds:
        edges = bottleneck_spanning_tree(weights, bound)
        time_ms = static_cycle_time_ms(topology, edges + [(j, i) for i, j in edges], config)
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
    symmetric with rows summing to 1, which is what consensus needs.
    """
    del config  # MATCHA's design does not depend on delays
    if not 0 < budget <= 1:
        raise ConfigError(f"matcha: budget must be in (0, 1], got {budget}")
    n = topology.n_nodes
    if base == "underlay":
        edges = sorted({(min(l.u, l.v), max(l.u, l.v)) for l in topology.links})
    elif base == "complete":
        edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    else:
        raise ConfigError(f"matcha: base must be 'underlay' or 'complete', got {base!r}")
    matchings = greedy_matchings(n, edges)
    probabilities = np.full(len(matchings), float(budget))
    alpha, rho = matcha_alpha(n, matchings, probabilities) if matchings else (0.0, 0.0)
    expected = np.eye(n) - alpha * _matcha_moments(n, matchings, probabilities)[0]  # E[A_t]
    return Overlay("matcha", n, tuple(edges), expected, matchings=tuple(tuple(m) for m in matchings),
                   probabilities=probabilities, alpha=alpha, seed=seed,
                   info={"budget": budget, "base": base, "rho": rho})


def complete(topology: Topology, config: CycleTimeConfig | None = None) -> Overlay:
    """Every silo talks to every other; A = J (exact averaging each round)."""
    n = topology.n_nodes
    edges = tuple((i, j) for i in range(n) for j in range(i + 1, n))
    return Overlay("complete", n, edges, np.full((n, n), 1.0 / n))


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
