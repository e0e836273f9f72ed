"""The Flower apps of ltfed's SFL: `server_app` (the SuperLink side) and `client_app` (each vehicle).

Importing this module imports `flwr` (ltfed[flower]); ltfed's core never imports it. The run
config (`[tool.flwr.app.config]` of the app folder that `write_app` generates, or
`flwr run -c 'key=value'`) carries:

    run        ltfed's RunConfig as JSON (model, train, federation, data.reader: the same on every node)
    out        the server's output folder (metrics.jsonl, the final checkpoint <model>.safetensors/.json)
    test-data  KIND:PATH of the server's held-out set ("" for none)
    silos      how many SuperNodes to wait for before the first round
    wait-s     how long to wait for them, and for each round's replies (seconds)

Each SuperNode's node config: `data=KIND:PATH silo=ID [cache=DIR]` (its own recording, read with
`ltfed.data.readers`; ids 0..N-1). See the package docstring for the round protocol.
"""

from __future__ import annotations

import copy
import json
import time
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
from ltfed.errors import ConfigError, TransportError
from ltfed.federated.algorithms import consensus_distance, draw_participation, stack_states
from ltfed.federated.flower import (aggregate, optimizer_arrays, optimizer_from_arrays,
                                    parse_node_config, payload_bytes, pooled_rmse, silo_order, stream_state_config,
                                    stream_state_from_config)
from ltfed.federated.simulator import (LoopEngine, round_learning_rate, silo_stream, silo_train_config,
                                       statistics_from_moments, steering_moments)
from ltfed.io import append_jsonl, write_json
from ltfed.models import build
from ltfed.models.steering import SteeringModel
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import history_design_moments

server_app = ServerApp()
client_app = ClientApp()


def run_config_of(context: Context) -> Any:
    """ltfed's RunConfig from the Flower run config's `run` (JSON)."""
    from ltfed.pipeline import RunConfig

    text = context.run_config.get("run")
    if not text:
        raise ConfigError("flower: the run config has no 'run' (ltfed's run config as JSON): generate the app "
                          "folder with `ltfed flower app`")
    run = from_dict(RunConfig, json.loads(str(text)))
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
    template.load_state_dict(msg.content["arrays"].to_torch_state_dict())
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
    prox = None
    if fed.algorithm == "fedprox":
        prox = ({k: v.detach().clone() for k, v in template.named_parameters()}, fed.fedprox_mu)
    loss = engine.local_steps(fed.local_steps, float(config["lr"]), prox)[0]
    context.state["optimizer"] = ArrayRecord(optimizer_arrays(engine.optimizer_state()))
    context.state["stream"] = ConfigRecord(stream_state_config(*stream.state()))
    metrics.update({"train-loss": float(loss), "silo": float(silo)})
    content = RecordDict({"arrays": ArrayRecord(engine.models[0].state_dict()), "metrics": MetricRecord(metrics)})
    return Message(content=content, reply_to=msg)


# --------------------------------------------------------------------------- server


def _exchange(grid: Grid, contents: dict[int, RecordDict], message_type: str, timeout: float,
              what: str) -> dict[int, RecordDict]:
    """Send one message per node, return node id -> reply content; TransportError on a missing or failed reply."""
    messages = [Message(content=content, message_type=message_type, dst_node_id=node)
                for node, content in contents.items()]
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


def _wait_for_nodes(grid: Grid, n: int, timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    while True:
        nodes = sorted(grid.get_node_ids())
        if len(nodes) >= n:
            return nodes
        if time.monotonic() > deadline:
            raise TransportError(f"flower: {len(nodes)} of {n} SuperNodes connected within {timeout:g} s")
        time.sleep(1.0)


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    """The SFL rounds of `run_federation`, with the silos behind Flower's Grid."""
    run = run_config_of(context)
    fed = run.federation
    out = Path(str(context.run_config.get("out") or "runs/flower"))
    out.mkdir(parents=True, exist_ok=True)
    timeout = float(context.run_config.get("wait-s", 300))
    expected = int(context.run_config.get("silos", 2))
    nodes = _wait_for_nodes(grid, expected, timeout)
    if len(nodes) != expected:
        raise ConfigError(f"flower: {len(nodes)} SuperNodes are connected, the run config says silos = {expected}: "
                          "start one SuperNode per silo, or write the app with --silos N")
    info = _exchange(grid, {node: RecordDict() for node in nodes}, "query", timeout, "silo query")
    records = [dict(info[node]["silo"]) for node in nodes]
    order = silo_order([int(r["silo"]) for r in records])
    nodes, records = [nodes[i] for i in order], [records[i] for i in order]  # nodes[i] holds silo i
    n = len(nodes)
    mean, std = statistics_from_moments(*(sum(float(r[k]) for r in records) for k in ("count", "sum", "squares")))
    torch.manual_seed(run.train.seed)  # the template initialisation of train_and_evaluate
    template = build(run.model)
    template.set_steering_statistics(mean, std)
    if template.has_closed_form_part:  # LTTD's highway: least squares on all silos from their summed moments
        requests = {node: RecordDict({"statistics": ConfigRecord({"mean": mean, "std": std})}) for node in nodes}
        replies = _exchange(grid, requests, "query", timeout, "least-squares moments")
        moments = [replies[node]["moments"].to_torch_state_dict() for node in nodes]
        template.fit(sum(m["gram"] for m in moments), sum(m["moment"] for m in moments))
    train = silo_train_config(run.train, fed, n)
    weights = torch.tensor([float(r["frames"]) for r in records], dtype=torch.float64) if fed.weight_by_data else None
    test = None
    test_source = str(context.run_config.get("test-data") or "")
    if test_source:
        test, _ = read_source(test_source, run.data.reader, run.data.cache_dir)
    test_features = _features(template, test, run.data.cache_dir) if test is not None else None
    rng = np.random.default_rng(fed.seed)
    global_state = {k: v.detach().clone() for k, v in template.state_dict().items()}
    model_bytes = payload_bytes(global_state)
    metrics_path = out / "metrics.jsonl"
    metrics_path.unlink(missing_ok=True)
    for round_index in range(fed.rounds):
        started = time.perf_counter()
        lr = round_learning_rate(train, fed, round_index)
        on_eval = (round_index + 1) % fed.eval_every == 0 or round_index + 1 == fed.rounds
        arrays = ArrayRecord(global_state)
        config = ConfigRecord({"round": round_index + 1, "lr": lr, "n-silos": n, "evaluate": on_eval})
        replies = _exchange(grid, {node: RecordDict({"arrays": arrays, "config": config}) for node in nodes},
                            "train", timeout, f"round {round_index + 1}")
        states = [replies[node]["arrays"].to_torch_state_dict() for node in nodes]
        metrics = [dict(replies[node]["metrics"]) for node in nodes]
        participation = draw_participation(rng, n, fed.participation)
        global_state = aggregate(states, weights, participation)
        entry: dict[str, Any] = {"round": round_index + 1, "lr": lr,
                                 "train_loss": float(np.mean([m["train-loss"] for m in metrics])),
                                 "participants": int(participation.sum()),
                                 "consensus_distance": consensus_distance(stack_states(states)),
                                 "bytes_per_client": 2 * model_bytes}  # the model down, the trained model up
        if on_eval:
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
