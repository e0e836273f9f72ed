"""`lerobot:PATH?camera=FEATURE&steering=COLUMN`: a LeRobot dataset folder, read without installing lerobot
(PyAV for the videos, pyarrow for the tables: `pip install 'ltfed[video]'`).

`meta/info.json` gives the frame rate, the features and the path templates `data_path` and `video_path`:
  v2.0, v2.1  one parquet table per episode and one MP4 per episode and camera; `meta/episodes.jsonl`, where
              present, each episode's tasks;
  v3.0        tables and MP4s that each hold several episodes one after the other; `meta/episodes/*/*.parquet`
              gives each episode's table and video file and where it lies in the video
              (`videos/<camera>/from_timestamp`, `to_timestamp`).
Each episode is one sequence whose condition is `episode_<index>` and whose `task` is its first task.

Query keys:
  camera    the video feature (`observation.images.front`); optional where the dataset has one.
  steering  the column holding the steering: a scalar column (`steering`), one element of a vector column by
            index (`action[0]`) or by the name its feature lists (`action.steering`). In
            `data.reader.steering_unit`.
  speed     the same for the speed (m/s), where the unit is yaw_rate.
  silos     the federation's silos: a mapping file, or `task` (one silo per task; `streams.assign_silos`).

Every frame's time is its presentation time in the episode's video; each table row's is its `timestamp`
column (seconds from the episode's start, as LeRobot writes them). Frames get the steering of the rows at
their times (`timesync.synchronise`) as a bag's frames do.

Bad input, one line naming the file: a folder without meta/info.json, another codebase version, a camera or
column the dataset lacks (the line lists those it has), an index beyond a vector's length, a missing table
or video, and a video shorter than its table.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from ltfed.data.readers.base import ReaderConfig
from ltfed.data.readers.streams import BadFrame, Container, StreamListing, add_synchronised, listing_settings
from ltfed.data.readers.timesync import steering_angle_rad
from ltfed.data.readers.video import check_covers, frame_times_ns, require_av, video_payloads
from ltfed.errors import ConfigError, DataError

QUERY_KEYS = ("camera", "steering", "speed", "silos")  # silos: every stream kind's (`streams.assign_silos`)
VERSIONS = ("v2.0", "v2.1", "v3.0")
COLUMN = re.compile(r"^(?P<name>[^\[\]]+?)(\[(?P<index>\d+)\])?$")


def require_pyarrow() -> Any:
    try:
        import pyarrow.parquet as parquet
    except ImportError:
        raise ConfigError("lerobot sources need pyarrow: pip install 'ltfed[video]'") from None
    return parquet


def read_info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DataError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: not valid JSON ({error})") from None
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise DataError(f"{path}: codebase_version {version!r} is not read (this reader reads {list(VERSIONS)})")
    for key in ("fps", "features", "data_path", "video_path", "total_episodes"):
        if key not in info:
            raise DataError(f"{path}: lacks {key!r}")
    return info


def read_tasks(root: Path) -> dict[int, str]:
    """episode index -> its first task, from meta/episodes.jsonl where present."""
    path = root / "meta" / "episodes.jsonl"
    tasks: dict[int, str] = {}
    if path.is_file():
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                tasks[int(entry["episode_index"])] = str((entry.get("tasks") or [""])[0])
            except (ValueError, KeyError, TypeError):
                raise DataError(f"{path}: line {number} is not an episode entry") from None
    return tasks


def column_values(table: Any, spec: str, features: dict[str, Any], where: str) -> np.ndarray:
    """(n,) float64 of the column `spec` names (module docstring: `name`, `name[i]`, `name.element`)."""
    columns = list(table.column_names)
    name, element = spec, None
    match = COLUMN.match(spec)
    if spec not in columns and match and match.group("index") is not None:
        name, element = match.group("name"), int(match.group("index"))
    elif spec not in columns and "." in spec:
        head, _, tail = spec.rpartition(".")
        names = features.get(head, {}).get("names")
        names = names if isinstance(names, list) else sum((list(v) for v in (names or {}).values()), [])
        if head in columns and tail in names:
            name, element = head, names.index(tail)
    if name not in columns:
        raise DataError(f"{where}: no column {spec!r}; the table has {columns}")
    values = table.column(name).to_pylist()
    try:
        if element is None:
            return np.asarray(values, dtype=np.float64)
        lengths = {len(v) for v in values}
        if min(lengths) <= element:
            raise DataError(f"{where}: {name} has {min(lengths)} elements, no [{element}]")
        return np.asarray([v[element] for v in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: column {spec!r} is not numbers") from None


def read(path: Path, config: ReaderConfig, query: dict[str, str], *, kind: str = "lerobot",
         bad: BadFrame) -> StreamListing:
    """The `StreamListing` of every episode of the LeRobot dataset at `path` (module docstring)."""
    require_av()
    parquet = require_pyarrow()
    if not path.is_dir():
        raise DataError(f"{path}: not found, or not a folder (a LeRobot dataset is a folder with meta/info.json)")
    info = read_info(path)
    features = info["features"]
    cameras = [k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video"]
    camera = query.get("camera")
    if camera is None:
        if len(cameras) != 1:
            raise DataError(f"{path}: name the camera (camera=FEATURE): video features {cameras}")
        camera = cameras[0]
    if camera not in cameras:
        raise DataError(f"{path}: no video feature {camera!r}; the dataset has {cameras}")
    if "steering" not in query:
        raise DataError(f"{path}: name the steering column (steering=COLUMN, COLUMN[i] or COLUMN.name); features: "
                        f"{[k for k in features if k not in cameras]}")
    if config.steering_unit == "yaw_rate" and "speed" not in query:
        raise DataError(f"{path}: steering_unit = yaw_rate needs the speed column (speed=COLUMN)")
    listing = StreamListing(root=path, containers=[], episodes=[], settings=listing_settings(config, query))
    if info["codebase_version"] == "v3.0":
        _read_files(path, info, camera, query, config, bad, listing, parquet)
    else:
        _read_episodes(path, info, camera, query, config, bad, listing, parquet)
    if not listing.containers:
        raise DataError(f"{path}: meta/info.json lists no episode")
    return listing


def _angles(values: np.ndarray, speeds: np.ndarray | None, config: ReaderConfig) -> np.ndarray:
    return steering_angle_rad(values, config.steering_unit, steering_ratio=config.steering_ratio,
                              wheelbase_m=config.wheelbase_m, speed_mps=speeds, min_speed_mps=config.min_speed_mps)


def _read_episodes(path: Path, info: dict[str, Any], camera: str, query: dict[str, str], config: ReaderConfig,
                   bad: BadFrame, listing: StreamListing, parquet: Any) -> None:
    """v2: one table and one video per episode, each video its own container."""
    features = info["features"]
    chunk = int(info.get("chunks_size", 1000))
    tasks = read_tasks(path)
    for episode in range(int(info["total_episodes"])):
        keys = {"episode_chunk": episode // chunk, "episode_index": episode, "video_key": camera}
        table_path = path / info["data_path"].format(**keys)
        video = path / info["video_path"].format(**keys)
        for needed in (table_path, video):
            if not needed.is_file():
                raise DataError(f"{needed}: not found (episode {episode} of {info['total_episodes']})")
        try:
            table = parquet.read_table(table_path)
        except Exception as error:  # noqa: BLE001 - pyarrow's failure is this file's, in one line
            raise DataError(f"{table_path}: cannot read this table ({type(error).__name__}: {error})") from None
        where = str(table_path)
        times = column_values(table, "timestamp", features, where)
        values = column_values(table, query["steering"], features, where)
        speeds = column_values(table, query["speed"], features, where) if "speed" in query else None
        if len(times) > 1 and np.any(np.diff(times) < 0):
            raise DataError(f"{table_path}: the timestamps go back at row {int(np.argmax(np.diff(times) < 0)) + 1}")
        frame_ns = frame_times_ns(video)
        steer_ns = np.round(times * 1e9).astype(np.int64)
        check_covers(video, frame_ns, steer_ns, config.sync_tolerance_ms, "table")
        angles = _angles(values, speeds, config)
        stat = table_path.stat()
        container = Container(path=video, identity=f"{camera}|{table_path}|{stat.st_size}|{stat.st_mtime_ns}",
                              times_ns=frame_ns, payloads=video_payloads(video, len(frame_ns)),
                              decode_payload=lambda image: image)
        extra = {"task": tasks[episode]} if episode in tasks else {}
        add_synchronised(listing, container, f"episode_{episode:06d}", query["steering"], steer_ns, angles, config,
                         bad, info=extra)


def _read_files(path: Path, info: dict[str, Any], camera: str, query: dict[str, str], config: ReaderConfig,
                bad: BadFrame, listing: StreamListing, parquet: Any) -> None:
    """v3: tables and videos holding several episodes; each video file one container, each episode the frames
    between its from_timestamp and to_timestamp there."""
    import pyarrow as pa

    features = info["features"]
    metas = sorted((path / "meta" / "episodes").rglob("*.parquet"))
    if not metas:
        raise DataError(f"{path}: a v3.0 dataset without meta/episodes/*/*.parquet")
    try:
        episodes = pa.concat_tables([parquet.read_table(m) for m in metas]).to_pylist()
    except Exception as error:  # noqa: BLE001 - pyarrow's failure is these files', in one line
        raise DataError(f"{path / 'meta' / 'episodes'}: cannot read the episode tables ({type(error).__name__}: "
                        f"{error})") from None
    key = f"videos/{camera}"
    needed = ["episode_index", "data/chunk_index", "data/file_index", f"{key}/chunk_index", f"{key}/file_index",
              f"{key}/from_timestamp", f"{key}/to_timestamp"]
    missing = [c for c in needed if episodes and c not in episodes[0]]
    if missing:
        raise DataError(f"{metas[0]}: lacks {missing}")
    half_frame_ns = 0.5e9 / float(info["fps"])
    containers: dict[Path, Container] = {}
    tables: dict[Path, tuple[Any, np.ndarray]] = {}
    episodes.sort(key=lambda e: (e[f"{key}/chunk_index"], e[f"{key}/file_index"], e[f"{key}/from_timestamp"]))
    for entry in episodes:
        episode = int(entry["episode_index"])
        video = path / info["video_path"].format(video_key=camera, chunk_index=entry[f"{key}/chunk_index"],
                                                 file_index=entry[f"{key}/file_index"])
        table_path = path / info["data_path"].format(chunk_index=entry["data/chunk_index"],
                                                     file_index=entry["data/file_index"])
        for file in (video, table_path):
            if not file.is_file():
                raise DataError(f"{file}: not found (episode {episode})")
        if table_path not in tables:
            try:
                table = parquet.read_table(table_path)
            except Exception as error:  # noqa: BLE001 - pyarrow's failure is this file's, in one line
                raise DataError(f"{table_path}: cannot read this table ({type(error).__name__}: {error})") from None
            tables[table_path] = (table, np.asarray(column_values(table, "episode_index", features, str(table_path))))
        table, owner = tables[table_path]
        rows = table.filter(pa.array(owner == episode))
        where = f"{table_path} (episode {episode})"
        times = column_values(rows, "timestamp", features, where)
        values = column_values(rows, query["steering"], features, where)
        speeds = column_values(rows, query["speed"], features, where) if "speed" in query else None
        if len(times) > 1 and np.any(np.diff(times) < 0):
            raise DataError(f"{where}: the timestamps go back at row {int(np.argmax(np.diff(times) < 0)) + 1}")
        if video not in containers:
            frame_ns = frame_times_ns(video)
            stat = table_path.stat()
            containers[video] = Container(path=video, identity=f"{camera}|{table_path}|{stat.st_size}|"
                                                               f"{stat.st_mtime_ns}", times_ns=frame_ns,
                                          payloads=video_payloads(video, len(frame_ns)),
                                          decode_payload=lambda image: image)
        container = containers[video]
        start_ns, end_ns = (float(entry[f"{key}/{k}"]) * 1e9 for k in ("from_timestamp", "to_timestamp"))
        inside = np.flatnonzero((container.times_ns >= start_ns - half_frame_ns)
                                & (container.times_ns < end_ns - half_frame_ns))
        if not len(inside):
            raise DataError(f"{video}: no frame between {start_ns / 1e9:.3f} s and {end_ns / 1e9:.3f} s "
                            f"(episode {episode}): a video shorter than its episodes")
        steer_ns = np.round(start_ns + times * 1e9).astype(np.int64)
        tasks = entry.get("tasks") or []
        extra = {"task": str(tasks[0])} if tasks else {}
        add_synchronised(listing, container, f"episode_{episode:06d}", query["steering"], steer_ns,
                         _angles(values, speeds, config), config, bad, info=extra, frames=inside)
