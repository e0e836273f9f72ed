"""What every reader shares: its config, the listing it returns, file-name ordering and gap detection.

A reader turns a path into a `Listing`: episodes (continuous sequences) of image files with one
steering angle each, plus per-frame problems it found (`EpisodeSpec.bad`). The generic part
(`ltfed.data.readers.read_source`) then applies the bad-frame policy, decodes through the cache
and builds the `DrivingRecording`.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ltfed.errors import ConfigError, DataError

BAD_FRAME_POLICIES = ("error", "skip")
UDACITY_CAMERAS = ("center", "left", "right")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass(frozen=True)
class ReaderConfig:
    """How real recordings are read (`data.reader` in a run config).

    image_height/width: every frame is resized to this (default 96x192: 2:1 like a road crop of a
    4:3 camera, divisible by 32 so every backbone's patch grid and strides fit, and 1/3 of
    the pixels of a 160x320 crop, so 20 000 frames cache in 1.1 GB).
    crop: (top, bottom, left, right) pixels cut from the source image before resizing (sky, hood).
    on_bad_frame: "error" (stop at the first bad frame with one DataError) or "skip" (drop it,
    breaking its sequence there; the read report counts what was skipped).
    workers: decode threads (0: min(8, CPU count)).
    gap_factor: a time (or numeric frame id) step larger than gap_factor x the median step of its
    file/folder starts a new sequence.
    chunk_frames: cut every sequence into episodes of at most this many frames (0: no cut; the
    LTTD reference code used 100).
    train_frame_stride: keep every k-th frame of the episodes not marked split="test" (the LTTD
    reference code used 5 for training and all frames for testing).
    steering_scale: multiplies every steering value after the format's own conversion.
    network: which `<network>_iros2025` folder an `ltfed-split` root holds (or `KIND:PATH#network`).
    allow_pickle: let `ltfed-split` .npz files hold pickled object arrays (off: nothing is unpickled).
    udacity_cameras: cameras read from Udacity data (center, left, right); side cameras get
    +/- side_camera_correction_rad (left +, right -: the simulator's positive steering is right;
    pass a negative correction for data whose positive steering is left).
    sim_steering_scale_rad: radians per unit of the simulator's normalised [-1, 1] steering
    (default 25 degrees, the simulator's maximum).
    """

    image_height: int = 96
    image_width: int = 192
    crop: tuple[int, ...] = (0, 0, 0, 0)
    on_bad_frame: str = "error"
    workers: int = 0
    gap_factor: float = 5.0
    chunk_frames: int = 0
    train_frame_stride: int = 1
    steering_scale: float = 1.0
    network: str = ""
    allow_pickle: bool = False
    udacity_cameras: tuple[str, ...] = ("center",)
    side_camera_correction_rad: float = math.radians(5.0)  # + on a left camera's steering, - on a right one's
    sim_steering_scale_rad: float = math.radians(25.0)
    # streamed recordings (`rosbag:`, `mcap:`): how each camera frame gets its steering (`timesync.py`)
    sync_method: str = "nearest"  # nearest | linear (between the steering messages around the frame)
    sync_tolerance_ms: float = 50.0  # a frame without a steering message this close is dropped and counted
    # the steering topic's unit: rad | deg | steering_wheel_rad | steering_wheel_deg | curvature | yaw_rate,
    # converted to the front-wheel angle by `timesync.steering_angle_rad` with the two vehicle parameters below
    steering_unit: str = "rad"
    steering_ratio: float = 15.0  # steering-wheel angle per front-wheel angle (passenger cars: about 12 to 20)
    wheelbase_m: float = 2.7  # front to rear axle (a mid-size car; curvature and yaw rate need it)
    min_speed_mps: float = 0.5  # yaw_rate: below this speed the steering is undefined and the frame dropped
    episode_gap_s: float = 1.0  # a pause of the camera longer than this starts a new episode
    max_steering_rad: float = 1.0  # a front-wheel angle beyond this (57 degrees) is out of range: a bad frame

    def __post_init__(self) -> None:
        where = "data.reader"
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 8 <= value <= 4096:
                raise ConfigError(f"{where}.{name}: must be an integer in 8..4096, got {value!r}")
        if len(self.crop) != 4 or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in self.crop):
            raise ConfigError(f"{where}.crop: must be 4 non-negative integers (top, bottom, left, right), "
                              f"got {self.crop!r}")
        object.__setattr__(self, "crop", tuple(int(c) for c in self.crop))
        if self.on_bad_frame not in BAD_FRAME_POLICIES:
            raise ConfigError(f"{where}.on_bad_frame: unknown {self.on_bad_frame!r}; valid: {list(BAD_FRAME_POLICIES)}")
        for name, low in (("workers", 0), ("chunk_frames", 0), ("train_frame_stride", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"{where}.{name}: must be an integer >= {low}, got {value!r}")
        if not self.gap_factor > 1:
            raise ConfigError(f"{where}.gap_factor: must be > 1, got {self.gap_factor!r}")
        for name in ("steering_scale", "side_camera_correction_rad", "sim_steering_scale_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{where}.{name}: must be a finite number, got {getattr(self, name)!r}")
        from ltfed.data.readers.timesync import STEERING_UNITS, SYNC_METHODS

        if self.sync_method not in SYNC_METHODS:
            raise ConfigError(f"{where}.sync_method: unknown {self.sync_method!r}; valid: {list(SYNC_METHODS)}")
        if self.steering_unit not in STEERING_UNITS:
            raise ConfigError(f"{where}.steering_unit: unknown {self.steering_unit!r}; valid: {list(STEERING_UNITS)}")
        for name in ("sync_tolerance_ms", "steering_ratio", "wheelbase_m", "episode_gap_s", "max_steering_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ConfigError(f"{where}.{name}: must be a finite number > 0, got {value!r}")
        if isinstance(self.min_speed_mps, bool) or not 0 <= self.min_speed_mps < math.inf:
            raise ConfigError(f"{where}.min_speed_mps: must be a finite number >= 0, got {self.min_speed_mps!r}")
        unknown = [c for c in self.udacity_cameras if c not in UDACITY_CAMERAS]
        if unknown or not self.udacity_cameras:
            raise ConfigError(f"{where}.udacity_cameras: must be a non-empty list of {list(UDACITY_CAMERAS)}, "
                              f"got {list(self.udacity_cameras)}")

    @property
    def decode_workers(self) -> int:
        return self.workers or min(8, os.cpu_count() or 1)


@dataclass
class EpisodeSpec:
    """One continuous sequence as a reader lists it.

    files:      absolute image paths, in time order (n,).
    steering:   (n,) float64 radians (NaN/inf allowed here: the policy deals with them).
    info:       the episode's `conditions` dict: at least "condition" and "source".
    bad:        frame index -> reason, for problems found while listing.
    """

    files: list[str]
    steering: np.ndarray
    info: dict[str, Any]
    bad: dict[int, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.files)

    def take(self, index: np.ndarray) -> "EpisodeSpec":
        """The frames at `index` (ascending), bad reasons re-indexed."""
        position = {int(old): new for new, old in enumerate(index)}
        return EpisodeSpec(files=[self.files[int(i)] for i in index], steering=self.steering[index],
                           info=dict(self.info),
                           bad={position[i]: r for i, r in self.bad.items() if i in position})


@dataclass
class Listing:
    """A reader's result: the data root (every file must lie under it), episodes, notes for the report."""

    root: Path
    episodes: list[EpisodeSpec]
    notes: list[str] = field(default_factory=list)


# --- helpers the readers share ------------------------------------------------------------------

_DIGITS = re.compile(r"\d+")


def natural_key(name: str) -> tuple:
    """Sort key of a relative file name: (folder, the numbers in the stem, name), so frame_9 < frame_10."""
    folder, base = os.path.split(name)
    stem = os.path.splitext(base)[0]
    return folder, tuple(int(d) for d in _DIGITS.findall(stem)), base


def frame_number(name: str) -> int | None:
    """The frame id of a file name whose stem holds exactly one run of digits (else None)."""
    runs = _DIGITS.findall(os.path.splitext(os.path.basename(name))[0])
    return int(runs[0]) if len(runs) == 1 else None


def gap_breaks(keys: np.ndarray, gap_factor: float) -> np.ndarray:
    """(n,) bool: True at i where a new sequence starts because keys[i] - keys[i-1] exceeds
    gap_factor x the median positive step. keys: (n,) increasing times or frame ids."""
    breaks = np.zeros(len(keys), dtype=bool)
    if len(keys) < 3:
        return breaks
    steps = np.diff(np.asarray(keys, dtype=np.float64))
    positive = steps[steps > 0]
    if positive.size == 0:
        return breaks
    breaks[1:] = steps > gap_factor * float(np.median(positive))
    return breaks


def cut(spec: EpisodeSpec, breaks: np.ndarray) -> list[EpisodeSpec]:
    """Split one listed sequence at the True positions of `breaks` (n,)."""
    starts = [0, *np.flatnonzero(breaks[1:]) + 1, len(spec)]
    return [spec.take(np.arange(a, b)) for a, b in zip(starts[:-1], starts[1:]) if b > a]


def inside(root: Path, relative: str, where: str) -> str:
    """The absolute path of `relative` under `root`; DataError when it escapes the root."""
    full = os.path.normpath(os.path.join(str(root), relative))
    base = os.path.normpath(str(root))
    if os.path.commonpath([full, base]) != base:
        raise DataError(f"{where}: image path {relative!r} escapes the data root {base}; "
                        f"file names must be relative paths inside the data root")
    return full


def parse_float(text: str, where: str) -> float:
    """A float from a CSV/text cell ("nan" and "inf" are accepted: the bad-frame policy handles them)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        raise DataError(f"{where}: {text!r} is not a number; fix the value") from None


def require_dir(path: Path, kind: str, hint: str) -> Path:
    """`path` when it is a folder; DataError naming KIND:PATH when it is missing or a file (hint: what to point at)."""
    if not path.exists():
        raise DataError(f"{kind}:{shown(path)}: no such file or folder; check the path")
    if not path.is_dir():
        raise DataError(f"{kind}:{shown(path)}: is a file, not a folder; point at {hint}")
    return path


def require_file(path: Path) -> Path:
    """`path` when it is not a folder; DataError naming it when a folder stands where a data file should be."""
    if path.is_dir():
        raise DataError(f"{shown(path)}: is a folder, but ltfed reads a file by this name; "
                        f"replace the folder with the file")
    return path


def shown(path: str | Path) -> str:
    """`path` as printable text: bytes that are not UTF-8 appear as \\xNN."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def _is_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def check_name(path: str | Path) -> None:
    """DataError naming the first file or folder name on `path` that is not UTF-8.

    Python keeps such bytes as surrogate escapes; they cannot be written to the cache key, a
    report or a JSON file, so ltfed refuses them up front."""
    text = str(path)
    if text.isascii() or _is_utf8(text):
        return
    bad = next(part for part in Path(text).parts if not _is_utf8(part))
    raise DataError(f"{shown(text)}: the name '{shown(bad)}' is not valid UTF-8; rename it "
                    f"(ltfed reads every file and folder name as UTF-8)")


def _within(path: str, base: str) -> bool:
    return path == base or path.startswith(base.rstrip(os.sep) + os.sep)


def check_links(root: Path, paths: Iterable[str | Path]) -> None:
    """DataError naming the first symbolic link (a file or a folder on the way to it) under `root`
    that resolves outside the data root, and its target. Links that stay inside are followed."""
    base = os.path.abspath(root)
    real_base = os.path.realpath(base)
    checked = {base}
    for path in paths:
        path = os.path.abspath(path)
        if not _within(path, base):
            raise DataError(f"{shown(path)}: is outside the data root {shown(base)}; every file must lie inside it")
        if path == base:
            continue
        chain = []
        folder = os.path.dirname(path)
        while folder not in checked:  # stops at base at the latest
            chain.append(folder)
            folder = os.path.dirname(folder)
        for step in [*reversed(chain), path]:
            if os.path.islink(step):
                target = os.path.realpath(step)
                if not _within(target, real_base):
                    raise DataError(f"{shown(step)}: is a symbolic link to {shown(target)}, outside the data root "
                                    f"{shown(real_base)}; copy the target into the root or remove the link")
        checked.update(chain)


def find_files(root: Path, names: tuple[str, ...]) -> list[Path]:
    """Every entry called one of `names` in `root` and its subfolders, sorted. Links to folders are
    not entered; DataError when one leads outside the root."""
    found = []
    for folder, dirs, files in os.walk(root):
        links = [d for d in dirs if os.path.islink(os.path.join(folder, d))]
        check_links(root, [os.path.join(folder, d) for d in links])
        found += [Path(folder, name) for name in dirs + files if name in names]
        dirs[:] = [d for d in dirs if d not in links]
    return sorted(found)


def read_text(path: Path, root: Path) -> str:
    """The text of a label file under `root`: UTF-8 with or without a byte-order mark.

    DataError naming the file when it is a folder, a link out of the root, unreadable or not UTF-8."""
    check_links(root, [path])
    require_file(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{shown(path)}: cannot be read ({exc.strerror}); check that it is readable") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise DataError(f"{shown(path)} line {line}: byte 0x{data[exc.start]:02x} is not UTF-8; "
                        f"save the file as UTF-8") from None


def csv_rows(path: Path, text: str) -> list[tuple[int, list[str]]]:
    """(line number, cells) of every row of CSV `text` (read from `path`) that is not blank."""
    reader = csv.reader(io.StringIO(text, newline=""))
    rows = []
    try:
        for cells in reader:
            if any(c.strip() for c in cells):
                rows.append((reader.line_num, cells))
    except csv.Error as exc:
        raise DataError(f"{shown(path)} line {reader.line_num}: not valid CSV ({exc}); fix the row") from None
    return rows


def csv_records(path: Path, rows: list[tuple[int, list[str]]], required: tuple[str, ...],
                layout: str) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    """(header, [(line, {column: cell}), ...]) of CSV rows whose first row is the header (names and
    cells stripped). DataError when a `required` column is missing or a row is shorter than the header."""
    header = [c.strip() for c in rows[0][1]] if rows else []
    missing = [c for c in required if c not in header]
    if missing:
        raise DataError(f"{shown(path)}: header must be {layout}, got {','.join(header) or 'none'} "
                        f"(missing {','.join(missing)})")
    records = []
    for line, cells in rows[1:]:
        if len(cells) < len(header):
            raise DataError(f"{shown(path)} line {line}: has {len(cells)} of the header's {len(header)} columns "
                            f"({','.join(header)}); complete the row or remove it")
        records.append((line, {k: v.strip() for k, v in zip(header, cells)}))
    return header, records
