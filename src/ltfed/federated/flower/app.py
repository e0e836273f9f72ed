"""The Flower apps of ltfed's SFL: `server_app` (the SuperLink side) and `client_app` (each vehicle).

Importing this module imports `flwr` (ltfed[flower]); ltfed's core never imports it. The run
config (`[tool.flwr.app.config]` of the app folder that `write_app` generates, or
`flwr run -c 'key=value'`) carries:

    run        ltfed's RunConfig as JSON (model, train, federation, data.reader: the same on every node)
    out        the server's output folder (metrics.jsonl, the final checkpoint <model>.safetensors/.json)
    test-data  KIND:PATH of the server's held-out set ("" for none)
    silos      how many SuperNodes to wait for before the first round
    wait-s     how long to wait for them, and for each round's replies (seconds)
    poll-s     the pause between the server's pulls of the replies (and of the connected nodes);
               default 0.2 s; 0: Flower's own `Grid.send_and_receive`, which pauses 3 s
    pack       true (default): the model travels as one array per dtype (`pack_state`: one Flower
               object instead of one per tensor); false: one array per tensor (the benchmark's baseline)

Each SuperNode's node config: `data=KIND:PATH silo=ID [cache=DIR]` (its own recording, read with
`ltfed.data.readers`; ids 0..N-1). See the package docstring for the round protocol.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from ltfed.checkpoint import save_model
from ltfed.config import from_dict, to_dict
from ltfed.data.features import load_or_encode
from ltfed.data.readers import read_source
from ltfed.data.recording import DrivingRecording
from ltfed.data.splits import DataConfig
from ltfed.errors import ConfigError, TransportError
from ltfed.federated.algorithms import consensus_distance, stack_states, unstack_state
from ltfed.federated.flower import (GRID_POLL_S, optimizer_arrays, optimizer_from_arrays, pack_state, unpack_state,
                                    parse_node_config, payload_bytes, pooled_rmse, silo_order, stream_state_config,
                                    stream_state_from_config)
from ltfed.federated.config import FederationConfig
from ltfed.federated.engines import LoopEngine
from ltfed.federated.rounds import RoundProtocol, initial_model
from ltfed.federated.silo import silo_stream, silo_train_config, statistics_from_moments, steering_moments
from ltfed.io import append_jsonl, write_json
from ltfed.models import ModelConfig, build
from ltfed.models.steering import SteeringModel
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import TrainConfig, history_design_moments

server_app = ServerApp()
client_app = ClientApp()


@dataclass(frozen=True)
class FlowerRun:
    """The sections of ltfed's run config (`ltfed.runs.RunConfig`) a Flower node uses; the run's
    other keys (name, out_dir, models) mean nothing on a node and are ignored."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    federation: FederationConfig = field(default_factory=FederationConfig)


def run_config_of(context: Context) -> FlowerRun:
    """The run's sections from the Flower run config's `run` (ltfed's run config as JSON)."""
    text = context.run_config.get("run")
    if not text:
        raise ConfigError("flower: the run config has no 'run' (ltfed's run config as JSON): generate the app "
                          "folder with `ltfed flower app`")
    values = json.loads(str(text))
    run = from_dict(FlowerRun, {k: v for k, v in values.items() if k in FlowerRun.__dataclass_fields__})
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
    """`local_steps` steps of the simulator's silo `silo` from the received global model."""
    run = run_config_of(context)
    fed = run.federation
    recording, silo, cache = _local_silo(context, run)
    config = msg.content["config"]
    train = silo_train_config(run.train, fed, int(config["n-silos"]))
    # a fresh process per message: seed torch's RNG (dropout) from (seed, silo, round), reproducibly
    torch.manual_seed(int(np.random.SeedSequence([fed.seed, silo, int(config["round"])]).generate_state(1)[0]))
    template = build(run.model)
    packed = "packed" in msg.content  # the reply travels as the model came
    template.load_state_dict(_received_state(msg.content, template))
    features = _features(template, recording, cache)
    metrics: dict[str, float] = {}
    if bool(config["evaluate"]):  # the received global model on this silo's data: pooled at the server
        result = evaluate(copy.deepcopy(template), recording, features=features)
        metrics.update({"sse": result.rmse ** 2 * result.n_samples, "count": float(result.n_samples)})
    stream = silo_stream(recording, train, template, fed.seed, silo, features)
    if "stream" in context.state:
        stream.load_state(*stream_state_from_config(dict(context.state["stream"])))
    engine = LoopEngine(template, [stream], train)
    if "optimizer" in context.state:
        engine.load_optimizer_state(optimizer_from_arrays(context.state["optimizer"].to_torch_state_dict()))
    prox = RoundProtocol(fed, train, int(config["n-silos"])).proximal(template)  # FedProx's anchor, or None
    loss = engine.local_steps(fed.local_steps, float(config["lr"]), prox)[0]
    context.state["optimizer"] = ArrayRecord(optimizer_arrays(engine.optimizer_state()))
    context.state["stream"] = ConfigRecord(stream_state_config(*stream.state()))
    metrics.update({"train-loss": float(loss), "silo": float(silo)})
    content = RecordDict({**_model_record(engine.models[0].state_dict(), packed), "metrics": MetricRecord(metrics)})
    return Message(content=content, reply_to=msg)


def _model_record(state: dict[str, torch.Tensor], packed: bool) -> dict[str, ArrayRecord]:
    """A model's state for a message: {"packed": one array per dtype} or {"arrays": one per tensor}."""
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
              what: str, poll_s: float = GRID_POLL_S) -> dict[int, RecordDict]:
    """Send one message per node, return node id -> reply content; TransportError on a missing or failed reply.
    `poll_s`: the pause between pulls of the replies; 0 for Flower's `send_and_receive` (3 s pauses)."""
    messages = [Message(content=content, message_type=message_type, dst_node_id=node)
                for node, content in contents.items()]
    if poll_s > 0:
        replies = _push_and_pull(grid, messages, timeout, poll_s)
    else:
        replies = list(grid.send_and_receive(messages, timeout=timeout))
    out, errors = {}, []
    for reply in replies:
        if reply.has_error():
            errors.append(f"node {reply.metadata.src_node_id}: {reply.error.reason}")
        else:
            out[reply.metadata.src_node_id] = reply.content
    if errors or len(out) != len(contents):
        missing = sorted(set(contents) - set(out))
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


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    """The SFL rounds of `run_federation`, with the silos behind Flower's Grid."""
    run = run_config_of(context)
    fed = run.federation
    out = Path(str(context.run_config.get("out") or "runs/flower"))
    out.mkdir(parents=True, exist_ok=True)
    timeout = float(context.run_config.get("wait-s", 300))
    expected = int(context.run_config.get("silos", 2))
    poll_s = float(context.run_config.get("poll-s", GRID_POLL_S))
    pack = bool(context.run_config.get("pack", True))
    if not poll_s >= 0:
        raise ConfigError(f"flower: poll-s = {poll_s} in the run config: set seconds >= 0 (0: send_and_receive)")
    nodes = _wait_for_nodes(grid, expected, timeout, poll_s)
    if len(nodes) != expected:
        raise ConfigError(f"flower: {len(nodes)} SuperNodes are connected, the run config says silos = {expected}: "
                          "start one SuperNode per silo, or write the app with --silos N")
    info = _exchange(grid, {node: RecordDict() for node in nodes}, "query", timeout, "silo query", poll_s)
    records = [dict(info[node]["silo"]) for node in nodes]
    order = silo_order([int(r["silo"]) for r in records])
    nodes, records = [nodes[i] for i in order], [records[i] for i in order]  # nodes[i] holds silo i
    n = len(nodes)
    mean, std = statistics_from_moments(*(sum(float(r[k]) for r in records) for k in ("count", "sum", "squares")))
    template = initial_model(run.model, run.train.seed)
    template.set_steering_statistics(mean, std)
    if template.has_closed_form_part:  # LTTD's highway: least squares on all silos from their summed moments
        requests = {node: RecordDict({"statistics": ConfigRecord({"mean": mean, "std": std})}) for node in nodes}
        replies = _exchange(grid, requests, "query", timeout, "least-squares moments", poll_s)
        moments = [replies[node]["moments"].to_torch_state_dict() for node in nodes]
        template.fit(sum(m["gram"] for m in moments), sum(m["moment"] for m in moments))
    train = silo_train_config(run.train, fed, n)
    weights = torch.tensor([float(r["frames"]) for r in records], dtype=torch.float64) if fed.weight_by_data else None
    test = None
    test_source = str(context.run_config.get("test-data") or "")
    if test_source:
        test, _ = read_source(test_source, run.data.reader, run.data.cache_dir)
    test_features = _features(template, test, run.data.cache_dir) if test is not None else None
    protocol = RoundProtocol(fed, train, n, weights=weights)
    global_state = {k: v.detach().clone() for k, v in template.state_dict().items()}
    model_bytes = payload_bytes(global_state)
    metrics_path = out / "metrics.jsonl"
    metrics_path.unlink(missing_ok=True)
    for round_index in range(protocol.rounds):
        started = time.perf_counter()
        plan = protocol.plan(round_index)
        model = _model_record(global_state, pack)
        config = ConfigRecord({"round": plan.number, "lr": plan.lr, "n-silos": n, "evaluate": plan.evaluates})
        replies = _exchange(grid, {node: RecordDict({**model, "config": config}) for node in nodes},
                            "train", timeout, f"round {plan.number}", poll_s)
        stacked = stack_states([_received_state(replies[node], template) for node in nodes])
        metrics = [dict(replies[node]["metrics"]) for node in nodes]
        global_state = unstack_state(protocol.combine(stacked, plan), 0)  # every silo receives the same one
        entry = protocol.entry(plan, [m["train-loss"] for m in metrics], started,
                               participants=int(plan.participation.sum()),
                               consensus_distance=consensus_distance(stacked),
                               bytes_per_client=2 * model_bytes)  # the model down, the trained model up
        if plan.evaluates:
            entry["silo_rmse"] = pooled_rmse([m["sse"] for m in metrics], [m["count"] for m in metrics])
            if test is not None:
                template.load_state_dict(global_state)
                result = evaluate(template, test, features=test_features)
                entry.update(test_rmse=result.rmse, test_mae=result.mae)
        entry["seconds"] = time.perf_counter() - started
        append_jsonl(metrics_path, entry)
        print(f"ltfed flower round {round_index + 1}/{fed.rounds}: " + json.dumps(entry), flush=True)
    template.load_state_dict(global_state)
    extra = {"flower": {"rounds": fed.rounds, "silos": n, "model_bytes": model_bytes},
             "federation": to_dict(fed), "train": to_dict(train)}
    save_model(template.eval(), run.model, out / run.model.name, extra=extra)
    write_json(out / "flower_result.json", {"status": "completed", "rounds": fed.rounds, "silos": n,
                                            "bytes_per_client_per_round": 2 * model_bytes})
