"""SFL on Flower: the plain functions, the apps in process (a stand-in Grid) equal to the simulator,
and one loopback deployment (SuperLink + 2 SuperNodes, TLS, SuperNode authentication) that ends with
the simulator's global model and refuses an unregistered SuperNode."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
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
from ltfed.federated.algorithms import draw_participation, fedavg_round, stack_states
from ltfed.federated.flower import (aggregate, optimizer_arrays, optimizer_from_arrays,
                                    parse_node_config, pooled_rmse, require_flwr, silo_order, stream_state_config,
                                    stream_state_from_config)
from ltfed.federated.simulator import FederationConfig, run_federation, silo_train_config
from ltfed.models import build
from ltfed.pipeline import DataConfig, RunConfig

flwr = pytest.importorskip("flwr", reason="Flower is not installed: pip install 'ltfed[flower]'")
from flwr.app import ArrayRecord, Context, RecordDict  # noqa: E402

SILOS, ROUNDS, LOCAL_STEPS = 2, 2, 2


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
    fed = FederationConfig(scenario="sfl", rounds=ROUNDS, local_steps=LOCAL_STEPS, engine="loop", participation=0.5,
                           checkpoint_every=0, **federation)
    data = DataConfig(source="embedded", reader=ReaderConfig(image_height=16, image_width=32), cache_dir=str(cache))
    return RunConfig(model=TINY, train=replace(TRAIN, grad_clip=0.5), federation=fed, data=data)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[list[str], Path]:
    root = tmp_path_factory.mktemp("flower_world")
    sources = [write_folder(silo, root / f"car{i}") for i, silo in enumerate(brightness_world(SILOS, seed=3))]
    return sources, root / "cache"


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


def test_the_aggregate_is_fedavg_round_with_weights_and_participation(model_factory):
    states = [model_factory("lttd", seed=s).state_dict() for s in range(3)]
    weights = torch.tensor([10.0, 30.0, 60.0], dtype=torch.float64)
    participation = torch.tensor([True, False, True])
    expected = fedavg_round(stack_states(states), weights, participation)
    got = aggregate(states, weights, participation)
    for name, value in got.items():
        assert torch.equal(value, expected[name][0]) and torch.equal(expected[name][0], expected[name][2]), name
    with pytest.raises(ValueError, match="no silo contributes"):
        aggregate(states, None, torch.zeros(3, dtype=torch.bool))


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
    from ltfed.federated.flower.cli import write_app

    run = flower_run(tmp_path / "cache")
    path = write_app(tmp_path / "app", to_dict(run), out=tmp_path / "out", silos=2, test_data="folder:/x y/\"q\"")
    project = tomllib.loads(path.read_text())
    config = project["tool"]["flwr"]["app"]["config"]
    assert from_dict(RunConfig, json.loads(config["run"])) == run
    assert config["silos"] == 2 and config["test-data"] == "folder:/x y/\"q\""
    assert project["tool"]["flwr"]["app"]["components"]["serverapp"] == "ltfed_flower_app:server_app"


def test_ltfed_flower_app_writes_the_folder_or_says_what_is_missing(tmp_path, capsys):
    from ltfed.cli import main

    assert main(["flower", "app", str(tmp_path / "app"), "--silos", "3", "--results", str(tmp_path / "out"),
                 "--set", 'federation.scenario="sfl"', "--set", "federation.rounds=4"]) == 0
    text = (tmp_path / "app" / "pyproject.toml").read_text()
    assert "silos = 3" in text and (tmp_path / "app" / "ltfed_flower_app.py").is_file()
    assert main(["flower", "app", str(tmp_path / "dfl"), "--silos", "3", "--results", str(tmp_path / "out")]) == 2
    assert "federation.scenario=sfl" in capsys.readouterr().err


def test_a_connection_is_added_to_the_flwr_config_not_overwritten(tmp_path):
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    from ltfed.federated.flower.cli import write_connection

    write_connection(tmp_path, "a", "127.0.0.1:1", None)
    write_connection(tmp_path, "b", "10.0.0.1:2", tmp_path / "ca.crt")
    config = tomllib.loads((tmp_path / "config.toml").read_text())["superlink"]
    assert config["default"] == "a" and config["a"] == {"address": "127.0.0.1:1", "insecure": True}
    assert config["b"]["root-certificates"] == str((tmp_path / "ca.crt").resolve())
    with pytest.raises(ConfigError, match="already has a connection 'a'"):
        write_connection(tmp_path, "a", "127.0.0.1:3", None)


# --------------------------------------------------------------------------- the apps in process


class InProcessGrid:
    """Flower's Grid as far as `server_main` uses it: each node's ClientApp called in this process,
    with a node state that persists across messages (as a SuperNode keeps it)."""

    def __init__(self, node_configs: list[dict], run_config: dict) -> None:
        self.contexts = {100 + 7 * i: Context(run_id=1, node_id=100 + 7 * i, node_config=c, state=RecordDict(),
                                              run_config=run_config)
                         for i, c in enumerate(node_configs)}
        self.bytes = 0

    def get_node_ids(self) -> list[int]:
        return list(self.contexts)[::-1]  # not in silo order: the server sorts by the reported silo id

    def send_and_receive(self, messages, *, timeout=None):
        from ltfed.federated.flower.app import client_app

        replies = []
        for message in messages:
            replies.append(client_app(message, self.contexts[message.metadata.dst_node_id]))
        return replies


@pytest.fixture
def task_identity(monkeypatch):
    """What a ServerApp process sets before its messages are made (run, node and task ids)."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)


@pytest.mark.parametrize("federation", [{"weight_by_data": True}, {"algorithm": "fedprox", "fedprox_mu": 0.5}],
                         ids=["fedavg-weighted", "fedprox"])
def test_the_apps_in_process_end_with_the_simulators_global_model(world, tmp_path, task_identity, federation):
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main

    sources, cache = world
    run = flower_run(cache, **federation)
    run_config = {"run": json.dumps(to_dict(run)), "out": str(tmp_path / "out"), "test-data": sources[0],
                  "silos": SILOS, "wait-s": 5.0}
    grid = InProcessGrid([{"data": s, "silo": i} for i, s in enumerate(sources)][::-1], run_config)
    server_main(grid, Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=run_config))
    model, config, extra = load_model(tmp_path / "out" / run.model.name)
    assert config == run.model and extra["flower"]["silos"] == SILOS
    assert_same_state(model.state_dict(), simulator_model(run, sources).state_dict(), rtol=1e-6, atol=1e-7)
    log = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert [e["round"] for e in log] == list(range(1, ROUNDS + 1))
    assert all(e["participants"] == 1 and e["silo_rmse"] > 0 and "test_rmse" in e for e in log)


# --------------------------------------------------------------------------- a loopback deployment


@pytest.mark.slow
def test_a_loopback_deployment_with_tls_and_node_auth_ends_with_the_simulators_model(world):
    """SuperLink (TLS, SuperNode auth) + 2 registered SuperNodes run 2 SFL rounds and end with
    `run_federation`'s global model; a SuperNode with an unregistered key is refused."""
    import tempfile

    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.cli import write_app
    from ltfed.federated.flower.deploy import LoopbackDeployment, have_tls_tools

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
            write_app(base / "app", to_dict(run), out=base / "out", silos=SILOS, wait_s=60)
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
