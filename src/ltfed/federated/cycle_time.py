"""How long one communication round takes on an overlay (Marfoq et al., NeurIPS 2020).

The link model. Silos i, j talk along the underlay's shortest path by distance d_ij (km):

    latency      l_ij = 0.0085 ms/km * d_ij + 4 ms
    bandwidth    A_ij = core link capacity / hops(i, j)        (the path's share of the core)
    arc delay    d(i, j) = T_c + l_ij + max(outdeg(i) M / C_up(i), indeg(j) M / C_dn(j), M / A_ij)

with model size M (bits), access capacities C_up, C_dn (bit/s) and T_c = local_steps x compute
time per step (ms): silo i computes, then sends its model to j over its shared uplink, j's shared
downlink and the path, whichever is slowest.

The cycle time of a static overlay. DPASGD is a max-plus linear system: silo j starts round k+1
once every in-neighbour i's round-k model has arrived, t_j(k+1) = max_i (t_i(k) + d(i, j)). Its
rounds advance, in the long run, at the *maximum cycle mean* of the arc-delay digraph (the max-plus
eigenvalue), computed exactly with Karp's algorithm. Every silo also has the self-loop i -> i of
delay T_c: a silo cannot go faster than its own computation. An undirected overlay edge is two arcs.

A star (server-based FedAvg) instead runs gather-then-broadcast: the round lasts
T_c + max_i up(i -> server) + max_i down(server -> i), with the server's in- and out-degree n-1.

MATCHA activates a random subgraph each round; its round lasts T_c plus the slowest active arc (with
degrees counted in that round's subgraph), and its cycle time is the mean over sampled rounds.

Stragglers and a round deadline (`Stragglers`). Silos compute at their own pace: silo i's T_c,i is
local_steps x its step time (one per silo, e.g. measured) x a lognormal factor exp(sigma z) drawn per
silo and round; its model then travels `silo_link_ms` (its slowest out-arc's delay without T_c; for
a star, the upload to the server). Under a deadline the rounds are synchronous: a silo whose model
has not arrived by the deadline is dropped from that round, and the round lasts until the last
on-time model arrived, or the whole deadline when someone was dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ltfed.checks import check_at_least, check_between, check_positive
from ltfed.errors import ConfigError, DataError

if TYPE_CHECKING:  # overlays.py imports this module; only the type is needed here
    from ltfed.federated.overlays import Overlay
    from ltfed.federated.topology import Topology

LATENCY_MS_PER_KM = 0.0085
LATENCY_BASE_MS = 4.0
DEFAULT_MODEL_BITS = 32 * 1_000_000  # about 1 M float32 parameters; pass the real model's size
DEFAULT_COMPUTE_MS = 10.0


# --- max-plus helpers -----------------------------------------------------------------------

def max_cycle_mean(delays: np.ndarray) -> float:
    """The maximum cycle mean of a weighted digraph, by Karp's algorithm.

    delays (n, n): delays[i, j] is the weight of arc i -> j; any non-finite entry (nan, inf) means
    "no arc". The graph need not be strongly connected. O(n * arcs). Raises DataError if the graph
    has no cycle.
    """
    w = np.asarray(delays, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] != w.shape[1]:
        raise DataError(f"delays must be a square (n, n) matrix, got shape {w.shape}")
    n = w.shape[0]
    src, dst = np.nonzero(np.isfinite(w))
    weight = w[src, dst]
    # walks[k, v]: the heaviest walk of exactly k arcs ending at v, starting anywhere. Starting
    # anywhere (walks[0] = 0) is Karp's algorithm from a virtual source with 0-weight arcs to
    # every node, so every node is reachable and no strong connectivity is needed.
    walks = np.full((n + 1, n), -np.inf)
    walks[0] = 0.0
    for k in range(1, n + 1):
        np.maximum.at(walks[k], dst, walks[k - 1, src] + weight)
    final = walks[n]
    on_cycle = np.isfinite(final)  # a walk of n arcs exists only through a cycle
    if not on_cycle.any():
        raise DataError("the delay digraph has no cycle, so it has no cycle mean")
    steps = (n - np.arange(n))[:, None]  # (n, 1): n - k for k = 0..n-1
    # Karp: max over v of min over k of (walks[n, v] - walks[k, v]) / (n - k); a k with no k-arc
    # walk to v gives +inf there and so never attains the min
    ratios = (final[None, on_cycle] - walks[:n, on_cycle]) / steps  # (n, nodes on a cycle)
    return float(ratios.min(axis=0).max())


# --- configuration and the link model -------------------------------------------------------

@dataclass(frozen=True)
class CycleTimeConfig:
    """Model size, computation and capacities of one round.

    core_capacity_bps: a core link's capacity; a path gets it divided by its hop count. None uses
    each path's smallest underlay link capacity (the topology's `capacity_bps`) instead.
    """

    model_bits: float = DEFAULT_MODEL_BITS
    compute_ms: float = DEFAULT_COMPUTE_MS
    local_steps: int = 1
    core_capacity_bps: float | None = 1e9
    access_up_bps: float = 1e10
    access_down_bps: float = 1e10

    def __post_init__(self) -> None:
        for field in ("model_bits", "access_up_bps", "access_down_bps"):
            check_positive(f"cycle time: {field}", getattr(self, field))
        if self.core_capacity_bps is not None:
            check_positive("cycle time: core_capacity_bps", self.core_capacity_bps)
        check_between("cycle time: compute_ms", self.compute_ms, 0, math.inf)
        if int(self.local_steps) != self.local_steps:
            raise ConfigError(f"cycle time: local_steps must be an integer >= 1, got {self.local_steps}")
        check_at_least("cycle time: local_steps", self.local_steps, 1)

    @property
    def local_ms(self) -> float:
        """T_c: the local computation of one round (ms)."""
        return self.local_steps * self.compute_ms


def latency_ms(topology: Topology) -> np.ndarray:
    """(n, n) path latency l_ij in ms (0 on the diagonal)."""
    latency = LATENCY_MS_PER_KM * topology.distances_km() + LATENCY_BASE_MS
    np.fill_diagonal(latency, 0.0)
    return latency


def path_bandwidth_bps(topology: Topology, config: CycleTimeConfig) -> np.ndarray:
    """(n, n) bandwidth A_ij of each path: core capacity / hops (inf on the diagonal)."""
    paths = topology.shortest_paths()
    core = paths.bottleneck_bps if config.core_capacity_bps is None else config.core_capacity_bps
    with np.errstate(divide="ignore"):
        return np.where(paths.hops > 0, core / np.maximum(paths.hops, 1), np.inf)


def arc_delays_ms(topology: Topology, arcs: list[tuple[int, int]], config: CycleTimeConfig) -> np.ndarray:
    """(n, n) delay of each arc i -> j (nan where there is none), the self-loops i -> i at T_c.

    Degrees are counted over `arcs`: a silo's uplink is shared by all its out-arcs, its downlink
    by all its in-arcs.
    """
    n = topology.n_nodes
    delays = np.full((n, n), np.nan)
    np.fill_diagonal(delays, config.local_ms)
    if not arcs:
        return delays
    src, dst = np.asarray(arcs, dtype=np.int64).T
    out_degree = np.bincount(src, minlength=n)
    in_degree = np.bincount(dst, minlength=n)
    bits = config.model_bits
    transfer_s = np.maximum.reduce([out_degree[src] * bits / config.access_up_bps,
                                    in_degree[dst] * bits / config.access_down_bps,
                                    bits / path_bandwidth_bps(topology, config)[src, dst]])
    delays[src, dst] = config.local_ms + latency_ms(topology)[src, dst] + 1000.0 * transfer_s
    return delays


def pair_delays_ms(topology: Topology, config: CycleTimeConfig) -> np.ndarray:
    """(n, n) symmetric arc delay without computation, at degree 1 (0 on the diagonal).

    The weights overlay builders design on: l_ij + max(M / C_up, M / C_dn, M / A_ij).
    """
    bits = config.model_bits
    transfer_s = np.maximum(bits / path_bandwidth_bps(topology, config),
                            max(bits / config.access_up_bps, bits / config.access_down_bps))
    weights = latency_ms(topology) + 1000.0 * transfer_s
    np.fill_diagonal(weights, 0.0)
    return weights


# --- cycle times ------------------------------------------------------------------------------

def static_cycle_time_ms(topology: Topology, arcs: list[tuple[int, int]], config: CycleTimeConfig) -> float:
    """Max cycle mean of the arcs' delay digraph (with the T_c self-loops)."""
    return max_cycle_mean(arc_delays_ms(topology, arcs, config))


def star_cycle_time_ms(topology: Topology, server: int, config: CycleTimeConfig) -> float:
    """T_c + the slowest upload to `server` + the slowest download from it."""
    n = topology.n_nodes
    leaves = [i for i in range(n) if i != server]
    if not leaves:
        return config.local_ms
    up = arc_delays_ms(topology, [(i, server) for i in leaves], config)[leaves, server]
    down = arc_delays_ms(topology, [(server, i) for i in leaves], config)[server, leaves]
    # each arc delay includes T_c once; the round computes once
    return float(config.local_ms + (up.max() - config.local_ms) + (down.max() - config.local_ms))


def matcha_round_times_ms(topology: Topology, overlay: Overlay, config: CycleTimeConfig, *,
                          rounds: int = 100, seed: int = 0) -> np.ndarray:
    """(rounds,) duration of each sampled MATCHA round: T_c + its slowest active arc."""
    rng = np.random.default_rng(seed)
    times = np.empty(rounds)
    for r in range(rounds):
        edges = overlay.active_edges(overlay.sample_active(r, rng))
        arcs = [(i, j) for i, j in edges] + [(j, i) for i, j in edges]
        delays = arc_delays_ms(topology, arcs, config)
        times[r] = np.nanmax(delays)  # the diagonal (T_c) is the floor of an idle round
    return times


def cycle_time_ms(topology: Topology, overlay: Overlay, config: CycleTimeConfig, *,
                  rounds: int = 100, seed: int = 0) -> float:
    """The duration of one round (ms) of `overlay` over `topology`; see the module docstring.

    rounds, seed: how many MATCHA rounds to sample, and from which seed (static overlays ignore them).
    """
    if overlay.n_nodes != topology.n_nodes:
        raise ConfigError(f"overlay {overlay.name!r} has {overlay.n_nodes} nodes but topology "
                          f"{topology.name!r} has {topology.n_nodes}")
    if overlay.server is not None:
        return star_cycle_time_ms(topology, overlay.server, config)
    if overlay.matchings:
        if rounds < 1:
            raise ConfigError(f"cycle time: rounds must be >= 1, got {rounds}")
        return float(matcha_round_times_ms(topology, overlay, config, rounds=rounds, seed=seed).mean())
    return static_cycle_time_ms(topology, overlay.arcs(), config)


# --- stragglers and a round deadline ---------------------------------------------------------

def silo_link_ms(topology: Topology, overlay: Overlay, config: CycleTimeConfig) -> np.ndarray:
    """(n,) per silo, how long its model travels after its computation: its slowest out-arc's delay
    without T_c (a star's leaf: its upload to the server; the server: 0). MATCHA counts every arc of its
    base graph with the degrees of all matchings together: an upper bound on any one round."""
    arcs = [(i, overlay.server) for i in range(overlay.n_nodes) if i != overlay.server] \
        if overlay.server is not None else overlay.arcs()
    delays = arc_delays_ms(topology, arcs, config) - config.local_ms
    np.fill_diagonal(delays, 0.0)
    return np.nanmax(np.where(np.isnan(delays), 0.0, delays), axis=1)


@dataclass(frozen=True)
class Stragglers:
    """Per-silo round times under a deadline (see the module docstring).

    step_ms (S,): one local step of each silo (ms); link_ms (S,): `silo_link_ms`; spread: sigma of the
    lognormal factor on each silo's compute time (0: none, nothing is drawn); deadline_ms: the round's.
    """

    step_ms: np.ndarray
    link_ms: np.ndarray
    local_steps: int
    deadline_ms: float
    spread: float = 0.0

    def __post_init__(self) -> None:
        step, link = np.asarray(self.step_ms, dtype=np.float64), np.asarray(self.link_ms, dtype=np.float64)
        if step.ndim != 1 or step.shape != link.shape:
            raise ConfigError(f"stragglers: one step and one link time per silo, got {step.shape} and {link.shape}")
        if not (np.isfinite(step).all() and (step > 0).all() and np.isfinite(link).all() and (link >= 0).all()):
            raise ConfigError("stragglers: step times must be finite and > 0 ms, link times finite and >= 0 ms")
        check_positive("federation.availability.deadline_ms", self.deadline_ms, unit="ms")
        check_between("federation.availability.compute_spread", self.spread, 0, math.inf)
        object.__setattr__(self, "step_ms", step)
        object.__setattr__(self, "link_ms", link)

    @property
    def n_silos(self) -> int:
        return len(self.step_ms)

    def arrivals_ms(self, rng: np.random.Generator) -> np.ndarray:
        """(S,) when each silo's model of this round arrives: T_c,i + link_ms[i]; draws S normals from
        `rng` when spread > 0 (in silo order), nothing otherwise."""
        compute = self.local_steps * self.step_ms
        if self.spread > 0:
            compute = compute * np.exp(self.spread * rng.standard_normal(self.n_silos))
        return compute + self.link_ms

    def round_ms(self, arrivals_ms: np.ndarray) -> float:
        """The round's length: the last on-time arrival, or the deadline when a silo was late."""
        on_time = arrivals_ms <= self.deadline_ms
        if not on_time.all():
            return float(self.deadline_ms)
        return float(arrivals_ms.max())
