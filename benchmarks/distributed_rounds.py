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
SuperLink, 2 SuperNodes, `flwr run`; `LoopbackDeployment` of `flower_loopback.py` in this folder),
twice in the same run: "before", Flower's defaults (the server's `Grid.send_and_receive`, which
pauses 3 s between pulls, and SuperExecs polling for tasks every 1 s: run config `poll-s = 0`,
FLWR_SUPEREXEC_TASK_POLL_INTERVAL unset), and "after", what ltfed uses now (push_messages + a
pull every 0.2 s, FLWR_SUPEREXEC_TASK_POLL_INTERVAL=0.2). Both read the same 2 recordings
(seeded random 16 x 32 frames written as `folder:` PNGs) and use the frozen backbone's cached
features. The Flower round time is the server's wall-clock of a round (`seconds` in its
metrics.jsonl: sending the model, every SuperNode's ClientApp process training, the replies,
FedAvg); bytes per client per round is the app's `bytes_per_client` (the model down and the
trained model up: the whole state dict, frozen backbone included). Medians over the timed rounds,
after one warm-up round; the last round (which also evaluates) is not timed. While each Flower run
goes, `CpuMonitor` samples the CPU seconds of every process of the deployment (by program:
flwr-clientapp, flower-superlink, ...), printed per timed round. Then it times what a ClientApp
process costs before its first message (a fresh Python importing flwr-clientapp's module and
ltfed's apps, alone and FLOWER_SILOS at once) and prints the floor that remains. `--no-flower`
skips the SFL rows; they are skipped with a reason when flwr is not importable; `--quick` skips them too
unless `--flower-rounds` is given (a loopback deployment takes minutes).

Hygiene: the load average, torch's threads and the cores are printed at the start and the end, with a
warning when the machine is oversubscribed (the torchrun row runs 4 one-thread ranks: on fewer cores it is
oversubscribed by design, and says so). The DFL rows' FLOPs (one silo step's forward + backward, counted
once by `torch.utils.flop_counter`, times silos and local steps) over their round time are printed as a
fraction of the fp32 matmul peak measured in this run at `--threads` threads. The Flower rows are not
FLOP-bound (process starts, RPCs, polls) and get no fraction.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (NOT_FLOP_BOUND, count_flops, cores, fraction_text, machine_load, measure_peaks,  # noqa: E402
                     peak_fraction, print_load, print_peaks, print_table, random_feature_silos, write_json)

from ltfed.config import to_dict  # noqa: E402
from ltfed.data.features import load_or_encode  # noqa: E402
from ltfed.data.readers import ReaderConfig, read_source  # noqa: E402
from ltfed.federated.distributed import gossip_bytes, run_dfl_rank, shutdown, silo_buffer  # noqa: E402
from ltfed.federated.overlays import build_overlay  # noqa: E402
from ltfed.federated.flower import GRID_POLL_S, POLL_ENV, payload_bytes  # noqa: E402
from ltfed.federated.config import FederationConfig, MonitorConfig, TransportConfig  # noqa: E402
from ltfed.federated.rounds import Mixing  # noqa: E402
from ltfed.federated.silo import BatchStream, silo_train_config  # noqa: E402
from ltfed.federated.simulator import run_federation  # noqa: E402
from ltfed.federated.topology import load_topology  # noqa: E402
from ltfed.models import ModelConfig, build  # noqa: E402
from ltfed.models.backbones import BackboneConfig  # noqa: E402
from ltfed.models.lttd import LTTDConfig  # noqa: E402
from ltfed.train.loop import TrainConfig, masked_mse  # noqa: E402

SILOS, N_TOKENS, DIM, HISTORY, FRAMES = 4, 19, 64, 5, 80
FLOWER_SILOS = 2
POLL_ENV_KEY = "FLWR_SUPEREXEC_TASK_POLL_INTERVAL"
SUPERNODE_IDLE_PULL_S = 3.0  # flwr 1.42: a SuperNode that found no message sleeps 3 s (not configurable)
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
    fed = FederationConfig(scenario="dfl", rounds=rounds, local_steps=args.local_steps, seed=args.seed,
                           engine="loop" if distributed else engine,
                           monitor=MonitorConfig(eval_every=rounds, checkpoint_every=0),
                           transport=TransportConfig(kind="distributed" if distributed else "simulator", timeout_s=120))
    train = train_config(args)
    A = torch.from_numpy(build_overlay("ring", load_topology(f"synthetic:{SILOS}")).A)
    return template, silos, features, fed, train, A


def round_flops(args: argparse.Namespace) -> int:
    """FLOPs of one DFL round's local work: one silo step (forward + backward) x silos x local steps."""
    template, silos, features, _, train, _ = inputs(args, "loop")
    stream = BatchStream(silos[0], train, HISTORY, np.random.default_rng([0, 0]), True, features[0])
    return count_flops(lambda: masked_mse(template, next(stream)).backward()) * SILOS * args.local_steps


def simulator_row(args: argparse.Namespace, engine: str) -> dict:
    template, silos, features, fed, train, A = inputs(args, engine)
    log: list[dict] = []
    run_federation(template, silos, None, fed, train, mixing=Mixing(matrix=A), features=features, progress=False,
                   log=log.append)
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
    result = run_dfl_rank(template, silos[rank], None, fed, train, mixing=Mixing(matrix=A), features=features[rank],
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
    from ltfed.data.splits import DataConfig
    from ltfed.run.config import RunConfig

    rounds = args.flower_rounds + 2  # + one warm-up round, + the last round (it evaluates: not timed)
    fed = FederationConfig(scenario="sfl", rounds=rounds, local_steps=args.local_steps, engine="loop", seed=args.seed,
                           monitor=MonitorConfig(eval_every=rounds, checkpoint_every=0))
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


# the two Flower set-ups of one run: today's defaults, and the short polls ltfed now uses
FLOWER_SETUPS = {
    "before": {"poll_s": 0.0, "env": {POLL_ENV_KEY: None}, "pack": False,
               "what": "one array per tensor, send_and_receive (3 s pulls), SuperExec polls every 1 s"},
    "after": {"poll_s": GRID_POLL_S, "env": {}, "pack": True,
              "what": f"one array per dtype, push + pull every {GRID_POLL_S:g} s, SuperExec polls every "
                      f"{POLL_ENV[POLL_ENV_KEY]} s"},
}


def flower_row(args: argparse.Namespace, run, sources: list[str], base: Path, setup: str) -> dict:
    """The same SFL run on a loopback deployment: insecure SuperLink + FLOWER_SILOS SuperNodes, `flwr run`,
    with the server's pull interval and the SuperExecs' task poll of FLOWER_SETUPS[setup]."""
    from flower_loopback import CpuMonitor, LoopbackDeployment

    from ltfed.federated.flower.files import write_app

    base, choice = base / setup, FLOWER_SETUPS[setup]
    out = base / "out"
    write_app(base / "app", to_dict(run), out=out, silos=FLOWER_SILOS, wait_s=120, poll_s=choice["poll_s"],
              pack=choice["pack"], insecure_no_node_auth=True)  # loopback only: no vehicle keys to check
    deployment = LoopbackDeployment(base / "deployment", env=choice["env"])
    try:
        with deployment:
            deployment.start_superlink()
            for i, source in enumerate(sources):
                deployment.start_supernode(f"node{i}", f'data="{source}" silo={i} cache="{run.data.cache_dir}"')
            with CpuMonitor(deployment.marker, mark=lambda: rounds_done(out / "metrics.jsonl")) as cpu:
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
    first, last = cpu.marks.get(1, {}), cpu.marks.get(len(log) - 1, {})  # after the warm-up, the last timed round
    return {"transport": f"Flower loopback, {FLOWER_SILOS} SuperNodes, {setup}: {choice['what']}",
            "ms_per_round": float(np.median([e["seconds"] for e in log[1:-1]]) * 1e3),
            "bytes_per_silo": float(np.mean([e["bytes_per_client"] for e in log[1:-1]])), "measured": True,
            "seconds": [e["seconds"] for e in log],
            "cpu_s_per_round": {k: (last[k] - first.get(k, 0.0)) / (len(log) - 2) for k in sorted(last)}
            if first and last else {}}


def rounds_done(metrics: Path) -> int:
    """Lines of the server's metrics.jsonl: one per finished round."""
    try:
        return metrics.read_text().count("\n")
    except FileNotFoundError:
        return 0


def clientapp_start_s(parallel: int, repeats: int = 3) -> float:
    """Median wall time of `parallel` fresh processes started together, each importing what a ClientApp
    process imports before its first message (flwr-clientapp's module, ltfed's apps: flwr, torch, ltfed)."""
    code = "import flwr.supernode.cli, ltfed.federated.flower.app"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", code], env=env) for _ in range(parallel)]
        if any(p.wait() != 0 for p in procs):
            raise SystemExit(f"{sys.executable} -c {code!r} failed")
        times.append(time.perf_counter() - started)
    return float(np.median(times))


def sfl_rows(args: argparse.Namespace) -> tuple[list[dict], dict]:
    """[simulator SFL, Flower before, Flower after] on the same 2 silos and what a ClientApp process costs
    to start, or ([], {}) with a printed reason."""
    if args.skip_flower:
        print(f"Flower rows: skipped ({args.skip_flower})")
        return [], {}
    try:
        import flwr  # noqa: F401
    except ImportError:
        print("Flower rows: skipped (flwr is not importable: pip install 'ltfed[flower]')")
        return [], {}
    base = Path(tempfile.mkdtemp(prefix="ltfb", dir="/tmp"))  # short: socket paths, readable logs
    try:
        run = sfl_run(args, base / "cache")
        sources = write_flower_silos(base / "data", args.seed)
        rows = [simulator_sfl_row(args, run, sources)]
        rows += [flower_row(args, run, sources, base, setup) for setup in FLOWER_SETUPS]
    finally:
        shutil.rmtree(base, ignore_errors=True)
    start = {"clientapp_start_s_alone": clientapp_start_s(1),
             f"clientapp_start_s_{FLOWER_SILOS}_at_once": clientapp_start_s(FLOWER_SILOS)}
    return rows, start


def print_flower_floor(sfl: list[dict], start: dict) -> None:
    """Where a loopback round's time goes: every round's time, the CPU seconds per timed round of each
    program of the deployment, what a ClientApp process costs to start, and the waits that remain."""
    simulator, before, after = sfl
    print("Flower round times (s; the first and the last round are not timed):")
    for name, row in (("before", before), ("after", after)):
        print(f"  {name}: {[round(x, 2) for x in row['seconds']]}")
    cpu_before, cpu_after = before["cpu_s_per_round"], after["cpu_s_per_round"]
    programs = [k for k in set(cpu_before) | set(cpu_after)  # not the odd `uname` or `file` a process runs
                if max(cpu_before.get(k, 0.0), cpu_after.get(k, 0.0)) > 0.01]
    programs.sort(key=lambda k: -cpu_after.get(k, 0.0))
    total_before, total_after = sum(cpu_before.values()), sum(cpu_after.values())
    rounds_s = (before["ms_per_round"] / 1e3, after["ms_per_round"] / 1e3)
    print_table(["CPU s per timed round (all processes of the deployment)", "before", "after"],
                [[k, cpu_before.get(k, 0.0), cpu_after.get(k, 0.0)] for k in programs]
                + [["all", total_before, total_after],
                   [f"cores busy (CPU s / round s; this machine has {os.cpu_count()})", total_before / rounds_s[0],
                    total_after / rounds_s[1]]])
    alone, together = start["clientapp_start_s_alone"], start[f"clientapp_start_s_{FLOWER_SILOS}_at_once"]
    print(f"a ClientApp process before its first message (Python importing flwr-clientapp's module and ltfed's "
          f"apps: flwr, torch): {alone:.2f} s alone, {together:.2f} s for {FLOWER_SILOS} at once")
    clientapp = cpu_after.get("flwr-clientapp", 0.0) / FLOWER_SILOS
    print(f"the floor that remains: {rounds_s[1]:.2f} s per round after (before: {rounds_s[0]:.2f} s; the simulator: "
          f"{simulator['ms_per_round']:.0f} ms). Waits left in flwr 1.42: each SuperNode's fixed "
          f"{SUPERNODE_IDLE_PULL_S:g} s idle pull (it pulls right after pushing its reply, finds nothing yet and "
          "sleeps: this also hides most of the server's 3 s pulls of `before`) and its 0.5 s checks for the "
          f"ClientApp's reply. The rest is CPU work, {total_after:.1f} CPU s per round: a new ClientApp process per "
          f"message ({clientapp:.2f} CPU s each, {alone:.2f} s of it starting Python and importing flwr and torch), "
          "and one RPC per Flower object at every hop (after: one object per dtype of the packed model; "
          "before: one per tensor)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="5 timed rounds instead of 20")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the simulator (default 2)")
    p.add_argument("--local-steps", type=int, default=2)
    p.add_argument("--rounds", type=int, default=None, help="timed rounds (default 20, --quick 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flower-rounds", type=int, default=None,
                   help="timed SFL rounds of the Flower rows (default 2; + a warm-up and a last round); "
                        "--quick skips the Flower rows unless this is given")
    p.add_argument("--no-flower", action="store_true", help="skip the SFL rows (simulator and Flower loopback)")
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.rounds = args.rounds or (5 if args.quick else 20)
    args.skip_flower = "--no-flower" if args.no_flower else None
    if args.flower_rounds is None:
        if args.quick and not args.no_flower:
            args.skip_flower = "--quick; pass --flower-rounds N to run them: a loopback deployment takes minutes"
        args.flower_rounds = 2
    if args.worker:
        worker(args)
        return
    torch.set_num_threads(args.threads)
    info = {"torch": torch.__version__, "cpu_count": os.cpu_count(), "silos": SILOS, "rounds": args.rounds,
            "local_steps": args.local_steps}
    print("DFL rounds: in-process simulator versus torch.distributed; SFL rounds: simulator versus Flower")
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items()))
    info["load_at_start"] = machine_load()
    print_load(info["load_at_start"])
    if SILOS > cores():
        print(f"  note: the torch.distributed row runs {SILOS} one-thread ranks on {cores()} cores: oversubscribed "
              "by design")
    peaks = measure_peaks(torch.device("cpu"), quick=args.quick)
    print_peaks(peaks)
    flops = round_flops(args)
    rows = [simulator_row(args, "loop"), simulator_row(args, "batched"), distributed_row(args)]
    for r in rows:
        r["round_flops"] = flops
        r["at_peak"] = peak_fraction(flops, r["ms_per_round"] / 1e3, peaks)
    base = rows[0]["ms_per_round"]
    table = [[f"DFL, {SILOS} silos (ring)", r["transport"], r["ms_per_round"], f"{r['bytes_per_silo']:,.0f}",
              r["measured"], f"{r['ms_per_round'] / base:.2f}x (vs simulator loop, DFL)",
              f"{100 * r['at_peak']['fraction_of_peak']:.1f} %"] for r in rows]
    print(f"model: {rows[-1]['bytes_per_silo'] / 4:,.0f} floats per silo buffer (parameters + float buffers)")
    sfl, start = sfl_rows(args)
    if sfl:
        sfl_base, before = sfl[0]["ms_per_round"], sfl[1]["ms_per_round"]
        table += [[f"SFL FedAvg, {FLOWER_SILOS} silos", r["transport"], r["ms_per_round"],
                   f"{r['bytes_per_silo']:,.0f}", r["measured"],
                   f"{r['ms_per_round'] / sfl_base:.2f}x (vs simulator SFL, same config)"
                   + (f"; before / after: {before / r['ms_per_round']:.2f}x" if i == 2 else ""),
                   "not FLOP-bound" if r["measured"] else ""]
                  for i, r in enumerate(sfl)]
        info.update(flower_rounds_timed=args.flower_rounds, **start)
    info["load_at_end"] = machine_load()
    print_table(["scenario", "transport", "ms/round (p50)", "bytes/silo/round", "measured bytes", "time ratio",
                 "of fp32 peak"], table)
    print(f"DFL rounds: {flops / 1e9:.3f} GFLOP each ({SILOS} silos x {args.local_steps} local steps, forward + "
          "backward; the mixing left out)")
    for r in rows:
        print(f"  {r['transport']}: {fraction_text(r['at_peak'])}")
    if sfl:
        print(f"Flower rows: {NOT_FLOP_BOUND} (a round is process starts, RPCs and polls)")
    print_load(info["load_at_end"], "at end")
    if sfl:
        print_flower_floor(sfl, start)
    write_json(args.json, {"info": info, "peaks": peaks, "rows": rows, "sfl_rows": sfl})


if __name__ == "__main__":
    main()
