"""Videos written by PyAV's own encoder (x264 in RGB at crf 0: lossless) from the embedded world, with a steering
log beside them, and LeRobot datasets (v2.1 layout: meta/info.json, one parquet table and one MP4 per episode)
written with pyarrow and PyAV."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_video(path: Path, frames: np.ndarray, fps: float = 15.0) -> Path:
    """An MP4 of `frames` (n, H, W, 3) uint8 at `fps`, lossless."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264rgb", rate=round(fps), options={"crf": "0"})
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "rgb24"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def write_log(path: Path, times_s: np.ndarray, angles: np.ndarray, speeds: np.ndarray | None = None) -> Path:
    rows = ["timestamp,steering" + (",speed" if speeds is not None else "")]
    for i, (t, a) in enumerate(zip(times_s, angles)):
        rows.append(f"{float(t)!r},{float(a)!r}" + (f",{float(speeds[i])!r}" if speeds is not None else ""))
    path.write_text("\n".join(rows) + "\n")
    return path


def lerobot_info(version: str, episodes: list[tuple[np.ndarray, np.ndarray]], fps: int, camera: str, *,
                 data_path: str, video_path: str) -> dict:
    """meta/info.json of a dataset of `episodes`: a camera, a 2-vector action (throttle, steering), timestamps."""
    height, width = episodes[0][0].shape[1:3]
    return {"codebase_version": version, "robot_type": "car", "fps": fps, "total_episodes": len(episodes),
            "total_frames": sum(len(f) for f, _ in episodes), "chunks_size": 1000, "data_path": data_path,
            "video_path": video_path,
            "features": {camera: {"dtype": "video", "shape": [height, width, 3],
                                  "names": ["height", "width", "channel"]},
                         "action": {"dtype": "float32", "shape": [2], "names": ["throttle", "steering"]},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                         "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                         "episode_index": {"dtype": "int64", "shape": [1], "names": None}}}


def write_lerobot(root: Path, episodes: list[tuple[np.ndarray, np.ndarray]], fps: int = 15,
                  camera: str = "observation.images.front", version: str = "v2.1") -> Path:
    """A LeRobot dataset of `episodes` [(frames, steering)], the steering as action[1] ("steering") beside a
    throttle action[0]."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = lerobot_info(version, episodes, fps, camera,
                        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                        video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    lines = []
    for index, (frames, steering) in enumerate(episodes):
        n = len(frames)
        table = pa.table({"action": [[0.3, float(s)] for s in steering],
                          "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps, type=pa.float32()),
                          "frame_index": np.arange(n), "episode_index": np.full(n, index)})
        path = root / info["data_path"].format(episode_chunk=0, episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        write_video(root / info["video_path"].format(episode_chunk=0, episode_index=index, video_key=camera), frames,
                    fps)
        lines.append(json.dumps({"episode_index": index, "tasks": [f"lap {index}"], "length": n}))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return root


def write_lerobot_v3(root: Path, episodes: list[tuple[np.ndarray, np.ndarray]], fps: int = 15,
                     camera: str = "observation.images.front") -> Path:
    """A LeRobot v3.0 dataset of `episodes`: one table and one MP4 holding them all one after the other, and
    meta/episodes/chunk-000/file-000.parquet saying where each lies (the steering as action[1])."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = lerobot_info("v3.0", episodes, fps, camera,
                        data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                        video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    rows = {"action": [], "timestamp": [], "episode_index": [], "index": []}
    meta = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                            f"videos/{camera}/chunk_index", f"videos/{camera}/file_index",
                            f"videos/{camera}/from_timestamp", f"videos/{camera}/to_timestamp")}
    start = 0
    for index, (frames, steering) in enumerate(episodes):
        n = len(frames)
        rows["action"] += [[0.3, float(s)] for s in steering]
        rows["timestamp"] += (np.arange(n) / fps).tolist()
        rows["episode_index"] += [index] * n
        rows["index"] += list(range(start, start + n))
        for key, value in (("episode_index", index), ("tasks", [f"lap {index}"]), ("length", n),
                           ("data/chunk_index", 0), ("data/file_index", 0), (f"videos/{camera}/chunk_index", 0),
                           (f"videos/{camera}/file_index", 0), (f"videos/{camera}/from_timestamp", start / fps),
                           (f"videos/{camera}/to_timestamp", (start + n) / fps)):
            meta[key].append(value)
        start += n
    table = pa.table({**rows, "timestamp": pa.array(rows["timestamp"], type=pa.float32())})
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table(meta), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    write_video(root / "videos" / camera / "chunk-000" / "file-000.mp4", np.concatenate([f for f, _ in episodes]),
                fps)
    return root
