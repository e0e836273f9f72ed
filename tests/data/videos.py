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


def write_lerobot(root: Path, episodes: list[tuple[np.ndarray, np.ndarray]], fps: int = 15,
                  camera: str = "observation.images.front", version: str = "v2.1") -> Path:
    """A LeRobot dataset of `episodes` [(frames, steering)], the steering as action[1] ("steering") beside a
    throttle action[0]."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    height, width = episodes[0][0].shape[1:3]
    info = {"codebase_version": version, "robot_type": "car", "fps": fps, "total_episodes": len(episodes),
            "total_frames": sum(len(f) for f, _ in episodes), "chunks_size": 1000,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {camera: {"dtype": "video", "shape": [height, width, 3],
                                  "names": ["height", "width", "channel"]},
                         "action": {"dtype": "float32", "shape": [2], "names": ["throttle", "steering"]},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                         "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                         "episode_index": {"dtype": "int64", "shape": [1], "names": None}}}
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
