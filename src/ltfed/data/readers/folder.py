"""`folder:PATH`: the minimal format for your own recordings.

    <root>/<episode>/steering.csv        header `frame,steering` or `frame,steering,timestamp`
    <root>/<episode>/<frame files>       any image files, named in the `frame` column
    <root>/<episode>/meta.json           optional: {"condition": "night_rain", ...} for the episode

One row per frame, in time order. `frame` is the image's path relative to the episode folder,
`steering` the steering angle in radians (positive = left, as ltfed), `timestamp` (optional) in
seconds: it must increase from row to row (a step back is a bad frame) and a step above
gap_factor x the median step starts a new sequence. The episode's condition is its folder name
unless meta.json says otherwise. PATH may also be a single episode folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ltfed.data.readers.base import (EpisodeSpec, Listing, ReaderConfig, csv_records, csv_rows, cut, find_files,
                                     gap_breaks, inside, parse_float, read_text, require_dir)
from ltfed.errors import DataError

CSV_NAME = "steering.csv"


def read_episode(folder: Path, root: Path, config: ReaderConfig) -> list[EpisodeSpec]:
    csv_path = folder / CSV_NAME
    columns, rows = csv_records(csv_path, csv_rows(csv_path, read_text(csv_path, root)), ("frame", "steering"),
                                "frame,steering[,timestamp]")
    if not rows:
        raise DataError(f"{csv_path}: no rows; an episode needs at least one frame")
    files = [inside(folder, r["frame"], f"{csv_path} line {line}") for line, r in rows]
    steering = np.asarray([parse_float(r["steering"], f"{csv_path} line {line} steering") for line, r in rows])
    times, bad = None, {}
    if "timestamp" in columns:
        times = np.asarray([parse_float(r["timestamp"], f"{csv_path} line {line} timestamp") for line, r in rows])
        last = -np.inf
        for k, (line, _) in enumerate(rows):
            if not times[k] > last:
                bad[k] = (f"timestamp {times[k]:g} (line {line} of {csv_path}) is not after the previous row's "
                          f"{last:g}; rows must be in time order")
            else:
                last = times[k]
    name = str(folder.relative_to(root)).replace("\\", "/") if folder != root else folder.name
    info = {"condition": name, "source": str(csv_path), "episode": name}
    meta = folder / "meta.json"
    if meta.exists():
        try:
            extra = json.loads(read_text(meta, root))
        except json.JSONDecodeError as exc:
            raise DataError(f"{meta}: not valid JSON ({exc})") from None
        if not isinstance(extra, dict):
            raise DataError(f"{meta}: must be a JSON object such as {{\"condition\": \"night\"}}")
        info.update(extra)
    spec = EpisodeSpec(files=files, steering=steering, info=info, bad=bad)
    if times is None:
        pieces = [spec]
    else:
        monotone = np.maximum.accumulate(times)  # bad (backward) rows do not make gaps
        pieces = cut(spec, gap_breaks(monotone, config.gap_factor))
    for piece in pieces:
        piece.info["group"] = str(folder)
    return pieces


def read(path: Path, config: ReaderConfig, option: str) -> Listing:
    require_dir(path, "folder", f"a folder of episode folders (each with a {CSV_NAME}) or at one episode folder")
    if (path / CSV_NAME).is_file():
        folders, root = [path], path.parent
    else:
        root = path
        folders = [p.parent for p in find_files(path, (CSV_NAME,))]
        if not folders:
            raise DataError(f"folder:{path}: no episode folder with a {CSV_NAME}; see docs/data.md, 'Bring your data'")
    episodes = []
    for folder in folders:
        episodes += read_episode(folder, root, config)
    return Listing(root=root, episodes=episodes)
