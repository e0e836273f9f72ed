"""A vehicle that goes silent mid-run: with `drop-silent` the Flower server drops it from the round (after
wait-s) and goes on with the others; without, the run stops with one line naming the node."""

from __future__ import annotations

import json
import logging

import pytest
import torch
from test_flower import SILOS, InProcessGrid, flower_run, in_process_run, make_world, server_context, set_task_identity

from ltfed.errors import TransportError

flwr = pytest.importorskip("flwr", reason="Flower is not installed: pip install 'ltfed[flower]'")


class SilentGrid(InProcessGrid):
    """The in-process vehicles, except that silo 1's node never answers a training message (it trains, so its
    state moves on, but the reply is lost: a vehicle that drove out of coverage)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.trained: dict[int, dict] = {}

    def push_messages(self, messages):
        ids = super().push_messages(messages)
        for message_id in list(self.replies):
            reply = self.replies[message_id]
            if reply.metadata.message_type == "train" and not reply.has_error():
                silo = int(reply.content["metrics"]["silo"])
                self.trained[silo] = reply.content
                if silo == 1:
                    del self.replies[message_id]
        return ids


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("flower_world"))


def silent_run(world, out, **overrides):
    sources, cache = world
    run = flower_run(cache, rounds=1, participation=1.0)
    grid, run_config = in_process_run(run, sources, out, overrides={"wait-s": 0.5, **overrides})
    silent = SilentGrid([{"data": s, "silo": i} for i, s in enumerate(sources)][::-1], run_config)
    return run, silent, run_config


def test_with_drop_silent_a_vehicle_that_does_not_answer_is_dropped_and_the_others_are_averaged(
        world, tmp_path, monkeypatch, caplog):
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower import unpack_state
    from ltfed.federated.flower.app import server_main

    set_task_identity(monkeypatch)
    assert SILOS == 2
    run, grid, run_config = silent_run(world, tmp_path / "out", **{"drop-silent": True})
    with caplog.at_level(logging.WARNING, logger="ltfed.federated.flower"):
        server_main(grid, server_context(run_config))
    (entry,) = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert entry["participants"] == 1
    assert [(d["silo"], d["reason"]) for d in entry["dropped"]] == [(1, "no reply within 0.5 s")]
    assert any("(silo 1): no reply within 0.5 s" in r.getMessage() for r in caplog.records)
    model, _, _ = load_model(tmp_path / "out" / run.model.name)
    silo0 = unpack_state(grid.trained[0]["packed"].to_torch_state_dict(), model.state_dict())
    for name, value in model.state_dict().items():  # the global model is the one vehicle that answered
        assert torch.equal(value, silo0[name]), name


def test_without_drop_silent_a_silent_vehicle_stops_the_run_with_one_line(world, tmp_path, monkeypatch):
    from ltfed.federated.flower.app import server_main

    set_task_identity(monkeypatch)
    _, grid, run_config = silent_run(world, tmp_path / "out")
    with pytest.raises(TransportError, match=r"round 1: 1/2 replies; no reply from nodes \[\d+\] within 0.5 s"):
        server_main(grid, server_context(run_config))


def test_a_vehicle_that_missed_rounds_goes_on_from_its_newest_state_and_without_any_is_refused(tmp_path, caplog):
    """Silent in round 2 (no state of round 2 or 3), asked for round 4: it continues from round 1's state."""
    from types import SimpleNamespace

    import numpy as np
    from test_simulator import TINY, TRAIN, brightness_world

    from ltfed.errors import CheckpointError
    from ltfed.federated.engines import LoopEngine
    from ltfed.federated.flower.app import _restore_vehicle, save_vehicle_state
    from ltfed.federated.silo import silo_stream
    from ltfed.models import build

    recording = brightness_world(1)[0]

    def fresh():
        torch.manual_seed(0)
        template = build(TINY)
        stream = silo_stream(recording, TRAIN, template, 0, 0, None)
        return LoopEngine(template, [stream], TRAIN), stream

    engine, stream = fresh()
    engine.local_steps(2, 1e-3, None)  # round 1, saved
    save_vehicle_state(tmp_path, 0, 1, engine, stream, "run")
    rng_after_1, pending_after_1 = stream.state()
    engine.local_steps(2, 1e-3, None)  # round 2: trained, but silent and nothing saved
    restored_engine, restored = fresh()
    with caplog.at_level(logging.WARNING, logger="ltfed.federated.flower"):
        _restore_vehicle(SimpleNamespace(state={}), restored_engine, restored, 0, 4, "run", tmp_path)
    assert "has no state of round 3 (it missed rounds): it goes on from its state of round 1" in caplog.text
    rng, pending = restored.state()
    assert rng == rng_after_1 and np.array_equal(pending, pending_after_1)
    assert restored_engine.optimizer_state().keys() == engine.optimizer_state().keys()
    with pytest.raises(CheckpointError, match="vehicle silo 0 cannot resume round 4: no state of round 3"):
        _restore_vehicle(SimpleNamespace(state={}), *fresh(), 0, 4, "run", tmp_path / "elsewhere")
