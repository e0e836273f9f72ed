"""Frames per second of reading real data: the first read (decode + resize into the cache) versus
cached reads (the memory-mapped cache, every frame touched).

The data set is generated before timing: `--frames` JPEG frames at 320x240 (a smooth road-like
gradient plus seeded noise, quality 90) in `folder` format, episodes of 500 frames. Both reads go
through `ltfed.data.readers.read_source` with the default `ReaderConfig` (96x192) unless
`--height/--width` say otherwise; the cached read also sums every frame, so its pages are really
read. The cached timing is the median of `--repeats` reads (the OS page cache is warm by then:
this is the steady state of a second run). The load average, torch's threads and the cores are printed at
the start and the end, with a warning when the machine is oversubscribed (the decode threads count as
compute threads). JPEG decoding, resizing and page reads are not FLOP-bound: no fraction of a matmul peak.

    python benchmarks/decode_cache.py [--quick] [--frames 20000] [--workers 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from _common import NOT_FLOP_BOUND, machine_load, print_header, print_load, print_table, write_json
from ltfed.data.readers import ReaderConfig, read_source

EPISODE_FRAMES = 500


def make_dataset(root: Path, n_frames: int, seed: int) -> None:
    """`folder` layout: root/ep<k>/<j>.jpg (320x240) + steering.csv."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:240, 0:320]
    base = np.stack([rows * 0.6, 80 + cols * 0.3, 200 - rows * 0.5], axis=-1)
    for start in range(0, n_frames, EPISODE_FRAMES):
        folder = root / f"ep{start // EPISODE_FRAMES:03d}"
        folder.mkdir(parents=True)
        lines = [["frame", "steering"]]
        for j in range(min(EPISODE_FRAMES, n_frames - start)):
            image = np.clip(base + rng.normal(0, 12, size=base.shape) + 40 * np.sin(j / 20), 0, 255).astype(np.uint8)
            Image.fromarray(image).save(folder / f"{j:05d}.jpg", quality=90)
            lines.append([f"{j:05d}.jpg", f"{0.2 * np.sin(j / 30):.5f}"])
        with open(folder / "steering.csv", "w", newline="") as handle:
            csv.writer(handle).writerows(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2000 frames unless --frames says otherwise")
    p.add_argument("--frames", type=int, default=None, help="JPEG frames to generate (default 20000; --quick 2000)")
    p.add_argument("--workers", type=int, default=0, help="decode threads (0: min(8, CPU count))")
    p.add_argument("--height", type=int, default=ReaderConfig.image_height)
    p.add_argument("--width", type=int, default=ReaderConfig.image_width)
    p.add_argument("--repeats", type=int, default=3, help="cached reads timed (the median is reported)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dir", type=Path, default=None, help="work folder (default: a temporary one, removed after)")
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    args = p.parse_args()
    args.frames = args.frames or (2000 if args.quick else 20_000)
    if args.frames < 1 or args.repeats < 1:
        raise SystemExit("--frames and --repeats must be >= 1")

    work = args.dir or Path(tempfile.mkdtemp(prefix="ltfed-decode-bench-"))
    data, cache = work / "data", work / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    config = ReaderConfig(image_height=args.height, image_width=args.width, workers=args.workers)
    info = {"frames": args.frames, "source": "320x240 JPEG q90", "target": f"{args.height}x{args.width}",
            "workers": config.decode_workers, "cpu_count": os.cpu_count(),
            "load_at_start": machine_load(config.decode_workers)}
    print_header("decode cache: first read (decode + resize + cache) vs cached reads", info)
    try:
        started = time.perf_counter()
        if not (data / "ep000" / "steering.csv").is_file():
            make_dataset(data, args.frames, args.seed)
        generate_s = time.perf_counter() - started
        source = f"folder:{data}"

        started = time.perf_counter()
        recording, report = read_source(source, config, cache)
        checksum = int(recording.frames.sum(dtype=np.uint64))
        first_s = time.perf_counter() - started
        assert report.decoded == recording.n_frames

        cached = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            recording, report = read_source(source, config, cache)
            again = int(recording.frames.sum(dtype=np.uint64))
            cached.append(time.perf_counter() - started)
            assert report.decoded == 0 and again == checksum
        cached_s = float(np.median(cached))
        n = recording.n_frames
        rows = [["first read (decode)", first_s, n / first_s], ["cached read (median)", cached_s, n / cached_s]]
        print(f"generated {n} frames in {generate_s:.1f} s (not timed below)")
        print_table(["read", "seconds", "frames/s"], rows)
        print(f"cached / first: {first_s / cached_s:.1f}x frames/s; cache {report.cache} "
              f"({recording.frames.nbytes / 2**20:.0f} MiB)")
        print(f"decode and cached reads: {NOT_FLOP_BOUND} (JPEG decoding, resizing, page reads)")
        info["load_at_end"] = machine_load(config.decode_workers)
        print_load(info["load_at_end"], "at end")
        write_json(args.json, {"info": info, "first_s": first_s, "cached_s": cached, "first_fps": n / first_s,
                               "cached_fps": n / cached_s, "ratio": first_s / cached_s})
    finally:
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
