"""Underlay topologies: the AWS meshes, the GML reader, synthetic graphs, the registry, and the
`ltfed topology show` command."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from ltfed.errors import ConfigError, DataError
from ltfed.federated.topology import (
    TOPOLOGIES, TOPOLOGY_DIR_ENV, Link, Topology, from_gml, gaia, haversine_km, load_topology, nws, synthetic,
)
from ltfed.cli.topology import register

REFERENCE_DIR = Path(__file__).parents[3] / "shared" / "topologies"  # test inputs only, never shipped


def reference(name: str) -> Path:
    path = REFERENCE_DIR / name
    if not path.is_file():
        pytest.skip(f"reference topology {path} is not available")
    return path


def direct_lengths(topology: Topology) -> np.ndarray:
    lengths = np.zeros((topology.n_nodes, topology.n_nodes))
    for link in topology.links:
        lengths[link.u, link.v] = lengths[link.v, link.u] = link.distance_km
    return lengths


def write_gml(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "net.gml"
    path.write_text(body)
    return path


TRIANGLE = """graph [
  node [ id 0 label "A" Latitude 10.0 Longitude 20.0 ]
  node [ id 1 label "B&#233;" Latitude 11.0 Longitude 21.0 ]
  node [ id 2 label "C" Latitude 12.0 Longitude 22.0 ]
  edge [ source 0 target 1 distance 100 capacity 2e9 ]
  edge [ source 1 target 2 distance 200 ]
  edge [ source 0 target 2 distance 400 ]
]
"""


# --- great-circle distances and the AWS meshes ---------------------------------------------------

def test_haversine_matches_known_distances():
    assert haversine_km((0, 0), (0, 1)) == pytest.approx(2 * math.pi * 6371 / 360)
    assert haversine_km((90, 0), (-90, 0)) == pytest.approx(math.pi * 6371)
    assert haversine_km((48.86, 2.35), (51.51, -0.13)) == pytest.approx(344, rel=0.01)  # Paris-London


@pytest.mark.parametrize("builder, n, first, last", [(gaia, 11, "Virginia", "São Paulo"),
                                                     (nws, 22, "Ashburn", "Toronto")])
def test_aws_topologies_are_full_meshes_of_1_gbps_links(builder, n, first, last):
    topology = builder()
    assert topology.n_nodes == n and topology.nodes[0] == first and topology.nodes[-1] == last
    assert len(topology.links) == n * (n - 1) // 2
    assert all(link.capacity_bps == 1e9 for link in topology.links)
    assert topology.coords is not None and len(topology.coords) == n
    assert (topology.hop_counts()[~np.eye(n, dtype=bool)] == 1).all()  # a mesh of great circles: direct


def test_gaia_distances_agree_with_the_reference_gml():
    ours, theirs = direct_lengths(gaia()), direct_lengths(from_gml(reference("gaia.gml")))
    np.testing.assert_allclose(ours, theirs, rtol=0.02)


def test_nws_distances_agree_with_the_reference_gml_except_san_jose():
    ours, ref = nws(), from_gml(reference("amazon_us.gml"))
    assert ref.n_nodes == ours.n_nodes
    # the reference geocoded "San José" to Costa Rica; AWS's site is San José, California
    keep = [i for i, name in enumerate(ours.nodes) if name != "San José"]
    np.testing.assert_allclose(direct_lengths(ours)[np.ix_(keep, keep)],
                               direct_lengths(ref)[np.ix_(keep, keep)], rtol=0.02, atol=1.0)


# --- shortest paths ------------------------------------------------------------------------------

def test_shortest_paths_follow_distance_and_count_hops(tmp_path):
    # the direct link 0-2 (400 km) is longer than 0-1-2 (300 km)
    topology = from_gml(write_gml(tmp_path, TRIANGLE))
    assert topology.distances_km()[0, 2] == 300 and topology.hop_counts()[0, 2] == 2
    assert topology.hop_counts()[0, 1] == 1 and topology.shortest_paths().bottleneck_bps[0, 2] == 1e9


def test_equal_length_paths_prefer_fewer_hops():
    topology = Topology("tie", ("a", "b", "c"), (Link(0, 1, 1.0), Link(1, 2, 1.0), Link(0, 2, 2.0)))
    assert topology.distances_km()[0, 2] == 2.0 and topology.hop_counts()[0, 2] == 1


def test_exodus_reads_as_79_connected_nodes_with_consistent_paths():
    topology = from_gml(reference("exodus.gml"))
    assert (topology.n_nodes, len(topology.links), topology.name) == (79, 147, "exodus")
    dist, hops = topology.distances_km(), topology.hop_counts()
    np.testing.assert_allclose(dist, dist.T)
    np.testing.assert_array_equal(hops, hops.T)
    assert np.isfinite(dist).all() and (hops[~np.eye(79, dtype=bool)] >= 1).all()
    # triangle inequality through every intermediate node
    assert (dist[:, None, :] <= dist[:, :, None] + dist[None, :, :] + 1e-6).all()


# --- the GML reader ------------------------------------------------------------------------------

def test_gml_reads_labels_coordinates_and_capacities(tmp_path):
    topology = from_gml(write_gml(tmp_path, TRIANGLE))
    assert topology.nodes == ("A", "Bé", "C") and topology.coords == ((10.0, 20.0), (11.0, 21.0), (12.0, 22.0))
    capacities = {(l.u, l.v): l.capacity_bps for l in topology.links}
    assert capacities == {(0, 1): 2e9, (1, 2): 1e9, (0, 2): 1e9}  # 1 Gbit/s unless given


@pytest.mark.parametrize("body, message", [
    (TRIANGLE.replace("distance 200 ", ""), "line 6: edge 1 (Bé - C) has no numeric `distance`"),
    (TRIANGLE.replace("target 2 distance 400", "target 7 distance 400"), "line 7: edge 2: target 7 is not a node id"),
    (TRIANGLE.rstrip()[:-1], "never closed"),
    (TRIANGLE.replace("distance 100", "distance @100"), "line 5: cannot read '@100'"),
    (TRIANGLE.replace("distance 100", "distance -100"), "line 5: edge 0: distance -100.0 must be finite"),
    ("graph [ node [ id 0 ] node [ id 1 ] node [ id 2 ] edge [ source 0 target 1 distance 1 ] ]", "disconnected"),
    ("node [ id 0 ]", "no `graph [ ... ]` block"),
])
def test_malformed_gml_raises_data_error_naming_file_and_place(tmp_path, body, message):
    path = write_gml(tmp_path, body)
    with pytest.raises(DataError, match="net.gml") as error:
        from_gml(path)
    assert message in str(error.value)


def test_every_reference_gml_reads_or_is_reported_disconnected():
    for path in sorted(reference("exodus.gml").parent.glob("*.gml")):
        try:
            topology = from_gml(path)
        except DataError as error:
            assert "disconnected" in str(error) and path.name in str(error)
        else:
            assert topology.n_nodes > 1 and np.isfinite(topology.distances_km()).all()


def test_topology_rejects_links_to_unknown_nodes_and_disconnected_graphs():
    with pytest.raises(DataError, match="link 0 joins nodes 0 and 5"):
        Topology("t", ("a", "b"), (Link(0, 5, 1.0),))
    with pytest.raises(DataError, match="disconnected"):
        Topology("t", ("a", "b", "c"), (Link(0, 1, 1.0),))


# --- synthetic networks ------------------------------------------------------------------------

@pytest.mark.parametrize("n, seed", [(2, 0), (10, 1), (50, 2), (300, 3)])
def test_synthetic_graphs_are_connected_and_reproducible(n, seed):
    topology = synthetic(n, seed)  # the constructor rejects disconnected graphs
    assert topology.n_nodes == n and topology.coords is not None
    assert topology.links == synthetic(n, seed).links
    assert np.isfinite(topology.distances_km()).all()


# --- the registry ---------------------------------------------------------------------------------

def test_load_topology_accepts_names_paths_and_synthetic_specs(tmp_path):
    assert load_topology("gaia").n_nodes == 11 and load_topology("nws").n_nodes == 22
    assert load_topology("synthetic:12:4").links == synthetic(12, 4).links
    assert load_topology("synthetic:7").n_nodes == 7
    assert load_topology(str(write_gml(tmp_path, TRIANGLE))).n_nodes == 3


def test_unknown_topology_lists_the_valid_names():
    with pytest.raises(ConfigError) as error:
        load_topology("atlantis")
    assert all(name in str(error.value) for name in TOPOLOGIES)
    with pytest.raises(ConfigError, match="synthetic:N"):
        load_topology("synthetic:many")


def test_exodus_is_read_from_the_topology_dir(monkeypatch):
    monkeypatch.delenv(TOPOLOGY_DIR_ENV, raising=False)
    with pytest.raises(ConfigError, match=TOPOLOGY_DIR_ENV):
        load_topology("exodus")
    monkeypatch.setenv(TOPOLOGY_DIR_ENV, str(reference("exodus.gml").parent))
    assert load_topology("exodus").n_nodes == 79
    assert load_topology("geantdistance").coords is not None  # any <name>.gml there


# --- the command line ------------------------------------------------------------------------------

def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="ltfed")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_topology_show_json_reports_overlay_gap_and_cycle_time(tmp_path, capsys):
    plot = tmp_path / "map.png"
    assert run_cli("topology", "show", "gaia", "--overlay", "mst", "--json", "--plot", str(plot)) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_nodes"] == 11 and report["underlay"]["n_edges"] == 55
    assert report["overlay"]["n_edges"] == 10 and report["overlay"]["degree"]["min"] >= 1
    assert 0 < report["overlay"]["spectral_gap"] < 1 and report["cycle_time_ms"] > 10
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_topology_show_prints_text_and_plots_to_the_default_path(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_cli("topology", "show", "synthetic:9:1", "--overlay", "matcha", "--model-bits", "8e6",
                   "--compute-ms", "5", "--local-steps", "2") == 0
    out = capsys.readouterr().out
    assert "spectral gap of A" in out and "cycle time:" in out and "overlay matcha" in out
    assert (tmp_path / "topology_synthetic9_matcha.png").is_file()


def test_topology_show_reports_unknown_topologies_as_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown topology"):
        run_cli("topology", "show", "atlantis", "--plot", str(tmp_path / "x.png"))


# --- at scale: the linear-time builder and lazy paths ---------------------------------------------

def dense_synthetic_pairs(n: int, seed: int) -> list[tuple[int, int, float]]:
    """`synthetic`'s links as the all-pairs construction draws them: the (n, n) great-circle distances,
    the pairs within the radius and the minimum spanning tree over every pair."""
    from ltfed.federated.topology import SYNTHETIC_LAT, SYNTHETIC_LON, prim_mst

    rng = np.random.default_rng(seed)
    lat, lon = rng.uniform(*SYNTHETIC_LAT, size=n), rng.uniform(*SYNTHETIC_LON, size=n)
    phi, lam = np.radians(lat), np.radians(lon)
    h = (np.sin((phi[:, None] - phi[None]) / 2) ** 2
         + np.cos(phi[:, None]) * np.cos(phi[None]) * np.sin((lam[:, None] - lam[None]) / 2) ** 2)
    dist = 2 * 6371.0 * np.arcsin(np.sqrt(np.clip(h, 0, 1)))
    area = 24 * 111.2 * 57 * 111.2 * math.cos(math.radians(37.0))
    radius = math.sqrt(area * 1.5 * math.log(max(n, 2)) / (math.pi * n))
    pairs = {(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(dist <= radius, k=1)))} | set(prim_mst(dist))
    return [(i, j, float(dist[i, j])) for i, j in sorted(pairs)]


@pytest.mark.parametrize("n, seed", [(2, 0), (5, 1), (12, 2), (25, 0), (40, 3), (90, 1), (250, 4)])
def test_synthetic_draws_the_same_links_as_the_all_pairs_construction(n, seed):
    # small n often leaves the radius graph in several components, which the tree's long edges join
    assert [(l.u, l.v, l.distance_km) for l in synthetic(n, seed).links] == dense_synthetic_pairs(n, seed)


def grid_with_ties(side: int = 7, seed: int = 0) -> Topology:
    """Integer lengths (many equal-length paths) and three capacities: the hard case for lazy paths."""
    rng = np.random.default_rng(seed)
    links = []
    for r in range(side):
        for c in range(side):
            u = r * side + c
            for v in ([u + 1] if c + 1 < side else []) + ([u + side] if r + 1 < side else []):
                links.append(Link(u, v, float(rng.integers(1, 3)), float(rng.choice([5e8, 1e9, 2e9]))))
    return Topology("grid", tuple(str(i) for i in range(side * side)), tuple(links))


@pytest.mark.parametrize("make", [lambda: synthetic(120, 3), grid_with_ties])
def test_paths_between_equals_the_all_pairs_result(make):
    lazy, full = make(), make()  # two objects: `lazy` never computes the all-pairs matrices
    n = lazy.n_nodes
    src, dst = np.divmod(np.arange(n * n), n)
    pairs = lazy.paths_between(src, dst)
    assert "_paths" not in lazy.__dict__
    for field in ("distance_km", "hops", "bottleneck_bps"):
        np.testing.assert_array_equal(getattr(pairs, field).reshape(n, n), getattr(full.shortest_paths(), field))
    some = full.paths_between([3, 0, 7], [5, 0, 1])  # once computed, read from the matrices
    assert some.hops.tolist() == full.hop_counts()[[3, 0, 7], [5, 0, 1]].tolist()


def test_search_stops_once_its_targets_or_enough_nodes_are_settled():
    topology = synthetic(300, 1)
    everything = topology.search(0)
    assert len(everything) == 300 and next(iter(everything)) == 0 and everything[0] == (0.0, 0, math.inf)
    distances = [d for d, _, _ in everything.values()]
    assert distances == sorted(distances)  # nearest first
    near = topology.search(0, [17], settle=5)
    assert 17 in near and len(near) >= 5 and all(near[v] == everything[v] for v in near)
    assert len(near) < 300 and list(near) == list(everything)[:len(near)]
    assert len(topology.search(0, limit=9)) == 9
    assert list(topology.search(0, until=lambda v: v == 42))[-1] == 42


def test_degrees_count_each_neighbour_once():
    topology = Topology("t", ("a", "b", "c"), (Link(0, 1, 1.0), Link(1, 0, 2.0), Link(1, 2, 1.0)))
    assert topology.degrees().tolist() == topology.adjacency().sum(axis=1).tolist() == [1, 2, 1]


def test_topology_show_at_scale_lists_a_summary(tmp_path, capsys):
    assert run_cli("topology", "show", "synthetic:1500", "--plot", str(tmp_path / "ring.png")) == 0
    out = capsys.readouterr().out
    assert "topology synthetic1500: 1500 nodes" in out and "overlay ring: 1500 arcs" in out
    assert "... and 1,490 more nodes (--json lists them all)" in out and "cycle time:" in out
    assert len(out.splitlines()) < 60 and (tmp_path / "ring.png").is_file()


def test_topology_show_refuses_the_complete_overlay_at_scale_in_one_line(tmp_path, capsys):
    from ltfed.cli import main
    from ltfed.federated.overlays import COMPLETE_UP_TO

    code = main(["topology", "show", f"synthetic:{COMPLETE_UP_TO + 1}", "--overlay", "complete",
                 "--plot", str(tmp_path / "x.png")])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and f"built up to {COMPLETE_UP_TO} silos" in err[0] and "star" in err[0]
    assert not (tmp_path / "x.png").exists()
