"""A round trip through `ltfed train`: each streamed source (a ROS bag, an MCAP file, a video with its log, a
LeRobot dataset) trains to the same result as the same frames and steering read from a folder of PNGs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from bags import write_bag, write_folder, write_mcap
from test_data_cli import train
from videos import write_lerobot, write_lerobot_v3, write_log, write_video

from ltfed.data.readers import ReaderConfig, read_source
from ltfed.data.world import WorldConfig, generate_world

H, W = 16, 32


def write_source(kind: str, world, root) -> str:
    """`world`'s episodes as a `kind` source under `root` (one recording per episode)."""
    episodes = [(world.frames[world.episode == e], world.steering_rad[world.episode == e])
                for e in range(world.n_episodes)]
    if kind == "lerobot":
        return f"lerobot:{write_lerobot(root, episodes)}?steering=action[1]"
    if kind == "lerobot-v3":
        return f"lerobot:{write_lerobot_v3(root, episodes)}?steering=action[1]"
    for e, (frames, angles) in enumerate(episodes):
        if kind == "rosbag":
            write_bag(root / f"ep{e}", frames, angles)
        elif kind == "mcap":
            root.mkdir(parents=True, exist_ok=True)
            write_mcap(root / f"ep{e}.mcap", frames, angles)
        else:
            write_video(root / f"ep{e}.mp4", frames)
            write_log(root / f"ep{e}.csv", np.arange(len(frames)) / 15.0, angles)
    return f"{kind}:{root}"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["rosbag", "mcap", "video", "lerobot", "lerobot-v3"])
def test_training_on_a_streamed_source_ends_as_training_on_the_same_frames_from_a_folder(tmp_path, kind):
    pytest.importorskip({"rosbag": "rosbags", "mcap": "mcap_ros2", "video": "av"}.get(kind, "pyarrow"))
    world = generate_world(WorldConfig(n_episodes=6, frames_per_episode=20, height=H, width=W, seed=5))
    source = write_source(kind, world, tmp_path / "stream")
    recording, _ = read_source(source, ReaderConfig(image_height=H, image_width=W), tmp_path / "cache")
    assert np.array_equal(recording.frames, world.frames)
    for e, condition in enumerate(c["condition"] for c in recording.conditions):  # the same episodes, same names
        rows = recording.episode == e
        write_folder(recording.frames[rows], recording.steering_rad[rows], tmp_path / "folder" / condition)
    results = {}
    for name, data in (("stream", source), ("folder", f"folder:{tmp_path / 'folder'}")):
        code, out = train(tmp_path / name, data)
        assert code == 0, out
        results[name] = json.loads((tmp_path / name / "runs" / "real" / "results.json").read_text())[0]
    assert results["stream"]["test_ground_truth"] == results["folder"]["test_ground_truth"]
