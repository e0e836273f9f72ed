"""`ltfed train --scenario sfl|dfl` end to end on a tiny world: silos, rounds, cycle time, outputs."""

import contextlib
import io
import json
import re

import pytest
import torch
from tiny import TINY_MODEL, TINY_WORLD

from ltfed.cli import main


def train(tmp_path, *scenario_args):
    args = ["train", *TINY_WORLD, *TINY_MODEL, "--set", "data.world.n_episodes=10",
            "--set", "train.runs_per_batch=2", "--set", "train.targets_per_run=8",
            "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path), "--name", "fed",
            "--models", "lttd", "--no-progress", *scenario_args]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(args)
    return code, out.getvalue(), tmp_path / "fed"


@pytest.mark.slow
@pytest.mark.parametrize("scenario, overlay", [("dfl", "ring"), ("dfl", "matcha"), ("sfl", None)])
def test_federated_training_logs_every_round_with_simulated_time(tmp_path, scenario, overlay):
    extra = ["--overlay", overlay] if overlay else []
    code, stdout, run_dir = train(tmp_path, "--scenario", scenario, "--topology", "synthetic:4", "--rounds", "3",
                                  "--local-steps", "2", *extra)
    assert code == 0
    assert "4 silos" in stdout  # the partition summary is printed
    rounds = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds] == [1, 2, 3]
    cycle = rounds[0]["simulated_ms"]
    assert cycle > 0 and rounds[2]["simulated_ms"] == pytest.approx(3 * cycle)
    assert all({"train_loss", "val_rmse", "test_rmse", "test_mae", "consensus_distance"} <= set(r) for r in rounds)
    result = json.loads((run_dir / "results.json").read_text())[0]
    assert result["scenario"] == scenario and result["silos"] == 4
    assert all(len(r["silo_train_loss"]) == 4 and r["train_loss"] == pytest.approx(sum(r["silo_train_loss"]) / 4)
               for r in rounds)  # every silo's own loss, and their mean
    best = min(rounds, key=lambda r: r["val_score"])  # the saved model is the best validation round's
    assert (result["model_selection"], result["selected_round"]) == ("best_val", best["round"])
    assert result["selected_val_score"] == pytest.approx(best["val_score"])
    assert result["overlay"] == (overlay or "star")
    assert result["cycle_time_ms"] == pytest.approx(cycle)
    assert (run_dir / "rmse_vs_simulated_time.png").read_bytes()[:4] == b"\x89PNG"


def test_an_unknown_topology_is_one_clear_error(tmp_path, capsys):
    code, _, _ = train(tmp_path, "--scenario", "dfl", "--topology", "atlantis", "--rounds", "1")
    assert code == 2
    err = capsys.readouterr().err
    assert "atlantis" in err and "gaia" in err


class Killed(Exception):
    pass


@pytest.mark.slow
def test_train_resume_continues_a_killed_run_to_the_uninterrupted_result(tmp_path, monkeypatch):
    """The process dies right after saving its state at round 2 of 4; `--resume` finishes the job (under a
    deadline: its log's simulated time goes on from round 2's)."""
    from safetensors.torch import load_file

    import ltfed.federated.simulator as simulator

    args = ("--scenario", "dfl", "--topology", "synthetic:3", "--rounds", "4", "--local-steps", "2",
            "--set", "federation.monitor.checkpoint_every=2", "--set", "federation.availability.deadline_ms=40",
            "--set", "federation.cost.compute_ms=20", "--set", "federation.availability.compute_spread=0.5")
    code, _, reference_dir = train(tmp_path / "reference", *args)
    assert code == 0

    real_save = simulator.save_federation_state

    def save_then_die(*a, **k):
        real_save(*a, **k)
        raise Killed

    monkeypatch.setattr(simulator, "save_federation_state", save_then_die)
    with pytest.raises(Killed):
        train(tmp_path / "killed", *args)
    monkeypatch.setattr(simulator, "save_federation_state", real_save)
    run_dir = tmp_path / "killed" / "fed"
    assert not (run_dir / "lttd.safetensors").exists()  # it died before finishing
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["train", "--resume", str(run_dir), "--no-progress"]) == 0

    reference = load_file(str(reference_dir / "lttd.safetensors"))
    resumed = load_file(str(run_dir / "lttd.safetensors"))
    assert reference.keys() == resumed.keys()
    for name in reference:
        assert torch.equal(reference[name], resumed[name]), name
    rounds = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds] == [1, 2, 3, 4]  # the log holds each round once
    expected = [json.loads(line)["simulated_ms"] for line in (reference_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["simulated_ms"] for r in rounds] == pytest.approx(expected)


@pytest.mark.slow
def test_eval_of_a_federated_run_scores_each_model_once(tmp_path):
    """The resumable state beside a checkpoint is not mistaken for a model."""
    code, _, run_dir = train(tmp_path, "--scenario", "sfl", "--topology", "synthetic:3", "--rounds", "2",
                             "--local-steps", "1", "--set", "federation.monitor.checkpoint_every=1")
    assert code == 0 and (run_dir / "lttd.federation_state.safetensors").is_file()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", str(run_dir), "--no-progress"]) == 0
    lines = [line for line in out.getvalue().splitlines() if "RMSE" in line]
    assert len(lines) == 1 and lines[0].startswith("lttd:")


def test_the_stragglers_of_a_run_are_its_silos_step_times_and_links_on_the_overlay():
    import numpy as np

    from ltfed.errors import ConfigError
    from ltfed.federated.config import AvailabilityConfig, FederationConfig
    from ltfed.federated.cycle_time import CycleTimeConfig, silo_link_ms
    from ltfed.federated.overlays import build_overlay
    from ltfed.federated.run import silo_stragglers
    from ltfed.federated.topology import load_topology

    topology, timing = load_topology("synthetic:4"), CycleTimeConfig(compute_ms=7.0, local_steps=2)
    overlay = build_overlay("ring", topology, timing)
    fed = FederationConfig(scenario="dfl", local_steps=2,
                           availability=AvailabilityConfig(deadline_ms=90.0, silo_compute_ms=(1.0, 2.0, 3.0, 4.0)))
    model = silo_stragglers(fed, topology, overlay, timing)
    assert model.step_ms.tolist() == [1.0, 2.0, 3.0, 4.0] and model.deadline_ms == 90.0 and model.local_steps == 2
    np.testing.assert_array_equal(model.link_ms, silo_link_ms(topology, overlay, timing))
    assert silo_stragglers(FederationConfig(scenario="dfl"), topology, overlay, timing) is None
    wrong = FederationConfig(scenario="dfl", availability=AvailabilityConfig(deadline_ms=9.0, silo_compute_ms=(1.0,)))
    with pytest.raises(ConfigError, match="one step time per silo, 4 for"):
        silo_stragglers(wrong, topology, overlay, timing)


@pytest.mark.slow
def test_a_run_with_a_deadline_logs_who_took_part_and_each_rounds_length(tmp_path):
    code, _, run_dir = train(tmp_path, "--scenario", "dfl", "--topology", "synthetic:4", "--rounds", "4",
                             "--set", "federation.availability.deadline_ms=40",
                             "--set", "federation.cost.compute_ms=20",
                             "--set", "federation.availability.compute_spread=0.5",
                             "--set", "federation.availability.probability=0.8")
    assert code == 0
    rounds = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert all(0 <= r["present"] <= 4 and 0 < r["round_ms"] <= 40 for r in rounds)
    assert rounds[-1]["simulated_ms"] == pytest.approx(sum(r["round_ms"] for r in rounds))
    assert min(r["present"] for r in rounds) < 4  # a 20 ms step x lognormal(0.5) misses 40 ms now and then


def test_a_diverging_federated_loss_stops_the_run_with_one_line_and_saves_nothing(tmp_path, capsys):
    code, _, run_dir = train(tmp_path, "--scenario", "dfl", "--topology", "synthetic:3", "--rounds", "3",
                             "--set", "train.lr=1e30", "--set", "train.grad_clip=0",
                             "--set", "federation.monitor.checkpoint_every=1")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "training diverged" in err
    assert not (run_dir / "lttd.safetensors").exists()
    diverged = int(re.search(r"round (\d+): the training loss is", err).group(1))
    state = run_dir / "lttd.federation_state.safetensors"
    if state.exists():  # only rounds before the diverged one were saved
        from ltfed.federated.state import read_federation_state

        assert read_federation_state(state)[0]["completed_rounds"] < diverged


def test_the_data_budget_counts_the_silos_that_train_in_a_round(tmp_path):
    from ltfed.federated.config import AvailabilityConfig, FederationConfig
    from ltfed.federated.run import training_share

    assert training_share(FederationConfig(scenario="sfl", availability=AvailabilityConfig(probability=0.5)), 4) == 1
    assert training_share(FederationConfig(scenario="dfl", availability=AvailabilityConfig(probability=0.7)),
                          4) == pytest.approx(0.7)
    assert training_share(FederationConfig(scenario="dfl", participation=0.5,
                                           availability=AvailabilityConfig(probability=0.8)), 4) == pytest.approx(0.4)
    trace = tmp_path / "up.csv"
    trace.write_text("1,1,1,1\n1,0,0,1\n")
    assert training_share(FederationConfig(scenario="dfl", availability=AvailabilityConfig(trace=str(trace))),
                          4) == pytest.approx(0.75)
