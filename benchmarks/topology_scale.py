"""Topologies and overlays at internet scale: construction time against the number of silos N.

For each N, `synthetic:N` is drawn (`topology`), then, each on a fresh copy of it (no cached searches, as one
`ltfed topology show` process has none), every overlay is built and given what `topology show` computes for it:
its cycle time (`overlay_cycle_time_ms`), its spectral gap and the report (`describe` + `format_report`); the
PNG map is timed on its own (`plot`, once per N, for the ring). Above `overlays.DENSE_UP_TO` silos nothing
forms an (n, n) delay matrix; `complete` is refused above `overlays.COMPLETE_UP_TO` silos (shown as
"refused"). The table gives seconds per cell and each column's ratio to the smallest N of the same run.

OpenBLAS runs one thread unless OPENBLAS_NUM_THREADS says otherwise. Each cell is the best of 3 runs (of 1
when a run takes over a second), after a warm-up at N = 30.
`--dense-up-to M` also times the dense path (every pair's shortest path and delay, the builders before this
scaling work, kept below `DENSE_UP_TO`) for the N <= M, with `DENSE_UP_TO` raised for those rows: the cubic
growth the sparse path removes. Nothing is asserted; all graphs are seeded.

    python benchmarks/topology_scale.py [--quick] [--sizes 100,1000,3000,10000] [--seed 0]
        [--dense-up-to 800] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

# one BLAS thread (unless the variable is set): the timed code is Python graph work and small dense
# eigenproblems, where a second OpenBLAS thread only waits for a core on a loaded machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _common import machine_load, print_load, print_table, write_json
import ltfed.federated.overlays as overlays
from ltfed.cli.topology import describe, format_report, plot_overlay
from ltfed.errors import ConfigError
from ltfed.federated.cycle_time import CycleTimeConfig
from ltfed.federated.topology import Topology, synthetic

OVERLAY_NAMES = ("ring", "mst", "mbst", "matcha", "star", "complete")


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """fn()'s value and its seconds: the best of 3 runs, or 1 run when it takes over a second (contention
    only ever adds time)."""
    start = time.perf_counter()
    value = fn()
    best = time.perf_counter() - start
    for _ in range(2 if best < 1.0 else 0):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return value, best


def fresh(topology: Topology) -> Topology:
    """The same graph without its cached neighbour lists and paths."""
    return Topology(topology.name, topology.nodes, topology.links, topology.coords)


def show_seconds(topology: Topology, name: str, config: CycleTimeConfig) -> dict[str, Any]:
    """One overlay as `topology show` computes it (no PNG): seconds of each step, or the refusal. Each
    build runs on a fresh copy of the topology (no searches cached); the later steps on the last one."""
    built: list[tuple[Topology, Any]] = []

    def build() -> None:
        copy = fresh(topology)
        built.append((copy, overlays.build_overlay(name, copy, config)))

    try:
        _, build_s = timed(build)
    except ConfigError as error:
        return {"refused": str(error)}
    topology, overlay = built[-1]
    cycle_ms, cycle_s = timed(lambda: overlays.overlay_cycle_time_ms(topology, overlay, config))
    gap, gap_s = timed(overlay.spectral_gap)
    _, report_s = timed(lambda: format_report(describe(topology, overlay, config, cycle_ms)))
    return {"build_s": build_s, "cycle_time_s": cycle_s, "spectral_gap_s": gap_s, "report_s": report_s,
            "total_s": build_s + cycle_s + gap_s + report_s, "cycle_time_ms": cycle_ms, "spectral_gap": gap}


def measure(n: int, seed: int, config: CycleTimeConfig, *, plot: Path | None) -> dict[str, Any]:
    topology, seconds = timed(lambda: synthetic(n, seed))
    row: dict[str, Any] = {"n": n, "links": len(topology.links), "topology_s": seconds,
                           "dense": n <= overlays.DENSE_UP_TO}
    for name in OVERLAY_NAMES:
        row[name] = show_seconds(topology, name, config)
    if plot is not None:
        ring = overlays.build_overlay("ring", topology, config)
        row["plot_s"] = timed(lambda: plot_overlay(topology, ring, plot))[1]
    return row


def cell(entry: dict[str, Any]) -> object:
    return "refused" if "refused" in entry else entry["total_s"]


def ratio(value: object, base: object) -> str:
    if isinstance(value, float) and isinstance(base, float) and base > 0:
        return f"{value / base:,.1f}x"
    return "-"


def print_rows(rows: list[dict[str, Any]], title: str) -> None:
    print(title)
    headers = ["N", "links", "topology s", *(f"{name} s" for name in OVERLAY_NAMES), "plot s"]
    table = [[r["n"], r["links"], r["topology_s"], *(cell(r[name]) for name in OVERLAY_NAMES), r.get("plot_s", "-")]
             for r in rows]
    print_table(headers, table)
    base = table[0]
    print(f"ratios to N = {base[0]} (N ratio, then each column's):")
    print_table(["N", "N ratio", "topology", *OVERLAY_NAMES, "plot"],
                [[r[0], f"{r[0] / base[0]:,.0f}x", *(ratio(v, b) for v, b in zip(r[2:], base[2:]))] for r in table])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="N = 100, 300, 1000, 3000, the dense path at 100 and 300")
    p.add_argument("--sizes", default="100,1000,3000,10000", help="comma-separated N (default 100,1000,3000,10000)")
    p.add_argument("--seed", type=int, default=0, help="synthetic:N:SEED (default 0)")
    p.add_argument("--dense-up-to", type=int, default=800,
                   help="also time the dense path at N = 100, 200, 400, 800 up to this (default 800; 0: none)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    sizes = [100, 300, 1000, 3000] if args.quick else [int(s) for s in args.sizes.split(",")]
    dense_sizes = [n for n in ((100, 300) if args.quick else (100, 200, 400, 800)) if n <= args.dense_up_to]
    config = CycleTimeConfig()
    load = machine_load(threads=1)
    print(f"synthetic:N:{args.seed} topologies, every overlay as `ltfed topology show` computes it (build, cycle time, "
          f"spectral gap, report; seconds); dense up to {overlays.DENSE_UP_TO} silos, sparse above")
    print_load(load)
    with tempfile.TemporaryDirectory() as folder:
        measure(30, args.seed, config, plot=Path(folder) / "ring.png")  # warm-up: first calls and imports
        rows = [measure(n, args.seed, config, plot=Path(folder) / "ring.png") for n in sizes]
    print_rows(rows, "as shipped:")
    dense_rows = []
    if dense_sizes:
        saved = overlays.DENSE_UP_TO
        overlays.DENSE_UP_TO = 10 ** 9
        try:
            dense_rows = [measure(n, args.seed, config, plot=None) for n in dense_sizes]
        finally:
            overlays.DENSE_UP_TO = saved
        print_rows(dense_rows, "\nthe dense path at every N (all-pairs shortest paths and the (n, n) delays):")
    end = machine_load(threads=1)
    print_load(end, "at end")
    write_json(args.json, {"seed": args.seed, "dense_up_to": overlays.DENSE_UP_TO,
                           "complete_up_to": overlays.COMPLETE_UP_TO, "rows": rows, "dense_rows": dense_rows,
                           "load_at_start": load, "load_at_end": end})


if __name__ == "__main__":
    main()
