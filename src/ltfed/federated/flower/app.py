"""The Flower apps of ltfed's SFL: `server_app` (the SuperLink side) and `client_app` (each vehicle).

Importing this module imports `flwr` (ltfed[flower]); ltfed's core never imports it. The run
config (`[tool.flwr.app.config]` of the app folder that `write_app` generates, or
`flwr run -c 'key=value'`) carries:

    run        ltfed's RunConfig as JSON (model, train, federation, data.reader: the same on every node)
    out        the server's output folder (metrics.jsonl, the final checkpoint <model>.safetensors/.json)
    test-data  KIND:PATH of the server's held-out set ("" for none)
    val-data   KIND:PATH of the server's validation set ("" for none): under
               `federation.monitor.model_selection = best_val` the server keeps the global model of the
               evaluated round with the lowest validation score (`RoundMonitor`, as the simulator) and saves it
    silos      how many SuperNodes to wait for before the first round
    wait-s     how long to wait for them, and for each round's replies (seconds)
    poll-s     the pause between the server's pulls of the replies (and of the connected nodes);
               default 0.2 s; 0: Flower's own `Grid.send_and_receive`, which pauses 3 s
    pack       true (default): the model travels as one array per dtype (`pack_state`: one Flower
               object instead of one per tensor); false: one array per tensor (the benchmark's baseline)
    node-keys  the vehicles' public-key fingerprints (`SHA256:...`, silo i's i-th, comma-separated): the
               server admits only SuperNodes holding these keys, each as its own silo
    insecure-no-node-auth  true: no node-keys, any SuperNode that reaches the SuperLink is admitted
    resume     true: continue from `<out>/flower_state.safetensors` (`flwr run APP CONN -c resume=true`)
    drop-silent  true: a vehicle that fails or does not reply to a round within wait-s is dropped from that
               round (logged, as a bad reply is; the others are averaged, the global model kept when nobody
               answered) instead of ending the run; false (default): the run stops with one line

Each SuperNode's node config: `data=KIND:PATH silo=ID [cache=DIR] [state=DIR]` (its own recording,
read with `ltfed.data.readers`; ids 0..N-1; `state`: where it keeps its resumable state, default
`<cache>/flower_state`). See the package docstring for the round protocol.

Resume. Every `federation.monitor.checkpoint_every` rounds (and after the last) each vehicle writes
its optimiser and batch-stream state (`silo<i>-round<r>.safetensors` in `<state>/<token>/`) before it
replies, and the server then writes its own (`flower_state.safetensors`: the global model, the round
protocol's rng, the rounds done, the run's token, the config and the silos' data summaries), each
atomically (a temporary file renamed). A restarted server (`resume=true`) re-admits the vehicles,
checks the config and every silo's data summary against the state, and continues from its round:
each vehicle, finding no state of the previous round in its (new) Flower context, reads the file
of that round. Both sides are deterministic, so the run ends with the parameters of an
uninterrupted one, bit for bit.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from safetensors.torch import save_file

from ltfed.checkpoint import save_model
from ltfed.config import from_dict, to_dict, upgrade_stored
from ltfed.data.features import load_or_encode
from ltfed.data.readers import read_source
from ltfed.data.recording import DrivingRecording
from ltfed.data.splits import DataConfig
from ltfed.devices import MOVED_FROM_TRAIN, RuntimeConfig, configure_cpu_heap, resolve_device
from ltfed.errors import CheckpointError, ConfigError, RunFolderError, TransportError
from ltfed.federated.algorithms import consensus_distance, stack_states, unstack_state
from ltfed.federated.flower import (GRID_POLL_S, changed_keys, check_packed, check_silo_record, check_state,
                                    check_train_metrics, flag_of, node_keys_of, optimizer_arrays,
                                    optimizer_from_arrays, pack_state, parse_node_config, payload_bytes,
                                    pem_fingerprint, pooled_rmse, silo_order, stream_state_config,
                                    stream_state_from_config, unpack_state)
from ltfed.federated.config import FederationConfig
from ltfed.federated.engines import LoopEngine
from ltfed.federated.rounds import BestRound, RoundMonitor, RoundProtocol, initial_model
from ltfed.federated.silo import BatchStream, silo_stream, silo_train_config, statistics_from_moments, steering_moments
from ltfed.federated.state import read_state_file, resumable_view
from ltfed.io import append_jsonl, atomic_path, read_jsonl, write_json, write_text
from ltfed.models import ModelConfig, build
from ltfed.models.steering import SteeringModel
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import TrainConfig, history_design_moments

server_app = ServerApp()
client_app = ClientApp()
log = logging.getLogger("ltfed.federated.flower")

SERVER_STATE = "flower_state.safetensors"  # in the server's `out`
STATE_VERSION = 1


@dataclass(frozen=True)
class FlowerRun:
    """The sections of ltfed's run config (`ltfed.run.config.RunConfig`) a Flower node uses; the run's
    other keys (name, out_dir, models) mean nothing on a node and are ignored."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    federation: FederationConfig = field(default_factory=FederationConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)  # each node's own device, precision, heap

    MOVED_KEYS: ClassVar[dict[str, str]] = MOVED_FROM_TRAIN


def run_config_of(context: Context) -> FlowerRun:
    """The run's sections from the Flower run config's `run` (ltfed's run config as JSON)."""
    text = context.run_config.get("run")
    if not text:
        raise ConfigError("flower: the run config has no 'run' (ltfed's run config as JSON): generate the app "
                          "folder with `ltfed flower app`")
    values = json.loads(str(text))
    sections = {k: v for k, v in values.items() if k in FlowerRun.__dataclass_fields__}
    run = from_dict(FlowerRun, upgrade_stored(FlowerRun, sections))  # an app written by an earlier ltfed too
    if run.federation.scenario != "sfl":
        raise ConfigError(f"flower runs SFL: federation.scenario is {run.federation.scenario!r}, set it to sfl")
    if run.federation.rounds < 1:
        raise ConfigError("flower: set federation.rounds >= 1 (the epoch budget needs every silo's data sizes)")
    return run


def _features(model: SteeringModel, recording: DrivingRecording, cache: str) -> np.ndarray | None:
    if model.uses_images and not model.encodes_while_training:
        return load_or_encode(model, recording, cache)
    return None


# --------------------------------------------------------------------------- client (a vehicle)


def _local_silo(context: Context, run: Any) -> tuple[DrivingRecording, int, str]:
    source, silo, cache = parse_node_config(context.node_config)
    cache = cache or run.data.cache_dir
    recording, _ = read_source(source, run.data.reader, cache)
    return recording, silo, cache


def _vehicle_state_folder(context: Context, cache: str, token: str) -> Path:
    """Where this vehicle keeps its resumable state for the run `token`: node config `state=DIR`, else
    `<cache>/flower_state`."""
    if not token or not all(c in "0123456789abcdef" for c in token):
        raise ConfigError(f"flower: the server sent run token {token!r}: expected hex digits")
    return Path(str(context.node_config.get("state") or Path(cache) / "flower_state")).resolve() / token


def vehicle_state_path(folder: Path, silo: int, round_number: int) -> Path:
    """The file of silo `silo`'s state after round `round_number` in a `_vehicle_state_folder`."""
    return Path(folder) / f"silo{silo}-round{round_number}.safetensors"


def save_vehicle_state(folder: Path, silo: int, round_number: int, engine: LoopEngine, stream: BatchStream,
                       token: str) -> Path:
    """A vehicle's state after round `round_number` (its optimiser's tensors, the batch stream's rng and
    pending runs (n, 3)) in ONE safetensors file, atomically; older files the server no longer needs
    (before the newest one of an earlier round) are removed."""
    rng_state, pending = stream.state()
    tensors = {f"optim/{k}": v.detach().cpu().contiguous() for k, v in engine.optimizer_state().items()}
    tensors["stream/pending"] = torch.from_numpy(np.ascontiguousarray(pending, dtype=np.int64))
    meta = {"version": STATE_VERSION, "kind": "flower-vehicle", "silo": silo, "round": round_number,
            "token": token, "stream_rng": rng_state}
    path = vehicle_state_path(folder, silo, round_number)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"ltfed": json.dumps(meta)})
    rounds = saved_vehicle_rounds(folder, silo)
    earlier = [r for r in rounds if r < round_number]
    for r in rounds:  # the server has saved the newest earlier round before it sent this one: keep that
        if earlier and r < earlier[-1]:
            vehicle_state_path(folder, silo, r).unlink(missing_ok=True)
    return path


def load_vehicle_state(path: Path, engine: LoopEngine, stream: BatchStream, silo: int, token: str) -> None:
    """Inverse of `save_vehicle_state`; CheckpointError naming the file when it is unreadable or another's."""
    meta, tensors = read_state_file(path, "vehicle state")
    if meta.get("version") != STATE_VERSION or meta.get("silo") != silo or meta.get("token") != token:
        raise CheckpointError(f"flower: {path} is not silo {silo}'s state of run {token} (version "
                              f"{meta.get('version')}, silo {meta.get('silo')}, run {meta.get('token')})")
    engine.load_optimizer_state({k.removeprefix("optim/"): v for k, v in tensors.items() if k.startswith("optim/")})
    stream.load_state(meta["stream_rng"], tensors["stream/pending"].numpy().reshape(-1, 3))


def saved_vehicle_rounds(folder: Path, silo: int) -> list[int]:
    """The rounds after which silo `silo` saved a state in `folder` (ascending)."""
    names = (f.name.removesuffix(".safetensors").rsplit("round", 1)[1]
             for f in Path(folder).glob(f"silo{silo}-round*.safetensors"))
    return sorted(int(n) for n in names if n.isdigit())


def _restore_vehicle(context: Context, engine: LoopEngine, stream: BatchStream, silo: int, round_number: int,
                     token: str, folder: Path) -> None:
    """The state this vehicle ended round `round_number - 1` with: from the node's Flower context (the usual
    case), none before round 1, else (a resumed run: a new Flower run, a fresh context) from its file.

    A vehicle that missed rounds (silent and dropped, `drop-silent`; or its node restarted) has no state of
    round `round_number - 1`: it goes on from the newest state of this run it has, in its context or its
    folder, with a warning; CheckpointError when it has none at all."""
    progress = dict(context.state["progress"]) if "progress" in context.state else {}
    in_context = progress.get("round") if progress.get("token") == token else None
    if in_context == round_number - 1:
        _load_context_state(context, engine, stream)
        return
    if round_number == 1:
        return
    path = vehicle_state_path(folder, silo, round_number - 1)
    if path.is_file():
        load_vehicle_state(path, engine, stream, silo, token)
        return
    on_disk = [r for r in saved_vehicle_rounds(folder, silo) if r < round_number - 1]
    newest = max([*on_disk, *([in_context] if in_context is not None and in_context < round_number else [])],
                 default=None)
    if newest is None:
        raise CheckpointError(f"flower: vehicle silo {silo} cannot resume round {round_number}: no state of round "
                              f"{round_number - 1} at {path} (its node config state=DIR must be the folder it "
                              "trained with; states are written every federation.monitor.checkpoint_every rounds)")
    log.warning("flower: vehicle silo %d has no state of round %d (it missed rounds): it goes on from its state "
                "of round %d", silo, round_number - 1, newest)
    if newest == in_context:
        _load_context_state(context, engine, stream)
    else:
        load_vehicle_state(vehicle_state_path(folder, silo, newest), engine, stream, silo, token)


def _load_context_state(context: Context, engine: LoopEngine, stream: BatchStream) -> None:
    """The optimiser and batch-stream state a vehicle keeps in its node's Flower context between rounds."""
    if "stream" in context.state:
        stream.load_state(*stream_state_from_config(dict(context.state["stream"])))
    if "optimizer" in context.state:
        engine.load_optimizer_state(optimizer_from_arrays(context.state["optimizer"].to_torch_state_dict()))


@client_app.query()
def client_query(msg: Message, context: Context) -> Message:
    """The silo's id, size and steering moments: all it shares before training. Asked again with the
    federation's steering statistics, its least-squares moments for a model's closed-form part."""
    run = run_config_of(context)
    recording, silo, _ = _local_silo(context, run)
    if "statistics" in msg.content:
        statistics = msg.content["statistics"]
        template = build(run.model)
        template.set_steering_statistics(float(statistics["mean"]), float(statistics["std"]))
        gram, moment = history_design_moments(template, recording)
        return Message(content=RecordDict({"moments": ArrayRecord({"gram": gram, "moment": moment})}), reply_to=msg)
    count, total, squares = steering_moments(recording)
    record = ConfigRecord({"silo": silo, "count": count, "sum": total, "squares": squares,
                           "frames": int(recording.n_frames)})
    return Message(content=RecordDict({"silo": record}), reply_to=msg)


@client_app.train()
def client_train(msg: Message, context: Context) -> Message:
    """`local_steps` steps of the simulator's silo `silo` from the received global model, on the vehicle's
    `runtime.device` (its features encoded and the received model evaluated there; the reply, the optimiser
    state and the vehicle's state file are CPU copies)."""
    run = run_config_of(context)
    device = resolve_device(run.runtime.device)  # a GPU this vehicle lacks: one line, before any work
    configure_cpu_heap(run.runtime.cpu_heap)
    fed = run.federation
    recording, silo, cache = _local_silo(context, run)
    config = msg.content["config"]
    train = silo_train_config(run.train, fed, int(config["n-silos"]))
    # a fresh process per message: seed torch's RNG (dropout) from (seed, silo, round), reproducibly
    torch.manual_seed(int(np.random.SeedSequence([fed.seed, silo, int(config["round"])]).generate_state(1)[0]))
    template = build(run.model)
    packed = "packed" in msg.content  # the reply travels as the model came
    template.load_state_dict(_received_state(msg.content, template))
    template.to(device)
    features = _features(template, recording, cache)
    metrics: dict[str, float] = {}
    if bool(config["evaluate"]):  # the received global model on this silo's data: pooled at the server
        result = evaluate(copy.deepcopy(template), recording, features=features)
        metrics.update({"sse": result.rmse ** 2 * result.n_samples, "count": float(result.n_samples)})
    stream = silo_stream(recording, train, template, fed.seed, silo, features)
    engine = LoopEngine(template, [stream], train, run.runtime)
    round_number, token = int(config["round"]), str(config["token"])
    folder = _vehicle_state_folder(context, cache, token)
    _restore_vehicle(context, engine, stream, silo, round_number, token, folder)
    prox = RoundProtocol(fed, train, int(config["n-silos"])).proximal(template)  # FedProx's anchor, or None
    loss = engine.local_steps(fed.local_steps, float(config["lr"]), prox)[0]
    context.state["optimizer"] = ArrayRecord(optimizer_arrays(engine.optimizer_state()))
    context.state["stream"] = ConfigRecord(stream_state_config(*stream.state()))
    context.state["progress"] = ConfigRecord({"round": round_number, "token": token})
    if bool(config["checkpoint"]):  # before the reply: the server saves its state only after it has every reply
        save_vehicle_state(folder, silo, round_number, engine, stream, token)
    metrics.update({"train-loss": float(loss), "silo": float(silo)})
    content = RecordDict({**_model_record(engine.models[0].state_dict(), packed), "metrics": MetricRecord(metrics)})
    return Message(content=content, reply_to=msg)


def _model_record(state: dict[str, torch.Tensor], packed: bool) -> dict[str, ArrayRecord]:
    """A model's state for a message: {"packed": one array per dtype} or {"arrays": one per tensor}, from
    CPU copies."""
    state = {k: v.detach().cpu() for k, v in state.items()}
    return {"packed": ArrayRecord(pack_state(state))} if packed else {"arrays": ArrayRecord(state)}


def _received_state(content: RecordDict, model: SteeringModel) -> dict[str, torch.Tensor]:
    """The state dict a `_model_record` carried, for `model`'s architecture."""
    if "packed" in content:
        return unpack_state(content["packed"].to_torch_state_dict(), model.state_dict())
    return content["arrays"].to_torch_state_dict()


# --------------------------------------------------------------------------- server


def _push_and_pull(grid: Grid, messages: list[Message], timeout: float, poll_s: float) -> list[Message]:
    """`Grid.send_and_receive` with a pause of `poll_s` between pulls instead of its fixed 3 s."""
    ids = list(grid.push_messages(messages))  # in the messages' order; None (or none at all) where not pushed
    unpushed = [m.metadata.dst_node_id for k, m in enumerate(messages) if k >= len(ids) or not ids[k]]
    if unpushed:
        raise TransportError(f"flower: the messages to nodes {unpushed} could not be pushed to the SuperLink "
                             "(too large or malformed: see the ServerApp's log)")
    pending = set(ids)
    deadline = time.monotonic() + timeout
    replies: list[Message] = []
    while pending:
        pulled = list(grid.pull_messages(sorted(pending)))
        replies.extend(pulled)
        pending -= {reply.metadata.reply_to_message_id for reply in pulled}
        if not pending or time.monotonic() >= deadline:
            break
        time.sleep(poll_s)
    return replies


def _exchange(grid: Grid, contents: dict[int, RecordDict], message_type: str, timeout: float,
              what: str, poll_s: float = GRID_POLL_S, silent: list[dict] | None = None) -> dict[int, RecordDict]:
    """Send one message per node, return node id -> reply content; TransportError on a missing or failed reply,
    or, given a `silent` list, each such node appended to it as {"node", "reason"} and left out of the result.
    `poll_s`: the pause between pulls of the replies; 0 for Flower's `send_and_receive` (3 s pauses)."""
    messages = [Message(content=content, message_type=message_type, dst_node_id=node)
                for node, content in contents.items()]
    if poll_s > 0:
        replies = _push_and_pull(grid, messages, timeout, poll_s)
    else:
        replies = list(grid.send_and_receive(messages, timeout=timeout))
    out, errors = {}, []
    for reply in replies:
        node = reply.metadata.src_node_id
        if node not in contents or node in out:  # Flower pairs replies with messages: never expected, never trusted
            log.warning("flower: %s: ignored %s from node %s", what,
                        "a second reply" if node in out else "a reply nobody asked for", node)
        elif reply.has_error():
            errors.append((node, reply.error.reason))
        else:
            out[node] = reply.content
    if silent is not None:
        failed = {node: reason for node, reason in errors}
        for node in sorted(set(contents) - set(out)):
            silent.append({"node": node, "reason": f"failed: {failed[node]}" if node in failed
                           else f"no reply within {timeout:g} s"})
        return out
    if errors or len(out) != len(contents):
        missing = sorted(set(contents) - set(out))
        errors = [f"node {node}: {reason}" for node, reason in errors]
        raise TransportError(f"flower: {what}: {len(out)}/{len(contents)} replies"
                             f"{'; ' + '; '.join(errors) if errors else ''}"
                             f"{f'; no reply from nodes {missing} within {timeout:g} s' if missing else ''}")
    return out


def _wait_for_nodes(grid: Grid, n: int, timeout: float, poll_s: float = GRID_POLL_S) -> list[int]:
    deadline = time.monotonic() + timeout
    while True:
        nodes = sorted(grid.get_node_ids())
        if len(nodes) >= n:
            return nodes
        if time.monotonic() > deadline:
            raise TransportError(f"flower: {len(nodes)} of {n} SuperNodes connected within {timeout:g} s")
        time.sleep(poll_s if poll_s > 0 else 1.0)  # poll-s = 0 keeps the old 1 s


def _wait_for_vehicles(grid: Grid, keys: list[str], timeout: float, poll_s: float = GRID_POLL_S) -> list[int]:
    """The node ids holding the run's vehicle keys, silo i's at index i (`keys[i]`, fingerprints), once all are
    connected; a node with another key (or a second node with one key) is ignored with a warning."""
    silo_of = {key: i for i, key in enumerate(keys)}
    deadline, warned = time.monotonic() + timeout, set()
    while True:
        admitted: dict[int, int] = {}  # silo -> node
        for info in grid.get_nodes():
            fingerprint = pem_fingerprint(info.public_key) if info.public_key else None
            silo = silo_of.get(fingerprint)
            if silo is None or silo in admitted:
                if info.node_id not in warned:
                    warned.add(info.node_id)
                    log.warning("flower: node %s (key %s) is not one of this run's vehicles: ignored", info.node_id,
                                fingerprint or "unreadable")
                continue
            admitted[silo] = info.node_id
        if len(admitted) == len(keys):
            return [admitted[i] for i in range(len(keys))]
        if time.monotonic() > deadline:
            missing = sorted(set(range(len(keys))) - set(admitted))
            raise TransportError(f"flower: {len(admitted)} of {len(keys)} vehicles connected within {timeout:g} s; "
                                 f"no SuperNode with the key of silos {missing} (node<i>.pub)")
        time.sleep(poll_s if poll_s > 0 else 1.0)


def _admit(grid: Grid, keys: list[str] | None, expected: int, timeout: float,
           poll_s: float) -> tuple[list[int], list[dict]]:
    """(node ids, their silo records), silo i's at index i: the vehicles the run admits (by key, or without
    node-keys any `expected` nodes) and their answers to the silo query, each checked (`check_silo_record`)."""
    if keys is not None:
        if len(keys) != expected:
            raise ConfigError(f"flower: the run config has {len(keys)} node-keys for silos = {expected}: one per silo")
        nodes = _wait_for_vehicles(grid, keys, timeout, poll_s)
    else:
        log.warning("flower: insecure-no-node-auth: any SuperNode that reaches the SuperLink is admitted as a vehicle")
        nodes = _wait_for_nodes(grid, expected, timeout, poll_s)
        if len(nodes) != expected:
            raise ConfigError(f"flower: {len(nodes)} SuperNodes are connected, the run config says silos = "
                              f"{expected}: start one SuperNode per silo, or write the app with --silos N")
    info = _exchange(grid, {node: RecordDict() for node in nodes}, "query", timeout, "silo query", poll_s)
    records = []
    for node in nodes:
        record = dict(info[node]["silo"]) if "silo" in info[node] else {}
        reason = check_silo_record(record)
        if reason:
            raise TransportError(f"flower: silo query: node {node}: {reason}; fix or remove that vehicle")
        records.append(record)
    if keys is not None:
        for i, (node, record) in enumerate(zip(nodes, records)):
            if record["silo"] != i:
                raise ConfigError(f"flower: node {node} holds the key of silo {i} (node{i}.pub) but its node config "
                                  f"says silo={record['silo']}: give it silo={i}")
        return nodes, records
    order = silo_order([int(r["silo"]) for r in records])
    return [nodes[i] for i in order], [records[i] for i in order]


def _reply_state(content: RecordDict, like: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor] | None, str]:
    """(the state dict a vehicle sent, "") when it fits the global model `like`, else (None, why)."""
    try:  # what a vehicle sends is untrusted: any failure to decode it only drops that reply
        if "packed" in content:
            packed = content["packed"].to_torch_state_dict()
            reason = check_packed(packed, like)
            if reason:
                return None, reason
            state = unpack_state(packed, like)
        elif "arrays" in content:
            state = content["arrays"].to_torch_state_dict()
        else:
            return None, "the reply holds no model"
    except Exception as error:
        return None, f"an unreadable model ({type(error).__name__}: {error})"
    reason = check_state(state, like)
    return (None, reason) if reason else ({name: state[name] for name in like}, "")


def screen_replies(replies: dict[int, RecordDict], nodes: list[int], like: dict[str, torch.Tensor],
                   evaluates: bool, frames: list[int]) -> tuple[dict[int, tuple[dict, dict]], list[dict]]:
    """({silo: (state, metrics)} of the replies that pass, [{node, silo, reason}] of those dropped): each reply
    (one per node: `_exchange` ignores a second) must come from one of `nodes` (silo i's node at index i),
    claim that node's silo, and carry a model that fits `like` with finite values and plausible metrics
    (`check_train_metrics`, `frames[i]` its silo's): so each silo is claimed once a round."""
    silo_of = {node: i for i, node in enumerate(nodes)}
    accepted: dict[int, tuple[dict, dict]] = {}
    dropped: list[dict] = []
    for node, content in replies.items():
        silo = silo_of.get(node)
        if silo is None:
            reason = "it is not one of this run's vehicles"
        elif "metrics" not in content:
            reason = "the reply holds no metrics"
        else:
            metrics = dict(content["metrics"])
            reason = check_train_metrics(metrics, silo, evaluates, frames[silo]) or ""
            if not reason:
                state, reason = _reply_state(content, like)
                if state is not None:
                    accepted[silo] = (state, metrics)
                    continue
        dropped.append({"node": node, "silo": silo, "reason": reason})
    return accepted, dropped


def _config_view(run: FlowerRun) -> dict[str, Any]:
    """What a resumed run must keep: the model, the training config, the data reader and the federation's
    algorithm (`resumable_view`: `rounds` may grow, `monitor` may change), as JSON."""
    return json.loads(json.dumps({"model": to_dict(run.model), "train": to_dict(run.train),
                                  "reader": to_dict(run.data.reader), "federation": resumable_view(run.federation)}))


def _silo_summary(records: list[dict]) -> list[dict]:
    return [{k: record[k] for k in ("count", "sum", "squares", "frames")} for record in records]


def save_server_state(path: Path, *, completed_rounds: int, rounds: int, global_state: dict[str, torch.Tensor],
                      rng: np.random.Generator, token: str, config: dict, silos: list[dict],
                      best: BestRound | None = None) -> None:
    """The server's resumable state in ONE safetensors file, atomically: the global model (`global/<name>`),
    the selected round's (`best/<name>`, where one is selected), and as JSON metadata the rounds done (of
    `rounds`), the round protocol's rng state, the run's token (the vehicles' state folder), the config
    (`_config_view`), every silo's data summary and the selected round."""
    tensors = {f"global/{k}": v.detach().contiguous() for k, v in global_state.items()}
    selected = best is not None and best.state is not None
    if selected:
        tensors.update({f"best/{k}": v.detach().contiguous() for k, v in best.state.items()})
    meta = {"version": STATE_VERSION, "kind": "flower-server", "completed_rounds": completed_rounds,
            "rounds": rounds, "rng": rng.bit_generator.state, "token": token, "config": config, "silos": silos,
            "best": {"round": best.round, "val_rmse": best.val_rmse} if selected else None}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"ltfed": json.dumps(meta)})


def read_server_state(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """(metadata, tensors: `global/<name>` and, where a round was selected, `best/<name>`) of a `save_server_state`
    file; CheckpointError naming it if unreadable."""
    meta, saved = read_state_file(path, "server state")
    tensors = {k: v for k, v in saved.items() if k.startswith(("global/", "best/"))}
    if meta.get("version") != STATE_VERSION or meta.get("kind") != "flower-server":
        raise CheckpointError(f"flower: {path}: not a Flower server state of version {STATE_VERSION}")
    return meta, tensors


def _saved_state(path: Path, resume: bool) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """The state to resume from (resume), or None for a fresh run; refuses a fresh run over an unfinished one."""
    if resume:
        if not path.is_file():
            raise CheckpointError(f"flower: cannot resume: no server state at {path} (written every "
                                  "federation.monitor.checkpoint_every rounds; 0 writes none)")
        return read_server_state(path)
    if path.is_file():
        meta, _ = read_server_state(path)
        if meta["completed_rounds"] < meta["rounds"]:
            raise RunFolderError(f"flower: {path.parent} holds an unfinished run ({meta['completed_rounds']} of "
                                 f"{meta['rounds']} rounds): resume it with `flwr run APP CONNECTION -c resume=true`,"
                                 " or write the app with another --results")
        path.unlink()  # a finished run's state: this fresh run replaces it
    return None


def _fit_closed_form(grid: Grid, nodes: list[int], template: SteeringModel, mean: float, std: float,
                     timeout: float, poll_s: float) -> None:
    """LTTD's highway: least squares on every silo's data from the vehicles' summed moments (gram, moment),
    each checked (finite, shaped as the others'); a bad one stops the run with one line naming the node."""
    requests = {node: RecordDict({"statistics": ConfigRecord({"mean": mean, "std": std})}) for node in nodes}
    replies = _exchange(grid, requests, "query", timeout, "least-squares moments", poll_s)
    moments = []
    for node in nodes:
        m = replies[node]["moments"].to_torch_state_dict() if "moments" in replies[node] else {}
        if set(m) != {"gram", "moment"} or (moments and any(m[k].shape != moments[0][k].shape for k in m)) \
                or not all(bool(torch.isfinite(v).all()) for v in m.values()):
            raise TransportError(f"flower: least-squares moments: node {node} sent moments that are not finite "
                                 "or not shaped as the others'; fix or remove that vehicle")
        moments.append(m)
    template.fit(sum(m["gram"] for m in moments), sum(m["moment"] for m in moments))


def _resume(saved: tuple[dict, dict[str, torch.Tensor]], path: Path, config: dict, silos: list[dict],
            protocol: RoundProtocol, like: dict[str, torch.Tensor],
            best: BestRound | None) -> tuple[int, str, dict[str, torch.Tensor]]:
    """(rounds done, the run's token, the global model) of a saved server state, its rng loaded into
    `protocol` and its selected round into `best`; CheckpointError naming what changed (config keys, a silo's
    data, the model)."""
    meta, stored = saved
    tensors = {k.removeprefix("global/"): v for k, v in stored.items() if k.startswith("global/")}
    changed = changed_keys(meta["config"], config, _config_view(FlowerRun()))  # a key added since: its default
    if changed:
        raise CheckpointError(f"flower: {path}: saved with a different config (changed: {changed})")
    if len(meta["silos"]) != len(silos) or set(tensors) != set(like):
        raise CheckpointError(f"flower: {path}: saved with {len(meta['silos'])} silos and another model")
    for i, (was, now) in enumerate(zip(meta["silos"], silos)):
        if was != now:
            raise CheckpointError(f"flower: {path}: silo {i}'s data differ from the saved run's ({was} -> {now}): "
                                  "the vehicles must hold the data they trained on")
    protocol.rng.bit_generator.state = meta["rng"]
    if best is not None and meta.get("best"):
        best.round, best.val_rmse = int(meta["best"]["round"]), float(meta["best"]["val_rmse"])
        best.state = {k.removeprefix("best/"): v.clone() for k, v in stored.items() if k.startswith("best/")}
    return int(meta["completed_rounds"]), str(meta["token"]), {k: tensors[k].clone() for k in like}


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    """The SFL rounds of `run_federation`, with the silos behind Flower's Grid."""
    run = run_config_of(context)
    fed = run.federation
    out = Path(str(context.run_config.get("out") or "runs/flower"))
    timeout = float(context.run_config.get("wait-s", 300))
    expected = int(context.run_config.get("silos", 2))
    poll_s = float(context.run_config.get("poll-s", GRID_POLL_S))
    pack = flag_of(context.run_config, "pack") if "pack" in context.run_config else True
    drop_silent = flag_of(context.run_config, "drop-silent")
    if not poll_s >= 0:
        raise ConfigError(f"flower: poll-s = {poll_s} in the run config: set seconds >= 0 (0: send_and_receive)")
    keys = node_keys_of(context.run_config)  # refuses a run config without node-keys or the explicit opt-out
    state_path = out / SERVER_STATE
    saved = _saved_state(state_path, flag_of(context.run_config, "resume"))
    out.mkdir(parents=True, exist_ok=True)
    nodes, records = _admit(grid, keys, expected, timeout, poll_s)
    n = len(nodes)
    frames = [int(r["frames"]) for r in records]
    mean, std = statistics_from_moments(*(sum(float(r[k]) for r in records) for k in ("count", "sum", "squares")))
    template = initial_model(run.model, run.train.seed)
    template.set_steering_statistics(mean, std)
    if template.has_closed_form_part and saved is None:  # resumed: the saved global model holds the fit
        _fit_closed_form(grid, nodes, template, mean, std, timeout, poll_s)
    train = silo_train_config(run.train, fed, n)
    weights = torch.tensor([float(f) for f in frames], dtype=torch.float64) if fed.sfl.weight_by_data else None
    test = None
    test_source = str(context.run_config.get("test-data") or "")
    if test_source:
        test, _ = read_source(test_source, run.data.reader, run.data.cache_dir)
    test_features = _features(template, test, run.data.cache_dir) if test is not None else None
    validation = None
    val_source = str(context.run_config.get("val-data") or "")
    if val_source:
        validation, _ = read_source(val_source, run.data.reader, run.data.cache_dir)
    val_features = _features(template, validation, run.data.cache_dir) if validation is not None else None
    monitor = RoundMonitor(fed, train, validation=validation, validation_features=val_features, test=test,
                           test_features=test_features)
    protocol = RoundProtocol(fed, train, n, weights=weights)
    global_state = {k: v.detach().clone() for k, v in template.state_dict().items()}
    config_view, silos = _config_view(run), _silo_summary(records)
    metrics_path = out / "metrics.jsonl"
    start, token = 0, uuid.uuid4().hex
    if saved is None:
        metrics_path.unlink(missing_ok=True)
    else:
        start, token, global_state = _resume(saved, state_path, config_view, silos, protocol, global_state,
                                             monitor.best)
        kept = [e for e in read_jsonl(metrics_path) if e.get("round", 0) <= start] if metrics_path.is_file() else []
        write_text(metrics_path, "".join(json.dumps(e) + "\n" for e in kept))  # a line past the state goes
        print(f"ltfed flower: resuming after round {start} of {fed.rounds} from {state_path}", flush=True)
    model_bytes = payload_bytes(global_state)
    for round_index in range(start, protocol.rounds):
        started = time.perf_counter()
        plan = protocol.plan(round_index)
        checkpoint = protocol.saves_state(plan.number)
        model = _model_record(global_state, pack)
        config = ConfigRecord({"round": plan.number, "lr": plan.lr, "n-silos": n, "evaluate": plan.evaluates,
                               "token": token, "checkpoint": checkpoint})
        silent: list[dict] | None = [] if drop_silent else None
        replies = _exchange(grid, {node: RecordDict({**model, "config": config}) for node in nodes},
                            "train", timeout, f"round {plan.number}", poll_s, silent)
        accepted, dropped = screen_replies(replies, nodes, global_state, plan.evaluates, frames)
        dropped += [{**d, "silo": nodes.index(d["node"])} for d in silent or []]
        for d in dropped:
            log.warning("flower: round %d: dropped the reply of node %s (silo %s): %s", plan.number, d["node"],
                        d["silo"], d["reason"])
        answered = torch.tensor([i in accepted for i in range(n)], dtype=torch.bool)
        plan = dataclasses.replace(plan, participation=plan.participation & answered)
        stacked = stack_states([accepted[i][0] if i in accepted else global_state for i in range(n)])
        metrics = [accepted[i][1] for i in sorted(accepted)]
        previous = global_state
        global_state = unstack_state(protocol.combine(stacked, plan, previous=previous), 0)  # every silo gets it
        distance = consensus_distance(stack_states([accepted[i][0] for i in sorted(accepted)])) if accepted \
            else math.nan
        entry = protocol.entry(plan, [accepted[i][1]["train-loss"] if i in accepted else math.nan for i in range(n)],
                               started, participants=int(plan.participation.sum()), consensus_distance=distance,
                               bytes_per_client=2 * model_bytes)  # the model down, the trained model up
        if dropped:
            entry["dropped"] = dropped
        if plan.evaluates:
            if metrics:
                entry["silo_rmse"] = pooled_rmse([m["sse"] for m in metrics], [m["count"] for m in metrics])
            template.load_state_dict(global_state)
        monitor.observe(plan, entry, template)  # validation and test scores, the selection
        entry["seconds"] = time.perf_counter() - started
        append_jsonl(metrics_path, entry)
        if checkpoint:
            save_server_state(state_path, completed_rounds=plan.number, rounds=fed.rounds, global_state=global_state,
                              rng=protocol.rng, token=token, config=config_view, silos=silos, best=monitor.best)
        print(f"ltfed flower round {round_index + 1}/{fed.rounds}: " + json.dumps(entry), flush=True)
    template.load_state_dict(global_state)
    monitor.finish(template)
    selected = monitor.best.round if monitor.best is not None and monitor.best.state is not None else fed.rounds
    extra = {"flower": {"rounds": fed.rounds, "silos": n, "model_bytes": model_bytes, "resumed_after": start,
                        "selected_round": selected},
             "federation": to_dict(fed), "train": to_dict(train)}
    save_model(template.eval(), run.model, out / run.model.name, extra=extra)
    write_json(out / "flower_result.json", {"status": "completed", "rounds": fed.rounds, "silos": n,
                                            "resumed_after": start, "selected_round": selected,
                                            "bytes_per_client_per_round": 2 * model_bytes})
