"""DFL across processes and machines on torch.distributed: one rank per silo, gossip over the overlay.

This module is a transport only. The rounds are the round protocol's (`ltfed.federated.rounds`:
each round's learning rate, consensus matrix A_t and evaluation cadence, the log entry), on the
same topology, partition and overlay as the simulator (`ltfed.federated.run`), the same per-silo
batch stream, model and optimiser (`silo_stream`, `LoopEngine` with one silo), and the mixing
θ_i ← Σ_j A_ij θ_j of `ltfed.federated.algorithms` (`mix_one`, row i of `mix`). What it adds is
moving tensors:

- each round a silo flattens its whole state dict (parameters and floating-point buffers such as
  BatchNorm's running statistics: exactly what the simulator's `mix` mixes; integer counters stay
  local) into one buffer `(P,)`, sends it to its out-neighbours and receives its in-neighbours'
  (point-to-point `isend`/`irecv` following A's sparsity), so a silo sends out-degree × P × 4
  bytes per round (one buffer per round on a ring);
- the steering statistics are an all-reduce of each silo's (count, sum, sum of squares);
- on evaluation rounds (`federation.monitor.eval_every`, and the last round) an all-reduce gives every
  rank the silos' average (the global model, which rank 0 evaluates and returns) and the
  consensus distance: monitoring traffic, not part of DPASGD, reported separately.

Launch: `torchrun` (or anything that sets RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT), one
process per silo: the number of processes must equal the topology's node count. Backend gloo
(CPU); `nccl` when asked for, or with `backend = auto` when every local rank has its own GPU (the
buffers then travel on that GPU; training stays on the CPU). Every blocking operation is bounded
by `federation.transport.timeout_s`: a rank that exits, hangs or never joins makes the others raise
`TransportError` (a clear one-line error from the CLI), never hang.

Randomness: batches come from each silo's own numpy stream, as in the simulator; the torch RNG
(dropout) is seeded per rank from (seed, rank), whereas the simulator's loop engine draws from
one global torch RNG in silo order, so the two transports end with identical parameters only
without dropout (`model.fusion.dropout = 0`; the equivalence test uses that).

Resume: every `federation.monitor.checkpoint_every` rounds each rank saves its own state (its newest
two are kept); `run_dfl_rank(resume=True)` has the ranks agree on the newest round all of them
saved and continue from it, to the parameters of an uninterrupted run.

Limits: one silo per process (no groups of silos per rank); every rank reads the same `data.source`
(checked: `DrivingRecording.content_key`) and keeps its own silo of the partition.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import ipaddress
import json
import os
import re
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor
from tqdm.auto import tqdm

from ltfed.data.recording import DrivingRecording
from ltfed.errors import CheckpointError, ConfigError, TransportError
from ltfed.federated.algorithms import FlatSpec, flatten, mix_one, unflatten
from ltfed.federated.config import FederationConfig, TransportConfig
from ltfed.federated.engines import LoopEngine
from ltfed.federated.rounds import Mixing, RoundProtocol
from ltfed.federated.silo import silo_stream, statistics_from_moments, steering_moments
from ltfed.federated.state import restore_federation_state, save_federation_state
from ltfed.models.steering import SteeringModel
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import TrainConfig, history_design_moments

LAUNCH_ENV = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


# --------------------------------------------------------------------------- process group


@dataclass(frozen=True)
class Peer:
    """This process's place in the federation: rank = its silo index."""

    rank: int
    world_size: int
    backend: str
    device: torch.device  # where buffers travel: cpu (gloo) or this rank's GPU (nccl)
    timeout_s: float


def launched_rank() -> int | None:
    """RANK from the environment (set by torchrun), or None when not launched as a rank."""
    rank = os.environ.get("RANK")
    return int(rank) if rank is not None else None


def resolve_backend(backend: str, local_rank: int) -> str:
    """`auto`: nccl when this rank has its own GPU (LOCAL_RANK < the GPU count), else gloo."""
    if backend != "auto":
        return backend
    return "nccl" if torch.cuda.is_available() and local_rank < torch.cuda.device_count() else "gloo"


def connect(transport: TransportConfig, n_silos: int) -> Peer:
    """Join the process group (once per process) and check it has one process per silo.

    Raises ConfigError when not launched as a rank or when the process count is not `n_silos`,
    TransportError when the rendezvous at MASTER_ADDR:MASTER_PORT fails within `transport.timeout_s`.
    """
    if dist.is_initialized():
        world, rank, backend = dist.get_world_size(), dist.get_rank(), dist.get_backend()
    else:
        missing = [name for name in LAUNCH_ENV if name not in os.environ]
        if missing:
            raise ConfigError(f"federation.transport.kind = distributed, but {', '.join(missing)} is not set: launch "
                              f"every rank with torchrun (README 'Run a real federation'), or use kind = simulator")
        world, rank = int(os.environ["WORLD_SIZE"]), int(os.environ["RANK"])
        backend = resolve_backend(transport.backend, int(os.environ.get("LOCAL_RANK", "0")))
        check_rendezvous_address(os.environ["MASTER_ADDR"], transport)
    if world != n_silos:
        raise ConfigError(f"federation: {world} processes were launched for a topology of {n_silos} silos; start "
                          f"one process per silo ({n_silos} in total over all hosts, e.g. torchrun --nproc-per-node "
                          f"{n_silos} on one host) or pick a topology of {world} nodes")
    if not dist.is_initialized():
        try:
            dist.init_process_group(backend, timeout=timedelta(seconds=transport.timeout_s))
        except Exception as error:  # the store raises its own error types (DistStoreError, RuntimeError, ...)
            raise TransportError(
                f"rank {rank}: could not join the federation at {os.environ['MASTER_ADDR']}:"
                f"{os.environ['MASTER_PORT']} within federation.transport.timeout_s = {transport.timeout_s:g} s "
                f"({_first_line(error)}); start all {world} ranks with the same MASTER_ADDR/MASTER_PORT") from None
    device = torch.device("cpu")
    if backend == "nccl":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    return Peer(rank, world, backend, device, transport.timeout_s)


def is_loopback(address: str) -> bool:
    """Whether `address` (an IP or a host name) names this machine's loopback interface only."""
    if address.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(address.strip().strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_rendezvous_address(address: str, transport: TransportConfig) -> None:
    """ConfigError for a rendezvous beyond loopback unless `transport.private_network`: anyone who reaches
    torch.distributed's ports can join the run, read every parameter or poison it."""
    if not is_loopback(address) and not transport.private_network:
        raise ConfigError(f"federation.transport: MASTER_ADDR={address} is not a loopback address, and "
                          f"torch.distributed has no authentication or encryption (whoever reaches its ports can join, "
                          f"read or poison the parameters): run every rank inside a private network (README "
                          f"'Security') and set federation.transport.private_network = true")


def shutdown() -> None:
    """Leave the process group, if joined."""
    if dist.is_initialized():
        dist.destroy_process_group()


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return re.sub(r"^\[[^\]]*\]\s*", "", text[0]) if text else type(error).__name__  # drop "[file.cc:78] "


@contextlib.contextmanager
def _guard(peer: Peer, what: str) -> Iterator[None]:
    """Turn a failed or timed-out collective/point-to-point operation into one clear TransportError."""
    try:
        yield
    except RuntimeError as error:  # torch.distributed's DistBackendError / DistError are RuntimeErrors
        raise TransportError(f"rank {peer.rank}: {what} failed ({_first_line(error)}): a peer rank exited or did not "
                             f"answer within federation.transport.timeout_s = {peer.timeout_s:g} s; see the other "
                             f"ranks' errors") from None


# --------------------------------------------------------------------------- plain functions


def neighbours(A: Tensor | np.ndarray, silo: int) -> tuple[list[int], list[int]]:
    """(sources, targets) of `silo` under A (S, S), itself excluded: it receives from every j with
    A[silo, j] ≠ 0 and sends to every k with A[k, silo] ≠ 0."""
    A = torch.as_tensor(A)
    sources = [j for j in torch.nonzero(A[silo] != 0).squeeze(1).tolist() if j != silo]
    targets = [k for k in torch.nonzero(A[:, silo] != 0).squeeze(1).tolist() if k != silo]
    return sources, targets


def silo_buffer(state: dict[str, Tensor]) -> tuple[Tensor, FlatSpec]:
    """One silo's state dict as a flat buffer `(P,)` (its floating-point entries, as `flatten` lays
    them out) and the spec that `load_buffer` needs (which carries the integer entries)."""
    flat, spec = flatten({name: value.detach().unsqueeze(0) for name, value in state.items()})
    return flat[0], spec


def load_buffer(flat: Tensor, spec: FlatSpec) -> dict[str, Tensor]:
    """Inverse of `silo_buffer`: `(P,)` -> the silo's state dict `name -> (*shape)`."""
    return {name: value[0] for name, value in unflatten(flat.unsqueeze(0), spec).items()}


def gossip_bytes(A: Tensor | np.ndarray, silo: int, numel: int, element_size: int = 4) -> int:
    """Bytes `silo` sends in one mixing: one buffer of `numel` elements per out-neighbour."""
    return len(neighbours(A, silo)[1]) * numel * element_size


# --------------------------------------------------------------------------- communication


def exchange(peer: Peer, flat: Tensor, sources: list[int], targets: list[int], what: str) -> dict[int, Tensor]:
    """Send `flat (P,)` to every target and receive one `(P,)` buffer from every source (on the CPU)."""
    buffer = flat.detach().to(peer.device).contiguous()
    received = {j: torch.empty_like(buffer) for j in sources}
    with _guard(peer, f"{what}: exchanging with silos {sorted(set(sources) | set(targets))}"):
        works = [dist.isend(buffer, dst=k) for k in targets] + [dist.irecv(t, src=j) for j, t in received.items()]
        for work in works:
            work.wait(timedelta(seconds=peer.timeout_s))
    return {j: t.cpu() for j, t in received.items()}


def all_reduce(peer: Peer, tensor: Tensor, op: dist.ReduceOp.RedOpType, what: str) -> Tensor:
    """`tensor` reduced over every rank (a new CPU tensor)."""
    work = tensor.detach().clone().to(peer.device)
    with _guard(peer, what):
        dist.all_reduce(work, op=op)
    return work.cpu()


def global_average(peer: Peer, state: dict[str, Tensor], what: str) -> tuple[dict[str, Tensor], float]:
    """(the silos' average state dict, the consensus distance (1/S) Σ_i ||θ_i − θ̄||²) on every rank.

    Floating-point entries are averaged with equal weights, integer entries take the maximum over
    silos: `fedavg` and `consensus_distance` of the stacked state, computed by all-reduces."""
    flat, spec = silo_buffer(state)
    mean = all_reduce(peer, flat, dist.ReduceOp.SUM, what) / peer.world_size
    own = ((flat.double() - mean.double()) ** 2).sum().reshape(1)
    distance = float(all_reduce(peer, own, dist.ReduceOp.SUM, what)[0]) / peer.world_size
    kept = {name: all_reduce(peer, value[0], dist.ReduceOp.MAX, what).unsqueeze(0) for name, value in spec.kept.items()}
    return load_buffer(mean, FlatSpec(spec.fields, kept, spec.names)), distance


def _fingerprint(value: object) -> int:
    """A 56-bit hash of a JSON-able value."""
    text = json.dumps(value, sort_keys=True, default=str)
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=7).digest(), "big")


def _agree(peer: Peer, value: object, what: str) -> bool:
    """Whether every rank holds the same `value` (one all-reduce of its hash's maximum and minimum)."""
    mine = _fingerprint(value)
    extremes = all_reduce(peer, torch.tensor([mine, -mine], dtype=torch.int64), dist.ReduceOp.MAX, what)
    return int(extremes[0]) == mine and int(extremes[1]) == -mine


def check_same_run(peer: Peer, fed: FederationConfig, train: TrainConfig, template: SteeringModel,
                   data_key: str = "") -> None:
    """ConfigError on every rank unless all ranks run the same federation, train and model config
    and read the same data (`data_key`: `DrivingRecording.content_key` of the training split)."""
    shared = {k: v for k, v in dataclasses.asdict(fed).items() if k != "transport"}
    entries = [(k, list(v.shape)) for k, v in template.state_dict().items()]
    if not _agree(peer, [shared, dataclasses.asdict(train), entries], "config check"):
        raise ConfigError("federation: the ranks were started with different configs (federation, train or model): "
                          "start every rank with the same command and config file")
    if not _agree(peer, data_key, "data check"):
        raise ConfigError("data: the ranks read different data (their training splits differ: another data.source "
                          "content, data.world.seed or data.split_seed): give every rank the same data and config")


def _torch_seed(seed: int, rank: int) -> int:
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


# --------------------------------------------------------------------------- resumable state

# Each rank keeps its newest two states: a rank killed while saving, or one checkpoint ahead of a peer
# that was killed first, still shares a round with every other rank.
RANK_STATES_KEPT = 2


def rank_state_path(folder: Path, label: str, rank: int, completed_rounds: int) -> Path:
    """Where rank `rank` saves its state after `completed_rounds` rounds of model `label`."""
    return Path(folder) / f"{label}.rank{rank}.round{completed_rounds}.safetensors"


def saved_rounds(folder: Path, label: str, rank: int) -> list[int]:
    """The rounds after which rank `rank` saved a state of `label` in `folder` (ascending)."""
    pattern = re.compile(rf"{re.escape(label)}\.rank{rank}\.round(\d+)\.safetensors")
    found = (pattern.fullmatch(p.name) for p in Path(folder).glob(f"{label}.rank{rank}.round*.safetensors"))
    return sorted(int(m.group(1)) for m in found if m)


def agreed_round(peer: Peer, folder: Path, label: str) -> int:
    """The newest round every rank saved a state after (0: some rank has none): the minimum over the
    ranks of each one's newest saved round."""
    newest = max(saved_rounds(folder, label, peer.rank), default=0)
    return -int(all_reduce(peer, torch.tensor([-newest], dtype=torch.int64), dist.ReduceOp.MAX,
                           "resume: agreeing on the round")[0])


def rank0_says(transport: TransportConfig, n_silos: int, flag: bool, what: str) -> bool:
    """Rank 0's `flag` on every rank (e.g. "this model finished before the run was killed": the other
    ranks, maybe on other machines, cannot see rank 0's run folder)."""
    peer = connect(transport, n_silos)
    value = torch.tensor([int(flag) if peer.rank == 0 else 0], dtype=torch.int64)
    return bool(all_reduce(peer, value, dist.ReduceOp.SUM, what)[0])


# --------------------------------------------------------------------------- one rank's rounds


@dataclass
class RankResult:
    """What one rank ends with: its own silo's state, the global model (the silos' average, on
    every rank) and its traffic: payload bytes it sent per round (gossip only)."""

    silo_state: dict[str, Tensor]
    global_model: SteeringModel
    bytes_sent: list[int] = field(default_factory=list)
    round_seconds: list[float] = field(default_factory=list)


def run_dfl_rank(template: SteeringModel, silo: DrivingRecording, test: DrivingRecording | None,
                 fed: FederationConfig, train: TrainConfig, *, mixing: Mixing, features: np.ndarray | None = None,
                 test_features: np.ndarray | None = None, progress: bool = True,
                 log: Callable[[dict], None] | None = None, data_key: str = "", state_dir: Path | None = None,
                 label: str = "model", resume: bool = False,
                 on_start: Callable[[int], None] | None = None) -> RankResult:
    """This rank's silo of `run_federation`'s DFL, exchanging with the other ranks each round.

    silo: this rank's own recording (rank = silo index); test: where given (rank 0), the global
    model is evaluated on it on evaluation rounds; mixing: as in `run_federation` (rank 0's static
    A is broadcast, so every rank mixes with the same one; a sampler must give every rank the same
    A_t from the shared seed, as `Overlay.sample_matrix` does).
    log(entry) gets the protocol's round entries plus `bytes_sent` (mean payload per silo).
    data_key: the training split's `content_key`, which every rank must share.
    state_dir: every `federation.monitor.checkpoint_every` rounds this rank saves its whole state there
    (`rank_state_path`, atomically; its silo's parameters, optimiser, batch stream and rng states, as the
    simulator's `save_federation_state` with one silo). resume: the ranks agree on the newest round they
    all saved (`agreed_round`), restore it and go on to exactly the parameters of an uninterrupted run.
    on_start(round): called once every rank has joined and they agreed on the rounds already done (0 for a
    new run): rank 0 then drops its log lines after that round, the others write what they keep.
    """
    n = mixing.matrix.shape[0] if mixing.matrix is not None else (
        dist.get_world_size() if dist.is_initialized() else int(os.environ.get("WORLD_SIZE", "0")))
    protocol = RoundProtocol(fed, train, n, mixing=mixing)  # checks A's shape; its rng: the same on every rank
    peer = connect(fed.transport, n)
    rank = peer.rank
    torch.manual_seed(_torch_seed(fed.seed, rank))
    moments = all_reduce(peer, torch.tensor(steering_moments(silo), dtype=torch.float64), dist.ReduceOp.SUM,
                         "steering statistics")
    template.set_steering_statistics(*statistics_from_moments(*moments.tolist()))
    if template.has_closed_form_part:  # the least-squares fit on all silos: sum their XᵀX and Xᵀy
        gram, moment = history_design_moments(template, silo)
        summed = all_reduce(peer, torch.cat([gram.flatten(), moment]), dist.ReduceOp.SUM, "least-squares moments")
        template.fit(summed[:gram.numel()].view_as(gram), summed[gram.numel():])
    check_same_run(peer, fed, train, template, data_key)
    if mixing.matrix is not None:  # every rank mixes with rank 0's A (the protocol's own copy)
        with _guard(peer, "broadcasting the consensus matrix"):
            dist.broadcast(protocol.mixing.matrix, src=0)
    streams = [silo_stream(silo, train, template, fed.seed, rank, features)]
    engine = LoopEngine(template, streams, train)
    global_model = copy.deepcopy(template)
    result = RankResult(silo_state={}, global_model=global_model)
    start_round = 0
    if resume and state_dir is not None:
        start_round = agreed_round(peer, state_dir, label)
        if start_round:
            path = rank_state_path(state_dir, label, rank, start_round)
            if not path.is_file():
                kept = saved_rounds(state_dir, label, rank)
                raise CheckpointError(f"rank {rank}: the ranks can resume {label} after round {start_round} only, "
                                      f"but this rank kept rounds {kept} in {state_dir}")
            restore_federation_state(path, engine, protocol.rng, streams, fed, None)
    if on_start:
        on_start(start_round)
    for round_index in tqdm(range(start_round, protocol.rounds), desc=f"dfl rounds (rank {rank})",
                            disable=not progress, initial=start_round, total=protocol.rounds):
        started = time.perf_counter()
        plan = protocol.plan(round_index)
        what = f"round {plan.number}"
        loss = engine.local_steps(fed.local_steps, plan.lr, None)[0]
        flat, spec = silo_buffer(engine.models[0].state_dict())
        sources, targets = neighbours(plan.matrix, rank)
        received = exchange(peer, flat, sources, targets, what)
        engine.models[0].load_state_dict(load_buffer(mix_one({rank: flat, **received}, plan.matrix[rank]), spec))
        sent = len(targets) * flat.numel() * flat.element_size()
        result.bytes_sent.append(sent)
        totals = all_reduce(peer, torch.tensor([loss, float(sent)], dtype=torch.float64), dist.ReduceOp.SUM, what)
        metrics: dict[str, float] = {"bytes_sent": float(totals[1]) / n}
        if plan.evaluates:
            average, metrics["consensus_distance"] = global_average(peer, engine.models[0].state_dict(),
                                                                    f"{what}: averaging")
            global_model.load_state_dict(average)
            if test is not None:
                evaluation = evaluate(global_model, test, features=test_features)
                metrics.update(test_rmse=evaluation.rmse, test_mae=evaluation.mae)
        entry = protocol.entry(plan, [float(totals[0]) / n], started, **metrics)
        result.round_seconds.append(entry["seconds"])
        if log:
            log(entry)
        if state_dir is not None and protocol.saves_state(plan.number):
            save_federation_state(rank_state_path(state_dir, label, rank, plan.number), completed_rounds=plan.number,
                                  engine=engine, rng=protocol.rng, streams=streams, fed=fed)
            for old_round in saved_rounds(state_dir, label, rank)[:-RANK_STATES_KEPT]:
                rank_state_path(state_dir, label, rank, old_round).unlink(missing_ok=True)
    result.silo_state = {k: v.detach().clone() for k, v in engine.models[0].state_dict().items()}
    global_model.eval()
    return result
