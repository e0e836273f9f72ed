"""Round time and bytes per silo: the in-process simulator versus torch.distributed (4 processes) and Flower.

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

Flower (SFL, FedAvg) is a different scenario, so it gets its own like-for-like baseline: the
simulator's SFL on 2 silos with exactly the Flower run's config (same head, same local steps and
batches, same rounds), against a loopback deployment of `ltfed.federated.flower` (one insecure
SuperLink, 2 SuperNodes, `flwr run`; `ltfed.federated.flower.deploy.LoopbackDeployment`). Both
read the same 2 recordings (seeded random 16 x 32 frames written as `folder:` PNGs) and use the
frozen backbone's cached features. The Flower round time is the server's wall-clock of a round
(`seconds` in its metrics.jsonl: sending the model, every SuperNode's ClientApp process training,
the replies, FedAvg); bytes per client per round is the app's `bytes_per_client` (the model down
and the trained model up: the whole state dict, frozen backbone included). Medians over the timed
rounds, after one warm-up round; the last round (which also evaluates) is not timed. `--no-flower`
skips both SFL rows; they are skipped with a reason when flwr is not importable.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, random_feature_silos, write_json  # noqa: E402

from ltfed.config import to_dict  # noqa: E402
from ltfed.data.features import load_or_encode  # noqa: E402
from ltfed.data.readers import ReaderConfig, read_source  # noqa: E402
from ltfed.federated.distributed import gossip_bytes, run_dfl_rank, shutdown, silo_buffer  # noqa: E402
from ltfed.federated.overlays import build_overlay  # noqa: E402
from ltfed.federated.flower import payload_bytes  # noqa: E402
from ltfed.federated.simulator import FederationConfig, run_federation, silo_train_config  # noqa: E402
from ltfed.federated.topology import load_topology  # noqa: E402
from ltfed.models import ModelConfig, build  # noqa: E402
from ltfed.models.backbones import BackboneConfig  # noqa: E402
from ltfed.models.lttd import LTTDConfig  # noqa: E402
from ltfed.train.loop import TrainConfig  # noqa: E402

SILOS, N_TOKENS, DIM, HISTORY, FRAMES = 4, 19, 64, 5, 80
FLOWER_SILOS = 2
MODEL = ModelConfig(name="lttd", history_len=HISTORY,
                    backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=DIM, frozen=True),
                    fusion=LTTDConfig(hidden_dim=128, joint_dim=256, dropout=0.0))


def train_config(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(runs_per_batch=4, targets_per_run=8, augment_flip=False, augment_shift_px=0,
                       warmup_steps=0, schedule="constant", seed=args.seed)


def inputs(args: argparse.Namespace, engine: str):
    """(template, silos, features, fed, train, A): identical in every process for the same args."""
    silos, features = random_feature_silos(SILOS, FRAMES, args.seed, n_tokens=N_TOKENS, dim=DIM)
    torch.manual_seed(args.seed)
    template = build(MODEL)
    rounds, distributed = args.rounds + 1, engine == "distributed"  # + one warm-up round
    fed = FederationConfig(scenario="dfl", rounds=rounds, local_steps=args.local_steps, eval_every=rounds,
                           engine="loop" if distributed else engine, checkpoint_every=0, seed=args.seed,
                           timeout_s=120, transport="distributed" if distributed else "simulator")
    train = train_config(args)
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


# --------------------------------------------------------------------------- SFL: simulator versus Flower


def write_flower_silos(root: Path, seed: int) -> list[str]:
    """FLOWER_SILOS recordings of 2 episodes x FRAMES/2 seeded random 16 x 32 frames, as `folder:` PNGs."""
    from PIL import Image

    rng = np.random.default_rng([seed, 6])
    sources = []
    for s in range(FLOWER_SILOS):
        for episode in range(2):
            folder = root / f"car{s}" / f"ep{episode}"
            folder.mkdir(parents=True)
            lines = ["frame,steering"]
            for j in range(FRAMES // 2):
                Image.fromarray(rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)).save(folder / f"f_{j:04d}.png")
                lines.append(f"f_{j:04d}.png,{0.1 * rng.standard_normal()!r}")
            (folder / "steering.csv").write_text("\n".join(lines) + "\n")
        sources.append(f"folder:{root / f'car{s}'}")
    return sources


def sfl_run(args: argparse.Namespace, cache: Path):
    """ltfed's RunConfig of the SFL rows: FedAvg over FLOWER_SILOS silos, timed rounds + warm-up + the last."""
    from ltfed.pipeline import DataConfig, RunConfig

    rounds = args.flower_rounds + 2  # + one warm-up round, + the last round (it evaluates: not timed)
    fed = FederationConfig(scenario="sfl", rounds=rounds, local_steps=args.local_steps, eval_every=rounds,
                           engine="loop", checkpoint_every=0, seed=args.seed)
    data = DataConfig(source="embedded", reader=ReaderConfig(image_height=16, image_width=32), cache_dir=str(cache))
    return RunConfig(model=MODEL, train=train_config(args), federation=fed, data=data)


def simulator_sfl_row(args: argparse.Namespace, run, sources: list[str]) -> dict:
    """`run_federation` (SFL) on the recordings the SuperNodes read, from the Flower server's initialisation."""
    cache = run.data.cache_dir
    silos = [read_source(s, run.data.reader, cache)[0] for s in sources]
    torch.manual_seed(run.train.seed)
    template = build(run.model)
    features = [np.asarray(load_or_encode(template, r, cache)) for r in silos]
    train = silo_train_config(run.train, run.federation, len(silos))
    log: list[dict] = []
    run_federation(template, silos, None, run.federation, train, features=features, progress=False, log=log.append)
    return {"transport": f"simulator SFL, {FLOWER_SILOS} silos (loop engine, {torch.get_num_threads()} threads)",
            "ms_per_round": float(np.median([e["seconds"] for e in log[1:-1]]) * 1e3),
            "bytes_per_silo": float(2 * payload_bytes(template.state_dict())), "measured": False}


def flower_row(args: argparse.Namespace, run, sources: list[str], base: Path) -> dict:
    """The same SFL run on a loopback deployment: insecure SuperLink + FLOWER_SILOS SuperNodes, `flwr run`."""
    from ltfed.federated.flower.cli import write_app
    from ltfed.federated.flower.deploy import LoopbackDeployment

    out = base / "out"
    write_app(base / "app", to_dict(run), out=out, silos=FLOWER_SILOS, wait_s=120)
    deployment = LoopbackDeployment(base / "deployment")
    try:
        with deployment:
            deployment.start_superlink()
            for i, source in enumerate(sources):
                deployment.start_supernode(f"node{i}", f'data="{source}" silo={i} cache="{run.data.cache_dir}"')
            result = deployment.run_app(base / "app", timeout=600)
            status = out / "flower_result.json"
            if not status.is_file():
                tails = "\n".join(f"--- {k}\n{v}" for k, v in deployment.log_tails().items())
                raise SystemExit(f"the Flower run did not complete:\n{(result.stdout + result.stderr)[-3000:]}\n"
                                 f"{tails}")
    finally:
        deployment.stop()
    left = deployment.alive()
    if left:
        raise SystemExit(f"Flower processes still alive after the deployment stopped: {left}")
    log = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {"transport": f"Flower loopback, {FLOWER_SILOS} SuperNodes (insecure, 1 thread each; server wall time)",
            "ms_per_round": float(np.median([e["seconds"] for e in log[1:-1]]) * 1e3),
            "bytes_per_silo": float(np.mean([e["bytes_per_client"] for e in log[1:-1]])), "measured": True,
            "seconds": [e["seconds"] for e in log]}


def sfl_rows(args: argparse.Namespace) -> list[dict]:
    """[simulator SFL, Flower] on the same 2 silos, or [] with a printed reason."""
    if args.no_flower:
        print("Flower rows: skipped (--no-flower)")
        return []
    try:
        import flwr  # noqa: F401
    except ImportError:
        print("Flower rows: skipped (flwr is not importable: pip install 'ltfed[flower]')")
        return []
    base = Path(tempfile.mkdtemp(prefix="ltfb", dir="/tmp"))  # short: socket paths, readable logs
    try:
        run = sfl_run(args, base / "cache")
        sources = write_flower_silos(base / "data", args.seed)
        simulator = simulator_sfl_row(args, run, sources)
        return [simulator, flower_row(args, run, sources, base)]
    finally:
        shutil.rmtree(base, ignore_errors=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="5 timed rounds instead of 20")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the simulator (default 2)")
    p.add_argument("--local-steps", type=int, default=2)
    p.add_argument("--rounds", type=int, default=None, help="timed rounds (default 20, --quick 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flower-rounds", type=int, default=2,
                   help="timed SFL rounds of the Flower rows (default 2; + a warm-up and a last round)")
    p.add_argument("--no-flower", action="store_true", help="skip the SFL rows (simulator and Flower loopback)")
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
    print("DFL rounds: in-process simulator versus torch.distributed; SFL rounds: simulator versus Flower")
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items()))
    rows = [simulator_row(args, "loop"), simulator_row(args, "batched"), distributed_row(args)]
    base = rows[0]["ms_per_round"]
    table = [[f"DFL, {SILOS} silos (ring)", r["transport"], r["ms_per_round"], f"{r['bytes_per_silo']:,.0f}",
              r["measured"], f"{r['ms_per_round'] / base:.2f}x (vs simulator loop, DFL)"] for r in rows]
    print(f"model: {rows[-1]['bytes_per_silo'] / 4:,.0f} floats per silo buffer (parameters + float buffers)")
    sfl = sfl_rows(args)
    if sfl:
        sfl_base = sfl[0]["ms_per_round"]
        table += [[f"SFL FedAvg, {FLOWER_SILOS} silos", r["transport"], r["ms_per_round"],
                   f"{r['bytes_per_silo']:,.0f}", r["measured"],
                   f"{r['ms_per_round'] / sfl_base:.2f}x (vs simulator SFL, same config)"] for r in sfl]
        info["flower_rounds_timed"] = args.flower_rounds
    info["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    print_table(["scenario", "transport", "ms/round (p50)", "bytes/silo/round", "measured bytes", "time ratio"],
                table)
    print(f"  load average at the end: {info['loadavg_at_end']}")
    write_json(args.json, {"info": info, "rows": rows, "sfl_rows": sfl})


if __name__ == "__main__":
    main()
