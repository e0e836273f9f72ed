"""One rank of the 4-process DFL equivalence test (and of the rank-failure test): run as a script.

`python dist_worker.py OUT [--fail-rank R [--hang-seconds S]] [--other-data-rank R]
[--state DIR [--resume]] [--kill-rank R --kill-after-round N] [--drop-silent] [--availability P | --trace CSV]
[--linger S] [--again] [--validate]` under torchrun (or with RANK, WORLD_SIZE, MASTER_ADDR,
MASTER_PORT set): trains this rank's silo of `inputs(world)` and writes `OUT/rank<R>.safetensors`
(its silo's final state), rank 0 also `OUT/global.safetensors` and `OUT/log.json`. The first thing
it writes is `OUT/pid<R>`, so the test can kill every process it started, whatever happens.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROUNDS, LOCAL_STEPS = 2, 2


def inputs(world: int, *, transport: str = "distributed", timeout_s: float = 30.0, rounds: int = ROUNDS,
           checkpoint_every: int = ROUNDS, drop_silent: bool = False, availability: float = 1.0, trace: str = ""):
    """(template, silos, fed, train, A): a tiny LTTD without dropout on a `world`-node ring (silos up with
    probability `availability`, or per the trace file `trace`)."""
    from test_simulator import TINY, TRAIN, brightness_world

    from ltfed.federated.overlays import build_overlay
    from ltfed.federated.config import AvailabilityConfig, FederationConfig, MonitorConfig, TransportConfig
    from ltfed.federated.topology import load_topology
    from ltfed.models import build

    torch.manual_seed(0)
    template = build(TINY)  # TINY has dropout 0: the transports then agree exactly (see distributed.py)
    silos = brightness_world(world)
    fed = FederationConfig(scenario="dfl", rounds=rounds, local_steps=LOCAL_STEPS, engine="loop",
                           transport=TransportConfig(kind=transport, timeout_s=timeout_s, drop_silent=drop_silent),
                           monitor=MonitorConfig(checkpoint_every=checkpoint_every),
                           availability=AvailabilityConfig(probability=availability, trace=trace))
    A = torch.from_numpy(build_overlay("ring", load_topology(f"synthetic:{world}")).A)
    return template, silos, fed, replace(TRAIN, grad_clip=0.5), A


def validation_silo():
    """Held-out episodes of the opposite task (steering negated), for the runs that select rounds by their
    validation score: the better a round fits the silos, the worse it scores, so the best round is not the last."""
    from dataclasses import replace

    from test_simulator import brightness_world

    held_out = brightness_world(1, seed=7)[0]
    return replace(held_out, steering_rad=-held_out.steering_rad)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--fail-rank", type=int, default=None, help="this rank hangs in round 2 ...")
    parser.add_argument("--hang-seconds", type=float, default=120.0, help="... for this long")
    parser.add_argument("--drop-silent", action="store_true")
    parser.add_argument("--availability", type=float, default=1.0)
    parser.add_argument("--trace", default="")
    parser.add_argument("--linger", type=float, default=0.0, help="rank 0 (the store) stays this long at the end")
    parser.add_argument("--again", action="store_true", help="then train a second model (rank 0: OUT/log2.json)")
    parser.add_argument("--timeout", type=float, default=30.0)
    parser.add_argument("--other-data-rank", type=int, default=None, help="this rank claims to read other data")
    parser.add_argument("--rounds", type=int, default=ROUNDS)
    parser.add_argument("--checkpoint-every", type=int, default=ROUNDS)
    parser.add_argument("--state", type=Path, default=None, help="save (and --resume from) rank states here")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--kill-rank", type=int, default=None, help="this rank SIGKILLs itself ...")
    parser.add_argument("--kill-after-round", type=int, default=None, help="... once it has logged this round")
    parser.add_argument("--validate", action="store_true",
                        help="rank 0 scores `validation_silo()` every round and returns the best round's model "
                             "(OUT/selected.json: the round and its score)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    (args.out / f"pid{rank}").write_text(str(os.getpid()))
    from safetensors.torch import save_file

    from ltfed.federated.distributed import run_dfl_rank, shutdown
    from ltfed.federated.rounds import Mixing

    template, silos, fed, train, A = inputs(world, timeout_s=args.timeout, rounds=args.rounds,
                                            checkpoint_every=args.checkpoint_every, drop_silent=args.drop_silent,
                                            availability=args.availability, trace=args.trace)

    def sampler(round_index, rng):  # the static ring through the time-varying path; a hang on demand
        if rank == args.fail_rank and round_index == 1:
            time.sleep(args.hang_seconds)
        return A.numpy()

    log = []

    def record(entry):
        log.append(entry)
        if rank == args.kill_rank and entry["round"] == args.kill_after_round:
            os.kill(os.getpid(), signal.SIGKILL)
    mixing = Mixing(matrix=A) if args.fail_rank is None else Mixing(sampler=sampler)
    data_key = "other data" if rank == args.other_data_rank else "the data"
    from ltfed.federated.rounds import BestRound

    selection = BestRound()
    validation = validation_silo() if args.validate and rank == 0 else None
    result = run_dfl_rank(template, silos[rank], None, fed, train, mixing=mixing, progress=False, log=record,
                          data_key=data_key, state_dir=args.state, label="lttd", resume=args.resume,
                          validation=validation, selection=selection)
    if validation is not None:
        (args.out / "selected.json").write_text(json.dumps({"round": selection.round, "score": selection.val_rmse}))
    save_file({k: v.contiguous() for k, v in result.silo_state.items()}, str(args.out / f"rank{rank}.safetensors"))
    if rank == 0:
        save_file({k: v.contiguous() for k, v in result.global_model.state_dict().items()},
                  str(args.out / "global.safetensors"))
        (args.out / "log.json").write_text(json.dumps(log))
    if args.again:  # a second model in the same process group (after a drop: over the ranks left)
        log.clear()
        run_dfl_rank(template, silos[rank], None, fed, train, mixing=mixing, progress=False, log=log.append,
                     data_key=data_key, label="second")
        if rank == 0:
            (args.out / "log2.json").write_text(json.dumps(log))
    if rank == 0:
        time.sleep(args.linger)
    shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
