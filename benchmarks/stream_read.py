"""A long ROS 2 bag through `ltfed data inspect`'s read: frames per second and peak memory against its length.

For each size a ROS 2 bag (MCAP storage) is written before timing: a camera topic of `sensor_msgs/Image` rgb8
frames at 15 Hz (a few hundred distinct seeded frames, cycled) and an AckermannDriveStamped steering topic at
50 Hz. Each read runs in its own process (`read_source`, as `ltfed data inspect` and `ltfed train` read): the
listing pass (timestamps from the raw messages, the steering deserialised), the synchronisation, then the kept
frames streamed from the bag into the memory-mapped frame cache, chunk by chunk; a second read of the same
bag opens the cache. Each child reports its wall time and its peak resident memory (ru_maxrss): flat memory
means the peak does not grow with the bag. Nothing is asserted.

    python benchmarks/stream_read.py [--quick] [--sizes 10000,100000] [--height 48 --width 96] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import NOT_FLOP_BOUND, machine_load, print_load, print_table, write_json

CHILD = """
import json, resource, sys, time
from ltfed.data.readers import ReaderConfig, read_source
path, cache, height, width = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
started = time.perf_counter()
recording, report = read_source(f"rosbag:{path}", ReaderConfig(image_height=height, image_width=width), cache)
checksum = int(recording.frames[::997].sum())  # the cache's pages are really read
print(json.dumps({"seconds": time.perf_counter() - started, "frames": recording.n_frames, "decoded": report.decoded,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "checksum": checksum}))
"""


def write_bag(path: Path, n_frames: int, height: int, width: int, seed: int) -> float:
    """The bag of the module docstring at `path`; returns its size in MB."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ltfed.data.readers.rosbag import typestore

    store = typestore()
    image, header, stamp = (store.types[k] for k in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                     "builtin_interfaces/msg/Time"))
    drive, stamped = store.types["ackermann_msgs/msg/AckermannDrive"], store.types[
        "ackermann_msgs/msg/AckermannDriveStamped"]
    rng = np.random.default_rng(seed)
    distinct = rng.integers(0, 256, size=(256, height, width, 3), dtype=np.uint8)
    t0 = 1_700_000_000 * 10**9
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        camera = writer.add_connection("/camera/image", image.__msgtype__, typestore=store)
        steering = writer.add_connection("/drive", stamped.__msgtype__, typestore=store)
        steer_every = 50 / 15
        next_steer = 0.0
        for i in range(n_frames):
            ns = t0 + round(i * 1e9 / 15)
            while next_steer <= i:  # the 50 Hz steering messages up to this frame
                steer_ns = t0 + round(next_steer * 1e9 / 15)
                message = stamped(header=header(stamp=stamp(sec=steer_ns // 10**9, nanosec=steer_ns % 10**9),
                                                frame_id=""),
                                  drive=drive(steering_angle=0.2 * np.sin(next_steer / 40), steering_angle_velocity=0,
                                              speed=5.0, acceleration=0, jerk=0))
                writer.write(steering, steer_ns, store.serialize_cdr(message, stamped.__msgtype__))
                next_steer += 1 / steer_every
            message = image(header=header(stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="cam"),
                            height=height, width=width, encoding="rgb8", is_bigendian=0, step=3 * width,
                            data=distinct[i % len(distinct)].reshape(-1))
            writer.write(camera, ns, store.serialize_cdr(message, image.__msgtype__))
    return sum(f.stat().st_size for f in path.iterdir()) / 1e6


def read_in_child(path: Path, cache: Path, height: int, width: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), str(cache), str(height), str(width)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="sizes 2000,20000 unless --sizes says otherwise")
    p.add_argument("--sizes", default=None, help="comma-separated frame counts (default 10000,100000)")
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    sizes = [int(s) for s in (args.sizes or ("2000,20000" if args.quick else "10000,100000")).split(",")]
    load = machine_load()
    print(f"stream read: ROS 2 bags (MCAP) of {sizes} frames, {args.height}x{args.width} rgb8 at 15 Hz, steering "
          f"at 50 Hz; read and cached at the same size ({NOT_FLOP_BOUND})")
    print_load(load)
    rows = []
    work = Path(tempfile.mkdtemp(prefix="ltfed-stream-read-"))
    try:
        for n in sizes:
            bag, cache = work / f"bag{n}", work / f"cache{n}"
            started = time.perf_counter()
            megabytes = write_bag(bag, n, args.height, args.width, args.seed)
            written = time.perf_counter() - started
            first = read_in_child(bag, cache, args.height, args.width)
            cached = read_in_child(bag, cache, args.height, args.width)
            rows.append({"frames": n, "bag_mb": megabytes, "write_s": written, "first_read_s": first["seconds"],
                         "first_read_frames_per_s": first["frames"] / first["seconds"],
                         "first_read_peak_rss_mb": first["peak_rss_mb"], "cached_read_s": cached["seconds"],
                         "cached_read_peak_rss_mb": cached["peak_rss_mb"], "decoded": first["decoded"]})
            shutil.rmtree(bag)
            shutil.rmtree(cache)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print_table(["frames", "bag MB", "first read s", "frames/s", "peak RSS MB", "cached read s",
                 "cached peak RSS MB"],
                [[f"{r['frames']:,}", f"{r['bag_mb']:.0f}", f"{r['first_read_s']:.1f}",
                  f"{r['first_read_frames_per_s']:,.0f}", f"{r['first_read_peak_rss_mb']:.0f}",
                  f"{r['cached_read_s']:.2f}", f"{r['cached_read_peak_rss_mb']:.0f}"] for r in rows])
    if len(rows) > 1:
        growth = rows[-1]["first_read_peak_rss_mb"] / rows[0]["first_read_peak_rss_mb"]
        print(f"ratio peak RSS {rows[-1]['frames']:,} / {rows[0]['frames']:,} frames: {growth:.2f}x for "
              f"{rows[-1]['frames'] / rows[0]['frames']:.0f}x the frames ({rows[-1]['bag_mb'] / 1e3:.1f} GB bag)")
    end = machine_load()
    print_load(end, "at end")
    write_json(args.json, {"sizes": sizes, "height": args.height, "width": args.width, "rows": rows,
                           "load_at_start": load, "load_at_end": end})


if __name__ == "__main__":
    main()
