"""DFL round time and bytes per silo: the in-process simulator versus torch.distributed, 4 processes.

Both transports run the same DPASGD on the same 4 silos (a ring from the overlay code on
synthetic:4), the same LTTD head (h = 128, d_z = 256) on cached frozen-backbone features (seeded
random tokens shaped like the compact CNN's, 19 × 64), `--local-steps` steps of 4 runs × 8 targets
per silo per round. The simulator runs every silo in this process (loop engine and batched
engine, `--threads` torch threads); torch.distributed runs one `torchrun --standalone` rank per
silo (gloo, 1 thread each: 4 processes on however many cores this machine has) and its round time
is rank 0's wall-clock of a round (local steps, exchange, the round's loss all-reduce).

Bytes per silo per round: for torch.distributed the payload each rank sent (measured by the
transport: out-degree × P × 4 bytes); for the simulator nothing moves, and the column shows what
the same mixing would send. The monitoring all-reduce (global average for evaluation) runs only
on the last round here and is not in either number. Medians over the timed rounds, after one
warm-up round. Prints ratios measured in this run; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, random_feature_silos, write_json  # noqa: E402

from ltfed.federated.distributed import gossip_bytes, run_dfl_rank, shutdown, silo_buffer  # noqa: E402
from ltfed.federated.overlays import build_overlay  # noqa: E402
from ltfed.federated.simulator import FederationConfig, run_federation  # noqa: E402
from ltfed.federated.topology import load_topology  # noqa: E402
from ltfed.models import ModelConfig, build  # noqa: E402
from ltfed.models.backbones import BackboneConfig  # noqa: E402
from ltfed.models.lttd import LTTDConfig  # noqa: E402
from ltfed.train.loop import TrainConfig  # noqa: E402

SILOS, N_TOKENS, DIM, HISTORY, FRAMES = 4, 19, 64, 5, 80


def inputs(args: argparse.Namespace, engine: str):
    """(template, silos, features, fed, train, A): identical in every process for the same args."""
    silos, features = random_feature_silos(SILOS, FRAMES, args.seed, n_tokens=N_TOKENS, dim=DIM)
    torch.manual_seed(args.seed)
    template = build(ModelConfig(name="lttd", history_len=HISTORY,
                                 backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=DIM, frozen=True),
                                 fusion=LTTDConfig(hidden_dim=128, joint_dim=256, dropout=0.0)))
    rounds, distributed = args.rounds + 1, engine == "distributed"  # + one warm-up round
    fed = FederationConfig(scenario="dfl", rounds=rounds, local_steps=args.local_steps, eval_every=rounds,
                           engine="loop" if distributed else engine, checkpoint_every=0, seed=args.seed,
                           timeout_s=120, transport="distributed" if distributed else "simulator")
    train = TrainConfig(runs_per_batch=4, targets_per_run=8, augment_flip=False, augment_shift_px=0,
                        warmup_steps=0, schedule="constant")
    A = torch.from_numpy(build_overlay("ring", load_topology(f"synthetic:{SILOS}")).A)
    return template, silos, features, fed, train, A


def simulator_row(args: argparse.Namespace, engine: str) -> dict:
    template, silos, features, fed, train, A = inputs(args, engine)
    log: list[dict] = []
    run_federation(template, silos, None, fed, train, consensus=A, features=features, progress=False, log=log.append)
    numel = silo_buffer(template.state_dict())[0].numel()
    return {"transport": f"simulator ({engine} engine, {torch.get_num_threads()} threads)",
            "ms_per_round": float(np.median([e["seconds"] for e in log[1:]]) * 1e3),
            "bytes_per_silo": float(np.mean([gossip_bytes(A, i, numel) for i in range(SILOS)])), "measured": False}


def worker(args: argparse.Namespace) -> None:
    """One torchrun rank: its silo's rounds; rank 0 writes the timings to --out."""
    torch.set_num_threads(1)
    rank = int(os.environ["RANK"])
    template, silos, features, fed, train, A = inputs(args, "distributed")
    log: list[dict] = []
    result = run_dfl_rank(template, silos[rank], None, fed, train, consensus=A, features=features[rank],
                          progress=False, log=log.append)
    if rank == 0:
        args.out.write_text(json.dumps({"seconds": [e["seconds"] for e in log],
                                        "bytes_per_silo": [e["bytes_sent"] for e in log],
                                        "rank0_bytes": result.bytes_sent}))
    shutdown()


def distributed_row(args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "rank0.json"
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(SILOS),
                   __file__, "--worker", "--out", str(out), "--rounds", str(args.rounds),
                   "--local-steps", str(args.local_steps), "--seed", str(args.seed)]
        done = subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                              timeout=600)
        if done.returncode != 0:
            raise SystemExit(f"torchrun failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
        result = json.loads(out.read_text())
    # the last round also averages the silos for evaluation (monitoring): not a gossip round, left out
    seconds = result["seconds"][1:-1] or result["seconds"][1:]
    return {"transport": f"torch.distributed ({SILOS} processes, gloo, 1 thread each)",
            "ms_per_round": float(np.median(seconds) * 1e3),
            "bytes_per_silo": float(np.mean(result["bytes_per_silo"])), "measured": True}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="5 timed rounds instead of 20")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the simulator (default 2)")
    p.add_argument("--local-steps", type=int, default=2)
    p.add_argument("--rounds", type=int, default=None, help="timed rounds (default 20, --quick 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.rounds = args.rounds or (5 if args.quick else 20)
    if args.worker:
        worker(args)
        return
    torch.set_num_threads(args.threads)
    info = {"torch": torch.__version__, "cpu_count": os.cpu_count(), "silos": SILOS, "rounds": args.rounds,
            "local_steps": args.local_steps, "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]}
    print("DFL rounds: in-process simulator versus torch.distributed")
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items()))
    rows = [simulator_row(args, "loop"), simulator_row(args, "batched"), distributed_row(args)]
    base = rows[0]["ms_per_round"]
    print_table(["transport", "ms/round (p50)", "bytes/silo/round", "measured bytes", "time vs simulator loop"],
                [[r["transport"], r["ms_per_round"], f"{r['bytes_per_silo']:,.0f}", r["measured"],
                  f"{r['ms_per_round'] / base:.2f}x"] for r in rows])
    print(f"model: {rows[-1]['bytes_per_silo'] / 4:,.0f} floats per silo buffer (parameters + float buffers)")
    write_json(args.json, {"info": info, "rows": rows})


if __name__ == "__main__":
    main()
