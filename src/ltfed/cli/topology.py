"""`ltfed topology show NAME|PATH.gml --overlay X`: nodes, links, overlay, spectral gap, cycle time.

`register(subparsers)` adds the `topology` command to ltfed's parser; the handler raises
`LtfedError`s, which the main CLI turns into one line on stderr. It answers in seconds up to 10,000
silos (`benchmarks/topology_scale.py`): nothing it computes needs every pair's path above
`overlays.DENSE_UP_TO` silos, and the text lists at most `LIST_UP_TO` lines per section (--json has all).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import DEFAULT_COMPUTE_MS, DEFAULT_MODEL_BITS, CycleTimeConfig
from ltfed.federated.overlays import OVERLAYS, Overlay, build_overlay, overlay_cycle_time_ms
from ltfed.federated.topology import TOPOLOGY_DIR_ENV, Topology, load_topology


# --- helpers ----------------------------------------------------------------------------------

def _degree_stats(degrees: np.ndarray) -> dict[str, float]:
    return {"min": int(degrees.min()), "mean": round(float(degrees.mean()), 3), "max": int(degrees.max())}


def spring_layout(n: int, edges: list[tuple[int, int]], *, seed: int = 0, iterations: int = 200) -> np.ndarray:
    """(n, 2) positions in [0, 1]^2 by Fruchterman-Reingold (springs on edges, repulsion between
    all pairs, a cooling step size)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(size=(n, 2))
    if n < 2:
        return pos
    k = 1.0 / np.sqrt(n)  # the ideal edge length
    src, dst = (np.asarray(edges, dtype=np.int64).T if edges else (np.zeros(0, int), np.zeros(0, int)))
    for step in range(iterations):
        delta = pos[:, None, :] - pos[None, :, :]  # (n, n, 2)
        dist = np.maximum(np.linalg.norm(delta, axis=-1), 1e-3)
        force = (delta * (k * k / dist ** 2)[..., None]).sum(axis=1)  # repulsion
        pull = (pos[src] - pos[dst]) * (np.linalg.norm(pos[src] - pos[dst], axis=1) / k)[:, None]
        np.add.at(force, src, -pull)
        np.add.at(force, dst, pull)
        length = np.maximum(np.linalg.norm(force, axis=1, keepdims=True), 1e-9)
        temperature = 0.1 * (1 - step / iterations) + 1e-3
        pos += force / length * np.minimum(length, temperature)
    pos -= pos.min(axis=0)
    return pos / np.maximum(pos.max(axis=0), 1e-9)


def describe(topology: Topology, overlay: Overlay, config: CycleTimeConfig, cycle_ms: float) -> dict[str, Any]:
    """Everything `topology show` reports, as one JSON-ready dict."""
    coords = topology.coords
    overlay_info = {k: v for k, v in overlay.info.items() if k != "tour"}
    if overlay.matchings:
        overlay_info["matchings"] = len(overlay.matchings)
        overlay_info["alpha"] = overlay.alpha
    return {
        "topology": topology.name,
        "n_nodes": topology.n_nodes,
        "nodes": [{"index": i, "name": name,
                   **({"lat": coords[i][0], "lon": coords[i][1]} if coords else {})}
                  for i, name in enumerate(topology.nodes)],
        "underlay": {
            "n_edges": len(topology.links),
            "degree": _degree_stats(topology.degrees()),
            "edges": [{"u": l.u, "v": l.v, "distance_km": round(l.distance_km, 3), "capacity_bps": l.capacity_bps}
                      for l in topology.links],
        },
        "overlay": {
            "name": overlay.name,
            "directed": overlay.directed,
            "n_edges": len(overlay.edges),
            "degree": _degree_stats(overlay.degrees()),
            "edges": [list(e) for e in overlay.edges],
            "server": overlay.server,
            "spectral_gap": round(overlay.spectral_gap(), 6),
            **overlay_info,
        },
        "config": {"model_bits": config.model_bits, "compute_ms": config.compute_ms,
                   "local_steps": config.local_steps, "core_capacity_bps": config.core_capacity_bps,
                   "access_up_bps": config.access_up_bps, "access_down_bps": config.access_down_bps},
        "cycle_time_ms": round(cycle_ms, 3),
    }


LIST_UP_TO = 1000  # the text lists a section's nodes, links or overlay edges in full up to this many lines
LIST_HEAD = 10  # ... and its first lines above


def _listed(items: list[Any], line: Callable[[Any], str], what: str) -> list[str]:
    """One line per item, or the first `LIST_HEAD` and a count of the rest when there are more than
    `LIST_UP_TO` (a 10,000-silo report stays a screenful; --json lists them all)."""
    if len(items) <= LIST_UP_TO:
        return [line(item) for item in items]
    return [line(item) for item in items[:LIST_HEAD]] + [f"  ... and {len(items) - LIST_HEAD:,} more {what} "
                                                         "(--json lists them all)"]


def format_report(report: dict[str, Any]) -> str:
    """The human-readable form of `describe`'s dict."""
    names = [node["name"] for node in report["nodes"]]
    under, over = report["underlay"], report["overlay"]
    arrow = "->" if over["directed"] else "--"
    lines = [f"topology {report['topology']}: {report['n_nodes']} nodes, {under['n_edges']} underlay links", "nodes:"]

    def node_line(node: dict[str, Any]) -> str:
        where = f"  ({node['lat']:.2f}, {node['lon']:.2f})" if "lat" in node else ""
        return f"  {node['index']:>3}  {node['name']}{where}"

    lines += _listed(report["nodes"], node_line, "nodes")
    lines.append("underlay links (km, Gbit/s):")
    lines += _listed(under["edges"], lambda e: f"  {names[e['u']]} -- {names[e['v']]}  {e['distance_km']:.1f} km  "
                                               f"{e['capacity_bps'] / 1e9:g}", "links")
    lines.append(f"overlay {over['name']}: {over['n_edges']} {'arcs' if over['directed'] else 'edges'}"
                 + (f", server {names[over['server']]}" if over["server"] is not None else ""))
    lines += _listed(over["edges"], lambda e: f"  {names[e[0]]} {arrow} {names[e[1]]}",
                     "arcs" if over["directed"] else "edges")
    for label, stats in (("underlay", under["degree"]), ("overlay", over["degree"])):
        lines.append(f"{label} degree: min {stats['min']}, mean {stats['mean']:.2f}, max {stats['max']}")
    lines.append(f"spectral gap of A: {over['spectral_gap']:.4f}"
                 + (f" (MATCHA rho = {over['rho']:.4f})" if "rho" in over else ""))
    cfg = report["config"]
    lines.append(f"cycle time: {report['cycle_time_ms']:.1f} ms  (model {cfg['model_bits']:.3g} bits, "
                 f"{cfg['local_steps']} x {cfg['compute_ms']:g} ms compute)")
    return "\n".join(lines)


ARROWS_UP_TO = 200  # a directed overlay's edges are drawn as arrows up to this many (else as lines)


def plot_overlay(topology: Topology, overlay: Overlay, path: str | Path, *, title: str = "") -> None:
    """A PNG map: underlay links in grey, overlay edges (arrows when directed) in colour; nodes at
    (lon, lat) when known, else a spring layout of the underlay."""
    from ltfed.plots import save_png, subplots

    if topology.coords is not None:
        pos = np.array([(lon, lat) for lat, lon in topology.coords])
    else:
        pos = spring_layout(topology.n_nodes, [(l.u, l.v) for l in topology.links])
    from matplotlib.collections import LineCollection

    fig, ax = subplots(figsize=(9, 6))
    # above ARROWS_UP_TO nodes, thinner lines and smaller dots (thousands stay a map, not a blot); as before below
    thin = min(1.0, math.sqrt(ARROWS_UP_TO / topology.n_nodes))
    # one collection per layer: one artist per link costs seconds at a few hundred nodes
    ax.add_collection(LineCollection([pos[[link.u, link.v]] for link in topology.links], colors="0.85",
                                     linewidths=0.6 * max(thin, 0.3), zorder=1))
    arrows = overlay.directed and len(overlay.edges) <= ARROWS_UP_TO
    if arrows:
        for i, j in overlay.edges:
            ax.annotate("", xy=pos[j], xytext=pos[i], zorder=2,
                        arrowprops={"arrowstyle": "-|>", "color": "tab:blue", "lw": 1.2, "shrinkA": 4, "shrinkB": 4})
    else:
        ax.add_collection(LineCollection([pos[[i, j]] for i, j in overlay.edges], colors="tab:blue",
                                         linewidths=1.0 * max(thin, 0.4), alpha=0.8, zorder=2))
    dots: dict[str, Any] = {"s": 22} if thin == 1 else {"s": 22 * thin ** 2, "linewidths": 0}
    ax.scatter(*pos.T, color="tab:red", zorder=3, **dots)
    if overlay.server is not None:
        ax.scatter(*pos[overlay.server], s=120, marker="*", color="gold", edgecolor="k", zorder=4)
    if topology.n_nodes <= 30:
        for (x, y), name in zip(pos, topology.nodes):
            ax.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    if topology.coords is not None:
        ax.set_xlabel("longitude (deg)")
        ax.set_ylabel("latitude (deg)")
    else:
        ax.set_axis_off()
    ax.autoscale_view()
    note = " (directions not drawn)" if overlay.directed and not arrows else ""
    ax.set_title((title or f"{topology.name}: {overlay.name}") + note)
    save_png(fig, path)


# --- the command ------------------------------------------------------------------------------

def cmd_topology_show(args: argparse.Namespace) -> int:
    if args.model_bits <= 0 or args.compute_ms < 0 or args.local_steps < 1 or args.rounds < 1:
        raise ConfigError("topology show: --model-bits must be > 0, --compute-ms >= 0, "
                          "--local-steps >= 1 and --rounds >= 1")
    topology = load_topology(args.topology)
    config = CycleTimeConfig(model_bits=args.model_bits, compute_ms=args.compute_ms, local_steps=args.local_steps)
    options = {"seed": args.seed} if args.overlay == "matcha" else {}
    overlay = build_overlay(args.overlay, topology, config, **options)
    cycle_ms = overlay_cycle_time_ms(topology, overlay, config, rounds=args.rounds, seed=args.seed)
    report = describe(topology, overlay, config, cycle_ms)
    plot_path = Path(args.plot) if args.plot else Path(f"topology_{topology.name}_{overlay.name}.png")
    plot_overlay(topology, overlay, plot_path,
                 title=f"{topology.name}: {overlay.name} overlay, cycle time {cycle_ms:.1f} ms")
    report["plot"] = str(plot_path)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
        print(f"wrote {plot_path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `topology show` to ltfed's subcommands."""
    parser = subparsers.add_parser("topology", help="underlay topologies and overlays: links, spectral gap, "
                                                    "cycle time, a map")
    sub = parser.add_subparsers(dest="topology_command", required=True)
    show = sub.add_parser("show", help="describe a topology and an overlay over it, and plot the overlay")
    show.add_argument("topology", metavar="NAME|PATH.gml",
                      help=f"gaia, nws, exodus (read from ${TOPOLOGY_DIR_ENV}/exodus.gml), a .gml file, "
                           "or synthetic:N[:SEED]")
    show.add_argument("--overlay", default="ring", choices=sorted(OVERLAYS), help="overlay (default ring)")
    show.add_argument("--model-bits", type=float, default=DEFAULT_MODEL_BITS,
                      help="model size in bits (default 32e6: about 1 M float32 parameters; "
                           "pass the real model's size)")
    show.add_argument("--compute-ms", type=float, default=DEFAULT_COMPUTE_MS,
                      help="computation time of one local step in ms (default 10)")
    show.add_argument("--local-steps", type=int, default=1, help="local steps per round (default 1)")
    show.add_argument("--rounds", type=int, default=100, help="MATCHA rounds sampled for its mean cycle time")
    show.add_argument("--seed", type=int, default=0, help="MATCHA's sampling seed")
    show.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    show.add_argument("--plot", metavar="PATH.png",
                      help="where to write the overlay map (default topology_<name>_<overlay>.png)")
    show.set_defaults(func=cmd_topology_show)
