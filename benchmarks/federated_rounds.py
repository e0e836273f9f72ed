"""Federated simulator: round time of the reference loop engine versus the batched (vmap) engine.

Both engines train the same LTTD head on cached frozen-backbone features (random tokens with
the compact CNN's shape: 19 tokens x 64), DFL on a ring, one round = `--local-steps` steps
per silo + the mixing. Silo counts 11 (Gaia), 22 (NWS), 79 (Exodus), then 200 and 500 for
scaling (batched only, with peak RSS). Also times the mixing step alone, on silos whose parameters differ (as
after local steps): `mix` as a run mixes (`mix_method` auto: neighbour by neighbour on the ring), `mix` as one
`A @ θ` matmul per stacked entry (the path before), and a per-parameter, per-neighbour Python loop (the
reference implementation's way). Prints ratios measured in the same run; asserts nothing.

"Know the limit": the script also counts the FLOPs of one silo step (forward + backward, by
`torch.utils.flop_counter`, once, outside the timed rounds), measures this CPU's fp32 (and bf16)
matmul peak at the same thread count at the start of the run (`_common.measure_peaks`), and prints
each engine's achieved GFLOP/s as a fraction of the fp32 peak. The load average, torch's threads
and the cores are printed at the start and the end, with a warning when the machine is
oversubscribed.

`--compare-before` also times both engines on the code path before this project's round speed-ups, kept as
flags, in a child process (the heap setting is process-wide): glibc's default heap (`--cpu-heap system`, not
`runtime.cpu_heap = retain`), the stacked optimisers updating each whole tensor at once (`--optimizer-blocks
none`, not cache-sized blocks of silos), each history frame projected in every slot (`--lag-embedding
before_activation`, where the default is after_activation) and the gossip as one matmul per entry (`--mix
matmul`, where a run sums a sparse A neighbour by neighbour), and prints how much faster each engine's round is
now.

Where the reference loop already runs near the matmul
rate, no batching can make a round much faster than FLOPs / matmul rate; the batched engine's
edge is the per-silo overhead it removes, which dominates for small heads (the small-head rows).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (count_flops, fraction_text, machine_load, measure_peaks, peak_fraction, print_load,  # noqa: E402
                     print_peaks, print_table, random_feature_silos, run_child, write_json)

from ltfed.devices import COMPILE_MODES, CPU_HEAPS, RuntimeConfig, configure_cpu_heap  # noqa: E402
from ltfed.federated.algorithms import MIX_METHODS, mix, mix_method  # noqa: E402
from ltfed.federated.engines import ENGINES  # noqa: E402
from ltfed.federated.silo import BatchStream, federation_steering_statistics  # noqa: E402
from ltfed.models import ModelConfig, build  # noqa: E402
from ltfed.models.backbones import BackboneConfig  # noqa: E402
from ltfed.models.lttd import LAG_EMBEDDINGS, LTTDConfig  # noqa: E402
from ltfed.train.loop import TrainConfig, masked_mse  # noqa: E402

N_TOKENS, DIM, HISTORY = 19, 64, 5


def ring_matrix(n: int) -> torch.Tensor:
    A = torch.eye(n, dtype=torch.float64) * 0.5
    A[torch.arange(n), (torch.arange(n) - 1) % n] += 0.5
    return A


def make_engine(name: str, n: int, args: argparse.Namespace):
    """Engine `name` on `n` silos of random cached features, on `args.device` (the template moved there: the
    engines train where it lives, `runtime.device`)."""
    torch.manual_seed(0)
    config = ModelConfig(name="lttd", history_len=HISTORY,
                         backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=DIM, frozen=True),
                         fusion=LTTDConfig(hidden_dim=args.hidden_dim, joint_dim=args.joint_dim, dropout=0.0,
                                           lag_embedding=getattr(args, "lag_embedding", LTTDConfig().lag_embedding)))
    template = build(config)
    train = TrainConfig(runs_per_batch=args.runs_per_batch, targets_per_run=8, augment_flip=False,
                        augment_shift_px=0)
    runtime = RuntimeConfig(compile=getattr(args, "compile", "off"))
    recordings, features = random_feature_silos(n, 2 * 40, seed=n, n_tokens=N_TOKENS, dim=DIM)
    template.set_steering_statistics(*federation_steering_statistics(recordings))
    streams = [BatchStream(r, train, HISTORY, np.random.default_rng([0, i]), True, f)
               for i, (r, f) in enumerate(zip(recordings, features))]
    engine = ENGINES[name](template.to(getattr(args, "device", "cpu")), streams, train, runtime)
    if name == "batched" and getattr(args, "optimizer_blocks", "cpu") == "none":  # the path before: whole tensors
        engine.optimizer.block_elements = None
    return engine


def round_seconds(engine, A: torch.Tensor, args: argparse.Namespace, rounds: int) -> float:
    """Median seconds of one round: local steps on every silo, stacked state, mixing, load back."""
    times = []
    for r in range(rounds + 1):
        start = time.perf_counter()
        engine.local_steps(args.local_steps, 1e-3, None)
        engine.load_stacked(mix(engine.stacked_state(), A, getattr(args, "mix", "auto")))
        if torch.device(getattr(args, "device", "cpu")).type == "cuda":
            torch.cuda.synchronize()
        if r:  # the first round warms up
            times.append(time.perf_counter() - start)
    return float(np.median(times))


def silo_step_gflop(args: argparse.Namespace) -> float:
    """GFLOP (matmul-like ops) of one silo's optimiser step: forward + backward of one batch."""
    engine = make_engine("loop", 1, args)
    return count_flops(lambda: masked_mse(engine.models[0], next(engine.streams[0]).to(engine.device)).backward()) / 1e9


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def mixing_loop(states: list[dict[str, torch.Tensor]], A: torch.Tensor) -> list[dict[str, torch.Tensor]]:
    """The reference implementation's mixing: for each silo, parameter and in-neighbour, accumulate."""
    out = []
    for i in range(len(states)):
        mixed = {}
        for name in states[i]:
            acc = torch.zeros_like(states[i][name], dtype=torch.float64)
            for j in torch.nonzero(A[i]).flatten().tolist():
                acc += A[i, j] * states[j][name].double()
            mixed[name] = acc.to(states[i][name].dtype)
        out.append(mixed)
    return out


def diverged(stacked: dict[str, torch.Tensor], seed: int = 0) -> dict[str, torch.Tensor]:
    """The trained entries of a fresh engine's state, each silo moved by its own seeded noise (as after local
    steps): silos that all hold the same entry are returned as they are by `mix` (`held_alike`), so timing a
    fresh state would time that check, not the mixing."""
    g = torch.Generator().manual_seed(seed)
    return {k: v + 1e-3 * torch.randn(v.shape, generator=g, dtype=v.dtype) if v.is_floating_point() and v.stride(0)
            else v for k, v in stacked.items()}


def timed_mix(stacked: dict[str, torch.Tensor], A: torch.Tensor, method: str) -> tuple[dict, float]:
    """`mix(stacked, A, method)` and its best time of 3 (after one untimed call)."""
    mix(stacked, A, method)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        mixed = mix(stacked, A, method)
        times.append(time.perf_counter() - start)
    return mixed, min(times)


def compare_before(args: argparse.Namespace, now: list[dict]) -> list[dict]:
    """Both engines' round times on the path before (glibc's default heap, optimisers over whole tensors),
    timed in a child process with this run's arguments; prints now / before per engine and silo count."""
    command = ["--engines-only", "--cpu-heap", "system", "--optimizer-blocks", "none", "--threads", str(args.threads),
               "--device", args.device, "--local-steps", str(args.local_steps), "--runs-per-batch",
               str(args.runs_per_batch), "--hidden-dim", str(args.hidden_dim), "--joint-dim", str(args.joint_dim),
               "--lag-embedding", "before_activation", "--mix", "matmul"]
    before = run_child(__file__, command + (["--quick"] if args.quick else []))["engines"]
    rows, entries = [], []
    for a, b in zip(now, before):
        entries.append({"silos": a["silos"], "loop_before_s": b["loop_s"], "batched_before_s": b["batched_s"],
                        "loop_speedup": b["loop_s"] / a["loop_s"], "batched_speedup": b["batched_s"] / a["batched_s"],
                        "loop_before_over_batched_now": b["loop_s"] / a["batched_s"]})
        rows.append([a["silos"], b["loop_s"] * 1e3, a["loop_s"] * 1e3, b["loop_s"] / a["loop_s"],
                     b["batched_s"] * 1e3, a["batched_s"] * 1e3, b["batched_s"] / a["batched_s"],
                     b["loop_s"] / a["batched_s"]])
    print("\nthe path before (child process: --cpu-heap system --optimizer-blocks none --lag-embedding "
          "before_activation --mix matmul) against now")
    print_table(["silos", "loop before ms", "loop now ms", "loop now/before", "batched before ms", "batched now ms",
                 "batched now/before", "loop before/batched now"], rows)
    return entries


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="11 and 79 silos, 1 timed round (well under a minute)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where the engines train (the feature streams stay on the CPU, as in a run)")
    p.add_argument("--local-steps", type=int, default=2)
    p.add_argument("--runs-per-batch", type=int, default=4)
    p.add_argument("--hidden-dim", type=int, default=128)
    p.add_argument("--joint-dim", type=int, default=256)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-small-head", dest="small_head", action="store_false",
                   help="skip the small-head rows (h=32, d_z=64)")
    p.add_argument("--cpu-heap", choices=CPU_HEAPS, default="retain",
                   help="runtime.cpu_heap for this process (default retain, as a run)")
    p.add_argument("--optimizer-blocks", choices=("cpu", "none"), default="cpu",
                   help="the batched engine's optimiser: cache-sized blocks of silos on the CPU (default, as a run) "
                        "or each whole stacked tensor at once (the path before)")
    p.add_argument("--lag-embedding", choices=LAG_EMBEDDINGS, default=LTTDConfig().lag_embedding,
                   help=f"model.fusion.lag_embedding (default the library's, {LTTDConfig().lag_embedding}: each "
                        "history frame projected once per run; before_activation: in every slot, the path before)")
    p.add_argument("--mix", choices=MIX_METHODS, default="auto",
                   help="the gossip's `mix` method (default auto, as a run: neighbour by neighbour for the ring; "
                        "matmul: one A @ θ per entry, the path before)")
    p.add_argument("--compile", choices=COMPILE_MODES, default="off",
                   help="runtime.compile for both engines (on: each engine's first round compiles, untimed)")
    p.add_argument("--compare-before", action="store_true",
                   help="also time both engines on the path before: --cpu-heap system --optimizer-blocks none "
                        "--lag-embedding before_activation --mix matmul (child process)")
    p.add_argument("--engines-only", action="store_true", help=argparse.SUPPRESS)  # the child's table alone
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    heap_retained = configure_cpu_heap(args.cpu_heap)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device cuda: no CUDA device is available to this torch {torch.__version__}; "
                         f"run with --device cpu")
    device = torch.device(args.device)
    rounds = 1 if args.quick else 4
    print(f"federated round time: LTTD head h={args.hidden_dim} d_z={args.joint_dim} on cached features, "
          f"{args.runs_per_batch} runs x 8 targets per step, u={args.local_steps}, threads={args.threads}, "
          f"device={args.device}, cpu heap {args.cpu_heap} ({'retained' if heap_retained else 'glibc defaults'}), "
          f"optimiser blocks {args.optimizer_blocks}, lag embedding {args.lag_embedding}, mix {args.mix}")
    load = {"at_start": machine_load()}
    print_load(load["at_start"])
    peaks = measure_peaks(device, quick=args.quick)
    print_peaks(peaks)
    results = {"config": vars(args) | {"json": None}, "load": load, "peaks": peaks, "engines": [], "scaling": [],
               "mixing": []}
    rows = []
    for n in ((11, 79) if args.quick else (11, 22, 79)):
        A = ring_matrix(n)
        loop = round_seconds(make_engine("loop", n, args), A, args, rounds)
        batched = round_seconds(make_engine("batched", n, args), A, args, rounds)
        rows.append([n, loop * 1e3, batched * 1e3, loop / batched])
        results["engines"].append({"silos": n, "loop_s": loop, "batched_s": batched})
    print_table(["silos", "loop ms/round", "batched ms/round", "loop/batched"], rows)
    if args.engines_only:
        write_json(args.json, results)
        return
    if args.compare_before:
        results["before"] = compare_before(args, results["engines"])

    # the limit: FLOPs of a round against this CPU's matmul peak
    step_gflop, peak = silo_step_gflop(args), peaks["fp32_matmul_gflops"]
    rows = []
    for entry in results["engines"]:
        round_gflop = step_gflop * entry["silos"] * args.local_steps
        entry["loop_at_peak"] = peak_fraction(round_gflop * 1e9, entry["loop_s"], peaks)
        entry["batched_at_peak"] = peak_fraction(round_gflop * 1e9, entry["batched_s"], peaks)
        rows.append([entry["silos"], round_gflop, round_gflop / entry["loop_s"], round_gflop / entry["batched_s"],
                     f"{100 * entry['loop_at_peak']['fraction_of_peak']:.1f} %",
                     f"{100 * entry['batched_at_peak']['fraction_of_peak']:.1f} %",
                     entry["loop_s"] / (round_gflop / peak)])
    results["limit"] = {"silo_step_gflop": step_gflop, "matmul_gflops": peak}
    print(f"\nthe limit: {step_gflop:.3f} GFLOP per silo step (forward + backward; the mixing's FLOPs are left out); "
          f"fp32 matmul peak measured in this run: {peak:.1f} GFLOP/s at {torch.get_num_threads()} threads")
    print_table(["silos", "GFLOP/round", "loop GFLOP/s", "batched GFLOP/s", "loop of fp32 peak",
                 "batched of fp32 peak", "max loop/any-engine at matmul rate"], rows)
    for entry in results["engines"]:
        print(f"{entry['silos']} silos: loop {fraction_text(entry['loop_at_peak'])}; "
              f"batched {fraction_text(entry['batched_at_peak'])}")

    if args.small_head:  # where per-silo overhead, not FLOPs, dominates: a tiny head
        small = argparse.Namespace(**{**vars(args), "hidden_dim": 32, "joint_dim": 64})
        rows = []
        for n in ((11,) if args.quick else (11, 79)):
            A = ring_matrix(n)
            loop = round_seconds(make_engine("loop", n, small), A, small, rounds)
            batched = round_seconds(make_engine("batched", n, small), A, small, rounds)
            rows.append([n, loop * 1e3, batched * 1e3, loop / batched])
            results["small_head"] = results.get("small_head", []) + [{"silos": n, "loop_s": loop, "batched_s": batched}]
        print("\nsmall head (h=32, d_z=64): per-silo overhead dominates")
        print_table(["silos", "loop ms/round", "batched ms/round", "loop/batched"], rows)

    rows = []
    for n in ((11, 79) if args.quick else (11, 22, 79, 200, 500)):
        seconds = round_seconds(make_engine("batched", n, args), ring_matrix(n), args, max(1, rounds - 2))
        rows.append([n, seconds * 1e3, seconds * 1e3 / n, peak_rss_mb()])
        results["scaling"].append({"silos": n, "batched_s": seconds, "peak_rss_mb": peak_rss_mb()})
    print("\nbatched engine as silos grow (peak RSS is the process's high-water mark so far)")
    print_table(["silos", "ms/round", "ms/round/silo", "peak RSS MB"], rows)

    rows = []
    for n in (11, 79):
        stacked = diverged(make_engine("batched", n, args).stacked_state())
        states = [{k: v[i] for k, v in stacked.items() if v.is_floating_point()} for i in range(n)]
        A = ring_matrix(n)
        now, now_s = timed_mix(stacked, A, "auto")
        _, matmul_s = timed_mix(stacked, A, "matmul")
        start = time.perf_counter()
        slow = mixing_loop(states, A)
        looped = time.perf_counter() - start
        worst = max(float((now[k][i] - slow[i][k]).abs().max()) for i in range(n) for k in slow[i])
        rows.append([n, now_s * 1e3, matmul_s * 1e3, looped * 1e3, matmul_s / now_s, looped / now_s, worst])
        results["mixing"].append({"silos": n, "method": mix_method(A), "mix_s": now_s, "matmul_s": matmul_s,
                                  "loop_s": looped, "max_abs_diff": worst})
    print(f"\nmixing step alone, on silos that differ: `mix` as a run mixes ({mix_method(ring_matrix(79))} on the "
          "ring), `mix` as one A @ θ matmul per stacked entry (the path before), a per-parameter, per-neighbour loop")
    print_table(["silos", "mix ms", "matmul ms", "loop ms", "matmul/mix", "loop/mix", "max |diff| vs loop"], rows)
    print("  (the mixing is memory-bound, not FLOP-bound: no fraction of the matmul peak for it)")
    load["at_end"] = machine_load()
    print_load(load["at_end"], "at end")
    if args.json:
        write_json(args.json, results)


if __name__ == "__main__":
    main()
