"""Where a training step's time goes, op by op, against the least time each op could take on this machine.

Runs a few steps of one workload under `_common.OpTimes` (a dispatch mode that times every aten op by wall
clock, on the physical tensors, so under the batched engine's vmap the silos' batched products) and prints,
per op and per (op, input shapes), the milliseconds per step, the share of the step, the achieved GFLOP/s and
GB/s, and the op on a roofline: its FLOPs at the fp32 matmul peak or its bytes at the copy bandwidth, whichever
takes longer, both measured in this run at the same thread count. Two sums close the report: the FLOP floor
(every FLOP of the step at the matmul peak: no schedule of these products beats it) and the roofline sum (each
op's inputs and outputs read and written once from memory: a bound for ops whose tensors come from memory, not
for those that stay in the caches, such as the stacked optimisers' blocks, which may beat it). The peak is a
large square matmul's, which small products do not reach.

Workloads (the models of `training_throughput.py` and `federated_rounds.py`):
  cll      a CLL optimiser step end to end: the paper-size LTTD with the trainable compact CNN, 16 runs x 16
           targets (`training_throughput.py` set-up (b));
  head     the same step of the head alone on cached features (set-up (a));
  batched  one DFL round of the batched engine on --silos silos of the LTTD head on cached features
           (`federated_rounds.py`: u local steps, then `mix` on a ring);
  loop     the same round on the loop engine.

What it measured is in the README ("Benchmarks", the targets).

torch.profiler's self times misattribute work under vmap on the CPU (a weight gradient's product shown at
twice its wall-clock time); this mode's per-op times add up to the step's time less the mode's own overhead
(printed: the step timed without the mode, with it, and the ops' sum).

    python benchmarks/op_times.py --workload cll|head|batched|loop [--silos 79] [--hidden-dim 256]
                                  [--joint-dim 1024] [--steps 3] [--top 15] [--threads 2] [--quick] [--json out]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from _common import (OpTimes, copy_bandwidth_gbs, machine_load, measure_peaks, op_roofline_seconds, parse_args,
                     parser, print_load, print_peaks, print_table, setup, synchronize, write_json)

WORKLOADS = ("cll", "head", "batched", "loop")


def workload_step(args: argparse.Namespace, device: torch.device) -> tuple[Callable[[int], None], str]:
    """The workload's step (called with the step's index) and a line that names it."""
    if args.workload in ("cll", "head"):
        import training_throughput as tt

        recording = tt.make_recording(args)
        history_len = args.history_lens[0]
        if args.workload == "cll":
            model, batches = tt.end_to_end_setup(args, recording, device, 16, history_len)
        else:
            model, batches, _ = tt.cached_features_setup(args, recording, device, history_len)
        what = "end to end" if args.workload == "cll" else "the head on cached features"
        f = args.fusion
        return tt.optimiser_step(model, batches), (
            f"CLL optimiser step, {what}: LTTD h {f.hidden_dim}, R {f.slices}, d_z {f.joint_dim}, {args.backbone} "
            f"{args.height}x{args.width}, history_len {history_len}, 16 runs x 16 targets")
    import federated_rounds as fr
    from ltfed.federated.algorithms import mix

    engine_args = argparse.Namespace(hidden_dim=args.hidden_dim, joint_dim=args.joint_dim, runs_per_batch=4,
                                     device=args.device, compile="off")
    engine = fr.make_engine(args.workload, args.silos, engine_args)
    A = fr.ring_matrix(args.silos)

    def round_(i: int) -> None:
        engine.local_steps(args.local_steps, 1e-3, None)
        engine.load_stacked(mix(engine.stacked_state(), A))

    return round_, (f"DFL round, {args.workload} engine, {args.silos} silos on a ring, LTTD head h {args.hidden_dim}, "
                    f"d_z {args.joint_dim} on cached features, u = {args.local_steps}, 4 runs x 8 targets per step")


def summarise(rows: dict, steps: int, step_s: float, peak: float, bandwidth: float) -> tuple[list, list, float]:
    """Per-op and per-(op, shapes) table rows (ms per step, share of the step, GFLOP/s, GB/s, roofline ms per
    step), heaviest first, and the roofline sum in seconds per step."""
    def line(label, row):
        ms = row["seconds"] / steps * 1e3
        floor = op_roofline_seconds(row, peak, bandwidth) / steps * 1e3
        return [label, row["calls"] / steps, ms, f"{100 * ms / (step_s * 1e3):.1f} %",
                row["flops"] / row["seconds"] / 1e9 if row["flops"] else "-",
                row["bytes"] / row["seconds"] / 1e9 if row["bytes"] else "-", floor]

    by_op: dict[str, dict[str, float]] = {}
    roofline: dict[str, float] = {}  # an op's is the sum of its calls' (one call's FLOPs, another's bytes)
    for (op, _), row in rows.items():
        total = by_op.setdefault(op, {"calls": 0, "seconds": 0.0, "flops": 0, "bytes": 0})
        for k in total:
            total[k] += row[k]
        roofline[op] = roofline.get(op, 0.0) + op_roofline_seconds(row, peak, bandwidth)
    per_op = [line(op, row)[:-1] + [roofline[op] / steps * 1e3]
              for op, row in sorted(by_op.items(), key=lambda kv: -kv[1]["seconds"])]
    per_shape = [line(f"{op} {shapes}", row) for (op, shapes), row in
                 sorted(rows.items(), key=lambda kv: -kv[1]["seconds"])]
    return per_op, per_shape, sum(roofline.values()) / steps


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--workload", choices=WORKLOADS, default="batched")
    p.add_argument("--silos", type=int, default=79, help="batched / loop: silos on the ring (default 79, Exodus)")
    p.add_argument("--hidden-dim", type=int, default=256, help="batched / loop: the head's h (default the paper's)")
    p.add_argument("--joint-dim", type=int, default=1024, help="batched / loop: the head's d_z (default the paper's)")
    p.add_argument("--local-steps", type=int, default=2)
    p.add_argument("--steps", type=int, default=3, help="steps timed under the op timer (default 3)")
    p.add_argument("--top", type=int, default=15, help="(op, shapes) rows printed (default 15)")
    args = parse_args(p)
    device = setup(args)
    warmup, timed_steps = (1, 3) if args.quick else (2, 5)
    load = {"at_start": machine_load()}
    print_load(load["at_start"])
    peaks = measure_peaks(device, quick=args.quick)
    print_peaks(peaks)
    bandwidth = copy_bandwidth_gbs(device)
    print(f"  copy bandwidth (256 MB fp32 copied, best of 5): {bandwidth:,.1f} GB/s")
    step, what = workload_step(args, device)
    print(f"\n{what}")
    for i in range(warmup):
        step(i)
    times = []
    for i in range(timed_steps):
        synchronize(device)
        start = time.perf_counter()
        step(warmup + i)
        synchronize(device)
        times.append(time.perf_counter() - start)
    step_s = float(np.median(times))
    timer = OpTimes(device)
    start = time.perf_counter()
    with timer:
        for i in range(args.steps):
            step(warmup + timed_steps + i)
    under_s = (time.perf_counter() - start) / args.steps
    ops_s = sum(r["seconds"] for r in timer.rows.values()) / args.steps
    peak = peaks["fp32_matmul_gflops"]
    per_op, per_shape, floor_s = summarise(timer.rows, args.steps, step_s, peak, bandwidth)
    print(f"step {step_s * 1e3:,.1f} ms (median of {timed_steps}); under the op timer {under_s * 1e3:,.1f} ms, "
          f"its ops {ops_s * 1e3:,.1f} ms")
    headers = ["op", "calls/step", "ms/step", "of the step", "GFLOP/s", "GB/s", "roofline ms/step"]
    print("\nby op (heaviest first)")
    print_table(headers, per_op[:args.top])
    print(f"\nby op and input shapes (the {args.top} heaviest)")
    print_table(headers, per_shape[:args.top])
    flops = sum(r["flops"] for r in timer.rows.values()) / args.steps
    flop_floor_s = flops / (peak * 1e9)
    print(f"\nmeasured {step_s * 1e3:,.1f} ms per step: {flops / 1e9:,.2f} GFLOP, {flops / step_s / 1e9:,.1f} GFLOP/s "
          f"= {100 * flops / step_s / 1e9 / peak:.1f} % of the matmul peak ({peak:,.1f} GFLOP/s)")
    print(f"FLOP floor (every FLOP at the peak): {flop_floor_s * 1e3:,.1f} ms, the step {step_s / flop_floor_s:.2f}x "
          f"it; roofline sum (each op at the peak or at the copy bandwidth, {bandwidth:,.1f} GB/s): "
          f"{floor_s * 1e3:,.1f} ms, the step {step_s / floor_s:.2f}x it")
    load["at_end"] = machine_load()
    print_load(load["at_end"], "at end")
    write_json(args.json, {"benchmark": "op_times", "workload": args.workload, "what": what, "load": load,
                           "peaks": peaks, "copy_bandwidth_gbs": bandwidth, "step_ms": step_s * 1e3,
                           "under_timer_ms": under_s * 1e3, "ops_ms": ops_s * 1e3, "roofline_ms": floor_s * 1e3,
                           "flop_floor_ms": flops / (peak * 1e9) * 1e3,
                           "gflop_per_step": flops / 1e9,
                           "by_op": [dict(zip(headers, row)) for row in per_op],
                           "by_shape": [dict(zip(headers, row)) for row in per_shape[:args.top]]})


if __name__ == "__main__":
    main()
