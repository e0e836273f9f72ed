"""Real driving data: readers behind one registry, selected by `KIND:PATH` (`data.source`).

Kinds (`READERS`): `ltfed-split` (the official LTTD layout), `udacity` (interpolated.csv or the
simulator's driving_log.csv), `dronet` (experiment folders), `folder` (your own recordings);
each module's docstring gives its exact layout. Recordings whose frames live inside container files
(`STREAM_KINDS`: `rosbag` for ROS 1 and ROS 2 bags and `mcap` for MCAP files, `rosbag.py`; `video` for a
video with a steering log, `video.py`; `lerobot` for a LeRobot dataset, `lerobot.py`) are
`KIND:PATH?key=value&...`: every frame gets the steering at its time
(`timesync.py`) and only the frames kept are decoded, streamed, into the cache (`streams.py`).
`read_source(source, config, cache_dir)` lists the frames, applies the bad-frame policy, decodes and
resizes every image once into a memory-mapped cache (`decode.py`) and returns the `DrivingRecording`
plus a `ReadReport`.

Bad input. Problems with a whole file or path always stop with one `DataError` naming it: a
data path that is a file where a folder is expected (or a folder where a label file is), a
missing .npz key, a truncated or corrupt .npz, mismatched lengths, an empty silo, a CSV that is
not UTF-8 or has a row shorter than its header, a file or folder name that is not UTF-8 (rename
it: names go into caches, reports and JSON as UTF-8 text), a path escaping the data root, and a
symbolic link under the root that resolves outside it (links that stay inside are followed).
Label files may start with a UTF-8 byte-order mark. Problems with
one frame (image missing, corrupt or truncated, a size different from the rest of its sequence,
NaN/inf steering, a timestamp that does not increase) stop with one `DataError` naming the file
when `on_bad_frame = "error"` (the default); with `"skip"` the frame is dropped, its sequence is
cut in two there, and `ReadReport.skipped` counts it. Grayscale, palette and RGBA images are
converted to RGB (alpha dropped) and counted in `ReadReport.converted`.

Every episode's `conditions` dict has "condition" (the sequence's folder/experiment/drive),
"source" (the file it was listed in) and "group" (episodes of one recorded sequence: side
cameras, pieces cut by a bad frame; a split keeps a group together); `ltfed-split` adds
"split" ("train"/"test") and, for silo files, "silo".
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ltfed.data.readers import decode, dronet, folder, lttd_split, streams, udacity
from ltfed.data.readers.base import EpisodeSpec, Listing, ReaderConfig, check_links, check_name, cut
from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError, DataError

__all__ = ["KINDS", "READERS", "STREAM_KINDS", "ReaderConfig", "ReadReport", "parse_source", "list_source",
           "read_source"]

READERS: dict[str, Callable[[Path, ReaderConfig, str], Listing]] = {
    "ltfed-split": lttd_split.read,
    "udacity": udacity.read,
    "dronet": dronet.read,
    "folder": folder.read,
}
# readers of recordings whose frames live in container files (`streams.py`): KIND:PATH?key=value&...; each
# module imports its optional library (rosbags, PyAV, pyarrow) only when it reads
STREAM_KINDS = {"rosbag": "rosbag", "mcap": "rosbag", "video": "video", "lerobot": "lerobot"}
KINDS = (*READERS, *STREAM_KINDS)  # every KIND of a data source


def parse_source(source: str) -> tuple[str, Path, str]:
    """"KIND:PATH[#option]" (or, for a stream kind, "KIND:PATH[?query]") -> (kind, path, option or query);
    ConfigError naming the valid kinds."""
    kind, sep, rest = str(source).partition(":")
    if not sep or kind not in (*READERS, *STREAM_KINDS) or not rest:
        raise ConfigError(f"data.source: {source!r} is not 'embedded' or KIND:PATH with KIND one of "
                          f"{sorted((*READERS, *STREAM_KINDS))} (e.g. folder:/data/my_drives)")
    path, _, option = rest.partition("?" if kind in STREAM_KINDS else "#")
    return kind, Path(path).expanduser(), option


def parse_query(query: str, source: str) -> dict[str, str]:
    """"a=1&b=/x" -> {"a": "1", "b": "/x"}; ConfigError for a key given twice or without a value."""
    from urllib.parse import parse_qsl

    try:
        pairs = parse_qsl(query, keep_blank_values=False, strict_parsing=bool(query))
    except ValueError:
        raise ConfigError(f"data.source: {source!r}: the query after '?' must be key=value pairs joined by '&'"
                          ) from None
    keys = [k for k, _ in pairs]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise ConfigError(f"data.source: {source!r}: query key(s) {twice} given twice")
    return dict(pairs)


@dataclass
class ReadReport:
    """What a read found. skipped: frames dropped by on_bad_frame="skip" (by reason in
    `skipped_by_reason`, first messages in `examples`); converted: source mode -> frames converted
    to RGB; source_sizes: "WxH" -> frames; decoded: frames decoded by this read (0: all cached)."""

    source: str
    root: str
    frames: int = 0
    episodes: int = 0
    skipped: int = 0
    skipped_by_reason: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    converted: dict[str, int] = field(default_factory=dict)
    source_sizes: dict[str, int] = field(default_factory=dict)
    decoded: int = 0
    cache: str = ""
    notes: list[str] = field(default_factory=list)
    streams: list[dict] = field(default_factory=list)  # a streamed recording's topics: rate, jitter, gaps
    sync: list[dict] = field(default_factory=list)  # and how each recording's frames got their steering
    stream_lines: list[str] = field(default_factory=list)  # both, as lines

    def lines(self) -> list[str]:
        """Human-readable lines: what was read, skipped, converted and noted."""
        out = [f"read {self.source}: {self.frames} frames in {self.episodes} episodes "
               f"({self.decoded} decoded, {self.frames - min(self.decoded, self.frames)} from the cache {self.cache})"]
        if self.skipped:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped_by_reason.items()))
            out.append(f"skipped {self.skipped} bad frames ({reasons}); first: {self.examples[0]}")
        if self.converted:
            out.append("converted to RGB: " + ", ".join(f"{v} {k} frames" for k, v in sorted(self.converted.items())))
        return out + self.stream_lines + self.notes


class _Bad:
    """Collects per-frame problems under the policy: raise at once, or count and mark."""

    def __init__(self, policy: str) -> None:
        self.policy = policy
        self.counts: Counter[str] = Counter()
        self.examples: list[str] = []

    def __call__(self, spec: EpisodeSpec, index: int, reason: str, message: str) -> None:
        self.report(f"{spec.files[index]}: {message}", reason, "fix or remove it")
        spec.bad[index] = message

    def report(self, text: str, reason: str, fix: str = "fix the recording") -> None:
        """One bad frame (`text` names it): DataError under "error", else counted (and the first few kept)."""
        if self.policy == "error":
            raise DataError(f"{text}; {fix}, or set data.reader.on_bad_frame=skip to drop bad frames")
        self.counts[reason] += 1
        if len(self.examples) < 5:
            self.examples.append(text)


def _reshape(episodes: list[EpisodeSpec], config: ReaderConfig) -> list[EpisodeSpec]:
    """chunk_frames, then train_frame_stride (not on split="test" episodes)."""
    out = []
    for spec in episodes:
        pieces = [spec]
        if config.chunk_frames:
            breaks = np.zeros(len(spec), dtype=bool)
            breaks[::config.chunk_frames] = True
            pieces = cut(spec, breaks)
        for piece in pieces:
            if config.train_frame_stride > 1 and piece.info.get("split") != "test":
                piece = piece.take(np.arange(0, len(piece), config.train_frame_stride))
            out.append(piece)
    return out


def list_source(source: str, config: ReaderConfig, *, bad: _Bad | None = None) -> Listing:
    """The reader's listing with listing-level frame checks applied (steering finite, file present)
    under the policy; nothing is decoded."""
    kind, path, option = parse_source(source)
    if kind in STREAM_KINDS:
        raise ConfigError(f"{source}: a {kind}: recording holds no image files to list or copy (`ltfed data split` "
                          f"copies files); train on it directly: --data {source}")
    listing = READERS[kind](path, config, option)
    for spec in listing.episodes:
        for name in spec.files:
            check_name(name)
    check_links(listing.root, (name for spec in listing.episodes for name in spec.files))
    listing.episodes = _reshape(listing.episodes, config)
    bad = bad or _Bad(config.on_bad_frame)
    # (listing file, image file): a frame is one moment of one drive, so one file lists it once (two split files,
    # such as an official train and test list, may name the same image: not checked here)
    listed_in: set[tuple[str, str]] = set()
    for spec in listing.episodes:
        spec.steering = np.asarray(spec.steering, dtype=np.float64) * config.steering_scale
        listed, spec.bad = spec.bad, {}  # the reader's findings go through the policy too
        for i in range(len(spec)):
            key = (str(spec.info["source"]), os.path.normpath(spec.files[i]))
            if key in listed_in:
                bad(spec, i, "duplicate", f"image file listed twice in {spec.info['source']}: a frame is one "
                                          f"moment of one drive")
                continue
            listed_in.add(key)
            if i in listed:
                bad(spec, i, "timestamp", listed[i])
            elif not np.isfinite(spec.steering[i]):
                bad(spec, i, "steering", f"steering is {spec.steering[i]} (listed in {spec.info['source']}); "
                                         f"fix the value")
            elif not Path(spec.files[i]).is_file():
                bad(spec, i, "missing", f"image file not found (listed in {spec.info['source']})")
    if not any(len(s) for s in listing.episodes):
        raise DataError(f"{source}: no frames found")
    return listing


def _good_runs(spec: EpisodeSpec) -> list[np.ndarray]:
    """Index runs of consecutive frames without a problem."""
    good = np.array([i not in spec.bad for i in range(len(spec))])
    runs, start = [], None
    for i, ok in enumerate([*good, False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            runs.append(np.arange(start, i))
            start = None
    return runs


def read_source(source: str, config: ReaderConfig | None = None, cache_dir: str | Path = ".ltfed_cache", *,
                progress: bool = False) -> tuple[DrivingRecording, ReadReport]:
    """The recording of `source` ("KIND:PATH[#option]") with frames (n, H, W, 3) uint8 at
    config.image_height x image_width, and the report of what was read, skipped and converted."""
    config = config or ReaderConfig()
    if parse_source(source)[0] in STREAM_KINDS:
        return _read_stream_source(source, config, cache_dir, progress=progress)
    bad = _Bad(config.on_bad_frame)
    listing = list_source(source, config, bad=bad)
    report = ReadReport(source=source, root=str(listing.root), notes=list(listing.notes))
    silos_before = {s.info["silo"] for s in listing.episodes if "silo" in s.info}

    # decode every frame still good, in listing order
    slots: list[tuple[int, int]] = [(e, i) for e, spec in enumerate(listing.episodes)
                                    for i in range(len(spec)) if i not in spec.bad]
    files = [listing.episodes[e].files[i] for e, i in slots]
    if not files:
        raise DataError(f"{source}: every frame was skipped as bad; first: {bad.examples[0]}")
    bar = _progress(len(files), progress)
    frames, info = decode.decode_cached(files, config.image_height, config.image_width, config.crop, cache_dir,
                                        workers=config.decode_workers, stop_at_error=config.on_bad_frame == "error",
                                        progress=lambda done, total: bar.update(done - bar.n))
    bar.close()
    report.decoded, report.cache = info.decoded, str(info.path)
    for k, message in sorted(info.errors.items()):
        e, i = slots[k]
        bad(listing.episodes[e], i, "corrupt", f"cannot decode the image ({message}); it is corrupt or truncated")

    # a frame whose source size differs from the rest of its sequence is bad
    slot_of = {s: k for k, s in enumerate(slots)}
    for e, spec in enumerate(listing.episodes):
        ks = [slot_of[(e, i)] for i in range(len(spec)) if i not in spec.bad]
        sizes = Counter(tuple(info.sizes[k]) for k in ks)
        if len(sizes) > 1:
            common = sizes.most_common(1)[0][0]
            for k in ks:
                if tuple(info.sizes[k]) != common:
                    w, h = info.sizes[k]
                    bad(spec, slots[k][1], "size", f"image is {w}x{h} but the rest of its sequence is "
                                                   f"{common[0]}x{common[1]}; resize it to match")

    # assemble: every run of good frames is an episode
    index, steering, episode, conditions = [], [], [], []
    modes: Counter[str] = Counter()
    sizes: Counter[str] = Counter()
    for e, spec in enumerate(listing.episodes):
        for run in _good_runs(spec):
            ks = [slot_of[(e, int(i))] for i in run]
            index += ks
            steering.append(spec.steering[run])
            episode.append(np.full(len(run), len(conditions), dtype=np.int64))
            info_e: dict[str, Any] = {**spec.info, "frames": len(run)}
            info_e.setdefault("group", f"{spec.info['source']}#{e}")
            conditions.append(info_e)
            for k in ks:
                modes[info.modes[k]] += 1
                sizes[f"{info.sizes[k][0]}x{info.sizes[k][1]}"] += 1
    if not index:
        raise DataError(f"{source}: every frame was skipped as bad; first: {bad.examples[0]}")
    silos_after = {c["silo"] for c in conditions if "silo" in c}
    if silos_before - silos_after:
        raise DataError(f"{source}: silo(s) {sorted(silos_before - silos_after)} lost every frame to bad-frame "
                        f"skipping; first: {bad.examples[0]}")
    if any(s.info.get("split") == "test" for s in listing.episodes) and not any(
            c.get("split") == "test" for c in conditions):
        raise DataError(f"{source}: the test split lost every frame to bad-frame skipping; first: {bad.examples[0]}")
    index_arr = np.asarray(index, dtype=np.int64)
    data = frames if np.array_equal(index_arr, np.arange(len(files))) else np.ascontiguousarray(frames[index_arr])
    kind = parse_source(source)[0]
    recording = DrivingRecording(frames=data, steering_rad=np.concatenate(steering).astype(np.float32),
                                 episode=np.concatenate(episode), conditions=conditions,
                                 name=f"{kind}:{Path(listing.root).name}")
    report.frames, report.episodes = recording.n_frames, recording.n_episodes
    report.skipped = sum(bad.counts.values())
    report.skipped_by_reason = dict(bad.counts)
    report.examples = bad.examples
    report.converted = {m: n for m, n in modes.items() if m != "RGB"}
    report.source_sizes = dict(sizes)
    return recording, report


def _read_stream_source(source: str, config: ReaderConfig, cache_dir: str | Path, *,
                        progress: bool) -> tuple[DrivingRecording, ReadReport]:
    """`read_source` of a recording whose frames live in container files (`STREAM_KINDS`, `streams.py`)."""
    import importlib

    kind, path, query = parse_source(source)
    reader = importlib.import_module(f"ltfed.data.readers.{STREAM_KINDS[kind]}")
    policy = _Bad(config.on_bad_frame)

    def bad(where: str, reason: str, message: str) -> None:
        policy.report(f"{where}: {message}", reason)

    query = parse_query(query, source)
    unknown = sorted(set(query) - set(reader.QUERY_KEYS))  # every stream reader lists its keys
    if unknown:
        raise ConfigError(f"{kind}:{path}: unknown query key(s) {unknown}; valid: {list(reader.QUERY_KEYS)}")
    silos = query.pop("silos", None)  # every stream kind takes it: the federation's silos (`streams.assign_silos`)
    listing = reader.read(path, config, query, kind=kind, bad=bad)
    if silos is not None:
        streams.assign_silos(listing, silos, source)
        listing.settings["silos"] = silos
    if not listing.episodes:
        raise DataError(f"{source}: no frame kept"
                        + (f"; first problem: {policy.examples[0]}" if policy.examples else
                           f" ({'; '.join(r.line() for r in listing.sync)})"))
    bar = _progress(sum(len(e.frames) for e in listing.episodes), progress)
    frames, info = streams.decode_stream_cached(listing, config.image_height, config.image_width, config.crop,
                                                cache_dir, workers=config.decode_workers,
                                                stop_at_error=config.on_bad_frame == "error",
                                                progress=lambda done, total: bar.update(done - bar.n))
    bar.close()
    starts = np.cumsum([0, *(len(e.frames) for e in listing.episodes)])  # each episode's first frame in the cache
    n_cached = int(starts[-1])
    ok = np.ones(n_cached, dtype=bool)
    for k, message in sorted(info.errors.items()):  # frames that failed to decode only
        e = int(np.searchsorted(starts, k, side="right")) - 1
        episode = listing.episodes[e]
        container = listing.containers[episode.container]
        bad(f"{container.path} at {container.describe_time(int(episode.frames[k - starts[e]]))}", "corrupt",
            f"cannot decode the image ({message})")
        ok[k] = False
    index, steering, episode_ids, conditions = [], [], [], []
    for e, episode in enumerate(listing.episodes):
        keys = np.arange(starts[e], starts[e + 1])
        for run in np.split(keys, np.flatnonzero(~ok[keys]) + 1):  # runs between the failed frames
            run = run[ok[run]]
            if not len(run):
                continue
            index.append(run)
            steering.append(episode.steering[run - starts[e]])
            episode_ids.append(np.full(len(run), len(conditions), dtype=np.int64))
            conditions.append({**episode.info, "frames": len(run)})
    if not index:
        raise DataError(f"{source}: every frame was skipped as bad; first: {policy.examples[0]}")
    index_arr = np.concatenate(index)
    data = frames if len(index_arr) == n_cached else np.ascontiguousarray(frames[index_arr])
    sizes = Counter(f"{w}x{h}" for w, h in info.sizes[index_arr].tolist())
    modes = Counter(info.modes[k] for k in index_arr.tolist())
    recording = DrivingRecording(frames=data, steering_rad=np.concatenate(steering).astype(np.float32),
                                 episode=np.concatenate(episode_ids), conditions=conditions,
                                 name=f"{kind}:{Path(listing.root).name}")
    report = ReadReport(source=source, root=str(listing.root), frames=recording.n_frames,
                        episodes=recording.n_episodes, skipped=sum(policy.counts.values()),
                        skipped_by_reason=dict(policy.counts), examples=policy.examples,
                        converted={m: n for m, n in modes.items() if m != "RGB"}, source_sizes=dict(sizes),
                        decoded=info.decoded, cache=str(info.path),
                        notes=list(listing.notes), streams=[dict(vars(s)) for s in listing.streams],
                        sync=[r.as_dict() for r in listing.sync])
    report.stream_lines = [*(s.line() for s in listing.streams), *(r.line() for r in listing.sync)]
    return recording, report


def _progress(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="decoding frames", unit="frame", disable=not enabled)
