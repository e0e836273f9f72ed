"""SFL on Flower: the plain functions, the server's pull loop against a stand-in Grid, the apps in
process (a stand-in Grid) equal to the simulator, and one loopback deployment (SuperLink + 2
SuperNodes, TLS, SuperNode authentication) that ends with the simulator's global model and refuses
an unregistered SuperNode."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_simulator import TINY, TRAIN, brightness_world

from ltfed.config import to_dict
from ltfed.data.readers import ReaderConfig, read_source
from ltfed.errors import ConfigError
from ltfed.federated.algorithms import draw_participation
from ltfed.federated.flower import (optimizer_arrays, optimizer_from_arrays,
                                    parse_node_config, pooled_rmse, require_flwr, silo_order, stream_state_config,
                                    stream_state_from_config)
from ltfed.federated.config import FederationConfig, MonitorConfig, SFLConfig
from ltfed.federated.silo import silo_train_config
from ltfed.federated.simulator import run_federation
from ltfed.models import build
from ltfed.data.splits import DataConfig
from ltfed.run.config import RunConfig

flwr = pytest.importorskip("flwr", reason="Flower is not installed: pip install 'ltfed[flower]'")
from flwr.app import ArrayRecord, ConfigRecord, Context, Error, Message, RecordDict  # noqa: E402

SILOS, ROUNDS, LOCAL_STEPS = 2, 2, 2
# benchmarks/flower_loopback.py: the loopback deployment, test and benchmark tooling (not in the package)
BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


# --------------------------------------------------------------------------- shared inputs


def write_folder(recording, root: Path) -> str:
    """A recording in the `folder:` format (PNG frames: lossless), one sub-folder per episode."""
    for episode in np.unique(recording.episode):
        folder = root / f"ep{episode}"
        folder.mkdir(parents=True)
        rows = []
        for j in np.flatnonzero(recording.episode == episode):
            name = f"f_{j:04d}.png"
            Image.fromarray(recording.frames[j]).save(folder / name)
            rows.append([name, repr(float(recording.steering_rad[j]))])
        with open(folder / "steering.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["frame", "steering"])
            writer.writerows(rows)
    return f"folder:{root}"


def flower_run(cache: Path, **federation) -> RunConfig:
    """SFL of a tiny LTTD (no dropout) with Adam (optimiser state across rounds) and λ drawn per round."""
    values = {"rounds": ROUNDS, "local_steps": LOCAL_STEPS, "participation": 0.5,
              "monitor": MonitorConfig(checkpoint_every=0), **federation}
    fed = FederationConfig(scenario="sfl", engine="loop", **values)
    data = DataConfig(source="embedded", reader=ReaderConfig(image_height=16, image_width=32), cache_dir=str(cache))
    return RunConfig(model=TINY, train=replace(TRAIN, grad_clip=0.5), federation=fed, data=data)


def make_world(root: Path) -> tuple[list[str], Path]:
    """SILOS vehicles' recordings in the `folder:` format under `root` (their sources) and a frame cache."""
    sources = [write_folder(silo, root / f"car{i}") for i, silo in enumerate(brightness_world(SILOS, seed=3))]
    return sources, root / "cache"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[list[str], Path]:
    return make_world(tmp_path_factory.mktemp("flower_world"))


def simulator_model(run: RunConfig, sources: list[str]):
    """`run_federation` (SFL) on the recordings the nodes read, from the server's initialisation."""
    silos = [read_source(s, run.data.reader, run.data.cache_dir)[0] for s in sources]
    torch.manual_seed(run.train.seed)
    template = build(run.model)
    train = silo_train_config(run.train, run.federation, len(silos))
    return run_federation(template, silos, None, run.federation, train, progress=False)


def assert_same_state(actual: dict, expected: dict, **tolerance) -> None:
    assert actual.keys() == expected.keys()
    for name, value in expected.items():
        torch.testing.assert_close(actual[name], value, msg=name, **tolerance)


def vehicle_keys(n: int) -> list[tuple[bytes, str]]:
    """n fresh ECDSA P-384 public keys as the SuperLink holds them (PEM) and their fingerprints (run config
    node-keys; what `ssh-keygen -lf` prints for the .pub)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    from ltfed.federated.flower import openssh_fingerprint

    keys = []
    for _ in range(n):
        public = ec.generate_private_key(ec.SECP384R1()).public_key()
        pem = public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
        line = public.public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH).decode()
        keys.append((pem, openssh_fingerprint(line)))
    return keys


def in_process_run(run: RunConfig, sources: list[str], out: Path, *, keys: list[tuple[bytes, str]] | None = None,
                   overrides: dict | None = None) -> tuple[InProcessGrid, dict]:
    """A stand-in Grid over SILOS in-process vehicles (silo i reads sources[i]; node ids not in silo order) and
    the run config, with vehicle keys (`vehicle_keys`, silo i's i-th; None: insecure-no-node-auth)."""
    run_config = {"run": json.dumps(to_dict(run)), "out": str(out), "test-data": sources[0], "silos": len(sources),
                  "wait-s": 5.0, "poll-s": 0.2, "pack": True, **(overrides or {})}
    if keys is None:
        run_config["insecure-no-node-auth"] = True
    else:
        run_config["node-keys"] = ",".join(fingerprint for _, fingerprint in keys)
    configs = [{"data": s, "silo": i} for i, s in enumerate(sources)][::-1]
    pems = [pem for pem, _ in keys][::-1] if keys is not None else None
    return InProcessGrid(configs, run_config, pems), run_config


def server_context(run_config: dict) -> Context:
    return Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=run_config)


# --------------------------------------------------------------------------- plain functions


def test_a_state_dict_round_trips_through_an_array_record(model_factory):
    state = model_factory("lttd").state_dict()
    back = ArrayRecord(state).to_torch_state_dict()
    assert list(back) == list(state)
    for name, value in state.items():
        assert back[name].dtype == value.dtype and torch.equal(back[name], value), name
    assert any(not v.is_floating_point() for v in state.values())  # BatchNorm counters travel as integers


def test_adam_state_and_the_batch_stream_round_trip_through_records(model_factory):
    model = model_factory("lttd")
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params)
    sum(p.sum() for p in params).backward()
    optimizer.step()
    flat = {f"silo0/{i}/{k}": torch.as_tensor(v).clone() for i, e in optimizer.state_dict()["state"].items()
            for k, v in e.items()}
    back = optimizer_from_arrays(ArrayRecord(optimizer_arrays(flat)).to_torch_state_dict())
    assert_same_state(back, flat, rtol=0, atol=0)
    assert all(back[k].shape == flat[k].shape for k in flat)  # Adam's step stays 0-d
    rng = np.random.default_rng([0, 1])
    rng.random(3)
    pending = np.arange(12).reshape(4, 3)
    state, runs = stream_state_from_config(stream_state_config(rng.bit_generator.state, pending))
    assert state == rng.bit_generator.state and np.array_equal(runs, pending)
    assert stream_state_from_config(stream_state_config(state, np.zeros((0, 3))))[1].shape == (0, 3)


def test_participation_is_drawn_as_the_simulator_draws_it():
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(5):
        lam = draw_participation(a, 10, 0.3)
        chosen = b.choice(10, size=3, replace=False)  # run_federation's draw
        assert lam.dtype == torch.bool and sorted(torch.nonzero(lam).squeeze(1).tolist()) == sorted(chosen.tolist())
    assert int(draw_participation(a, 4, 0.01).sum()) == 1  # at least one silo


def test_pooled_rmse_is_over_all_samples_not_a_mean_of_rmses():
    errors = [np.array([0.1, 0.3]), np.array([1.0] * 8)]
    sse, counts = [float((e**2).sum()) for e in errors], [len(e) for e in errors]
    assert pooled_rmse(sse, counts) == pytest.approx(float(np.sqrt(np.mean(np.concatenate(errors) ** 2))))
    assert pooled_rmse(sse, counts) != pytest.approx(np.mean([np.sqrt(np.mean(e**2)) for e in errors]))
    with pytest.raises(ValueError):
        pooled_rmse([0.0], [0])


def test_node_configs_and_silo_ids_are_checked():
    assert parse_node_config({"data": "folder:/d", "silo": 3}) == ("folder:/d", 3, None)
    assert parse_node_config({"data": "folder:/d", "silo": "1", "cache": "/c"}) == ("folder:/d", 1, "/c")
    with pytest.raises(ConfigError, match="data=KIND:PATH and silo=ID"):
        parse_node_config({"partition-id": 0})
    with pytest.raises(ConfigError, match="integer"):
        parse_node_config({"data": "folder:/d", "silo": "x"})
    assert silo_order([1, 0, 2]) == [1, 0, 2]
    with pytest.raises(ConfigError, match=r"ids are \[0, 0\]"):
        silo_order([0, 0])


def test_require_flwr_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "flwr", None)
    with pytest.raises(ConfigError, match=r"pip install 'ltfed\[flower\]'"):
        require_flwr()


def test_the_generated_app_folder_carries_the_run_config(tmp_path):
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib

    from ltfed.config import from_dict
    from ltfed.federated.flower.files import write_app

    run = flower_run(tmp_path / "cache")
    path = write_app(tmp_path / "app", to_dict(run), out=tmp_path / "out", silos=2, test_data="folder:/x y/\"q\"",
                     node_keys=["SHA256:a", "SHA256:b"])
    project = tomllib.loads(path.read_text())
    config = project["tool"]["flwr"]["app"]["config"]
    assert from_dict(RunConfig, json.loads(config["run"])) == run
    assert config["silos"] == 2 and config["test-data"] == "folder:/x y/\"q\""
    assert config["node-keys"] == "SHA256:a,SHA256:b" and config["insecure-no-node-auth"] is False
    assert config["resume"] is False  # `flwr run APP CONN -c resume=true` continues a killed run
    assert config["poll-s"] == 0.2  # the server pulls the replies every 0.2 s (0: Flower's send_and_receive)
    assert project["tool"]["flwr"]["app"]["components"]["serverapp"] == "ltfed_flower_app:server_app"


def test_ltfed_flower_app_writes_the_folder_or_says_what_is_missing(tmp_path, capsys):
    from ltfed.cli import main

    assert main(["flower", "app", str(tmp_path / "app"), "--silos", "3", "--results", str(tmp_path / "out"),
                 "--set", 'federation.scenario="sfl"', "--set", "federation.rounds=4", "--insecure-no-node-auth"]) == 0
    text = (tmp_path / "app" / "pyproject.toml").read_text()
    assert "silos = 3" in text and (tmp_path / "app" / "ltfed_flower_app.py").is_file()
    assert "FLWR_SUPEREXEC_TASK_POLL_INTERVAL=0.2" in capsys.readouterr().out  # the environment to start nodes with
    assert main(["flower", "app", str(tmp_path / "dfl"), "--silos", "3", "--results", str(tmp_path / "out")]) == 2
    assert "federation.scenario=sfl" in capsys.readouterr().err


def test_a_connection_is_added_to_the_flwr_config_not_overwritten(tmp_path):
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    from ltfed.federated.flower.files import write_connection

    from ltfed.federated.flower.files import make_certificates

    write_connection(tmp_path, "a", "127.0.0.1:1", None, insecure_plaintext=True)
    (tmp_path / "ca.crt").write_bytes(make_certificates(tmp_path / "certs")["ca"].read_bytes())
    write_connection(tmp_path, "b", "10.0.0.1:2", tmp_path / "ca.crt")
    config = tomllib.loads((tmp_path / "config.toml").read_text())["superlink"]
    assert config["default"] == "a" and config["a"] == {"address": "127.0.0.1:1", "insecure": True}
    assert config["b"]["root-certificates"] == str((tmp_path / "ca.crt").resolve())
    with pytest.raises(ConfigError, match="already has a connection 'a'"):
        write_connection(tmp_path, "a", "127.0.0.1:3", None, insecure_plaintext=True)


# --------------------------------------------------------------------------- the server's pull loop


class SlowGrid:
    """A Grid whose node `n` answers from the `answer_at[n]`-th pull of its message on (never when absent
    from `answer_at`; with an Error for nodes in `fail`); it records the ids asked for in each pull."""

    def __init__(self, answer_at: dict[int, int], fail: tuple[int, ...] = (), unpushed: tuple[int, ...] = (),
                 nodes_after: int = 0) -> None:
        self.answer_at, self.fail, self.unpushed, self.nodes_after = answer_at, fail, unpushed, nodes_after
        self.inbox: dict[str, Message] = {}
        self.pulls: list[list[str]] = []
        self.node_queries = 0

    def get_node_ids(self) -> list[int]:
        self.node_queries += 1
        return sorted(self.answer_at) if self.node_queries > self.nodes_after else []

    def push_messages(self, messages):
        ids = []
        for message in messages:
            if message.metadata.dst_node_id in self.unpushed:
                ids.append(None)  # what Flower's Grid returns for a message it could not push
                continue
            message.metadata.__dict__["_message_id"] = uuid.uuid4().hex  # as Flower's own grids set it
            self.inbox[message.metadata.message_id] = message
            ids.append(message.metadata.message_id)
        return ids

    def pull_messages(self, message_ids):
        self.pulls.append(list(message_ids))
        replies = []
        for i in message_ids:
            message = self.inbox[i]
            node = message.metadata.dst_node_id
            if len(self.pulls) < self.answer_at.get(node, float("inf")):
                continue
            del self.inbox[i]
            if node in self.fail:
                replies.append(Message(Error(code=0, reason="the ClientApp raised"), reply_to=message))
            else:
                replies.append(Message(RecordDict({"echo": ConfigRecord({"node": node})}), reply_to=message))
        return replies

    def send_and_receive(self, messages, *, timeout=None):
        raise AssertionError("poll_s > 0 must not use send_and_receive (it pauses 3 s between pulls)")


def test_the_server_pulls_every_poll_s_until_each_node_has_answered(task_identity):
    from ltfed.federated.flower.app import _exchange, _wait_for_nodes

    grid = SlowGrid({11: 1, 12: 4}, nodes_after=3)
    started = time.monotonic()
    assert _wait_for_nodes(grid, 2, timeout=5, poll_s=0.01) == [11, 12]
    replies = _exchange(grid, {11: RecordDict(), 12: RecordDict()}, "query", 5, "silo query", poll_s=0.01)
    assert time.monotonic() - started < 1.5  # Flower's send_and_receive would have paused 3 s per pull
    assert grid.node_queries == 4
    assert {node: dict(reply["echo"]) for node, reply in replies.items()} == {11: {"node": 11}, 12: {"node": 12}}
    assert len(grid.pulls) == 4 and len(grid.pulls[0]) == 2
    assert all(len(ids) == 1 for ids in grid.pulls[1:])  # an answered message is not asked for again


def test_a_silent_failed_or_unpushed_node_is_named_in_one_transport_error(task_identity):
    from ltfed.errors import TransportError
    from ltfed.federated.flower.app import _exchange, _wait_for_nodes

    contents = {11: RecordDict(), 12: RecordDict()}
    grid = SlowGrid({11: 2})
    started = time.monotonic()
    with pytest.raises(TransportError, match=r"round 3: 1/2 replies; no reply from nodes \[12\] within 0.3 s"):
        _exchange(grid, contents, "train", 0.3, "round 3", poll_s=0.02)
    assert 0.3 <= time.monotonic() - started < 2.0
    assert len(grid.pulls) >= 5 and all(ids == grid.pulls[-1] and len(ids) == 1 for ids in grid.pulls[2:])
    with pytest.raises(TransportError, match=r"1/2 replies; node 12: the ClientApp raised; no reply from nodes"):
        _exchange(SlowGrid({11: 1, 12: 1}, fail=(12,)), contents, "train", 5, "round 1", poll_s=0.01)
    with pytest.raises(TransportError, match=r"messages to nodes \[12\] could not be pushed"):
        _exchange(SlowGrid({11: 1, 12: 1}, unpushed=(12,)), contents, "train", 5, "round 1", poll_s=0.01)
    with pytest.raises(TransportError, match="1 of 2 SuperNodes connected within 0.1 s"):
        _wait_for_nodes(SlowGrid({11: 1}), 2, timeout=0.1, poll_s=0.01)


# --------------------------------------------------------------------------- the apps in process


class InProcessGrid:
    """Flower's Grid as far as `server_main` uses it: each node's ClientApp called in this process,
    with a node state that persists across messages (as a SuperNode keeps it). `calls` counts which
    of the two ways in was used (send_and_receive, or push_messages + pull_messages)."""

    def __init__(self, node_configs: list[dict], run_config: dict, public_keys: list[bytes] | None = None) -> None:
        self.contexts = {100 + 7 * i: Context(run_id=1, node_id=100 + 7 * i, node_config=c, state=RecordDict(),
                                              run_config=run_config)
                         for i, c in enumerate(node_configs)}
        self.public_keys = dict(zip(self.contexts, public_keys or []))  # node id -> PEM, as the SuperLink holds them
        self.replies: dict[str, Message] = {}
        self.calls = {"send_and_receive": 0, "push_messages": 0, "pull_messages": 0}

    def get_node_ids(self) -> list[int]:
        return list(self.contexts)[::-1]  # not in silo order: the server sorts by the reported silo id

    def get_nodes(self):
        from flwr.proto.node_pb2 import NodeInfo

        return [NodeInfo(node_id=node, public_key=self.public_keys.get(node, b"")) for node in self.get_node_ids()]

    def _answer(self, message):
        from ltfed.federated.flower.app import client_app

        return client_app(message, self.contexts[message.metadata.dst_node_id])

    def send_and_receive(self, messages, *, timeout=None):
        self.calls["send_and_receive"] += 1
        return [self._answer(message) for message in messages]

    def push_messages(self, messages):
        self.calls["push_messages"] += 1
        ids = []
        for message in messages:
            message.metadata.__dict__["_message_id"] = uuid.uuid4().hex  # as Flower's own grids set it
            self.replies[message.metadata.message_id] = self._answer(message)
            ids.append(message.metadata.message_id)
        return ids

    def pull_messages(self, message_ids):
        self.calls["pull_messages"] += 1
        return [self.replies.pop(i) for i in message_ids if i in self.replies]


def set_task_identity(monkeypatch) -> None:
    """What a ServerApp process sets before its messages are made (run, node and task ids)."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)


@pytest.fixture
def task_identity(monkeypatch):
    set_task_identity(monkeypatch)


@pytest.mark.parametrize(("federation", "poll_s", "pack"), [({"weight_by_data": True}, 0.2, True),
                                                             ({"algorithm": "fedprox", "fedprox_mu": 0.5}, 0.0, False)],
                         ids=["fedavg-weighted-push-pull-packed", "fedprox-send-and-receive-per-tensor"])
def test_the_apps_in_process_end_with_the_simulators_global_model(world, tmp_path, task_identity, federation,
                                                                  poll_s, pack):
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main

    sources, cache = world
    run = flower_run(cache, sfl=SFLConfig(**federation))
    grid, run_config = in_process_run(run, sources, tmp_path / "out", keys=vehicle_keys(SILOS),
                                      overrides={"poll-s": poll_s, "pack": pack})
    server_main(grid, server_context(run_config))
    exchanges = 2 + ROUNDS  # the silo query, the least-squares moments, the rounds
    assert grid.calls == ({"send_and_receive": exchanges, "push_messages": 0, "pull_messages": 0} if poll_s == 0
                          else {"send_and_receive": 0, "push_messages": exchanges, "pull_messages": exchanges})
    model, config, extra = load_model(tmp_path / "out" / run.model.name)
    assert config == run.model and extra["flower"]["silos"] == SILOS
    assert_same_state(model.state_dict(), simulator_model(run, sources).state_dict(), rtol=1e-6, atol=1e-7)
    log = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert [e["round"] for e in log] == list(range(1, ROUNDS + 1))
    assert all(e["participants"] == 1 and e["silo_rmse"] > 0 and "test_rmse" in e for e in log)


def test_the_server_selects_the_best_validation_round_as_the_simulator_does(world, tmp_path, task_identity):
    """With `val-data` the server scores every round on its validation set and saves the best round's model: the
    simulator's, given the same validation episodes (the opposite task, so the best round is not the last)."""
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main
    from ltfed.federated.rounds import BestRound

    sources, cache = world
    held_out = brightness_world(1, seed=7)[0]
    val_source = write_folder(replace(held_out, steering_rad=-held_out.steering_rad), tmp_path / "val")
    run = flower_run(cache, rounds=4)
    grid, run_config = in_process_run(run, sources, tmp_path / "out", keys=vehicle_keys(SILOS),
                                      overrides={"val-data": val_source})
    server_main(grid, server_context(run_config))
    model, _, extra = load_model(tmp_path / "out" / run.model.name)

    silos = [read_source(s, run.data.reader, run.data.cache_dir)[0] for s in sources]
    validation = read_source(val_source, run.data.reader, run.data.cache_dir)[0]
    torch.manual_seed(run.train.seed)
    selection = BestRound()
    expected = run_federation(build(run.model), silos, None, run.federation,
                              silo_train_config(run.train, run.federation, len(silos)), progress=False,
                              validation=validation, selection=selection)
    assert extra["flower"]["selected_round"] == selection.round < 4
    assert_same_state(model.state_dict(), expected.state_dict(), rtol=1e-6, atol=1e-7)
    log = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert all("val_score" in e for e in log)


def test_a_packed_model_is_one_array_per_dtype_and_unpacks_to_the_same_state(model_factory):
    from ltfed.federated.flower import pack_state, unpack_state

    model = model_factory("lttd", seed=1)
    state = model.state_dict()
    packed = pack_state(state)
    assert set(packed) == {str(v.dtype).removeprefix("torch.") for v in state.values()}
    assert sum(p.numel() for p in packed.values()) == sum(v.numel() for v in state.values())
    unpacked = unpack_state(packed, model_factory("lttd", seed=2).state_dict())
    assert list(unpacked) == list(state) and all(torch.equal(unpacked[k], state[k]) for k in state)
    with pytest.raises(ConfigError, match="different models"):
        unpack_state({k: v[:-1] for k, v in packed.items()}, state)


# --------------------------------------------------------------------------- a loopback deployment


@pytest.mark.slow
def test_a_loopback_deployment_with_tls_and_node_auth_ends_with_the_simulators_model(world):
    """SuperLink (TLS, SuperNode auth) + 2 registered SuperNodes run 2 SFL rounds and end with
    `run_federation`'s global model; a SuperNode with an unregistered key is refused."""
    import tempfile

    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.files import read_node_keys, write_app
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    from flower_loopback import LoopbackDeployment, have_tls_tools

    if not have_tls_tools():
        pytest.skip("needs openssl and ssh-keygen")
    sources, cache = world
    base = Path(tempfile.mkdtemp(prefix="ltfl", dir="/tmp"))
    tests = str(Path(__file__).resolve().parents[1])
    run = flower_run(cache)
    deployment = LoopbackDeployment(base, tls=True, node_auth=True,
                                    env={"PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])})
    try:
        with deployment:
            keys = [deployment.make_node_key(f"node{i}") for i in range(3)]  # node2: never registered
            write_app(base / "app", to_dict(run), out=base / "out", silos=SILOS, wait_s=60,
                      node_keys=read_node_keys(base / "keys", SILOS))  # node2's key is neither registered nor listed
            deployment.start_superlink()
            for key in keys[:SILOS]:
                deployment.register(key)
            for i in range(SILOS):
                deployment.start_supernode(f"node{i}", f'data="{sources[i]}" silo={i} cache="{cache}"', key=keys[i])
            intruder = deployment.start_supernode("intruder", f'data="{sources[0]}" silo=0 cache="{cache}"',
                                                  key=keys[2])
            result = deployment.run_app(base / "app", timeout=180)
            status = (base / "out" / "flower_result.json")
            assert status.is_file(), (result.stdout + result.stderr)[-4000:]
            assert json.loads(status.read_text())["status"] == "completed"
            try:
                intruder.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
            refused = deployment.logs["intruder"].read_text()
            link_log = deployment.logs["superlink"].read_text()
            model, _, extra = load_model(base / "out" / run.model.name)
        output = deployment.log_tails()
    finally:
        deployment.stop()
        shutil.rmtree(base, ignore_errors=True)
    assert extra["flower"]["silos"] == SILOS
    assert_same_state(model.state_dict(), simulator_model(run, sources).state_dict(), rtol=1e-6, atol=1e-7)
    assert intruder.returncode not in (None, 0), refused[-2000:]  # exit code 305: it could not activate
    assert "Failed to activate SuperNode" in refused, refused[-2000:]
    assert "No SuperNode found with the given public key" in link_log, link_log[-3000:]
    assert not deployment.alive(), output
