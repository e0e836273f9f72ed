"""`udacity:PATH`: the Udacity challenge's `interpolated.csv` and the simulator's `driving_log.csv`.

PATH is one CSV file or a folder searched (recursively) for `interpolated.csv` and
`driving_log.csv`; each CSV is one drive whose images are relative to the CSV's folder.

* `interpolated.csv` (header `index,timestamp,width,height,frame_id,filename,angle,torque,speed,
  lat,long,alt`): rows with `frame_id` `center_camera` (and `left_camera`/`right_camera` if
  `udacity_cameras` asks), `angle` in radians, sorted by `timestamp` (ns); a repeated timestamp is
  a bad frame; a step above gap_factor x the median step starts a new sequence.
* `driving_log.csv` (no header, or the header the sample data ships: `center,left,right,steering,
  throttle,brake,speed`): rows in recording order, steering in [-1, 1] times
  `sim_steering_scale_rad` (25 degrees). Absolute image paths (recorded on another machine) are
  looked up as `IMG/<file name>` beside the CSV. Timestamps come from the simulator's file names
  (`center_YYYY_MM_DD_HH_MM_SS_mmm.jpg`) when they have them: a gap starts a new sequence and a
  step back in time is a bad frame.

Side cameras are episodes of their own, sharing the centre camera's condition and `group` (so a
split never separates them), with steering +correction (left) / -correction (right).
"""

from __future__ import annotations

import datetime as dt
import os
import re
from pathlib import Path

import numpy as np

from ltfed.data.readers.base import (EpisodeSpec, Listing, ReaderConfig, csv_records, csv_rows, cut, find_files,
                                     gap_breaks, inside, parse_float, read_text, require_dir)
from ltfed.errors import DataError

INTERPOLATED_COLUMNS = ("timestamp", "frame_id", "filename", "angle")
CAMERA_IDS = {"center": "center_camera", "left": "left_camera", "right": "right_camera"}
SIM_COLUMNS = ("center", "left", "right", "steering", "throttle", "brake", "speed")
SIM_TIME = re.compile(r"(\d{4})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{3})")


def _side_offset(camera: str, config: ReaderConfig) -> float:
    return {"center": 0.0, "left": 1.0, "right": -1.0}[camera] * config.side_camera_correction_rad


def _episodes(csv_path: Path, root: Path, camera: str, files: list[str], steering: np.ndarray,
              times: np.ndarray | None, bad: dict[int, str], config: ReaderConfig) -> list[EpisodeSpec]:
    rel = csv_path.parent.relative_to(root) if csv_path.parent != root else Path(csv_path.parent.name)
    info = {"condition": str(rel).replace("\\", "/") or csv_path.parent.name, "source": str(csv_path),
            "camera": camera}
    spec = EpisodeSpec(files=files, steering=steering + _side_offset(camera, config), info=info, bad=bad)
    breaks = gap_breaks(times, config.gap_factor) if times is not None else np.zeros(len(files), bool)
    pieces = cut(spec, breaks)
    for k, piece in enumerate(pieces):
        piece.info["group"] = f"{csv_path}#{k}"
    return pieces


def read_interpolated(csv_path: Path, root: Path, config: ReaderConfig,
                      rows: list[tuple[int, list[str]]]) -> list[EpisodeSpec]:
    """The episodes of one interpolated.csv (its CSV `rows`, header first)."""
    _, rows = csv_records(csv_path, rows, INTERPOLATED_COLUMNS, f"index,timestamp,width,height,frame_id,filename,"
                          f"angle,... (at least {','.join(INTERPOLATED_COLUMNS)})")
    out = []
    for camera in config.udacity_cameras:
        chosen = [(line, r) for line, r in rows if r["frame_id"] == CAMERA_IDS[camera]]
        if not chosen:
            continue
        stamps = []
        for line, r in chosen:
            try:
                stamps.append(int(r["timestamp"]))
            except (TypeError, ValueError):
                raise DataError(f"{csv_path} line {line}: timestamp {r['timestamp']!r} is not an integer "
                                f"(nanoseconds); fix the value") from None
        order = sorted(range(len(chosen)), key=lambda i: stamps[i])
        times = np.asarray([stamps[i] for i in order], dtype=np.float64)
        files = [inside(csv_path.parent, chosen[i][1]["filename"], f"{csv_path} line {chosen[i][0]}") for i in order]
        steering = np.asarray([parse_float(chosen[i][1]["angle"], f"{csv_path} line {chosen[i][0]} angle")
                               for i in order])
        bad = {k: f"timestamp {int(times[k])} repeats the previous {camera} frame's "
                  f"(line {chosen[order[k]][0]}); remove the duplicate row"
               for k in range(1, len(order)) if times[k] <= times[k - 1]}
        out += _episodes(csv_path, root, camera, files, steering, times, bad, config)
    if not out:
        raise DataError(f"{csv_path}: no rows with frame_id in {[CAMERA_IDS[c] for c in config.udacity_cameras]}")
    return out


def _sim_image(csv_path: Path, text: str, where: str) -> str:
    text = text.strip()
    if os.path.isabs(text) or re.match(r"^[A-Za-z]:[\\/]", text):
        # a path on the recording machine: the simulator saves images in IMG/ beside the log
        return str(csv_path.parent / "IMG" / re.split(r"[\\/]", text)[-1])
    return inside(csv_path.parent, text.replace("\\", "/"), where)


def _sim_time(name: str) -> float | None:
    m = SIM_TIME.search(os.path.basename(name))
    if not m:
        return None
    y, mo, d, h, mi, s, ms = (int(g) for g in m.groups())
    try:
        return dt.datetime(y, mo, d, h, mi, s, ms * 1000).timestamp()
    except ValueError:
        return None


def read_driving_log(csv_path: Path, root: Path, config: ReaderConfig,
                     rows: list[tuple[int, list[str]]]) -> list[EpisodeSpec]:
    """The episodes of one simulator driving_log.csv (its CSV `rows`)."""
    if rows and rows[0][1][0].strip() == "center":
        rows = rows[1:]  # the sample data's header line
    for line, r in rows:
        if len(r) < 4:
            raise DataError(f"{csv_path} line {line}: {len(r)} columns; driving_log.csv rows are "
                            f"{','.join(SIM_COLUMNS)}")
    if not rows:
        raise DataError(f"{csv_path}: no rows")
    out = []
    column = {"center": 0, "left": 1, "right": 2}
    for camera in config.udacity_cameras:
        files = [_sim_image(csv_path, r[column[camera]], f"{csv_path} line {line}") for line, r in rows]
        steering = np.asarray([parse_float(r[3], f"{csv_path} line {line} steering") for line, r in rows])
        steering = steering * config.sim_steering_scale_rad
        stamps = [_sim_time(f) for f in files]
        times = np.asarray(stamps, dtype=np.float64) if all(s is not None for s in stamps) else None
        bad = {}
        if times is not None:
            bad = {k: f"time {os.path.basename(files[k])} is not after the previous row's "
                      f"(line {rows[k][0]}); rows must be in recording order"
                   for k in range(1, len(files)) if times[k] <= times[k - 1]}
        out += _episodes(csv_path, root, camera, files, steering, times, bad, config)
    return out


def read(path: Path, config: ReaderConfig, option: str) -> Listing:
    if path.is_file() and path.suffix.lower() == ".csv":
        root, csvs = path.parent, [path]
    else:
        require_dir(path, "udacity", "interpolated.csv, driving_log.csv or a folder holding them (in any subfolder)")
        root = path
        csvs = find_files(path, ("interpolated.csv", "driving_log.csv"))
        if not csvs:
            raise DataError(f"udacity:{path}: no interpolated.csv or driving_log.csv in it or its subfolders")
    episodes: list[EpisodeSpec] = []
    for csv_path in csvs:
        rows = csv_rows(csv_path, read_text(csv_path, root))
        if rows and "frame_id" in (c.strip() for c in rows[0][1]):
            episodes += read_interpolated(csv_path, root, config, rows)
        else:
            episodes += read_driving_log(csv_path, root, config, rows)
    return Listing(root=root, episodes=episodes)
