"""Federated DAgger: every silo rolls out its own model in its own episodes, keeps what it visited in its own
aggregate, and the federation trains on warm; rounds can be selected by validation drives."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ltfed.config import from_dict
from ltfed.data.world import WorldConfig, generate_world
from ltfed.federated.algorithms import stack_states
from ltfed.federated.config import FederationConfig
from ltfed.federated.partition import partition_episodes, silo_recordings
from ltfed.federated.rounds import Mixing
from ltfed.federated.run import FederatedLearner, federated_dagger
from ltfed.federated.simulator import SiloStates, run_federation
from ltfed.models import ModelConfig, build
from ltfed.train.dagger import DaggerConfig
from ltfed.train.loop import TrainConfig

WORLD = WorldConfig(seed=3, n_episodes=6, frames_per_episode=30, height=16, width=32, fps=5.0)
TRAIN = TrainConfig(optimizer="adam", lr=3e-3, runs_per_batch=4, targets_per_run=8, augment_flip=False,
                    augment_shift_px=0, warmup_steps=0, schedule="constant",
                    dagger=DaggerConfig(iterations=2, epochs_per_iteration=1))


TINY = {"name": "lttd", "history_len": 3, "head_hidden_dim": 16,
        "backbone": {"embed_dim": 16, "cnn_channels": (8, 8, 16, 16), "image_height": 16, "image_width": 32},
        "fusion": {"hidden_dim": 32, "slices": 4, "joint_dim": 32}}


def tiny_model(seed: int = 0):
    torch.manual_seed(seed)
    model = build(from_dict(ModelConfig, TINY))
    model.set_steering_statistics(0.01, 0.1)
    return model


def test_each_silo_rolls_out_its_own_model_and_keeps_its_frames_to_itself():
    recording = generate_world(WORLD)
    parts = partition_episodes(recording, 3, scheme="iid", seed=0)
    silos = silo_recordings(recording, parts)
    # three silos whose models differ, as after DFL's last mixing
    models = [tiny_model(seed) for seed in range(3)]
    states = SiloStates(stack_states([m.state_dict() for m in models]))
    global_model = tiny_model(0)
    seen: list[list] = []

    def run_phase(data, fed, train, features, log):  # records what each silo trains on; trains nothing
        seen.append(data)
        return global_model

    summary = federated_dagger(global_model, silos, None, FederationConfig(scenario="dfl", rounds=1), TRAIN, WORLD,
                               states, validation=None, run_phase=run_phase, log_round=lambda e: None, log=None)

    assert summary["dagger_iterations"] == 2 and len(seen) == 2
    for aggregates in seen:
        for silo, (aggregate, own) in enumerate(zip(aggregates, silos)):
            # the silo's recorded frames first, then only frames driven in its own episodes
            np.testing.assert_array_equal(aggregate.frames[:own.n_frames], own.frames)
            rolled = aggregate.conditions[own.n_episodes:]
            assert rolled and {c["source_episode"] for c in rolled} <= set(parts[silo].tolist())
    grown = [a.n_frames for a in seen[1]]
    assert all(g > s.n_frames for g, s in zip(grown, seen[0]))  # each iteration adds to each silo's aggregate
    drivers = FederatedLearner(global_model, states, 3, run_phase).drivers()
    for driver, model in zip(drivers, models):  # silo i drives with silo i's weights
        for key, value in model.state_dict().items():
            torch.testing.assert_close(driver.state_dict()[key], value)


def test_a_warm_federation_starts_every_silo_from_its_own_state_and_leaves_the_last():
    recording = generate_world(WORLD)
    silos = silo_recordings(recording, partition_episodes(recording, 2, scheme="iid", seed=0))
    fed = FederationConfig(scenario="dfl", rounds=2, local_steps=1)
    mixing = Mixing(matrix=torch.eye(2))  # no mixing: each silo's model stays its own
    states = SiloStates()
    template = tiny_model()
    run_federation(template, silos, None, fed, TRAIN, mixing=mixing, progress=False, silo_states=states)
    first = {k: v.clone() for k, v in states.stacked.items()}
    statistics = (float(template.steering_mean), float(template.steering_std))
    assert any(not torch.equal(v[0], v[1]) for v in first.values())  # the silos differ
    zero_rounds = SiloStates({k: v.clone() for k, v in first.items()})
    # a warm federation of one round at a negligible lr leaves every silo exactly where it was, statistics included
    still = FederationConfig(scenario="dfl", rounds=1, local_steps=1)
    from dataclasses import replace

    run_federation(template, silos, None, still, replace(TRAIN, lr=1e-12), mixing=mixing, progress=False,
                   silo_states=zero_rounds)
    kept = [k for k, _ in template.named_parameters()] + ["steering_mean", "steering_std"]  # BN statistics move
    for key in kept:
        torch.testing.assert_close(zero_rounds.stacked[key], first[key], msg=key)
    assert (float(template.steering_mean), float(template.steering_std)) == pytest.approx(statistics)


TINY_FEDERATED = ["--topology", "synthetic:3", "--set", "data.world.n_episodes=8", "--set", "train.epochs=1",
                  "--set", "train.runs_per_batch=4", "--set", "train.targets_per_run=8"]


@pytest.mark.parametrize("scenario", ["dfl", "sfl"])
def test_a_federated_run_trains_with_dagger_and_selects_rounds_by_validation_drives(tmp_path, scenario):
    from tiny import TINY_MODEL, TINY_WORLD, run_cli

    code, out = run_cli("train", "--scenario", scenario, *TINY_WORLD, *TINY_MODEL, *TINY_FEDERATED,
                        "--models", "lttd", "--set", "train.dagger.iterations=1",
                        "--set", "federation.monitor.model_selection=best_drive",
                        "--out", str(tmp_path / "runs"), "--name", "r", "--set", f"data.cache_dir={tmp_path}/cache",
                        "--no-progress")
    assert code == 0, out
    assert f"{scenario} DAgger: DAgger iteration 1" in out
    rows = {r["model"]: r for r in json.loads((tmp_path / "runs" / "r" / "results.json").read_text())}
    assert set(rows) == {"lttd-bc", "lttd"}  # the behaviour-cloned global model DAgger started from, kept
    summary = rows["lttd"]
    assert summary["dagger_iterations"] == 1 and len(summary["dagger_history"]) == 2
    assert summary["model_selection"] == "best_drive" and "selected_val_drive_interventions_per_km" in summary
    assert summary["rounds_with_dagger"] > summary["rounds"] and "test_drive" in summary
    lines = [json.loads(line) for line in (tmp_path / "runs" / "r" / "metrics.jsonl").read_text().splitlines()]
    rounds = [e["round"] for e in lines if "round" in e]
    assert rounds == list(range(1, summary["rounds_with_dagger"] + 1))  # the phases go on numbering the rounds
    assert all("val_drive_interventions_per_km" in e for e in lines if "round" in e and "dagger_iteration" not in e)
