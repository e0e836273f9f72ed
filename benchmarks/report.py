"""The README's benchmark table from one run of the suite: every benchmark's baseline and ltfed's number
side by side, their ratio measured in that run, and each number's fraction of the machine's matmul peak.

    python benchmarks/report.py suite.json [--out table.md]

`suite.json` is the merged JSON of `benchmarks/gpu_suite.py` (any device: `--device cpu` on a CPU). Each
benchmark that ran (status ok) gives its rows; one that failed, timed out or was skipped gives one row that
says so, so a table is never silently shorter than the plan. The fractions are the benchmarks' own (FLOPs
counted by `torch.utils.flop_counter` over the p50 time, against the fp32 matmul peak measured in the same
benchmark at the same thread count; bf16 rows against the bf16 peak); a benchmark that is not FLOP-bound
(mixing, decoding, Flower's RPCs) says so instead. Above the table: the machine, torch, the load average at
the suite's start and end, and the suite's command, so the table can be regenerated and compared.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any, Callable

Row = tuple[str, str, str, str, str, str]  # benchmark, measure, baseline, ltfed, ratio, of peak (baseline / ltfed)
HEADER = ("benchmark", "measure", "baseline", "ltfed", "ratio", "of matmul peak (baseline / ltfed)")
NOT_FLOP_BOUND = "not FLOP-bound"


def number(value: float) -> str:
    """Three significant figures or more, thousands separated: 0.279, 2.17, 75.0, 1,471."""
    size = abs(value)
    if size >= 100:
        return f"{value:,.0f}"
    return f"{value:.1f}" if size >= 10 else f"{value:.2f}" if size >= 1 else f"{value:.3g}"


def ratio(value: float) -> str:
    return f"{value:.2f}×"


def peak(*fractions: dict[str, Any] | None) -> str:
    """"4.1 % / 11.0 %" of each `peak_fraction` dict (a bf16 one says so); "-" for a missing one."""
    def one(fraction: dict[str, Any] | None) -> str:
        if not fraction:
            return "-"
        text = f"{100 * fraction['fraction_of_peak']:.1f} %"
        return text + " (bf16)" if fraction.get("peak_dtype") == "bf16" else text

    return " / ".join(one(f) for f in fractions)


# --------------------------------------------------------------------------- one extractor per benchmark


def streaming_rows(name: str, result: dict) -> list[Row]:
    rows = []
    for run in result["runs"]:
        recompute, streaming = run["modes"]["recompute"], run["modes"]["streaming"]
        rows.append((name, f"ms per frame, batch 1 (p50 / p90); {run['config']}",
                     f"recompute every frame: {number(recompute['p50_ms'])} / {number(recompute['p90_ms'])}",
                     f"ring-buffer streaming: {number(streaming['p50_ms'])} / {number(streaming['p90_ms'])}",
                     ratio(recompute["p50_ms"] / streaming["p50_ms"]),
                     peak(recompute.get("at_p50"), streaming.get("at_p50"))))
    return rows


TRAINING_PAIRS = (  # (baseline set-up, ltfed set-up, what the ratio says), labels as training_throughput.SETUPS
    ("(c) naive, runs 256x1", "(b) end to end, runs 16x16", "runs of 16 targets against every sample re-encoding "
                                                            "its frames"),
    ("(b) end to end, runs 16x16", "(a) head, cached features", "the head alone on cached (frozen-backbone) "
                                                                "features against end to end"),
    ("(a) head, cached features [the path before]", "(a) head, cached features", "the head on cached features: "
                                                                                 "now against the path before"),
    ("(b) end to end, runs 16x16 [the path before]", "(b) end to end, runs 16x16", "end to end: now against the "
                                                                                   "path before"),
)


def training_rows(name: str, result: dict) -> list[Row]:
    rows = []
    for run in result["runs"]:
        results = run["results"]
        for base, ours, what in TRAINING_PAIRS:
            if base in results and ours in results:
                b, o = results[base], results[ours]
                rows.append((name, f"samples/s at the p50 step, {what}; {run['config']}",
                             f"{base}: {number(b['samples_per_s_at_p50_step'])}",
                             f"{ours}: {number(o['samples_per_s_at_p50_step'])}",
                             ratio(o["samples_per_s_at_p50_step"] / b["samples_per_s_at_p50_step"]),
                             peak(b.get("at_p50_step"), o.get("at_p50_step"))))
    return rows


def deploy_rows(name: str, result: dict) -> list[Row]:
    rows = []
    for entry in result["results"]:
        runtimes = entry["runtimes"]
        eager = runtimes["torch eager"]
        others = {k: v for k, v in runtimes.items() if not k.startswith("torch eager") or "bf16" in k}
        if not others:
            continue
        fastest = min(others, key=lambda k: others[k]["p50_ms"])
        listed = "; ".join(f"{k} {number(v['p50_ms'])}" for k, v in others.items())
        rows.append((name, f"ms per streaming step, batch 1 (p50); {entry['title']}, {entry['threads']} thread(s)",
                     f"torch eager: {number(eager['p50_ms'])}", listed,
                     f"{ratio(eager['p50_ms'] / others[fastest]['p50_ms'])} ({fastest})",
                     peak(eager.get("at_p50"), others[fastest].get("at_p50"))))
    return rows


def federated_rows(name: str, result: dict) -> list[Row]:
    config = result["config"]
    head = f"LTTD head h = {config['hidden_dim']}, d_z = {config['joint_dim']}"
    if config.get("compile") == "on":  # older results have no such key: eager
        head += ", both engines compiled (runtime.compile = on)"
    rows = [(name, f"ms per round, {e['silos']} silos, {head}", f"loop engine: {number(e['loop_s'] * 1e3)}",
             f"batched (vmap) engine: {number(e['batched_s'] * 1e3)}", ratio(e["loop_s"] / e["batched_s"]),
             peak(e.get("loop_at_peak"), e.get("batched_at_peak"))) for e in result["engines"]]
    for entry in result.get("before", []):
        rows.append((name, f"ms per round, {entry['silos']} silos, {head}: the path before (glibc's heap, "
                           "whole-tensor optimisers; child process)",
                     f"batched before: {number(entry['batched_before_s'] * 1e3)}; loop before: "
                     f"{number(entry['loop_before_s'] * 1e3)}",
                     "batched now (row above)", f"{ratio(entry['batched_speedup'])} (loop before / batched now "
                                                f"{ratio(entry['loop_before_over_batched_now'])})", "-"))
    for e in result.get("small_head", []):
        rows.append((name, f"ms per round, {e['silos']} silos, small head h = 32, d_z = 64",
                     f"loop engine: {number(e['loop_s'] * 1e3)}", f"batched engine: {number(e['batched_s'] * 1e3)}",
                     ratio(e["loop_s"] / e["batched_s"]), "-"))
    scaling = result.get("scaling", [])
    if len(scaling) > 1:
        first, rest = scaling[0], scaling[1:]
        rows.append((name, f"ms per silo-round as silos grow, batched engine, {head}",
                     f"{first['silos']} silos: {number(first['batched_s'] * 1e3 / first['silos'])}",
                     "; ".join(f"{e['silos']} silos: {number(e['batched_s'] * 1e3 / e['silos'])} (peak RSS "
                               f"{e['peak_rss_mb'] / 1024:.1f} GB)" for e in rest),
                     ratio((first["batched_s"] / first["silos"]) / (rest[-1]["batched_s"] / rest[-1]["silos"])),
                     "-"))
    for e in result.get("mixing", []):
        if "mix_s" not in e:  # results before the neighbour-by-neighbour gossip: `mix` was the matmul
            rows.append((name, f"ms per gossip step, {e['silos']} silos, {head}",
                         f"per-parameter, per-neighbour loop: {number(e['loop_s'] * 1e3)}",
                         f"`mix`, one matmul per stacked entry: {number(e['matmul_s'] * 1e3)}",
                         ratio(e["loop_s"] / e["matmul_s"]), NOT_FLOP_BOUND))
            continue
        rows.append((name, f"ms per gossip step, {e['silos']} silos on a ring, {head}",
                     f"one matmul per stacked entry (the path before): {number(e['matmul_s'] * 1e3)}; "
                     f"per-parameter, per-neighbour loop: {number(e['loop_s'] * 1e3)}",
                     f"`mix` ({e['method']}): {number(e['mix_s'] * 1e3)}",
                     f"{ratio(e['matmul_s'] / e['mix_s'])} (loop / mix {ratio(e['loop_s'] / e['mix_s'])})",
                     NOT_FLOP_BOUND))
    return rows


def distributed_rows(name: str, result: dict) -> list[Row]:
    rows = []
    dfl = result["rows"]
    base = dfl[0]
    for row in dfl[1:]:
        rows.append((name, f"ms per DFL round (p50), {base['transport']} against {row['transport']}",
                     number(base["ms_per_round"]),
                     f"{number(row['ms_per_round'])} ({row['bytes_per_silo']:,.0f} bytes per silo)",
                     ratio(base["ms_per_round"] / row["ms_per_round"]),
                     peak(base.get("at_peak"), row.get("at_peak"))))
    sfl = result.get("sfl_rows") or []
    if sfl:
        base = sfl[0]
        for row in sfl[1:]:
            rows.append((name, f"ms per SFL FedAvg round, {base['transport']} against {row['transport']}",
                         number(base["ms_per_round"]), f"{number(row['ms_per_round'])} "
                         f"({row['bytes_per_silo']:,.0f} bytes per client)",
                         ratio(base["ms_per_round"] / row["ms_per_round"]), NOT_FLOP_BOUND))
    return rows


def decode_rows(name: str, result: dict) -> list[Row]:
    return [(name, "frames/s, JPEG recording to model-size frames", f"first read (decode + resize + cache): "
             f"{number(result['first_fps'])}", f"cached (memory-mapped) read: {number(result['cached_fps'])}",
             ratio(result["ratio"]), NOT_FLOP_BOUND)]


EXTRACTORS: dict[str, Callable[[str, dict], list[Row]]] = {
    "streaming_latency.py": streaming_rows,
    "training_throughput.py": training_rows,
    "deploy_latency.py": deploy_rows,
    "federated_rounds.py": federated_rows,
    "distributed_rounds.py": distributed_rows,
    "decode_cache.py": decode_rows,
}


def script_of(record: dict) -> str | None:
    """The benchmark script a suite record ran ("streaming_latency.py"), from its command or its `script`."""
    if "script" in record:
        return record["script"]
    found = re.search(r"benchmarks/(\w+\.py)", record.get("command", ""))
    return found.group(1) if found else None


def rows_of(suite: dict) -> list[Row]:
    """Every row of the table, benchmarks in the suite's order."""
    rows: list[Row] = []
    for name, record in suite["benchmarks"].items():
        script = script_of(record)
        if record.get("status") != "ok" or "result" not in record:
            why = record.get("why") or f"exit status {record.get('returncode')}"
            rows.append((name, f"{record.get('status', 'not run')}: {why}", "-", "-", "-", "-"))
            continue
        if script not in EXTRACTORS:
            raise SystemExit(f"report: benchmark {name!r} ran {script!r}, which this report does not know; "
                             f"known: {sorted(EXTRACTORS)}")
        try:
            rows += EXTRACTORS[script](name, record["result"])
        except (KeyError, TypeError, IndexError) as error:
            raise SystemExit(f"report: benchmark {name!r} ({script}): its JSON lacks the field {error}") from None
    return rows


def machine_line(suite: dict) -> str:
    where = suite.get("gpu") or suite.get("cpu") or "unknown CPU"
    return (f"{suite['device']} ({where}; {suite.get('cpu_count')} CPUs), torch {suite.get('torch')}, "
            f"load average {suite.get('load_at_start')} at the start and {suite.get('load_at_end')} at the end, "
            f"suite {suite.get('started_at')} to {suite.get('finished_at')} ({suite.get('wall_s', 0):.0f} s"
            + (", --quick" if suite.get("quick") else "") + ")"
            + (f"; `{suite['suite_command']}`" if suite.get("suite_command") else ""))


def peaks_line(suite: dict) -> str:
    """"The fp32 matmul peak each benchmark measured (GFLOP/s): a 180, b 185 (2 threads), ..." (each fraction of
    the table is against its own benchmark's peak; the machine's rate moves from run to run)."""
    parts = []
    for name, record in suite["benchmarks"].items():
        peaks = (record.get("result") or {}).get("peaks")
        if isinstance(peaks, dict) and "fp32_matmul_gflops" in peaks:
            parts.append(f"{name} {peaks['fp32_matmul_gflops']:,.0f}")
        elif isinstance(peaks, dict) and peaks:  # per thread count (deploy_latency)
            parts.append(f"{name} " + ", ".join(f"{p['fp32_matmul_gflops']:,.0f} ({t} threads)"
                                                for t, p in peaks.items()))
    return "The fp32 matmul peak each benchmark measured (GFLOP/s): " + "; ".join(parts) + "." if parts else ""


def markdown(suite: dict) -> str:
    rows = rows_of(suite)
    cell = lambda text: str(text).replace("|", "\\|")  # noqa: E731
    peaks = peaks_line(suite)
    lines = [f"Measured on {machine_line(suite)}.", *([peaks] if peaks else []), "",
             "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("suite", type=Path, help="the merged JSON of benchmarks/gpu_suite.py")
    p.add_argument("--out", type=Path, default=None, help="write the markdown here (default: standard output)")
    args = p.parse_args(argv)
    try:
        suite = json.loads(args.suite.read_text())
    except FileNotFoundError:
        raise SystemExit(f"report: {args.suite}: no such file") from None
    except json.JSONDecodeError as error:
        raise SystemExit(f"report: {args.suite}: not JSON ({error})") from None
    if not isinstance(suite, dict) or "benchmarks" not in suite or "device" not in suite:
        raise SystemExit(f"report: {args.suite}: not a suite JSON (no 'benchmarks' or 'device' field): "
                         "write one with benchmarks/gpu_suite.py")
    text = markdown(suite)
    if args.out is None:
        sys.stdout.write(text)
    else:
        from ltfed.io import write_text

        write_text(args.out, text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
