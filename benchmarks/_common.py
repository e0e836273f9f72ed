"""Shared helpers of the benchmark scripts: arguments, device setup, timing, tables, JSON, and the
benchmarks' hygiene: the machine's load and thread counts (with a warning when oversubscribed), the
FLOPs of a measured operation and the matmul peak it is compared against, measured in the same run.

Nothing here asserts a timing: the scripts report numbers and ratios measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import replace
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.flop_counter import FlopCounterMode, flop_registry

from ltfed.data.recording import DrivingRecording
from ltfed.devices import CPU_HEAPS, configure_cpu_heap
from ltfed.io import write_json as atomic_write_json
from ltfed.models import ModelConfig, build
from ltfed.models.backbones import BACKBONES, BackboneConfig
from ltfed.models.lttd import LAG_EMBEDDINGS, LTTDConfig
from ltfed.models.steering import SteeringModel

HISTORY_LEN = 5
DEFAULT_BACKBONE, DEFAULT_HEIGHT, DEFAULT_WIDTH = "compact_cnn", 48, 96

# The authors' released configuration of LTTD (`--reference-config`): a frozen MobileNetV2 (width 1.0) at
# 224x224, fusion h = 512, R = 32, d_z = 1024, 2 glimpses, at history 2 and 10. What it does not name keeps
# ltfed's defaults (the backbone's token width 64, the fusion's token layouts and its highway).
REFERENCE_CONFIG: dict[str, Any] = {
    "backbone": "mobilenet_v2", "mobilenet_width_mult": 1.0, "image": [224, 224], "frozen_backbone": True,
    "hidden_dim": 512, "slices": 32, "joint_dim": 1024, "glimpses": 2, "history_lens": [2, 10],
}


# --------------------------------------------------------------------------- arguments and setup


def parser(description: str) -> argparse.ArgumentParser:
    """The arguments both scripts take; parse them with `parse_args`, which resolves `--reference-config`."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="fewer iterations (well under a minute)")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--backbone", choices=sorted(BACKBONES), default=None, help=f"default {DEFAULT_BACKBONE}")
    p.add_argument("--height", type=int, default=None, help=f"image rows (default {DEFAULT_HEIGHT})")
    p.add_argument("--width", type=int, default=None, help=f"image columns (default {DEFAULT_WIDTH})")
    p.add_argument("--history-len", default=None,
                   help=f"comma-separated history lengths, one run each (default {HISTORY_LEN}; "
                        f"with --reference-config {','.join(map(str, REFERENCE_CONFIG['history_lens']))})")
    p.add_argument("--reference-config", action="store_true",
                   help="the authors' released LTTD: frozen MobileNetV2 at 224x224, h 512, R 32, d_z 1024, "
                        "2 glimpses, history 2 and 10 (sets --backbone, --height, --width)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lag-embedding", choices=LAG_EMBEDDINGS, default=None,
                   help=f"model.fusion.lag_embedding (default: the library's, {LTTDConfig().lag_embedding}: each "
                        "history frame projected once per run; before_activation: in every slot)")
    p.add_argument("--cpu-heap", choices=CPU_HEAPS, default="retain",
                   help="runtime.cpu_heap for this process (default retain, as `ltfed train` runs; system: glibc's "
                        "defaults)")
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    return p


def parse_args(p: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """Parse, then resolve the model: `args.history_lens` (list of int), `args.fusion` (LTTDConfig),
    `args.frozen_backbone` and `args.reference` (REFERENCE_CONFIG or None) are added; `--reference-config`
    sets the backbone and the image size, and is refused together with --backbone, --height or --width."""
    args = p.parse_args(argv)
    if args.reference_config:
        given = [f"--{k}" for k in ("backbone", "height", "width") if getattr(args, k) is not None]
        if given:
            p.error(f"--reference-config sets the backbone and the image size: drop {', '.join(given)}")
        args.backbone = REFERENCE_CONFIG["backbone"]
        args.height, args.width = REFERENCE_CONFIG["image"]
        args.fusion = LTTDConfig(**{k: REFERENCE_CONFIG[k] for k in ("hidden_dim", "slices", "joint_dim",
                                                                     "glimpses")})
        args.frozen_backbone, args.reference = True, dict(REFERENCE_CONFIG)
        default_lens = REFERENCE_CONFIG["history_lens"]
    else:
        args.backbone = args.backbone or DEFAULT_BACKBONE
        args.height = args.height or DEFAULT_HEIGHT
        args.width = args.width or DEFAULT_WIDTH
        args.fusion, args.frozen_backbone, args.reference = LTTDConfig(), False, None
        default_lens = [HISTORY_LEN]
    if args.lag_embedding is not None:
        args.fusion = replace(args.fusion, lag_embedding=args.lag_embedding)
    try:
        args.history_lens = ([int(h) for h in args.history_len.split(",")] if args.history_len is not None
                             else list(default_lens))
    except ValueError:
        p.error(f"--history-len: comma-separated integers, got {args.history_len!r}")
    if not args.history_lens or min(args.history_lens) < 1:
        p.error(f"--history-len: every length must be >= 1, got {args.history_len!r}")
    return args


def setup(args: argparse.Namespace) -> torch.device:
    """Threads, seeds, the CPU heap (`--cpu-heap`) and the device; exits with a clear message if CUDA is asked
    for but absent."""
    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.heap_retained = configure_cpu_heap(args.cpu_heap)  # process-wide, as a run sets it
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device cuda: no CUDA device is available to this torch {torch.__version__} "
                         f"(built with CUDA {torch.version.cuda}); run with --device cpu")
    return torch.device(args.device)


def model_config(args: argparse.Namespace, history_len: int = HISTORY_LEN, *, frozen: bool = False) -> ModelConfig:
    """The LTTD ModelConfig of these arguments at `history_len` (frozen backbone if asked or if the
    configuration says so: `--reference-config`)."""
    backbone = BackboneConfig(name=args.backbone, image_height=args.height, image_width=args.width,
                              frozen=frozen or getattr(args, "frozen_backbone", False))
    return ModelConfig(name="lttd", history_len=history_len, backbone=backbone,
                       fusion=getattr(args, "fusion", None) or LTTDConfig())


def config_label(args: argparse.Namespace, history_len: int) -> str:
    """One line naming the measured configuration, e.g. "reference config (frozen MobileNetV2 224x224, h 512,
    R 32, d_z 1024, 2 glimpses), history_len 10"."""
    f = getattr(args, "fusion", None) or LTTDConfig()
    fusion = f"h {f.hidden_dim}, R {f.slices}, d_z {f.joint_dim}, {f.glimpses} glimpses"
    if f.lag_embedding != LTTDConfig().lag_embedding:
        fusion += f", lag {f.lag_embedding.replace('_', ' ')}"
    if getattr(args, "reference", None):
        return f"reference config (frozen MobileNetV2 {args.height}x{args.width}, {fusion}), history_len {history_len}"
    return f"{args.backbone} {args.height}x{args.width}, {fusion}, history_len {history_len}"


def build_lttd(args: argparse.Namespace, device: torch.device, *, frozen: bool = False,
               history_len: int = HISTORY_LEN) -> SteeringModel:
    """The LTTD model of `model_config(args, history_len)` with the chosen backbone and image size, seeded."""
    torch.manual_seed(args.seed)
    model = build(model_config(args, history_len, frozen=frozen))
    # non-trivial statistics so that standardisation is exercised (and must agree between code paths)
    model.set_steering_statistics(0.01, 0.1)
    return model.to(device)


def random_feature_silos(n: int, frames: int, seed: int, *, n_tokens: int = 19,
                         dim: int = 64) -> tuple[list[DrivingRecording], list[np.ndarray]]:
    """`n` silos of 2 episodes x frames/2 with seeded steering, and their cached "features"
    (frames, n_tokens, dim) float32: random tokens with the compact CNN's shape (19 x 64)."""
    rng = np.random.default_rng(seed)
    recordings, features = [], []
    for s in range(n):
        recordings.append(DrivingRecording(frames=np.zeros((frames, 16, 32, 3), dtype=np.uint8),
                                           steering_rad=(0.1 * rng.standard_normal(frames)).astype(np.float32),
                                           episode=np.repeat(np.arange(2), frames // 2), name=f"silo{s}"))
        features.append(rng.standard_normal((frames, n_tokens, dim)).astype(np.float32))
    return recordings, features


def random_frames(n: int, height: int, width: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded uint8 frames (n, height, width, 3) and steering angles (n,) float32 in radians."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    steering = (0.1 * rng.standard_normal(n)).astype(np.float32)
    return frames, steering


# --------------------------------------------------------------------------- timing


def run_child(script: str | Path, argv: list[str]) -> dict:
    """Run benchmark `script` in a child process (a process-wide setting such as the heap must differ from this
    one's) with `argv` plus `--json <temporary file>`, its stdout silenced, and return the JSON it wrote."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "child.json"
        subprocess.run([sys.executable, str(Path(script).resolve()), *argv, "--json", str(out)], check=True,
                       stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device) -> tuple[object, float]:
    """(fn(), seconds it took), the device synchronised before and after."""
    synchronize(device)
    start = time.perf_counter()
    result = fn()
    synchronize(device)
    return result, time.perf_counter() - start


def time_steps(fn: Callable[[int], object], *, warmup: int, iterations: int, device: torch.device) -> list[float]:
    """Seconds of each call fn(i), i = warmup .. warmup + iterations - 1, after untimed fn(0 .. warmup - 1)."""
    for i in range(warmup):
        fn(i)
    return [timed(lambda: fn(i), device)[1] for i in range(warmup, warmup + iterations)]


def percentile_ms(seconds: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(seconds), q) * 1e3)


# --------------------------------------------------------------------------- load, FLOPs and the peak


def cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one, else the CPU count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def machine_load(threads: int | None = None) -> dict[str, Any]:
    """The load average, torch's intra-op threads, the cores, and whether the machine is oversubscribed.

    threads: how many compute threads the benchmark runs at once (default: torch's intra-op count; a benchmark
    running several processes passes their total). Oversubscribed: the 1-minute load average above the cores,
    or more threads than cores; `warning` then says so in one line, else it is None."""
    n_cores, intra_op = cores(), torch.get_num_threads()
    threads = intra_op if threads is None else threads
    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    reasons = []
    if load is not None and load[0] > n_cores:
        reasons.append(f"load average {load[0]:.2f} > {n_cores} cores")
    if threads > n_cores:
        reasons.append(f"{threads} compute threads > {n_cores} cores")
    warning = ("WARNING: oversubscribed (" + "; ".join(reasons) + "): timings are slowed by contention (fewer "
               "threads suffer less); compare only ratios measured in the same run") if reasons else None
    return {"loadavg_1_5_15": load, "torch_threads": intra_op, "torch_interop_threads": torch.get_num_interop_threads(),
            "compute_threads": threads, "cpu_count": os.cpu_count(), "cores": n_cores,
            "oversubscribed": bool(reasons), "warning": warning}


def print_load(load: dict[str, Any], when: str = "at start") -> None:
    """One line of `machine_load`'s numbers, and its warning line when there is one."""
    print(f"  load {when}: load average {load['loadavg_1_5_15']}, {load['torch_threads']} torch threads "
          f"({load['compute_threads']} compute threads in all), {load['cores']} cores (cpu_count {load['cpu_count']})")
    if load["warning"]:
        print(f"  {load['warning']}")


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of one call fn() as `torch.utils.flop_counter` counts them (matmuls, convolutions, attention; not
    element-wise work). Call it outside the timed loop: the call runs for real (an optimiser step would step)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 matmuls have hardware behind them: AMX or AVX512-BF16 on the CPU, bf16 support on a GPU."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None)
    if amx is not None and amx():
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(flag in flags.split() for flag in ("avx512_bf16", "amx_bf16"))


def matmul_peak_gflops(device: torch.device, dtype: torch.dtype = torch.float32, *, size: int = 1536,
                       best_of: int = 6) -> float:
    """This device's matmul rate (GFLOP/s) in `dtype` at the current thread count: the best of `best_of` timed
    (size x size) @ (size x size) products after one untimed one (the best run is the least disturbed)."""
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    a @ b
    best = min(timed(lambda: a @ b, device)[1] for _ in range(best_of))
    return 2 * size**3 / best / 1e9


def measure_peaks(device: torch.device, *, quick: bool = False) -> dict[str, Any]:
    """The fp32 matmul peak and the bf16 one (with whether this hardware has fast bf16), at this thread count."""
    best_of = 3 if quick else 6
    fp32 = matmul_peak_gflops(device, torch.float32, best_of=best_of)
    bf16 = matmul_peak_gflops(device, torch.bfloat16, best_of=best_of)
    return {"fp32_matmul_gflops": fp32, "bf16_matmul_gflops": bf16, "bf16_fast": bf16_is_fast(device),
            "threads": torch.get_num_threads(), "matmul": "1536 x 1536 @ 1536 x 1536, best of " + str(best_of)}


def print_peaks(peaks: dict[str, Any]) -> None:
    fp32, bf16 = peaks["fp32_matmul_gflops"], peaks["bf16_matmul_gflops"]
    fast = "fast bf16 hardware (AMX / AVX512-BF16 / bf16 GPU)" if peaks["bf16_fast"] else \
        "no fast bf16 hardware reported: bf16 is emulated"
    print(f"  matmul peak ({peaks['matmul']}, {peaks['threads']} threads): fp32 {fp32:,.1f} GFLOP/s; "
          f"bf16 {bf16:,.1f} GFLOP/s ({bf16 / fp32:.2f}x fp32; {fast})")


def peak_fraction(flops: float, seconds: float, peaks: dict[str, Any], dtype: str = "fp32") -> dict[str, float]:
    """{"gflops": achieved GFLOP/s, "peak_gflops", "fraction_of_peak"} of `flops` done in `seconds`."""
    peak = peaks[f"{dtype}_matmul_gflops"]
    gflops = flops / seconds / 1e9
    return {"gflops": gflops, "peak_gflops": peak, "fraction_of_peak": gflops / peak, "peak_dtype": dtype}


def fraction_text(fraction: dict[str, float]) -> str:
    """"X GFLOP/s = Y % of the measured fp32 matmul peak (Z GFLOP/s)"."""
    return (f"{fraction['gflops']:,.1f} GFLOP/s = {100 * fraction['fraction_of_peak']:.1f} % of the measured "
            f"{fraction['peak_dtype']} matmul peak ({fraction['peak_gflops']:,.1f} GFLOP/s)")


def copy_bandwidth_gbs(device: torch.device, *, megabytes: int = 256, best_of: int = 5) -> float:
    """Memory bandwidth in GB/s of copying a `megabytes` fp32 tensor into another (bytes read + written over
    the best time), at this thread count: what an element-wise pass over tensors larger than the caches gets."""
    source = torch.ones(megabytes * 2**20 // 4, device=device)
    target = torch.empty_like(source)
    target.copy_(source)  # the first touch of target's pages is not timed
    best = min(timed(lambda: target.copy_(source), device)[1] for _ in range(best_of))
    return 2 * source.numel() * source.element_size() / best / 1e9


class OpTimes(TorchDispatchMode):
    """Every aten op run under it (on the physical tensors: under `torch.func.vmap` the silos' batched ops),
    timed by wall clock (the device synchronised around each op), with its FLOPs (`torch.utils.flop_counter`'s
    registry: matrix products and convolutions) and the bytes of its tensor inputs and outputs (views and other
    aliasing ops move none): `rows[(op, shapes)] = {"calls", "seconds", "flops", "bytes"}`.

    Unlike torch.profiler's self time, which misattributes work under vmap on the CPU, the sum of these times
    is the step's time less this mode's own overhead (a few %)."""

    def __init__(self, device: torch.device) -> None:
        super().__init__()
        self.device = device
        self.rows: dict[tuple[str, tuple], dict[str, float]] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        synchronize(self.device)
        start = time.perf_counter()
        out = func(*args, **kwargs)
        synchronize(self.device)
        seconds = time.perf_counter() - start
        inputs = [a for a in tree_leaves((args, kwargs)) if isinstance(a, torch.Tensor)]
        key = (str(func.overloadpacket), tuple(tuple(t.shape) for t in inputs[:3]))
        row = self.rows.setdefault(key, {"calls": 0, "seconds": 0.0, "flops": 0, "bytes": 0})
        row["calls"] += 1
        row["seconds"] += seconds
        if func.overloadpacket in flop_registry:
            row["flops"] += flop_registry[func.overloadpacket](*args, **kwargs, out_val=out)
        if not func.is_view:
            outputs = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor)]
            row["bytes"] += sum(t.numel() * t.element_size() for t in inputs + outputs)
        return out


def op_roofline_seconds(row: dict[str, float], peak_gflops: float, bandwidth_gbs: float) -> float:
    """An op's `row` (`OpTimes`) on a roofline: its FLOPs at the matmul peak or its bytes at the copy bandwidth,
    whichever takes longer. A lower bound for an op whose tensors come from memory; not for one whose tensors
    stay in the caches (the stacked optimisers' cache-sized blocks, `mix`'s column blocks), which may beat it."""
    return max(row["flops"] / (peak_gflops * 1e9), row["bytes"] / (bandwidth_gbs * 1e9))


NOT_FLOP_BOUND = "not FLOP-bound: no fraction of the matmul peak is reported"


# --------------------------------------------------------------------------- reporting


def machine_info(args: argparse.Namespace, device: torch.device) -> dict:
    info = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "load_at_start": machine_load(),
        "device": str(device),
        "backbone": args.backbone,
        "image": [args.height, args.width],
        "history_len": getattr(args, "history_lens", [HISTORY_LEN]),
        "fusion": {k: getattr(getattr(args, "fusion", None) or LTTDConfig(), k)
                   for k in ("hidden_dim", "slices", "joint_dim", "glimpses")},
        "frozen_backbone": getattr(args, "frozen_backbone", False),
        "reference_config": getattr(args, "reference", None),
        "quick": args.quick,
        "seed": args.seed,
        "cpu_heap": f"{args.cpu_heap} ({'retained' if getattr(args, 'heap_retained', False) else 'glibc defaults'})",
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def print_header(title: str, info: dict) -> None:
    """The title, the run's settings, and its load at the start (with the oversubscription warning)."""
    print(title)
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items() if not k.startswith("load_")))
    if "load_at_start" in info:
        print_load(info["load_at_start"])


def print_table(headers: list[str], rows: list[list[object]]) -> None:
    """A plain left-aligned text table; floats printed with 2 decimals (or 3 significant digits when small)."""
    def cell(value: object) -> str:
        if isinstance(value, float):
            return f"{value:.3g}" if abs(value) < 1 else f"{value:,.2f}"
        return str(value)

    text = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in text)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    print("  ".join("-" * w for w in widths))
    for row in text:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def write_json(path: Path | None, payload: dict) -> None:
    """`payload` to `path` (atomically: `ltfed.io.write_json`), if given."""
    if path is not None:
        atomic_write_json(path, payload)
        print(f"wrote {path}")
