"""`video:PATH?log=LOG.csv`: a video file with a CSV log of the steering by time, read with PyAV
(`pip install 'ltfed[video]'`).

PATH is a video (any container and codec FFmpeg decodes: .mp4, .mkv, .mov, ...) or a folder of them, each
one container whose condition is its path under PATH. Its log is `log=` (a path relative to the video's
folder; default `<video name>.csv` beside it): a CSV with a header row holding `timestamp` (seconds on the
video's clock: 0 at its first frame) and `steering` (in `data.reader.steering_unit`; a `speed` column, m/s,
where the unit is yaw_rate), one row per steering sample, rows in time order. `offset_s=` shifts the log's
clock onto the video's (a log that starts 0.2 s after the video: offset_s=0.2). `silos=` gives the
federation's silos (folder or a mapping file: `streams.assign_silos`).

Every frame's time is its presentation timestamp; the frames get their steering as a bag's do
(`timesync.synchronise`), and are split into episodes at pauses longer than `data.reader.episode_gap_s`.

Bad input, one line naming the file: a video FFmpeg cannot open or that holds no video stream, a missing
log, a log without the two columns (the line lists its header), a value that is not a number (the line
names the row), timestamps that go back, and a log that runs past the video's end by more than the
tolerance (a video shorter than its log: the line gives both times).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ltfed.data.readers.base import ReaderConfig
from ltfed.data.readers.streams import BadFrame, Container, StreamListing, add_synchronised, listing_settings
from ltfed.data.readers.timesync import steering_angle_rad
from ltfed.errors import ConfigError, DataError

QUERY_KEYS = ("log", "offset_s", "silos")  # silos: every stream kind's (`streams.assign_silos`)
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".avi", ".webm")


def require_av() -> Any:
    try:
        import av
    except ImportError:
        raise ConfigError("video and lerobot sources need PyAV: pip install 'ltfed[video]'") from None
    return av


def _open(path: Path) -> Any:
    av = require_av()
    try:
        container = av.open(str(path))
    except Exception as error:  # noqa: BLE001 - FFmpeg's failure is this file's, in one line
        raise DataError(f"{path}: cannot open this video ({type(error).__name__}: {error})") from None
    if not container.streams.video:
        container.close()
        raise DataError(f"{path}: holds no video stream")
    return container


def frame_times_ns(path: Path) -> np.ndarray:
    """(n,) int64 the presentation times of every frame of the video's first video stream, from its first
    frame, read from the packets (nothing is decoded)."""
    container = _open(path)
    try:
        stream = container.streams.video[0]
        base = stream.time_base
        pts = sorted(p.pts for p in container.demux(stream) if p.pts is not None and p.size)
    except Exception as error:  # noqa: BLE001 - a damaged file: this file's, in one line
        raise DataError(f"{path}: cannot read the video ({type(error).__name__}: {error})") from None
    finally:
        container.close()
    if not pts:
        raise DataError(f"{path}: its video stream holds no frames")
    times = np.asarray([int(round(float(p * base) * 1e9)) for p in pts], dtype=np.int64)
    return times - times[0]


def video_payloads(path: Path, count: int) -> Callable[[np.ndarray], Iterator[Any]]:
    """The decoded frames (PIL images) at the given indices (ascending), streamed from the video; DataError where
    the video decodes to other than the `count` frames its packets announced."""

    def payloads(indices: np.ndarray) -> Iterator[Any]:
        wanted = iter(np.asarray(indices, dtype=np.int64).tolist())
        target = next(wanted, None)
        container = _open(path)
        i = -1
        try:
            for i, frame in enumerate(container.decode(video=0)):
                if target is None:
                    break
                if i == target:
                    yield frame.to_image()
                    target = next(wanted, None)
        except DataError:
            raise
        except Exception as error:  # noqa: BLE001 - a damaged stream: this file's, with the frame reached
            raise DataError(f"{path}: cannot decode frame {i + 1} ({type(error).__name__}: {error})") from None
        finally:
            container.close()
        if target is not None:
            raise DataError(f"{path}: decoded {i + 1} frames where its packets announced {count}")

    return payloads


def read_log(path: Path, unit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(times s, steering values, speeds or None) of a steering log (module docstring)."""
    if not path.is_file():
        raise DataError(f"{path}: steering log not found (a CSV with timestamp and steering columns)")
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.reader(handle))
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text") from None
    if not rows:
        raise DataError(f"{path}: empty steering log")
    header = [h.strip() for h in rows[0]]
    need = ["timestamp", "steering", *(["speed"] if unit == "yaw_rate" else [])]
    missing = [c for c in need if c not in header]
    if missing:
        raise DataError(f"{path}: the header lacks {missing} (it has {header})")
    columns = [header.index(c) for c in need]
    values = []
    for number, row in enumerate(rows[1:], start=2):
        try:
            values.append([float(row[c]) for c in columns])
        except (ValueError, IndexError):
            raise DataError(f"{path}: row {number} is not {len(need)} numbers in {need}: {row}") from None
    table = np.asarray(values, dtype=np.float64).reshape(-1, len(need))
    if not len(table):
        raise DataError(f"{path}: the steering log holds no rows")
    if not np.all(np.isfinite(table[:, 0])):
        raise DataError(f"{path}: row {int(np.argmax(~np.isfinite(table[:, 0]))) + 2}: the timestamp is not finite")
    back = np.flatnonzero(np.diff(table[:, 0]) < 0)
    if len(back):
        raise DataError(f"{path}: the timestamps go back at row {int(back[0]) + 3} "
                        f"(t = {table[back[0] + 1, 0]:.3f} s after {table[back[0], 0]:.3f} s)")
    return table[:, 0], table[:, 1], table[:, 2] if unit == "yaw_rate" else None


def check_covers(video: Path, frame_ns: np.ndarray, steer_ns: np.ndarray, tolerance_ms: float, what: str) -> None:
    """DataError unless the video's frames reach the last steering sample (within the tolerance): a video shorter
    than its `what` (a cut video, or the wrong log or table)."""
    if len(steer_ns) and steer_ns[-1] > frame_ns[-1] + tolerance_ms * 1e6:
        raise DataError(f"{video}: the video ends at t = {frame_ns[-1] / 1e9:.3f} s but its {what} runs to "
                        f"t = {steer_ns[-1] / 1e9:.3f} s: a video shorter than its log or table")


def read(path: Path, config: ReaderConfig, query: dict[str, str], *, kind: str = "video",
         bad: BadFrame) -> StreamListing:
    """The `StreamListing` of every video at `path` with its steering log (module docstring)."""
    require_av()
    try:
        offset_s = float(query.get("offset_s", "0"))
    except ValueError:
        raise ConfigError(f"{kind}:{path}: offset_s must be a number of seconds, got {query['offset_s']!r}") from None
    if not math.isfinite(offset_s):
        raise ConfigError(f"{kind}:{path}: offset_s must be finite, got {offset_s}")
    if not path.exists():
        raise DataError(f"{path}: not found")
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
    if not files:
        raise DataError(f"{path}: no video found ({', '.join(VIDEO_SUFFIXES)})")
    root = path if path.is_dir() else path.parent
    listing = StreamListing(root=root, containers=[], episodes=[], settings=listing_settings(config, query))
    for file in files:
        log = file.parent / query["log"] if "log" in query else file.with_suffix(".csv")
        times_s, values, speeds = read_log(log, config.steering_unit)
        frame_ns = frame_times_ns(file)
        steer_ns = np.round((times_s + offset_s) * 1e9).astype(np.int64)
        check_covers(file, frame_ns, steer_ns, config.sync_tolerance_ms, f"log {log.name}")
        name = str(file.relative_to(root)) if file != root else file.name
        stat = log.stat()
        angles = steering_angle_rad(values, config.steering_unit, steering_ratio=config.steering_ratio,
                                    wheelbase_m=config.wheelbase_m, speed_mps=speeds,
                                    min_speed_mps=config.min_speed_mps)
        container = Container(path=file, identity=f"frames|{log}|{stat.st_size}|{stat.st_mtime_ns}|{offset_s}",
                              times_ns=frame_ns, payloads=video_payloads(file, len(frame_ns)),
                              decode_payload=lambda image: image)
        add_synchronised(listing, container, name, log.name, steer_ns, angles, config, bad)
    return listing
