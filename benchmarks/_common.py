"""Shared helpers of the benchmark scripts: arguments, device setup, timing, tables, JSON.

Nothing here asserts a timing: the scripts report numbers and ratios measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ltfed.data.recording import DrivingRecording
from ltfed.models import ModelConfig, build
from ltfed.models.backbones import BACKBONES, BackboneConfig
from ltfed.models.steering import SteeringModel

HISTORY_LEN = 5


# --------------------------------------------------------------------------- arguments and setup


def parser(description: str) -> argparse.ArgumentParser:
    """The arguments both scripts take."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="fewer iterations (well under a minute)")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--backbone", choices=sorted(BACKBONES), default="compact_cnn")
    p.add_argument("--height", type=int, default=48, help="image rows (default 48)")
    p.add_argument("--width", type=int, default=96, help="image columns (default 96)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    return p


def setup(args: argparse.Namespace) -> torch.device:
    """Threads, seeds and the device; exits with a clear message if CUDA is asked for but absent."""
    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device cuda: no CUDA device is available to this torch {torch.__version__} "
                         f"(built with CUDA {torch.version.cuda}); run with --device cpu")
    return torch.device(args.device)


def build_lttd(args: argparse.Namespace, device: torch.device, *, frozen: bool = False) -> SteeringModel:
    """The default LTTD model (history_len 5) with the chosen backbone and image size, seeded."""
    torch.manual_seed(args.seed)
    backbone = BackboneConfig(name=args.backbone, image_height=args.height, image_width=args.width, frozen=frozen)
    model = build(ModelConfig(name="lttd", history_len=HISTORY_LEN, backbone=backbone))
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


# --------------------------------------------------------------------------- reporting


def machine_info(args: argparse.Namespace, device: torch.device) -> dict:
    info = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "device": str(device),
        "backbone": args.backbone,
        "image": [args.height, args.width],
        "history_len": HISTORY_LEN,
        "quick": args.quick,
        "seed": args.seed,
    }
    if hasattr(os, "getloadavg"):
        info["loadavg_at_start"] = [round(x, 2) for x in os.getloadavg()]
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def print_header(title: str, info: dict) -> None:
    print(title)
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items()))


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
    if path is not None:
        path.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"wrote {path}")
