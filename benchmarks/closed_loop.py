"""Closed-loop speed in the embedded world: frames rendered per second and closed-loop steps per second.

What DAgger and `ltfed drive` pay for, row by row (all on the same episodes of a demo-size world, 48x96 frames):

* offline render: `generate_episode`, the recorded drive rendered in chunks of frames (the baseline: how fast
  the world renders when it knows the whole trajectory in advance);
* online render: `WorldEnv` driven by the noise-free expert, one frame rendered per step where the car is
  (the physics and the expert's command included, no model);
* one car: `ltfed.deploy.drive.drive_episode` with a `StreamingPredictor` of an LTTD at the demo's sizes (one
  model step per frame, one car after the other);
* batched: `ltfed.train.dagger.roll_out` with `--parallel` cars at once (one model step for all of them), as
  DAgger's rollouts and a run's test drives are.

The model is LTTD at its initialisation (seeded): it leaves the lane often, and each departure puts the car back
(as in training), which costs a step like any other. Printed ratios: online against offline rendering, and
batched against one-car steps per second; both measured in this run. Nothing is asserted about timings.

    python benchmarks/closed_loop.py [--quick] [--threads N] [--parallel 16] [--json out.json]
"""

from __future__ import annotations

import time

import torch

from _common import (build_lttd, machine_info, machine_load, parse_args, parser, print_header, print_load, print_table,
                     setup, write_json)
from ltfed.data.world import WorldConfig, generate_episode
from ltfed.data.world_env import WorldEnv
from ltfed.deploy.drive import ExpertDriver, drive_episode
from ltfed.deploy.streaming import StreamingPredictor
from ltfed.train.dagger import roll_out


def expert_steps(world: WorldConfig, episodes: list[int]) -> int:
    """Drive `episodes` with the expert through WorldEnv; the number of steps taken."""
    expert, steps = ExpertDriver(), 0
    for episode in episodes:
        env = WorldEnv(world)
        frame, info = env.reset(options={"episode": episode})
        done = False
        while not done:
            frame, _, terminated, truncated, info = env.step(expert.act(frame, info))
            steps += 1
            done = terminated or truncated
    return steps


def main(argv: list[str] | None = None) -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--parallel", type=int, default=16, help="cars driven at once in the batched rows (default 16)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per row (default: --parallel)")
    p.add_argument("--frames", type=int, default=None, help="frames per episode (default 200, 60 with --quick)")
    args = parse_args(p, argv)
    device = setup(args)
    if device.type != "cpu":
        raise SystemExit("closed_loop.py renders on the CPU: run it without --device cuda")
    frames = args.frames or (60 if args.quick else 200)
    n_episodes = args.episodes or args.parallel
    world = WorldConfig(n_episodes=n_episodes, frames_per_episode=frames, height=args.height, width=args.width)
    episodes = list(range(n_episodes))
    info = machine_info(args, device)
    print_header(f"closed-loop speed: {n_episodes} episodes x {frames} frames, LTTD at its initialisation, "
                 f"batched rows {args.parallel} cars", info)

    model = build_lttd(args, device, history_len=5).eval()
    generate_episode(world, 0)  # warm-up: numpy's first calls, the model's first step
    drive_episode(StreamingPredictor(model), world, 0)

    rows: list[dict] = []

    def measure(name: str, what: str, fn) -> float:
        started = time.perf_counter()
        steps = fn()
        seconds = time.perf_counter() - started
        rows.append({"row": name, "what": what, "steps": int(steps), "seconds": round(seconds, 3),
                     "per_s": round(steps / seconds, 1)})
        return steps / seconds

    offline = measure("offline render", "frames rendered / s", lambda: sum(
        len(generate_episode(world, e)["steering"]) for e in episodes))
    online = measure("online render (expert)", "steps / s", lambda: expert_steps(world, episodes))
    predictor = StreamingPredictor(model)
    with torch.inference_mode():
        one_car = measure("one car (StreamingPredictor)", "steps / s", lambda: sum(
            len(drive_episode(predictor, world, e).distance_m) for e in episodes))
        batched = measure(f"batched ({args.parallel} cars)", "steps / s", lambda: roll_out(
            model, world, episodes, parallel=args.parallel, keep=False).frames)
    ratios = {"online_over_offline_render": round(online / offline, 3),
              "batched_over_one_car": round(batched / one_car, 3)}
    print_table(["row", "what", "steps", "seconds", "per s"],
                [[r["row"], r["what"], r["steps"], r["seconds"], r["per_s"]] for r in rows])
    print(f"online / offline render: {ratios['online_over_offline_render']:.2f}x; "
          f"batched / one car: {ratios['batched_over_one_car']:.2f}x")
    info["load_at_end"] = machine_load()
    print_load(info["load_at_end"], "at end")
    write_json(args.json, {"benchmark": "closed_loop", "machine": info, "rows": rows, "ratios": ratios})


if __name__ == "__main__":
    main()
