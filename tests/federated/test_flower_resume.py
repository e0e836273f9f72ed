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
    with pytest.raises(CheckpointError, match=r"vehicle silo \d cannot resume round 3: no state of round 2 at "):
        _run(world, tmp_path / "out", tmp_path / "elsewhere", keys, run=run, resume=True)  # not its state folder
    # a longer budget is not a change: the run goes on to round 4 (federation.rounds may grow)
    longer = replace(run, federation=replace(run.federation, rounds=ROUNDS + 1))
    _run(world, tmp_path / "out", tmp_path / "state", keys, run=longer, resume=True)
    assert [e["round"] for e in _log(tmp_path / "out")] == [1, 2, 3, 4]
