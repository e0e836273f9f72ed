"""Recordings whose frames live inside container files (a ROS bag, an MCAP file): streamed, decoded once.

A stream reader (`rosbag.py`) returns a `StreamListing`: per container its camera frames' timestamps and
how to iterate their payloads (the raw messages, in recording order), and the episodes: runs of frames,
each with its synchronised steering (`timesync.py`). Only the frames an episode keeps are decoded, in
listing order, into the memory-mapped frame cache (`decode_stream_cached`), so the recording's frames are
that cache itself: a bag much larger than memory streams through with a few chunks in RAM. The cache is
built as `decode.decode_cached` builds its own (chunked, each chunk recorded atomically, resumable; only a
folder with `meta.json` is complete) and keyed by every container's size and modification time, the topics,
the synchronisation settings and the frames kept.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from PIL import Image

from ltfed.data.readers import decode
from ltfed.data.readers.timesync import StreamStats, SyncReport, stream_stats, synchronise
from ltfed.errors import DataError


@dataclass
class Container:
    """One recording file (or ROS 2 bag folder) of camera frames.

    times_ns: (n,) int64 the camera frames' timestamps (the clock the steering was synchronised on);
    payloads(indices): the payloads of the frames at `indices` (ascending), in order, streamed;
    decode_payload(payload): its image (PIL), or ValueError/OSError for a frame that cannot be decoded."""

    path: Path
    identity: str  # what besides the file's size and mtime names its frames (the camera topic)
    times_ns: np.ndarray
    payloads: Callable[[np.ndarray], Iterator[Any]]
    decode_payload: Callable[[Any], Image.Image]

    def describe_time(self, index: int) -> str:
        """"t = 12.345 s" of frame `index`, from the container's first frame."""
        return f"t = {(int(self.times_ns[index]) - int(self.times_ns[0])) / 1e9:.3f} s"


@dataclass
class StreamEpisode:
    """A continuous run of one container's frames: their indices (ascending), steering (rad) and conditions."""

    container: int
    frames: np.ndarray
    steering: np.ndarray
    info: dict[str, Any]


@dataclass
class StreamListing:
    root: Path
    containers: list[Container]
    episodes: list[StreamEpisode]
    streams: list[StreamStats] = field(default_factory=list)
    sync: list[SyncReport] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)  # what else the frames kept depend on (cache key)


BadFrame = Callable[[str, str, str], None]  # (where: "FILE at t = ...", reason, message), under the policy


def add_synchronised(listing: StreamListing, container: Container, name: str, steering_name: str,
                     steer_ns: np.ndarray, angles: np.ndarray, config: Any, bad: BadFrame,
                     info: dict[str, Any] | None = None, frames: np.ndarray | None = None) -> None:
    """`container` (where `listing` does not hold it yet) and the episodes of its `frames` (ascending indices; None:
    all) into `listing`: every frame given the steering at its time (`synchronise`: `config.sync_method` within
    `config.sync_tolerance_ms`; `angles` (m,) rad at `steer_ns`, on the container's clock), a frame whose time does
    not increase or whose angle is beyond `config.max_steering_rad` reported to `bad`, and the kept frames cut into
    episodes at camera pauses longer than `config.episode_gap_s` and at every frame left out."""
    held = [i for i, c in enumerate(listing.containers) if c is container]
    if not held:
        listing.containers.append(container)
    index = held[0] if held else len(listing.containers) - 1
    subset = np.arange(len(container.times_ns)) if frames is None else np.asarray(frames, dtype=np.int64)
    frame_ns = container.times_ns[subset]
    listing.streams += [stream_stats(f"{name} {container.identity.split('|')[0]}", frame_ns, config.gap_factor),
                        stream_stats(f"{name} {steering_name}", steer_ns, config.gap_factor)]
    per_frame, kept, report = synchronise(frame_ns, steer_ns, angles, method=config.sync_method,
                                          tolerance_ns=round(config.sync_tolerance_ms * 1e6))
    listing.sync.append(report)
    stalled = np.zeros(len(frame_ns), dtype=bool)
    stalled[1:] = np.diff(frame_ns) <= 0
    beyond = ~stalled & kept & (np.abs(np.nan_to_num(per_frame)) > config.max_steering_rad)
    for i in np.flatnonzero(stalled | beyond):  # the frames at fault only, in time order
        where = f"{container.path} at {container.describe_time(int(subset[i]))}"
        if stalled[i]:
            bad(where, "timestamp", f"camera timestamp does not increase ({name})")
        else:
            bad(where, "steering", f"steering {per_frame[i]:+.3f} rad is beyond data.reader.max_steering_rad = "
                                   f"{config.max_steering_rad:g} (check data.reader.steering_unit)")
    good = kept & ~stalled & ~beyond
    breaks = np.ones(len(frame_ns), dtype=bool)
    breaks[1:] = (np.diff(frame_ns) > config.episode_gap_s * 1e9) | ~good[:-1]  # a pause, or a frame left out
    starts = np.flatnonzero(breaks)
    for a, b in zip(starts, [*starts[1:], len(frame_ns)]):
        positions = np.arange(a, b)[good[a:b]]
        if len(positions):
            listing.episodes.append(StreamEpisode(container=index, frames=subset[positions],
                                                  steering=per_frame[positions],
                                                  info={"condition": name, "source": str(container.path),
                                                        "group": name, **(info or {})}))


def assign_silos(listing: StreamListing, spec: str, source: str) -> None:
    """Every episode's "silo" label (the federation's silos, `partition = given`) by `spec` (the `silos=` query key):
    "folder" (the first folder under the source's root that holds the recording; silos numbered in name order),
    a mapping file (a .json or .csv, relative to the root or absolute: JSON `{"<condition>": silo}` or a CSV with
    header `recording,silo`, every recording (its condition: its path under the root, or a LeRobot episode's
    name) named, silos 0..K-1), or a metadata key every recording carries (a ROS 2 bag's `custom_data` such as
    `vehicle`, a LeRobot episode's `task`): one silo per value, numbered in sorted order."""
    names = [e.info["condition"] for e in listing.episodes]
    if spec not in ("folder",) and not spec.endswith((".json", ".csv")):
        lacking = [e.info["condition"] for e in listing.episodes if spec not in e.info]
        if lacking:
            keys = sorted({k for e in listing.episodes for k in e.info} - {"condition", "source", "group"})
            raise DataError(f"{source}: {lacking[0]} has no {spec!r} (silos=folder, a .json or .csv "
                            f"mapping, or a metadata key the recordings carry: {keys or 'none'})")
        order = sorted({str(e.info[spec]) for e in listing.episodes})
        for episode in listing.episodes:
            episode.info["silo"] = order.index(str(episode.info[spec]))
        return
    if spec == "folder":
        tops = [Path(name).parts[0] if len(Path(name).parts) > 1 else None for name in names]
        if None in tops:
            raise DataError(f"{source}: silos=folder needs every recording inside a folder under {listing.root} (one "
                            f"folder per silo); {names[tops.index(None)]} is not")
        order = sorted(set(tops))
        silos = {name: order.index(top) for name, top in zip(names, tops)}
    else:
        path = Path(spec) if Path(spec).is_absolute() else listing.root / spec
        if not path.is_file():
            raise DataError(f"{path}: silo mapping not found (silos=folder, or a JSON or CSV file of recording -> "
                            f"silo)")
        try:
            if path.suffix == ".json":
                mapping = json.loads(path.read_text(encoding="utf-8"))
            else:
                import csv

                rows = list(csv.DictReader(path.read_text(encoding="utf-8-sig").splitlines()))
                mapping = {row["recording"]: row["silo"] for row in rows}
            silos = {str(k): int(v) for k, v in mapping.items()}
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            raise DataError(f"{path}: not a mapping of recording -> silo (JSON object, or CSV with header "
                            f"recording,silo): {type(error).__name__}: {error}") from None
        missing = sorted(set(names) - set(silos))
        if missing:
            raise DataError(f"{path}: names no silo for {missing[0]}" + (f" and {len(missing) - 1} more recording(s)"
                                                                           if len(missing) > 1 else ""))
    for episode in listing.episodes:
        episode.info["silo"] = silos[episode.info["condition"]]


def listing_settings(config: Any, query: dict[str, str]) -> dict[str, Any]:
    """What besides the containers the kept frames and their steering depend on (`StreamListing.settings`)."""
    return {"query": dict(sorted(query.items())), "unit": config.steering_unit, "method": config.sync_method,
            "tolerance_ms": config.sync_tolerance_ms, "ratio": config.steering_ratio,
            "wheelbase_m": config.wheelbase_m, "min_speed_mps": config.min_speed_mps, "gap_s": config.episode_gap_s,
            "max_rad": config.max_steering_rad, "policy": config.on_bad_frame}


def stream_cache_key(listing: StreamListing, height: int, width: int, crop: tuple[int, ...]) -> str:
    """16 hex digits naming the kept frames: the decode version, size and crop, every container's path, size,
    mtime and identity, the listing's settings and every episode's frame indices."""
    digest = hashlib.sha256(json.dumps([decode.DECODE_VERSION, height, width, list(crop), listing.settings],
                                       sort_keys=True, default=str).encode())
    for container in listing.containers:
        # a ROS 2 bag is a folder: the files in it (its storage files, metadata.yaml), not the folder's own stat
        files = sorted(p for p in container.path.iterdir() if p.is_file()) if container.path.is_dir() else [
            container.path]
        stats = decode.file_stats([str(f) for f in files])
        digest.update(f"{container.path}\0{list(zip(map(str, files), stats))}\0{container.identity}\n".encode())
    for episode in listing.episodes:
        digest.update(f"{episode.container}:".encode() + np.ascontiguousarray(episode.frames, np.int64).tobytes())
    return digest.hexdigest()[:16]


def _fit(args: tuple[Container, Any, int, int, tuple]) -> tuple[np.ndarray | None, tuple[int, int], str, str | None]:
    container, payload, height, width, crop = args
    try:
        image = container.decode_payload(payload)
        frame, size, mode = decode.fit_image(image, height, width, crop)
        return frame, size, mode, None
    except (OSError, ValueError) as exc:  # a frame that cannot be decoded is a bad frame, reported by its time
        return None, (0, 0), "", f"{type(exc).__name__}: {exc}"


def _kept_payloads(listing: StreamListing) -> Iterator[tuple[Container, Any]]:
    """(container, payload) of every kept frame, in listing order (episodes of one container in frame order)."""
    for c, container in enumerate(listing.containers):
        episodes = [e for e in listing.episodes if e.container == c]
        if not episodes:
            continue
        indices = np.concatenate([e.frames for e in episodes])
        if np.any(np.diff(indices) <= 0):
            raise ValueError("a container's episodes must list its frames in order, each once")
        for payload in container.payloads(indices):
            yield container, payload


def decode_stream_cached(listing: StreamListing, height: int, width: int, crop: tuple[int, int, int, int],
                         cache_dir: str | Path, *, workers: int = 1, stop_at_error: bool = False,
                         progress: Callable[[int, int], None] | None = None
                         ) -> tuple[np.ndarray | None, decode.DecodeInfo]:
    """Frames (n, height, width, 3) uint8 (a read-only memmap) of every kept frame of `listing`, in listing order,
    decoded at most once (module docstring). stop_at_error and progress as in `decode.decode_cached`."""
    n = sum(len(e.frames) for e in listing.episodes)
    key = stream_cache_key(listing, height, width, crop)
    stream = _kept_payloads(listing)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        def decode_chunk(a: int, b: int) -> decode.ChunkResults:
            return list(pool.map(_fit, [(container, payload, height, width, crop)
                                        for container, payload in islice(stream, b - a)]))

        return decode.build_cache(Path(cache_dir) / f"frames-{key}", key, n, height, width, crop, decode_chunk,
                                  skip_chunk=lambda a, b: list(islice(stream, b - a)),  # payloads only: no decoding
                                  stop_at_error=stop_at_error, progress=progress)
