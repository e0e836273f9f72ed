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
  rank the silos' average (the global model, which rank 0 evaluates, selects by its validation score as the
  simulator does, `ltfed.federated.rounds.RoundMonitor`, and returns) and the consensus distance: monitoring
  traffic, not part of DPASGD, reported separately.

Launch: `torchrun` (or anything that sets RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT), one
process per silo: the number of processes must equal the topology's node count. Backend gloo
(CPU); `nccl` when asked for, or with `backend = auto` when this local rank has its own GPU (the
buffers then travel on that GPU). Training runs where `runtime.device` says (`ltfed.devices.rank_device`):
the CPU, or with cuda (or auto on a machine with a GPU per local rank) this rank's GPU cuda:LOCAL_RANK,
one GPU per local rank (a LOCAL_RANK without its own GPU is one ConfigError); the buffers exchanged and
reduced come back to the training device. Every blocking operation is bounded
by `federation.transport.timeout_s`: a rank that exits, hangs or never joins makes the others raise
`TransportError` (a clear one-line error from the CLI), never hang.

Randomness: batches come from each silo's own numpy stream, as in the simulator; the torch RNG
(dropout) is seeded per rank from (seed, rank), whereas the simulator's loop engine draws from
one global torch RNG in silo order, so the two transports end with identical parameters only
without dropout (`model.fusion.dropout = 0`; the equivalence test uses that).

Absent and vanished silos: a silo the round protocol plans absent (participation, availability, a
deadline over the cycle-time model's stragglers) skips its local steps and its row of A_t is e_i, as in
the simulator. With `federation.transport.drop_silent = true` a rank that vanishes (exits, is killed,
hangs or lags) is dropped instead of ending the run: each round every rank posts its loss in the
rendezvous store once its local steps are done (`roll_call`); rank 0 waits up to `timeout_s` for the
others and posts whom it heard; the round then mixes over those (`RoundProtocol.restrict`: the ring
re-formed around the missing, other overlays renormalised) and a dropped rank stays out for the rest of
the run (later rounds, later models and their collectives run over the others, `Peer.members`). A rank
that learns it was dropped stops with a TransportError; one that vanishes during the exchange itself
is left out by the silos that miss its buffer (they renormalise their row) and dropped at the next roll
call. Rank 0 is the coordinator (and, launched without torchrun, hosts the store): it must stay. Note
that torchrun stops every rank of a machine when one of them fails: ranks survive a peer on another
machine (one torchrun per machine), not a sibling.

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
import math
import re
import sys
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
from ltfed.devices import RuntimeConfig, configure_cpu_heap, local_ranks, training_device
from ltfed.errors import CheckpointError, ConfigError, TransportError
from ltfed.federated.algorithms import FlatSpec, flatten, mask_consensus, mix_one, unflatten
from ltfed.federated.config import FederationConfig, TransportConfig
from ltfed.federated.cycle_time import Stragglers
from ltfed.federated.engines import LoopEngine
from ltfed.federated.rounds import BestRound, Mixing, RoundMonitor, RoundPlan, RoundProtocol
from ltfed.federated.silo import silo_stream, statistics_from_moments, steering_moments
from ltfed.federated.state import restore_federation_state, save_federation_state
from ltfed.models.steering import SteeringModel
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
    members: tuple[int, ...] = ()  # the ranks still in the federation (all but those dropped, `drop_silent`)
    group: object | None = None  # their process group for collectives (None: the default group, every rank)


# Ranks this process's federation dropped (`federation.transport.drop_silent`): every later round, model
# and collective runs over the others. Rank 0's roll calls keep the members agreeing on it.
_DROPPED: set[int] = set()
_GROUPS: dict[tuple[int, ...], object] = {}


def launched_rank() -> int | None:
    """RANK from the environment (set by torchrun), or None when not launched as a rank."""
    rank = os.environ.get("RANK")
    return int(rank) if rank is not None else None


def resolve_backend(backend: str, local_rank: int, local_world_size: int = 1) -> str:
    """`auto`: nccl when every rank of this machine has its own GPU (LOCAL_WORLD_SIZE <= the GPU count, as
    `devices.rank_device` decides for runtime.device = auto), else gloo: all ranks of a machine alike, never a
    mix of backends in one process group."""
    if backend != "auto":
        return backend
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    return "nccl" if local_rank < gpus and local_world_size <= gpus else "gloo"


def check_launch(transport: TransportConfig, n_silos: int) -> tuple[int, int]:
    """(world size, rank) of this torchrun rank, checked without joining anything (a run checks it before its
    folder is made): the launch variables set, one process per silo, a rendezvous address the transport allows.
    ConfigError otherwise."""
    missing = [name for name in LAUNCH_ENV if name not in os.environ]
    if missing:
        raise ConfigError(f"federation.transport.kind = distributed, but {', '.join(missing)} is not set: launch "
                          f"every rank with torchrun (docs/distributed.md), or use kind = simulator")
    world, rank = int(os.environ["WORLD_SIZE"]), int(os.environ["RANK"])
    check_world_size(world, n_silos)
    check_rendezvous_address(os.environ["MASTER_ADDR"], transport)
    return world, rank


def check_world_size(world: int, n_silos: int) -> None:
    if world != n_silos:
        raise ConfigError(f"federation: {world} processes were launched for a topology of {n_silos} silos; start "
                          f"one process per silo ({n_silos} in total over all hosts, e.g. torchrun --nproc-per-node "
                          f"{n_silos} on one host) or pick a topology of {world} nodes")


def connect(transport: TransportConfig, n_silos: int) -> Peer:
    """Join the process group (once per process) and check it has one process per silo.

    Raises ConfigError when not launched as a rank or when the process count is not `n_silos`,
    TransportError when the rendezvous at MASTER_ADDR:MASTER_PORT fails within `transport.timeout_s`.
    """
    if dist.is_initialized():
        world, rank, backend = dist.get_world_size(), dist.get_rank(), dist.get_backend()
        check_world_size(world, n_silos)
    else:
        world, rank = check_launch(transport, n_silos)
        backend = resolve_backend(transport.backend, *local_ranks())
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
    members = tuple(r for r in range(world) if r not in _DROPPED)
    group = None
    if len(members) < world:  # only the members create it (the dropped ones may be gone)
        if members not in _GROUPS:
            _GROUPS[members] = dist.new_group(list(members), timeout=timedelta(seconds=transport.timeout_s),
                                              use_local_synchronization=True)
        group = _GROUPS[members]
    return Peer(rank, world, backend, device, transport.timeout_s, members, group)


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
                          f"read or poison the parameters): run every rank inside a private network (docs/"
                          f"distributed.md, 'Security') and set federation.transport.private_network = true")


def shutdown() -> None:
    """Leave the process group, if joined (and forget the ranks dropped from it)."""
    if dist.is_initialized():
        dist.destroy_process_group()
    _DROPPED.clear()
    _GROUPS.clear()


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


def exchange(peer: Peer, flat: Tensor, sources: list[int], targets: list[int], what: str, *,
             tolerant: bool = False) -> dict[int, Tensor]:
    """Send `flat (P,)` to every target and receive one `(P,)` buffer from every source (on `flat`'s device).

    tolerant: a peer that fails (exited, timed out) is left out instead of raising: the result then lacks
    its buffer, and a send to it is given up."""
    buffer = flat.detach().to(peer.device).contiguous()
    received = {j: torch.empty_like(buffer) for j in sources}
    failed: set[int] = set()
    with _guard(peer, f"{what}: exchanging with silos {sorted(set(sources) | set(targets))}"):
        works = ([(k, dist.isend(buffer, dst=k)) for k in targets]
                 + [(j, dist.irecv(t, src=j)) for j, t in received.items()])
        for other, work in works:
            try:
                work.wait(timedelta(seconds=peer.timeout_s))
            except RuntimeError:
                if not tolerant:
                    raise
                failed.add(other)
    return {j: t.to(flat.device) for j, t in received.items() if j not in failed}


def roll_call(peer: Peer, key: str, value: float) -> dict[int, float]:
    """Who of `peer.members` is still in the federation, by rank 0's count, with the `value` each posted.

    Every member posts `value` (its round's loss) under `key` in the rendezvous store; rank 0 waits up
    to `timeout_s` for the others, then posts whom it heard; the others wait for that answer (up to twice
    `timeout_s`: rank 0 may still be training). Returns rank -> value of the ranks heard, the same on every
    rank that reads it."""
    store = dist.distributed_c10d._get_default_store()  # torch's rendezvous store (no public getter)
    with _guard(peer, f"{key}: roll call"):
        store.set(f"{key}/{peer.rank}", json.dumps(value))
        if peer.rank != 0:
            store.wait([f"{key}/heard"], timedelta(seconds=2 * peer.timeout_s))
            return {int(r): v for r, v in json.loads(store.get(f"{key}/heard")).items()}
        deadline = time.monotonic() + peer.timeout_s
        heard: dict[int, float] = {}
        for rank in peer.members:
            try:
                store.wait([f"{key}/{rank}"], timedelta(seconds=max(deadline - time.monotonic(), 1e-3)))
            except RuntimeError:  # DistStoreError: not posted in time
                continue
            heard[rank] = json.loads(store.get(f"{key}/{rank}"))
        store.set(f"{key}/heard", json.dumps(heard))
    return heard


def forget_roll_call(peer: Peer, key: str) -> None:
    """Rank 0 deletes an old roll call's keys from the store (every member has read it long since)."""
    if peer.rank == 0:
        store = dist.distributed_c10d._get_default_store()
        for name in [f"{key}/{rank}" for rank in range(peer.world_size)] + [f"{key}/heard"]:
            store.delete_key(name)


def all_reduce(peer: Peer, tensor: Tensor, op: dist.ReduceOp.RedOpType, what: str) -> Tensor:
    """`tensor` reduced over every rank (a new tensor on `tensor`'s device)."""
    work = tensor.detach().clone().to(peer.device)
    with _guard(peer, what):
        dist.all_reduce(work, op=op, group=peer.group)
    return work.to(tensor.device)


def global_average(peer: Peer, state: dict[str, Tensor], what: str) -> tuple[dict[str, Tensor], float]:
    """(the silos' average state dict, the consensus distance (1/S) Σ_i ||θ_i − θ̄||²) on every rank,
    over `peer.members` (every silo, unless some were dropped).

    Floating-point entries are averaged with equal weights, integer entries take the maximum over
    silos: `fedavg` and `consensus_distance` of the stacked state, computed by all-reduces."""
    flat, spec = silo_buffer(state)
    count = len(peer.members) or peer.world_size
    mean = all_reduce(peer, flat, dist.ReduceOp.SUM, what) / count
    own = ((flat.double() - mean.double()) ** 2).sum().reshape(1)
    distance = float(all_reduce(peer, own, dist.ReduceOp.SUM, what)[0]) / count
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

# a roll call's keys stay in the store this many rounds, for a lagging rank to learn it was dropped
ROLL_CALLS_KEPT = 10


def _after_roll_call(peer: Peer, protocol: RoundProtocol, plan: RoundPlan, label: str,
                     loss: float) -> tuple[RoundPlan, Peer, list[float]]:
    """`drop_silent`'s step between local steps and mixing: (the plan over the ranks heard, the peer over
    them, every silo's loss (NaN: not heard)). Raises TransportError on a rank that was not heard."""
    key = f"ltfed/{label}/round{plan.number}"
    heard = roll_call(peer, key, loss)
    if peer.rank not in heard:
        raise TransportError(f"rank {peer.rank}: dropped from the federation in round {plan.number}: rank 0 did not "
                             f"hear from it within federation.transport.timeout_s = {peer.timeout_s:g} s "
                             f"(federation.transport.drop_silent = true); the other ranks go on without it")
    gone = sorted(set(peer.members) - set(heard))
    if gone:
        _DROPPED.update(gone)
        if peer.rank == 0:
            print(f"round {plan.number}: dropped rank(s) {gone}: not heard within federation.transport.timeout_s = "
                  f"{peer.timeout_s:g} s; {len(heard)} silos go on", file=sys.stderr, flush=True)
        peer = connect(protocol.fed.transport, peer.world_size)
    if plan.number > ROLL_CALLS_KEPT:
        forget_roll_call(peer, f"ltfed/{label}/round{plan.number - ROLL_CALLS_KEPT}")
    up = torch.zeros(peer.world_size, dtype=torch.bool)
    up[list(heard)] = True
    return protocol.restrict(plan, up), peer, [heard.get(r, math.nan) for r in range(peer.world_size)]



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
                 label: str = "model", resume: bool = False, on_start: Callable[[int], None] | None = None,
                 stragglers: Stragglers | None = None, validation: DrivingRecording | None = None,
                 validation_features: np.ndarray | None = None, selection: BestRound | None = None,
                 runtime: RuntimeConfig | None = None) -> RankResult:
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
    stragglers: the silos' round times a deadline checks (`federation.availability.deadline_ms`), as in
    `run_federation`. validation (rank 0; with `validation_features` and `selection`, as in `run_federation`):
    under `federation.monitor.model_selection = "best_val"` rank 0 returns the global model of the evaluated
    round with the lowest validation score (`RoundMonitor`, as the simulator), and keeps the selection in its
    state for a resume. With `federation.transport.drop_silent` a rank not heard within `timeout_s` of rank 0
    is dropped (module docstring); the log entries then count the silos `present`.
    The silo trains on `rank_device(runtime.device, LOCAL_RANK, LOCAL_WORLD_SIZE)` (`ltfed.devices.RuntimeConfig`;
    default: its defaults), and the returned models live there; the steering statistics and the least-squares
    fit are computed on the CPU first.
    """
    runtime = runtime or RuntimeConfig()
    device = training_device(runtime.device, distributed=True)
    configure_cpu_heap(runtime.cpu_heap)
    n = mixing.matrix.shape[0] if mixing.matrix is not None else (
        dist.get_world_size() if dist.is_initialized() else int(os.environ.get("WORLD_SIZE", "0")))
    # checks A's shape; its rng: the same on every rank
    protocol = RoundProtocol(fed, train, n, mixing=mixing, stragglers=stragglers)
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
    if mixing.matrix is not None:  # every rank mixes with rank 0's A (the protocol's own copy, on the CPU)
        matrix = protocol.mixing.matrix.to(peer.device)  # nccl broadcasts GPU tensors only
        with _guard(peer, "broadcasting the consensus matrix"):
            dist.broadcast(matrix, src=0, group=peer.group)
        protocol.mixing.matrix.copy_(matrix)
    template.to(device)  # after the statistics and the fit, which ran on the CPU
    streams = [silo_stream(silo, train, template, fed.seed, rank, features)]
    engine = LoopEngine(template, streams, train, runtime)
    global_model = copy.deepcopy(template)
    result = RankResult(silo_state={}, global_model=global_model)
    monitor = RoundMonitor(fed, train, validation=validation, validation_features=validation_features, test=test,
                           test_features=test_features, selection=selection, log=log)
    start_round = 0
    if resume and state_dir is not None:
        start_round = agreed_round(peer, state_dir, label)
        if start_round:
            path = rank_state_path(state_dir, label, rank, start_round)
            if not path.is_file():
                kept = saved_rounds(state_dir, label, rank)
                raise CheckpointError(f"rank {rank}: the ranks can resume {label} after round {start_round} only, "
                                      f"but this rank kept rounds {kept} in {state_dir}")
            restore_federation_state(path, engine, protocol.rng, streams, fed, monitor.best)
    if on_start:
        on_start(start_round)
    drop = fed.transport.drop_silent
    for round_index in tqdm(range(start_round, protocol.rounds), desc=f"dfl rounds (rank {rank})",
                            disable=not progress, initial=start_round, total=protocol.rounds):
        started = time.perf_counter()
        plan = protocol.plan(round_index)
        what = f"round {plan.number}"
        trains = plan.trains is None or bool(plan.trains[rank])  # an absent silo keeps its model
        loss = engine.local_steps(fed.local_steps, plan.lr, None)[0] if trains else math.nan
        flat, spec = silo_buffer(engine.models[0].state_dict())
        if drop:
            plan, peer, losses = _after_roll_call(peer, protocol, plan, label, loss)
        sources, targets = neighbours(plan.matrix, rank)
        received = exchange(peer, flat, sources, targets, what, tolerant=drop)
        weights = plan.matrix[rank]
        if len(received) < len(sources):  # a peer vanished mid-exchange: mix over the buffers that came
            arrived = torch.ones(n, dtype=torch.bool)
            arrived[sorted(set(sources) - set(received))] = False
            weights = mask_consensus(plan.matrix, arrived)[rank]
        engine.models[0].load_state_dict(load_buffer(mix_one({rank: flat, **received}, weights), spec))
        sent = len(targets) * flat.numel() * flat.element_size()
        result.bytes_sent.append(sent)
        if drop:  # every rank knows A_t and who is in: the traffic needs no reduction
            total_sent = sum(gossip_bytes(plan.matrix, r, flat.numel(), flat.element_size()) for r in peer.members)
        else:
            totals = all_reduce(peer, torch.tensor([loss if trains else 0.0, float(trains), float(sent)],
                                                   dtype=torch.float64), dist.ReduceOp.SUM, what)
            losses = [float(totals[0]) / float(totals[1])] if totals[1] else []
            total_sent = float(totals[2])
        metrics: dict[str, float] = {"bytes_sent": total_sent / n}
        if plan.evaluates:
            average, metrics["consensus_distance"] = global_average(peer, engine.models[0].state_dict(),
                                                                    f"{what}: averaging")
            global_model.load_state_dict(average)
        entry = protocol.entry(plan, losses, started, **metrics)
        result.round_seconds.append(entry["seconds"])
        monitor.observe(plan, entry, global_model)
        if state_dir is not None and protocol.saves_state(plan.number):
            save_federation_state(rank_state_path(state_dir, label, rank, plan.number), completed_rounds=plan.number,
                                  engine=engine, rng=protocol.rng, streams=streams, fed=fed, best=monitor.best)
            for old_round in saved_rounds(state_dir, label, rank)[:-RANK_STATES_KEPT]:
                rank_state_path(state_dir, label, rank, old_round).unlink(missing_ok=True)
    result.silo_state = {k: v.detach().clone() for k, v in engine.models[0].state_dict().items()}
    monitor.finish(global_model)
    return result
