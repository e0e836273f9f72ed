"""Underlay networks: the physical links between silos (vehicles' data centres).

A `Topology` is an undirected graph of named nodes (optionally at (lat, lon)), each link with a
length `distance_km` and a capacity `capacity_bps`. Silos reach each other along shortest paths
by distance; `shortest_paths()` gives those distances and the hop counts of the paths, which the
cycle-time model (`cycle_time.py`) turns into latency and bandwidth. It computes every pair (n
Dijkstras, three (n, n) matrices); at internet scale `paths_between(src, dst)` gives the same
numbers for the pairs asked only, and `search` one Dijkstra stopped early (`benchmarks/topology_scale.py`).

Builders: `gaia()` (11 AWS regions), `nws()` (22 AWS North America sites) — full meshes over
great-circle distances with 1 Gbit/s links —, `from_gml(path)` (Topology Zoo / Rocketfuel GML
with a `distance` per edge), `synthetic(n, seed)` (a connected random geometric graph).

`load_topology(name_or_path)` accepts a registered name (`TOPOLOGIES`), a path to a `.gml` file,
or `synthetic:N[:SEED]`. Names that are only GML files (`exodus`, 79 nodes, and any other
`<name>.gml`) are looked up in the folder named by the environment variable
`LTFED_TOPOLOGY_DIR`: ltfed ships no GML files.
"""

from __future__ import annotations

import heapq
import html
import math
import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from ltfed.errors import ConfigError, DataError

EARTH_RADIUS_KM = 6371.0
DEFAULT_LINK_CAPACITY_BPS = 1e9
TOPOLOGY_DIR_ENV = "LTFED_TOPOLOGY_DIR"

# (name, latitude, longitude) in degrees. Gaia's three US regions are named after states and sit
# at the states' geographic centres (as geocoding the names does, and as the Gaia GML of Marfoq et
# al. does: distances then agree within 1%); the other sites are their cities.
GAIA_SITES = (
    ("Virginia", 37.12, -78.49),
    ("California", 36.70, -118.76),
    ("Oregon", 43.98, -120.74),
    ("Dublin", 53.35, -6.26),
    ("Frankfurt", 50.11, 8.68),
    ("Tokyo", 35.68, 139.69),
    ("Seoul", 37.57, 126.98),
    ("Singapore", 1.35, 103.82),
    ("Sydney", -33.87, 151.21),
    ("Mumbai", 19.08, 72.88),
    ("São Paulo", -23.55, -46.63),
)
NWS_SITES = (
    ("Ashburn", 39.04, -77.49),
    ("Atlanta", 33.75, -84.39),
    ("Boston", 42.36, -71.06),
    ("Chicago", 41.88, -87.63),
    ("Dallas", 32.78, -96.80),
    ("Denver", 39.74, -104.99),
    ("Hayward", 37.67, -122.08),
    ("Jacksonville", 30.33, -81.66),
    ("Los Angeles", 34.05, -118.24),
    ("Miami", 25.76, -80.19),
    ("Minneapolis", 44.98, -93.27),
    ("Montreal", 45.50, -73.57),
    ("New York", 40.71, -74.01),
    ("Newark", 40.74, -74.17),
    ("Palo Alto", 37.44, -122.14),
    ("Phoenix", 33.45, -112.07),
    ("Philadelphia", 39.95, -75.17),
    ("San José", 37.34, -121.89),
    ("Seattle", 47.61, -122.33),
    ("South Bend", 41.68, -86.25),
    ("St. Louis", 38.63, -90.20),
    ("Toronto", 43.65, -79.38),
)
# synthetic sites are drawn in a continental-US-sized box (degrees)
SYNTHETIC_LAT = (25.0, 49.0)
SYNTHETIC_LON = (-124.0, -67.0)


# --- helpers -------------------------------------------------------------------------------

def haversine_km(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Great-circle distance between two (lat, lon) points in degrees, on a sphere of radius 6371 km."""
    lat1, lon1, lat2, lon2 = map(math.radians, (*a, *b))
    h = math.sin((lat2 - lat1) / 2) ** 2 + math.cos(lat1) * math.cos(lat2) * math.sin((lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS_KM * math.asin(min(1.0, math.sqrt(h)))


class UnionFind:
    """Disjoint sets over nodes 0..n-1 (path halving): connectivity and Kruskal-style tree building."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, x: int) -> int:
        parent = self.parent
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def union(self, a: int, b: int) -> bool:
        """Join the sets of a and b; False if they were already one."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[ra] = rb
        return True


def prim_mst(weights: np.ndarray) -> list[tuple[int, int]]:
    """Prim's minimum spanning tree of the complete graph with weights (n, n); edges (i < j)."""
    n = weights.shape[0]
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    best, parent = weights[0].astype(np.float64).copy(), np.zeros(n, dtype=np.int64)
    edges: list[tuple[int, int]] = []
    for _ in range(n - 1):
        v = int(np.argmin(np.where(in_tree, np.inf, best)))
        edges.append((min(v, int(parent[v])), max(v, int(parent[v]))))
        in_tree[v] = True
        closer = weights[v] < best
        best, parent = np.where(closer, weights[v], best), np.where(closer, v, parent)
    return edges


def _components(n: int, pairs: list[tuple[int, int]]) -> list[list[int]]:
    """Connected components (lists of node indices) of an undirected graph."""
    sets = UnionFind(n)
    for u, v in pairs:
        sets.union(u, v)
    groups: dict[int, list[int]] = {}
    for x in range(n):
        groups.setdefault(sets.find(x), []).append(x)
    return list(groups.values())


# --- the topology ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Link:
    """One undirected underlay link between nodes `u` and `v` (indices)."""

    u: int
    v: int
    distance_km: float
    capacity_bps: float = DEFAULT_LINK_CAPACITY_BPS


@dataclass(frozen=True)
class ShortestPaths:
    """All-pairs shortest paths by distance; ties go to the path with fewer hops.

    distance_km (n, n), hops (n, n) int, bottleneck_bps (n, n): the smallest link capacity on
    the path (inf on the diagonal).
    """

    distance_km: np.ndarray
    hops: np.ndarray
    bottleneck_bps: np.ndarray


@dataclass(frozen=True)
class Topology:
    """An undirected underlay: `nodes` names, `links`, and optionally each node's (lat, lon)."""

    name: str
    nodes: tuple[str, ...]
    links: tuple[Link, ...]
    coords: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        n = len(self.nodes)
        if n == 0:
            raise DataError(f"topology {self.name!r} has no nodes")
        if self.coords is not None and len(self.coords) != n:
            raise DataError(f"topology {self.name!r}: {len(self.coords)} coordinates for {n} nodes")
        for k, link in enumerate(self.links):
            if not (0 <= link.u < n and 0 <= link.v < n) or link.u == link.v:
                raise DataError(f"topology {self.name!r}: link {k} joins nodes {link.u} and {link.v}, "
                                f"which must be two different nodes in 0..{n - 1}")
            if not (math.isfinite(link.distance_km) and link.distance_km >= 0):
                raise DataError(f"topology {self.name!r}: link {k} has distance {link.distance_km}; "
                                "it must be finite and >= 0")
            if not (math.isfinite(link.capacity_bps) and link.capacity_bps > 0):
                raise DataError(f"topology {self.name!r}: link {k} has capacity {link.capacity_bps}; "
                                "it must be finite and > 0")
        parts = _components(n, [(link.u, link.v) for link in self.links])
        if len(parts) > 1:
            stray = min(parts, key=len)
            raise DataError(f"topology {self.name!r} is disconnected: {len(parts)} components, e.g. "
                            f"{[self.nodes[i] for i in stray[:5]]} cannot reach {self.nodes[parts[0][0]]!r}")

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    def adjacency(self) -> np.ndarray:
        """(n, n) bool, symmetric: True where a link joins the two nodes."""
        adj = np.zeros((self.n_nodes, self.n_nodes), dtype=bool)
        for link in self.links:
            adj[link.u, link.v] = adj[link.v, link.u] = True
        return adj

    def degrees(self) -> np.ndarray:
        """(n,) int: links per node (parallel links count once), without the (n, n) adjacency."""
        if not self.links:
            return np.zeros(self.n_nodes, dtype=np.int64)
        ends = np.array([(link.u, link.v) for link in self.links], dtype=np.int64)
        pairs = np.unique(np.sort(ends, axis=1), axis=0)
        return np.bincount(pairs.ravel(), minlength=self.n_nodes)

    @cached_property
    def _neighbours(self) -> list[list[tuple[int, float, float]]]:
        """Per node, (neighbour, length, capacity) of its links, in the order of `links`."""
        neighbours: list[list[tuple[int, float, float]]] = [[] for _ in range(self.n_nodes)]
        for link in self.links:
            neighbours[link.u].append((link.v, link.distance_km, link.capacity_bps))
            neighbours[link.v].append((link.u, link.distance_km, link.capacity_bps))
        return neighbours

    @cached_property
    def uniform_capacity_bps(self) -> float | None:
        """The capacity every link has (then every path's bottleneck), or None when they differ."""
        capacities = {link.capacity_bps for link in self.links}
        return capacities.pop() if len(capacities) == 1 else None

    @cached_property
    def _paths(self) -> ShortestPaths:
        n = self.n_nodes
        neighbours = self._neighbours
        dist = np.full((n, n), np.inf)
        hops = np.zeros((n, n), dtype=np.int64)
        bottleneck = np.full((n, n), np.inf)
        for source in range(n):
            # Dijkstra on (distance, hops): lexicographic weights are still non-negative, so the
            # first pop of a node is final; zero-length links (Rocketfuel has some) are fine.
            # Per-node lists, not dicts: this loop is the cost of a large topology (n Dijkstras).
            best_d, best_h = [math.inf] * n, [0] * n
            capacity, done = [math.inf] * n, [False] * n
            best_d[source] = 0.0
            row_d, row_h, row_c = dist[source], hops[source], bottleneck[source]
            heap = [(0.0, 0, source)]
            while heap:
                d, h, u = heapq.heappop(heap)
                if done[u]:
                    continue
                done[u] = True
                row_d[u], row_h[u], row_c[u] = d, h, capacity[u]
                for v, length, cap in neighbours[u]:
                    if done[v]:
                        continue
                    nd, nh = d + length, h + 1
                    if nd < best_d[v] or (nd == best_d[v] and nh < best_h[v]):
                        best_d[v], best_h[v] = nd, nh
                        capacity[v] = min(capacity[u], cap)
                        heapq.heappush(heap, (nd, nh, v))
        # equal-length paths may differ in capacity by direction; keep the matrix symmetric
        bottleneck = np.minimum(bottleneck, bottleneck.T)
        return ShortestPaths(distance_km=dist, hops=hops, bottleneck_bps=bottleneck)

    def shortest_paths(self) -> ShortestPaths:
        """All-pairs shortest paths by distance (computed once, then cached): n Dijkstras and three
        (n, n) matrices, so for a few thousand nodes at most; `paths_between` answers for given pairs."""
        return self._paths

    def distances_km(self) -> np.ndarray:
        """(n, n) shortest-path distance in km (0 on the diagonal)."""
        return self._paths.distance_km

    def hop_counts(self) -> np.ndarray:
        """(n, n) int: links on each shortest path (0 on the diagonal)."""
        return self._paths.hops

    def search(self, source: int, targets: object = None, *, settle: int = 0,
               until: Callable[[int], bool] | None = None,
               limit: int | None = None) -> dict[int, tuple[float, int, float]]:
        """Dijkstra from `source` on (distance, hops), the same search as `shortest_paths()`'s row
        `source`, stopped once every node of `targets` (a collection of indices; None: no targets) is
        settled and at least `settle` nodes are, as soon as `until(node)` is true of a settled node, or
        once `limit` nodes are settled. With neither targets, settle nor until it settles every node.

        Returns {node: (distance_km, hops, capacity_bps)} for each settled node in settling order
        (nearest first; the source at (0, 0, inf)); capacity is the smallest link capacity along the
        path from `source` (`shortest_paths()` symmetrises it over the two directions).
        """
        neighbours, pop, push = self._neighbours, heapq.heappop, heapq.heappush
        wanted = set() if targets is None else set(targets)
        remaining = len(wanted)
        enough = self.n_nodes if targets is None and settle == 0 else settle
        limit = self.n_nodes if limit is None else limit
        best: dict[int, tuple[float, int]] = {source: (0.0, 0)}
        capacity: dict[int, float] = {source: math.inf}
        done: dict[int, tuple[float, int, float]] = {}
        heap = [(0.0, 0, source)]
        while heap:
            d, h, u = pop(heap)
            if u in done:
                continue
            cu = capacity[u]
            done[u] = (d, h, cu)
            if u in wanted:
                remaining -= 1
            if (remaining == 0 and len(done) >= enough) or len(done) >= limit or (until is not None and until(u)):
                break
            for v, length, cap in neighbours[u]:
                if v in done:
                    continue
                nd, nh = d + length, h + 1
                old = best.get(v)
                if old is None or nd < old[0] or (nd == old[0] and nh < old[1]):
                    best[v] = (nd, nh)
                    capacity[v] = cu if cu < cap else cap
                    push(heap, (nd, nh, v))
        return done

    def paths_between(self, src: np.ndarray, dst: np.ndarray) -> ShortestPaths:
        """Shortest paths of the pairs (src[k], dst[k]) only: distance_km, hops and bottleneck_bps, (m,)
        each, equal to `shortest_paths()`'s entries [src[k], dst[k]] (read from it once it is computed).

        One Dijkstra per distinct source, stopped once its targets are settled; when link capacities
        differ, the bottleneck also needs the searches from the targets (the matrix is symmetrised).
        """
        src = np.asarray(src, dtype=np.int64).ravel()
        dst = np.asarray(dst, dtype=np.int64).ravel()
        if src.shape != dst.shape:
            raise ValueError(f"paths_between: {src.shape[0]} sources for {dst.shape[0]} targets")
        if "_paths" in self.__dict__:
            paths = self._paths
            return ShortestPaths(paths.distance_km[src, dst], paths.hops[src, dst], paths.bottleneck_bps[src, dst])
        dist, hops, capacity = self._searched(src, dst)
        uniform = self.uniform_capacity_bps
        if uniform is not None:
            bottleneck = np.where(src == dst, np.inf, uniform)
        else:
            bottleneck = np.minimum(capacity, self._searched(dst, src)[2])
        return ShortestPaths(distance_km=dist, hops=hops, bottleneck_bps=bottleneck)

    def _searched(self, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, hops, path capacity from the source), (m,) each, by one stopped search per source."""
        dist = np.empty(len(src))
        hops = np.empty(len(src), dtype=np.int64)
        capacity = np.empty(len(src))
        order = np.argsort(src, kind="stable")
        bounds = np.flatnonzero(np.diff(src[order])) + 1
        for group in np.split(order, bounds):
            if len(group) == 0:
                continue
            targets = dst[group].tolist()
            found = self.search(int(src[group[0]]), targets)
            for k, target in zip(group.tolist(), targets):
                dist[k], hops[k], capacity[k] = found[target]
        return dist, hops, capacity


# --- builders -------------------------------------------------------------------------------

def full_mesh(name: str, sites: tuple[tuple[str, float, float], ...], *,
              capacity_bps: float = DEFAULT_LINK_CAPACITY_BPS) -> Topology:
    """A link between every pair of sites, as long as their great-circle distance."""
    coords = tuple((lat, lon) for _, lat, lon in sites)
    links = tuple(Link(i, j, haversine_km(coords[i], coords[j]), capacity_bps)
                  for i in range(len(sites)) for j in range(i + 1, len(sites)))
    return Topology(name=name, nodes=tuple(s[0] for s in sites), links=links, coords=coords)


def gaia() -> Topology:
    """Gaia: 11 AWS regions on four continents, a full mesh of 1 Gbit/s links."""
    return full_mesh("gaia", GAIA_SITES)


def nws() -> Topology:
    """NWS: 22 AWS North America sites, a full mesh of 1 Gbit/s links."""
    return full_mesh("nws", NWS_SITES)


def _great_circle_km(phi_a: np.ndarray, lam_a: np.ndarray, phi_b: np.ndarray, lam_b: np.ndarray) -> np.ndarray:
    """Haversine distances (km) between points a and b (radians; equal shapes, element by element)."""
    h = np.sin((phi_a - phi_b) / 2) ** 2 + np.cos(phi_a) * np.cos(phi_b) * np.sin((lam_a - lam_b) / 2) ** 2
    return 2 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(np.clip(h, 0, 1)))


def _pairs_within(points: np.ndarray, cutoff: float) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i < j, (m,) each: a superset of the pairs of points (n, 3) at most `cutoff` apart.

    The points are binned into cubes of side `cutoff`; only pairs in the same or adjacent cubes are
    returned, so the cost is linear in n for points spread over a surface.
    """
    n = points.shape[0]
    if n < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    cell = np.floor(points / cutoff).astype(np.int64)
    cell -= cell.min(axis=0) - 1  # indices from 1, so that a neighbour's offset -1 stays >= 0
    dims = cell.max(axis=0) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    cells, starts, counts = np.unique(key[order], return_index=True, return_counts=True)
    found_i, found_j = [], []
    # each unordered pair of adjacent cubes once: the zero offset and the 13 offsets whose first non-zero
    # component is positive
    offsets = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) >= (0, 0, 0)]
    for dx, dy, dz in offsets:
        target = cells + (dx * dims[1] + dy) * dims[2] + dz
        at = np.minimum(np.searchsorted(cells, target), len(cells) - 1)
        hit = np.nonzero(cells[at] == target)[0]
        a, b = hit, at[hit]  # cube a and its neighbour b, as indices into `cells`
        # every point of cube a (one row each) ...
        rows = np.repeat(np.arange(len(a)), counts[a])
        p = starts[a][rows] + np.arange(len(rows)) - np.repeat(np.cumsum(counts[a]) - counts[a], counts[a])
        # ... with every point of cube b
        width = counts[b][rows]
        cols = np.repeat(np.arange(len(rows)), width)
        q = starts[b][rows][cols] + np.arange(len(cols)) - np.repeat(np.cumsum(width) - width, width)
        p = p[cols]
        if (dx, dy, dz) == (0, 0, 0):
            keep = p < q
            p, q = p[keep], q[keep]
        i, j = order[p], order[q]
        found_i.append(np.minimum(i, j))
        found_j.append(np.maximum(i, j))
    return np.concatenate(found_i), np.concatenate(found_j)


def _geometric_links(phi: np.ndarray, lam: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i < j: the pairs of sites within `radius` km (great circle), and the edges of the sites'
    minimum spanning tree (over all pairs) that are longer, without forming the (n, n) distance matrix.

    The tree's edges longer than `radius` are those of the minimum spanning tree of the radius graph's
    components, each pair of components at its closest two sites; the shorter ones are radius pairs.
    """
    n = len(phi)
    unit = np.stack([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)], axis=1)
    chord = 2 * math.sin(min(radius / (2 * EARTH_RADIUS_KM), math.pi / 2))  # within radius <=> chord <= this
    i, j = _pairs_within(unit, chord * (1 + 1e-6) + 1e-12)
    close = _great_circle_km(phi[i], lam[i], phi[j], lam[j]) <= radius
    i, j = i[close], j[close]
    parts = _components(n, list(zip(i.tolist(), j.tolist())))
    if len(parts) == 1:
        return i, j
    parts.sort(key=len, reverse=True)
    label = np.empty(n, dtype=np.int64)
    for c, members in enumerate(parts):
        label[members] = c
    # every site outside the largest component against every site: (s, n) distances
    outside = np.sort(np.concatenate([np.asarray(m) for m in parts[1:]]))
    dist = _great_circle_km(phi[outside, None], lam[outside, None], phi[None], lam[None])
    k = len(parts)
    between = np.full((k, k), np.inf)
    closest: dict[tuple[int, int], tuple[int, int]] = {}
    for c in range(k):
        in_c = label == c
        for row, site in enumerate(outside):
            d = label[site]
            if d == c:
                continue
            col = int(np.argmin(np.where(in_c, dist[row], np.inf)))
            if dist[row, col] < between[d, c]:
                between[d, c] = between[c, d] = dist[row, col]
                closest[(min(c, d), max(c, d))] = (int(site), col)
    extra = [closest[(min(a, b), max(a, b))] for a, b in prim_mst(between)]
    ends = np.sort(np.asarray(extra, dtype=np.int64), axis=1)
    return np.concatenate([i, ends[:, 0]]), np.concatenate([j, ends[:, 1]])


def synthetic(n: int, seed: int = 0) -> Topology:
    """A connected random geometric graph of `n` sites in a continental-US-sized box.

    Sites are uniform in (lat, lon); two sites are linked when closer than a radius that gives
    about 1.5 ln(n) neighbours on average, and the sites' minimum spanning tree is added so that
    the graph is always connected. Links are great-circle distances at 1 Gbit/s. The cost is
    about linear in n (no (n, n) matrix; `benchmarks/topology_scale.py`).
    """
    if n < 1:
        raise ConfigError(f"synthetic topology needs n >= 1 nodes, got {n}")
    rng = np.random.default_rng(seed)
    lat = rng.uniform(*SYNTHETIC_LAT, size=n)
    lon = rng.uniform(*SYNTHETIC_LON, size=n)
    coords = tuple((float(a), float(b)) for a, b in zip(lat, lon))
    phi, lam = np.radians(lat), np.radians(lon)
    area_km2 = ((SYNTHETIC_LAT[1] - SYNTHETIC_LAT[0]) * 111.2
                * (SYNTHETIC_LON[1] - SYNTHETIC_LON[0]) * 111.2 * math.cos(math.radians(37.0)))
    radius = math.sqrt(area_km2 * 1.5 * math.log(max(n, 2)) / (math.pi * n))
    i, j = _geometric_links(phi, lam, radius)
    pairs = np.unique(np.stack([i, j], axis=1), axis=0)  # sorted (i, j), each pair once
    lengths = _great_circle_km(phi[pairs[:, 0]], lam[pairs[:, 0]], phi[pairs[:, 1]], lam[pairs[:, 1]])
    links = tuple(Link(int(a), int(b), float(d)) for (a, b), d in zip(pairs.tolist(), lengths.tolist()))
    return Topology(name=f"synthetic{n}", nodes=tuple(f"s{i}" for i in range(n)), links=links, coords=coords)


# GML: `key value` pairs where a value is a number, a "string" or a [ nested list ]
_GML_SPACE = re.compile(r"(?:\s+|#[^\n]*)*")
_GML_TOKEN = re.compile(r'(\[)|(\])|"([^"]*)"|([A-Za-z_][A-Za-z0-9_]*)|([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)')


def _gml_tokens(text: str, source: str) -> list[tuple[str, object, int]]:
    """(kind, value, line) tokens; kind in '[', ']', 'str', 'key', 'num'."""
    tokens: list[tuple[str, object, int]] = []
    pos, line = 0, 1
    while True:
        space = _GML_SPACE.match(text, pos)
        line += text.count("\n", pos, space.end())
        pos = space.end()
        if pos >= len(text):
            return tokens
        match = _GML_TOKEN.match(text, pos)
        if match is None:
            raise DataError(f"{source}: line {line}: cannot read {text[pos:pos + 20].split()[0]!r} as GML")
        opening, closing, string, key, number = match.groups()
        if opening:
            tokens.append(("[", None, line))
        elif closing:
            tokens.append(("]", None, line))
        elif string is not None:
            tokens.append(("str", html.unescape(string), line))
        elif key:
            tokens.append(("key", key, line))
        else:
            tokens.append(("num", float(number), line))
        line += text.count("\n", pos, match.end())
        pos = match.end()


def _gml_parse(tokens: list[tuple[str, object, int]], source: str) -> list[tuple[str, object, int]]:
    """Tokens -> nested [(key, value, line)] where a list value is itself such a list."""
    stack: list[list[tuple[str, object, int]]] = [[]]
    pending: tuple[str, int] | None = None
    for kind, value, line in tokens:
        if pending is None:
            if kind == "key":
                pending = (str(value), line)
            elif kind == "]" and len(stack) > 1:
                stack.pop()
            else:
                raise DataError(f"{source}: line {line}: expected a key, found "
                                f"{'an unmatched ]' if kind == ']' else repr(value)}")
            continue
        key, key_line = pending
        pending = None
        if kind == "[":
            child: list[tuple[str, object, int]] = []
            stack[-1].append((key, child, key_line))
            stack.append(child)
        elif kind in ("num", "str"):
            stack[-1].append((key, value, key_line))
        else:
            raise DataError(f"{source}: line {line}: key {key!r} has no value")
    if pending is not None:
        raise DataError(f"{source}: line {pending[1]}: key {pending[0]!r} has no value")
    if len(stack) > 1:
        raise DataError(f"{source}: a [ is never closed (file truncated?)")
    return stack[0]


def _field(entries: list, key: str) -> tuple[object, int] | None:
    for k, value, line in entries:
        if k == key:
            return value, line
    return None


def from_gml(path: str | Path, *, name: str | None = None) -> Topology:
    """Read a Topology Zoo / Rocketfuel-style GML file: `graph [ node [..] edge [..] ]`.

    Nodes need an `id` (a `label` names them; `Latitude`/`Longitude` on every node give
    coordinates). Edges need `source`, `target` and a numeric `distance` (km, or the file's own
    unit: Rocketfuel files store latencies there, used as given); `capacity` (bit/s) defaults to
    1 Gbit/s. Parallel edges keep the shortest. Malformed files, a missing distance, an edge to an
    unknown node and a disconnected graph raise DataError naming the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise DataError(f"cannot read topology file {path}: {error.strerror}") from None
    entries = _gml_parse(_gml_tokens(text, str(path)), str(path))
    graph = _field(entries, "graph")
    if graph is None or not isinstance(graph[0], list):
        raise DataError(f"{path}: no `graph [ ... ]` block")
    ids: dict[int, int] = {}
    names: list[str] = []
    lat_lon: list[tuple[float, float] | None] = []
    for key, value, line in graph[0]:
        if key != "node":
            continue
        if not isinstance(value, list):
            raise DataError(f"{path}: line {line}: `node` must be a [ ... ] block")
        node_id = _field(value, "id")
        if node_id is None or not isinstance(node_id[0], float) or not node_id[0].is_integer():
            raise DataError(f"{path}: line {line}: node without an integer `id`")
        if int(node_id[0]) in ids:
            raise DataError(f"{path}: line {line}: node id {int(node_id[0])} appears twice")
        ids[int(node_id[0])] = len(names)
        label = _field(value, "label")
        names.append(str(label[0]) if label is not None else str(int(node_id[0])))
        lat, lon = _field(value, "Latitude"), _field(value, "Longitude")
        both = lat is not None and lon is not None and isinstance(lat[0], float) and isinstance(lon[0], float)
        lat_lon.append((lat[0], lon[0]) if both else None)  # type: ignore[index]
    if not names:
        raise DataError(f"{path}: the graph has no nodes")
    if len(set(names)) < len(names):  # Rocketfuel labels can repeat: make names unique with the id
        seen = {n for n in names if names.count(n) > 1}
        names = [f"{n}#{gid}" if n in seen else n for n, gid in zip(names, ids)]
    shortest: dict[tuple[int, int], Link] = {}
    edge_index = 0
    for key, value, line in graph[0]:
        if key != "edge":
            continue
        where = f"{path}: line {line}: edge {edge_index}"
        edge_index += 1
        if not isinstance(value, list):
            raise DataError(f"{where} must be a [ ... ] block")
        ends = []
        for end in ("source", "target"):
            field = _field(value, end)
            is_id = field is not None and isinstance(field[0], float) and field[0].is_integer()
            if not is_id or int(field[0]) not in ids:  # type: ignore[index, arg-type]
                shown = "(missing)" if field is None else (
                    f"{field[0]:g}" if isinstance(field[0], float) else repr(field[0]))
                raise DataError(f"{where}: {end} {shown} is not a node id")
            ends.append(ids[int(field[0])])
        distance = _field(value, "distance")
        if distance is None or not isinstance(distance[0], float):
            raise DataError(f"{where} ({names[ends[0]]} - {names[ends[1]]}) has no numeric `distance`")
        capacity = _field(value, "capacity")
        if capacity is not None and not isinstance(capacity[0], float):
            raise DataError(f"{where}: capacity {capacity[0]!r} is not a number")
        if ends[0] == ends[1]:
            continue  # a self-loop carries no traffic between silos
        if not (math.isfinite(distance[0]) and distance[0] >= 0):
            raise DataError(f"{where}: distance {distance[0]} must be finite and >= 0")
        if capacity is not None and not (math.isfinite(capacity[0]) and capacity[0] > 0):
            raise DataError(f"{where}: capacity {capacity[0]} must be finite and > 0")
        u, v = sorted(ends)
        link = Link(u, v, distance[0], capacity[0] if capacity is not None else DEFAULT_LINK_CAPACITY_BPS)
        if (u, v) not in shortest or link.distance_km < shortest[(u, v)].distance_km:
            shortest[(u, v)] = link
    parts = _components(len(names), list(shortest))
    if len(parts) > 1:
        stray = min(parts, key=len)
        raise DataError(f"{path}: the graph is disconnected ({len(parts)} components); e.g. nodes "
                        f"{[names[i] for i in stray[:5]]} cannot reach {names[parts[0][0]]!r}")
    coords = tuple(lat_lon) if all(c is not None for c in lat_lon) else None  # type: ignore[arg-type]
    return Topology(name=name or path.stem, nodes=tuple(names), links=tuple(shortest.values()), coords=coords)


def from_topology_dir(name: str) -> Topology:
    """`<name>.gml` from the folder in $LTFED_TOPOLOGY_DIR (ltfed ships no GML files)."""
    folder = os.environ.get(TOPOLOGY_DIR_ENV)
    if not folder:
        raise ConfigError(f"topology {name!r} is read from {name}.gml: set {TOPOLOGY_DIR_ENV} to the "
                          f"folder holding it, or pass the file's path")
    path = Path(folder) / f"{name}.gml"
    if not path.is_file():
        raise ConfigError(f"topology {name!r}: no file {path} (from {TOPOLOGY_DIR_ENV}); pass the file's path")
    return from_gml(path, name=name)


def exodus() -> Topology:
    """Exodus (Rocketfuel AS 3967, 79 nodes), from `$LTFED_TOPOLOGY_DIR/exodus.gml`."""
    return from_topology_dir("exodus")


# --- registry -------------------------------------------------------------------------------

TOPOLOGIES: dict[str, Callable[[], Topology]] = {"gaia": gaia, "nws": nws, "exodus": exodus}


def _synthetic_spec(spec: str) -> tuple[int, int]:
    """(N, SEED) of `synthetic:N[:SEED]`."""
    parts = spec.split(":")[1:]
    if not 1 <= len(parts) <= 2 or not all(p.strip().isdigit() for p in parts):
        raise ConfigError(f"bad synthetic topology {spec!r}: write synthetic:N or synthetic:N:SEED")
    if int(parts[0]) < 1:
        raise ConfigError(f"synthetic topology {spec!r} needs n >= 1 nodes, got {int(parts[0])}")
    return int(parts[0]), int(parts[1]) if len(parts) == 2 else 0


def topology_size(name_or_path: str) -> int:
    """The number of sites `load_topology(name_or_path)` has, without drawing a synthetic graph."""
    spec = str(name_or_path).strip()
    return _synthetic_spec(spec)[0] if spec.startswith("synthetic:") else load_topology(spec).n_nodes


def load_topology(name_or_path: str) -> Topology:
    """A registered name, a path to a `.gml` file, `synthetic:N[:SEED]`, or `<name>` for a
    `<name>.gml` in $LTFED_TOPOLOGY_DIR."""
    spec = str(name_or_path).strip()
    if spec in TOPOLOGIES:
        return TOPOLOGIES[spec]()
    if spec.startswith("synthetic:"):
        return synthetic(*_synthetic_spec(spec))
    if spec.lower().endswith(".gml") or Path(spec).is_file():
        if not Path(spec).is_file():
            raise ConfigError(f"topology file {spec} does not exist")
        return from_gml(spec)
    folder = os.environ.get(TOPOLOGY_DIR_ENV)
    if folder and (Path(folder) / f"{spec}.gml").is_file():
        return from_topology_dir(spec)
    raise ConfigError(f"unknown topology {spec!r}: use one of {sorted(TOPOLOGIES)}, a path to a .gml "
                      f"file, or synthetic:N[:SEED] (exodus, and any <name>, is read from "
                      f"${TOPOLOGY_DIR_ENV}/<name>.gml)")
