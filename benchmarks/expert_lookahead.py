"""How the world's frame-rate expert drives, by how far ahead it looks: the measurement behind
`WorldConfig.expert_lookahead_frames`.

The expert a car steered once per frame is labelled by (`WorldEnv`'s `expert_action_rad`: DAgger's labels, the
noise-free expert's drives) holds its command for a frame interval. Pure pursuit of a point nearer than the
distance covered in that interval overshoots it. Each row drives the same episodes with the expert pursuing
max(`lookahead_m`, k x speed / fps) for one k (k = 0: the recorded driver's 4 m alone), at each frame rate,
and gives the drives' mean interventions per km, mean and max |lateral offset|, mean |heading error|, steering
jerk, and the worst episode's mean |heading error| with its speed. No timings: the numbers are deterministic.

    python benchmarks/expert_lookahead.py [--quick] [--episodes 16] [--fps 2,10] [--k 0,1,1.5,2] [--json out.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from _common import print_table, write_json
from ltfed.data.world import WorldConfig, episode_scene
from ltfed.deploy.drive import ExpertDriver, drive_episode


def expert_drives(world: WorldConfig, episodes: list[int]) -> dict:
    """The frame-rate expert alone on `episodes` of `world`: per-drive means and the worst episode."""
    summaries = [(episode_scene(world, e).speed_mps, drive_episode(ExpertDriver(), world, e).summary())
                 for e in episodes]
    worst_speed, worst = max(summaries, key=lambda item: item[1]["mean_abs_heading_error_rad"])

    def mean(key: str) -> float:
        return float(np.mean([s[key] for _, s in summaries]))

    return {"interventions_per_km": mean("interventions_per_km"), "mean_abs_offset_m": mean("mean_abs_offset_m"),
            "max_abs_offset_m": max(s["max_abs_offset_m"] for _, s in summaries),
            "mean_abs_heading_error_rad": mean("mean_abs_heading_error_rad"),
            "steering_jerk_rad_s2": mean("steering_jerk_rad_s2"),
            "worst_heading_error_rad": worst["mean_abs_heading_error_rad"], "worst_speed_mps": worst_speed}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="4 episodes of 120 frames (seconds)")
    p.add_argument("--episodes", type=int, default=16, help="episodes per row (default 16)")
    p.add_argument("--frames", type=int, default=400, help="frames per episode (default 400, as the demo)")
    p.add_argument("--fps", default="2,10", help="comma-separated frame rates (default 2,10)")
    p.add_argument("--k", default="0,1,1.5,2", help="comma-separated expert_lookahead_frames (default 0,1,1.5,2)")
    p.add_argument("--seed", type=int, default=0, help="the world's seed")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    episodes, frames = (4, 120) if args.quick else (args.episodes, args.frames)
    rates = [float(f) for f in args.fps.split(",")]
    ks = [float(k) for k in args.k.split(",")]
    print(f"the frame-rate expert alone: {episodes} episodes x {frames} frames of a world seeded {args.seed} "
          f"(speeds 5-10 m/s, look-ahead 4 m), per frame rate and k = expert_lookahead_frames")
    rows = []
    for fps in rates:
        for k in ks:
            world = WorldConfig(seed=args.seed, n_episodes=episodes, frames_per_episode=frames, fps=fps,
                                expert_lookahead_frames=k)
            rows.append({"fps": fps, "k": k, **expert_drives(world, list(range(episodes)))})
    print_table(["fps", "k", "interventions/km", "mean |offset| m", "max |offset| m", "mean |heading| rad",
                 "jerk rad/s²", "worst episode |heading| rad (speed m/s)"],
                [[r["fps"], r["k"], r["interventions_per_km"], r["mean_abs_offset_m"], r["max_abs_offset_m"],
                  r["mean_abs_heading_error_rad"], r["steering_jerk_rad_s2"],
                  f"{r['worst_heading_error_rad']:.3f} ({r['worst_speed_mps']:.1f})"] for r in rows])
    write_json(args.json, {"episodes": episodes, "frames": frames, "seed": args.seed,
                           "rows": rows})


if __name__ == "__main__":
    main()
