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
