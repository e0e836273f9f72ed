"""Small datasets in every real-data format, written with PIL into a test's tmp_path.

Frame j of episode k is a uniform image whose red channel is `red(j)` and green channel
`green(k)`, and its steering is `angle(k, j)`: a test can check that frames, steering and order
stay aligned after reading. `one_line_error` is the check every bad-input test makes of a message.
"""

from __future__ import annotations

import csv
import datetime as dt
import itertools
from pathlib import Path

import numpy as np
from PIL import Image

SOURCE_SIZE = (40, 30)  # (width, height) of the generated source images
TINY_READER = ["--set", "data.reader.image_height=16", "--set", "data.reader.image_width=32"]


def red(j: int) -> int:
    return 20 + 5 * (j % 40)


def green(k: int) -> int:
    return (40 * k + 30) % 256


def angle(k: int, j: int) -> float:
    return round(0.01 * j - 0.1 * k, 6)


def one_line_error(excinfo, *needles: str) -> str:
    """The message of a raised error, checked to be one line holding every needle."""
    message = str(excinfo.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, (needle, message)
    return message


def write_image(path: Path, k: int, j: int, *, size: tuple[int, int] = SOURCE_SIZE, mode: str = "RGB") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.new("RGB", size, (red(j), green(k), 128))
    if mode != "RGB":
        image = image.convert(mode)
    image.save(path, quality=95) if path.suffix == ".jpg" else image.save(path)
    return path


def folder_dataset(root: Path, *, episodes: int = 3, frames: int = 12, suffix: str = ".png",
                   timestamps: bool = False, conditions: list[str] | None = None) -> Path:
    """root/ep<k>/f_<j>.png + steering.csv (frame,steering[,timestamp]) [+ meta.json]."""
    for k in range(episodes):
        folder = root / f"ep{k}"
        rows = []
        for j in range(frames):
            name = f"f_{j:03d}{suffix}"
            write_image(folder / name, k, j)
            rows.append([name, angle(k, j)] + ([round(0.1 * j, 3)] if timestamps else []))
        with open(folder / "steering.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["frame", "steering"] + (["timestamp"] if timestamps else []))
            writer.writerows(rows)
        if conditions:
            (folder / "meta.json").write_text(f'{{"condition": "{conditions[k % len(conditions)]}"}}')
    return root


def rewrite_csv(folder: Path, edit) -> None:
    """Apply edit(rows) to an episode's steering.csv rows (header excluded)."""
    with open(folder / "steering.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    body = edit(body)
    with open(folder / "steering.csv", "w", newline="") as handle:
        csv.writer(handle).writerows([header, *body])


def write_npz(path: Path, names: list[str], truths, **extra) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, file_names=np.asarray(names), ground_truths=np.asarray(truths, dtype=np.float32), **extra)


def split_dataset(root: Path, *, network: str = "carla", silos: int = 3, seqs_per_silo: int = 2,
                  test_seqs: int = 2, frames: int = 10) -> Path:
    """root/images/seq<k>/<j>.jpg and root/<network>_iros2025/{train/<s>.npz, train/train.npz, test/test.npz}."""
    net = root / f"{network}_iros2025"
    sequence_ids = itertools.count()  # k, in order, over the silos then the test set

    def sequences(count: int) -> tuple[list[str], list[float]]:
        """`count` new sequences of `frames` images: their file names and steering angles."""
        names, truths = [], []
        for _ in range(count):
            k = next(sequence_ids)
            seq = [f"images/seq{k}/{j:05d}.jpg" for j in range(frames)]
            for j, name in enumerate(seq):
                write_image(root / name, k, j, size=SOURCE_SIZE)
            names += seq
            truths += [angle(k, j) for j in range(frames)]
        return names, truths

    all_names, all_truths = [], []
    for s in range(silos):
        names, truths = sequences(seqs_per_silo)
        write_npz(net / "train" / f"{s}.npz", names[::-1], truths[::-1])  # the reader sorts by name
        all_names += names
        all_truths += truths
    write_npz(net / "train" / "train.npz", all_names, all_truths)
    names, truths = sequences(test_seqs)
    write_npz(net / "test" / "test.npz", names, truths)
    return net


def interpolated_dataset(root: Path, *, drives: int = 2, frames: int = 12, gap_at: int | None = None) -> Path:
    """root/HMB_<d>/{center,left,right}/<ns>.jpg + interpolated.csv at 20 Hz (a 10 s gap before frame gap_at)."""
    for d in range(drives):
        folder = root / f"HMB_{d}"
        rows = []
        t0 = 1_479_425_441_000_000_000 + d * 10 ** 12
        for j in range(frames):
            ts = t0 + j * 50_000_000 + (10 * 10 ** 9 if gap_at is not None and j >= gap_at else 0)
            for camera in ("left", "center", "right"):
                name = f"{camera}/{ts}.jpg"
                write_image(folder / name, d, j)
                rows.append([len(rows), ts, 40, 30, f"{camera}_camera", name, angle(d, j), 0.0, 10.0, 0, 0, 0])
        rows.sort(key=lambda r: (r[1], r[4]))
        with open(folder / "interpolated.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["index", "timestamp", "width", "height", "frame_id", "filename", "angle", "torque",
                             "speed", "lat", "long", "alt"])
            writer.writerows(rows[::-1])  # out of order: the reader sorts by timestamp
    return root


def driving_log_dataset(root: Path, *, frames: int = 12, header: bool = False, absolute: bool = True) -> Path:
    """root/sim/IMG/{center,left,right}_<time>.jpg + driving_log.csv (paths from another machine)."""
    folder = root / "sim"
    start = dt.datetime(2016, 12, 1, 13, 30, 48)
    rows = []
    for j in range(frames):
        stamp = (start + dt.timedelta(milliseconds=100 * j)).strftime("%Y_%m_%d_%H_%M_%S_") + f"{(100 * j) % 1000:03d}"
        cells = []
        for camera in ("center", "left", "right"):
            name = f"{camera}_{stamp}.jpg"
            write_image(folder / "IMG" / name, 0, j)
            cells.append(f"C:\\Users\\someone\\Desktop\\IMG\\{name}" if absolute else f"IMG/{name}")
        rows.append(cells + [angle(0, j) * 2, 0.5, 0.0, 20.0])
    with open(folder / "driving_log.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        if header:
            writer.writerow(["center", "left", "right", "steering", "throttle", "brake", "speed"])
        writer.writerows(rows)
    return root


def dronet_dataset(root: Path, *, experiments: int = 3, frames: int = 10, collision: bool = True) -> Path:
    """root/<exp>/images/frame_<j>.jpg + sync_steering.txt (a header line, then angle,torque,...)."""
    for k in range(experiments):
        folder = root / f"exp_{k}"
        for j in range(frames):
            write_image(folder / "images" / f"frame_{j:05d}.jpg", k, j)
        lines = ["# angle,torque,speed,lat,long,alt"] + [f"{angle(k, j)},0.0,5.0,0,0,0" for j in range(frames)]
        (folder / "sync_steering.txt").write_text("\n".join(lines) + "\n")
    if collision:
        folder = root / "collision_0"
        for j in range(3):
            write_image(folder / "images" / f"frame_{j:05d}.jpg", 9, j)
        (folder / "labels.txt").write_text("0\n1\n0\n")
    return root
