"""Resume on Flower: a server killed mid-round restarts (`resume = true`) from its last state, the vehicles
(fresh Flower contexts, as in a new `flwr run`) from theirs, and the run ends with the parameters of an
uninterrupted one, bit for bit; what cannot be resumed is refused with one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_flower import (SILOS, InProcessGrid, flower_run, in_process_run, make_world, server_context,
                         set_task_identity, vehicle_keys)

from ltfed.errors import CheckpointError, RunFolderError
from ltfed.federated.config import MonitorConfig

flwr = pytest.importorskip("flwr", reason="Flower is not installed: pip install 'ltfed[flower]'")

ROUNDS, EVERY = 3, 2  # states after rounds 2 and 3: a kill during round 3 resumes from round 2
SEED = 2  # λ picks silo 1, 0, 0: a resumed server that did not restore the rng would pick silo 1 in round 3


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("flower_world"))


@pytest.fixture
def task_identity(monkeypatch):
    set_task_identity(monkeypatch)


class Killed(Exception):
    """The server process dying (kill -9): nothing after it runs."""


class KillingGrid(InProcessGrid):
    """In-process vehicles; the server dies in round `kill_round` after the vehicles have trained and replied
    (and written their states) but before it has their replies."""

    def __init__(self, *args, kill_round: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.kill_round = kill_round

    def push_messages(self, messages):
        messages = list(messages)
        ids = super().push_messages(messages)
        if any(m.metadata.message_type == "train" and int(m.content["config"]["round"]) == self.kill_round
               for m in messages):
            raise Killed(f"killed in round {self.kill_round}")
        return ids


def _run(world, out: Path, state: Path, keys, *, run, grid_type=InProcessGrid, resume: bool = False, **kwargs):
    """The SFL run `run` on in-process vehicles whose states live under `state/silo<i>`; returns the grid."""
    from ltfed.federated.flower.app import server_main

    sources, _ = world
    _, run_config = in_process_run(run, sources, out, keys=keys, overrides={"resume": resume})
    configs = [{"data": s, "silo": i, "state": str(state / f"silo{i}")} for i, s in enumerate(sources)][::-1]
    grid = grid_type(configs, run_config, [pem for pem, _ in keys][::-1], **kwargs)
    server_main(grid, server_context(run_config))
    return grid


def _log(out: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"}
            for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_a_server_killed_mid_round_resumes_to_the_uninterrupted_runs_parameters_bit_for_bit(world, tmp_path,
                                                                                            task_identity):
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import SERVER_STATE, read_server_state

    keys = vehicle_keys(SILOS)
    run = flower_run(world[1], rounds=ROUNDS, seed=SEED, monitor=MonitorConfig(checkpoint_every=EVERY))
    _run(world, tmp_path / "a", tmp_path / "state-a", keys, run=run)
    with pytest.raises(Killed):
        _run(world, tmp_path / "b", tmp_path / "state-b", keys, run=run, grid_type=KillingGrid, kill_round=3)
    meta, _ = read_server_state(tmp_path / "b" / SERVER_STATE)
    assert meta["completed_rounds"] == EVERY and [e["round"] for e in _log(tmp_path / "b")] == [1, 2]
    # the vehicles trained round 3 before the kill: they hold their states of rounds 2 and 3, none older
    saved = sorted(p.name for p in (tmp_path / "state-b" / "silo1" / meta["token"]).iterdir())
    assert saved == ["silo1-round2.safetensors", "silo1-round3.safetensors"]
    with pytest.raises(RunFolderError, match=r"holds an unfinished run \(2 of 3 rounds\).*-c resume=true"):
        _run(world, tmp_path / "b", tmp_path / "state-b", keys, run=run)  # a fresh run would wipe it
    resumed = _run(world, tmp_path / "b", tmp_path / "state-b", keys, run=run, resume=True)  # fresh contexts
    assert all("progress" in c.state for c in resumed.contexts.values())
    expected, _, _ = load_model(tmp_path / "a" / run.model.name)
    actual, _, extra = load_model(tmp_path / "b" / run.model.name)
    assert extra["flower"]["resumed_after"] == EVERY
    for name, value in expected.state_dict().items():
        assert torch.equal(actual.state_dict()[name], value), name
    assert _log(tmp_path / "b") == _log(tmp_path / "a")  # the same rounds, losses, RMSEs; no line twice
    assert json.loads((tmp_path / "b" / "flower_result.json").read_text())["resumed_after"] == EVERY


def test_what_cannot_be_resumed_is_refused_with_one_line(world, tmp_path, task_identity):
    from dataclasses import replace

    keys = vehicle_keys(SILOS)
    run = flower_run(world[1], rounds=ROUNDS, seed=SEED, monitor=MonitorConfig(checkpoint_every=EVERY))
    with pytest.raises(CheckpointError, match=r"cannot resume: no server state at .*flower_state.safetensors"):
        _run(world, tmp_path / "out", tmp_path / "state", keys, run=run, resume=True)
    with pytest.raises(Killed):
        _run(world, tmp_path / "out", tmp_path / "state", keys, run=run, grid_type=KillingGrid, kill_round=3)
    changed = replace(run, train=replace(run.train, lr=run.train.lr * 2))
    with pytest.raises(CheckpointError, match=r"saved with a different config \(changed: \['train.lr'\]\)"):
        _run(world, tmp_path / "out", tmp_path / "state", keys, run=changed, resume=True)
    swapped = (world[0][::-1], world[1])  # each vehicle now holds the other's recording
    with pytest.raises(CheckpointError, match=r"silo 0's data differ from the saved run's"):
        _run(swapped, tmp_path / "out", tmp_path / "state", keys, run=run, resume=True)
    with pytest.raises(CheckpointError, match=r"vehicle silo \d cannot resume round 3: no state of round 2 at "):
        _run(world, tmp_path / "out", tmp_path / "elsewhere", keys, run=run, resume=True)  # not its state folder
    # a longer budget is not a change: the run goes on to round 4 (federation.rounds may grow)
    longer = replace(run, federation=replace(run.federation, rounds=ROUNDS + 1))
    _run(world, tmp_path / "out", tmp_path / "state", keys, run=longer, resume=True)
    assert [e["round"] for e in _log(tmp_path / "out")] == [1, 2, 3, 4]


@pytest.mark.slow
def test_a_loopback_server_killed_with_sigkill_resumes_to_the_uninterrupted_runs_parameters(world, tmp_path,
                                                                                         task_identity):
    """SuperLink (TLS, node auth) + 2 SuperNodes: `kill -9` of the ServerApp once its state after round 1
    exists, then `flwr run ... -c resume=true`: the final model is the in-process uninterrupted run's, bit
    for bit (the same apps; one torch thread on both sides)."""
    import os
    import shutil
    import signal
    import sys
    import tempfile
    import time

    from test_flower import BENCHMARKS

    from ltfed.checkpoint import load_model
    from ltfed.config import to_dict
    from ltfed.federated.flower.app import SERVER_STATE
    from ltfed.federated.flower.files import read_node_keys, write_app
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    from flower_loopback import LoopbackDeployment, have_tls_tools

    if not have_tls_tools():
        pytest.skip("needs openssl and ssh-keygen")
    sources, cache = world
    run = flower_run(cache, rounds=ROUNDS, seed=SEED, monitor=MonitorConfig(checkpoint_every=1))
    _run(world, tmp_path / "reference", tmp_path / "reference-state", vehicle_keys(SILOS), run=run)
    expected, _, _ = load_model(tmp_path / "reference" / run.model.name)
    base = Path(tempfile.mkdtemp(prefix="ltfr", dir="/tmp"))
    out = base / "out"
    tests = str(Path(__file__).resolve().parents[1])
    deployment = LoopbackDeployment(base, tls=True, node_auth=True,
                                    env={"PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])})
    try:
        with deployment:
            keys = [deployment.make_node_key(f"node{i}") for i in range(SILOS)]
            write_app(base / "app", to_dict(run), out=out, silos=SILOS, wait_s=90,
                      node_keys=read_node_keys(base / "keys", SILOS))
            deployment.start_superlink()
            for key in keys:
                deployment.register(key)
            for i in range(SILOS):
                deployment.start_supernode(f"node{i}", f'data="{sources[i]}" silo={i} cache="{cache}" '
                                                       f'state="{base}/state{i}"', key=keys[i])
            first = deployment.start_app(base / "app")
            deadline = time.monotonic() + 240
            while not (out / SERVER_STATE).is_file():
                assert time.monotonic() < deadline and first.poll() is None, deployment.log_tails()
                time.sleep(0.1)
            servers = deployment.pids_of("flwr-serverapp")
            assert servers, deployment.log_tails()
            for pid in servers:
                os.kill(pid, signal.SIGKILL)
            first.kill()
            assert not (out / "flower_result.json").exists()  # killed before the end
            result = deployment.run_app(base / "app", timeout=300, run_config="resume=true")
            status = out / "flower_result.json"
            assert status.is_file(), (result.stdout + result.stderr)[-4000:]
            outcome = json.loads(status.read_text())
            actual, _, _ = load_model(out / run.model.name)
            log = _log(out)
    finally:
        deployment.stop()
        shutil.rmtree(base, ignore_errors=True)
    assert outcome["status"] == "completed" and 1 <= outcome["resumed_after"] < ROUNDS
    assert [e["round"] for e in log] == list(range(1, ROUNDS + 1))
    for name, value in expected.state_dict().items():
        assert torch.equal(actual.state_dict()[name], value), name


def test_changed_keys_names_what_differs_and_a_key_saved_before_it_existed_counts_as_its_default():
    from ltfed.federated.flower import changed_keys

    saved = {"train": {"lr": 0.1, "clip": 1.0}, "federation": {"seed": 0}}
    assert changed_keys(saved, saved) == []
    assert changed_keys(saved, {"train": {"lr": 0.2, "clip": 1.0}, "federation": {"seed": 0}}) == ["train.lr"]
    newer = {"train": {"lr": 0.1, "clip": 1.0}, "federation": {"seed": 0, "aggregation": "mean"}}
    defaults = {"train": {"lr": 1.0, "clip": 0.0}, "federation": {"seed": 0, "aggregation": "mean"}}
    assert changed_keys(saved, newer) == ["federation.aggregation"]
    assert changed_keys(saved, newer, defaults) == []  # saved before the key existed: it had its default
    assert changed_keys(saved, {**newer, "federation": {"seed": 0, "aggregation": "median"}}, defaults) == [
        "federation.aggregation"]
