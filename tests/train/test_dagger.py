"""DAgger: rollouts of the model mixed with the expert, labelled by the expert at the visited states, aggregated,
and the model retrained warm; the batched driver is the streaming step for many cars."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from ltfed.data.recording import DrivingRecording, concatenate
from ltfed.data.windows import LABEL, OWN_STEERING, load_runs, tile_runs
from ltfed.data.world import WorldConfig, generate_world
from ltfed.data.world_env import WorldEnv
from ltfed.deploy.streaming import StreamingPredictor
from ltfed.errors import ConfigError, DataError
from ltfed.models import ModelConfig, build
from ltfed.train.dagger import BatchedDriver, DaggerConfig, dagger, roll_out, with_labels
from ltfed.train.loop import TrainConfig, train_model

WORLD = WorldConfig(seed=2, n_episodes=4, frames_per_episode=30, height=16, width=32, fps=5.0)
TINY = {"history_len": 3, "head_hidden_dim": 16,
        "backbone": {"embed_dim": 16, "cnn_channels": (8, 8, 16, 16), "image_height": 16, "image_width": 32},
        "fusion": {"hidden_dim": 32, "slices": 4, "joint_dim": 32}}


def tiny_model(name: str = "lttd", seed: int = 0):
    from ltfed.config import from_dict

    torch.manual_seed(seed)
    model = build(from_dict(ModelConfig, {**TINY, "name": name}))
    model.set_steering_statistics(0.01, 0.1)
    return model


@pytest.mark.parametrize("name", ["lttd", "gru", "single_frame"])
def test_the_batched_driver_steers_as_the_streaming_predictor_does_car_by_car(name):
    model = tiny_model(name)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(2, 9, 16, 32, 3), dtype=np.uint8)  # two cars, nine frames each
    executed = 0.05 * rng.standard_normal((2, 9))
    driver = BatchedDriver(model, 2)
    streams = [StreamingPredictor(model), StreamingPredictor(model)]
    for t in range(9):
        batched = driver.predict(frames[:, t], np.arange(2))
        for car in range(2):
            # the streaming predictor is told the executed angle of the previous frame, the model's own or not
            previous = float(executed[car, t - 1]) if t else None
            alone = streams[car].step(frames[car, t], previous_steering_rad=previous)
            assert batched[car] == pytest.approx(alone, abs=1e-5)
        driver.record(np.arange(2), executed[:, t], np.zeros(2, dtype=bool))


def test_rollouts_record_the_executed_angle_as_history_and_the_experts_command_as_label():
    model = tiny_model()
    by_expert = roll_out(model, WORLD, [0, 1], beta=1.0, label="command")
    recording = by_expert.recording
    # the expert alone: it never leaves its lane and executes its own labels; its angles are commands the car
    # followed as given, not a recording's measured (lagged, noisy) steering: they carry the provenance bit too
    assert by_expert.interventions == 0 and recording.n_episodes == 2
    np.testing.assert_allclose(recording.steering_rad, recording.extras[LABEL], atol=1e-7)
    assert recording.extras[OWN_STEERING].all()
    assert [c["source_episode"] for c in recording.conditions] == [0, 1]

    alone = roll_out(model, WORLD, [0, 1], beta=0.0).recording  # the default label: the command
    actuator = roll_out(model, WORLD, [0, 1], beta=0.0, label="actuator").recording
    np.testing.assert_array_equal(actuator.steering_rad, alone.steering_rad)  # the same drives ...
    assert alone.extras[OWN_STEERING].all()
    # each label is the expert's command at the state the stored frame was rendered at
    env = WorldEnv(WORLD)
    frame, info = env.reset(options={"episode": 0})
    a, b = alone.episode_bounds()[0]
    for t in range(a, min(b, a + 6)):
        np.testing.assert_array_equal(alone.frames[t], frame)
        assert alone.extras[LABEL][t] == pytest.approx(info["expert_action_rad"], abs=1e-6)
        assert actuator.extras[LABEL][t] == pytest.approx(info["expert_actuator_rad"], abs=1e-6)  # ... labelled
        frame, _, _, _, info = env.step(alone.steering_rad[t])


def test_a_drive_is_cut_into_episodes_at_each_intervention():
    model = tiny_model("constant")
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(3.0)  # steer hard to one side: the car leaves its lane again and again
    rollouts = roll_out(model, WORLD, [0], beta=0.0)
    assert rollouts.interventions >= 1
    assert rollouts.recording.n_episodes == rollouts.interventions + 1
    assert rollouts.recording.n_frames == rollouts.frames == WORLD.frames_per_episode


def test_training_reads_the_label_and_the_provenance_the_recording_carries():
    world = generate_world(WORLD, workers=1)
    labelled = with_labels(world, "command")
    runs = tile_runs(labelled, targets_per_run=8)
    batch = load_runs(labelled, runs, history_len=3, targets_per_run=8, with_images=False)
    index = runs[:, :1] + np.arange(8)[None, :]
    keep = batch.target_valid.numpy()
    np.testing.assert_array_equal(batch.targets.numpy()[keep], world.extras["driver_command_rad"][index[keep]])
    np.testing.assert_array_equal(batch.steering_rad.numpy()[:, 3:][keep], world.steering_rad[index[keep]])
    assert batch.own is not None and not batch.own.any()
    flipped = load_runs(labelled, runs, history_len=3, targets_per_run=8, with_images=False,
                        flip=np.ones(len(runs), dtype=bool))
    np.testing.assert_array_equal(flipped.targets.numpy(), -batch.targets.numpy())
    with pytest.raises(DataError, match="driver_command_rad"):
        with_labels(DrivingRecording(world.frames, world.steering_rad, world.episode, world.conditions), "command")


def test_concatenate_renumbers_the_episodes_and_keeps_the_shared_extras():
    world = generate_world(WORLD, workers=1)
    two = concatenate([world.select_episodes([3]), with_labels(world.select_episodes([1, 2]), "actuator")])
    assert two.episode_ids().tolist() == [0, 1, 2]
    assert [c["episode"] for c in two.conditions] == [3, 1, 2]
    assert LABEL not in two.extras and "driver_command_rad" in two.extras
    np.testing.assert_array_equal(two.frames[:30], world.frames[90:120])


@pytest.mark.slow
def test_dagger_aggregates_rollouts_and_retrains_warm_keeping_the_best_validation_drive():
    world = generate_world(WORLD, workers=1)
    train, val = world.select_episodes([0, 1, 2]), world.select_episodes([3])
    config = TrainConfig(epochs=1, runs_per_batch=4, targets_per_run=8, warmup_steps=0,
                         dagger=DaggerConfig(iterations=2, epochs_per_iteration=1))
    model = tiny_model()
    train_model(model, train, val, config, progress=False)
    statistics = (float(model.steering_mean), float(model.steering_std))
    seen = []

    def retrain(m, recording, validation, cfg):
        seen.append(recording.n_frames)
        assert recording.extras[OWN_STEERING].any() and LABEL in recording.extras
        train_model(m, recording, validation, cfg, progress=False, warm=True)

    logged = []
    summary = dagger(model, train, val, WORLD, config, retrain=retrain, log=logged.append)

    assert seen[0] == train.n_frames + 90 and seen[1] == train.n_frames + 180  # every iteration adds its rollouts
    assert [e["dagger_iteration"] for e in logged] == [0, 1, 2]
    assert [e["beta"] for e in logged[1:]] == [0.5, 0.25]
    assert (float(model.steering_mean), float(model.steering_std)) == statistics  # warm: the statistics are kept
    # the iteration kept drives the validation episodes with the fewest interventions, then closest to the centre
    keys = [(e["val_drive_interventions_per_km"], e["val_drive_mean_abs_offset_m"]) for e in logged]
    assert keys[summary["dagger_best_iteration"]] == min(keys)


@pytest.mark.parametrize("relabel_recorded", [False, True])
def test_recorded_frames_keep_their_steering_as_label_unless_relabelled_by_the_command(relabel_recorded):
    world = generate_world(WORLD, workers=1)
    train = world.select_episodes([0, 1])
    config = TrainConfig(dagger=DaggerConfig(iterations=1, label="command", relabel_recorded=relabel_recorded))
    aggregates = []
    dagger(tiny_model(), train, None, WORLD, config, retrain=lambda m, rec, val, cfg: aggregates.append(rec))

    labels = aggregates[0].extras[LABEL]
    recorded = train.extras["driver_command_rad"] if relabel_recorded else train.steering_rad
    np.testing.assert_array_equal(labels[:train.n_frames], recorded)
    assert not aggregates[0].extras[OWN_STEERING][:train.n_frames].any()
    # the rolled-out frames are labelled by the expert, not by the angle the model executed there
    own = aggregates[0].extras[OWN_STEERING][train.n_frames:]
    assert own.any()
    executed = aggregates[0].steering_rad[train.n_frames:]
    assert not np.allclose(labels[train.n_frames:][own], executed[own])


def test_rolled_out_frames_weigh_rollout_weight_in_the_loss_and_recorded_frames_one():
    from ltfed.data.windows import WEIGHT

    world = generate_world(WORLD, workers=1)
    train = world.select_episodes([0, 1])
    aggregates = []
    for rollout_weight in (1.0, 0.25):
        config = TrainConfig(dagger=DaggerConfig(iterations=1, rollout_weight=rollout_weight))
        dagger(tiny_model(), train, None, WORLD, config, retrain=lambda m, rec, val, cfg: aggregates.append(rec))

    assert WEIGHT not in aggregates[0].extras  # equal weights: no weights at all
    weights = aggregates[1].extras[WEIGHT]
    assert (weights[:train.n_frames] == 1.0).all() and (weights[train.n_frames:] == 0.25).all()
    assert len(weights) > train.n_frames


def test_bad_dagger_settings_are_refused_naming_the_field():
    with pytest.raises(ConfigError, match="train.dagger.beta_decay"):
        DaggerConfig(beta_decay=1.5)
    with pytest.raises(ConfigError, match="train.dagger.label"):
        DaggerConfig(label="oracle")
    with pytest.raises(ConfigError, match="train.dagger.rollout_weight"):
        DaggerConfig(rollout_weight=0.0)
    with pytest.raises(ConfigError, match="train.dagger.iterations"):
        DaggerConfig(iterations=-1)


@pytest.mark.parametrize("sets, says", [
    (["--scenario", "dfl", "--set", "train.model_selection=best_drive"], "federation.monitor.model_selection"),
    (["--scenario", "sfl", "--set", "federation.monitor.model_selection=best_drive",
      "--set", "data.windowing=reference"],
     "needs the embedded world"),
    (["--scenario", "cll", "--set", "train.dagger.iterations=1", "--set", "data.windowing=reference"],
     "needs the embedded world"),
])
def test_training_that_drives_is_refused_where_it_cannot_before_any_folder_is_made(tmp_path, capsys, sets, says):
    from tiny import TINY_MODEL, TINY_WORLD, run_cli

    code, _ = run_cli("train", *sets, *TINY_WORLD, *TINY_MODEL, "--models", "lttd", "--out", str(tmp_path / "runs"),
                      "--set", f"data.cache_dir={tmp_path}/cache", "--no-progress")

    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "runs").exists()


def test_federated_closed_loop_training_is_refused_over_torch_distributed():
    from ltfed.config import load_config
    from ltfed.run.pipeline import check_closed_loop_training
    from ltfed.run.config import RunConfig

    run = load_config(RunConfig, None, ['federation.scenario="dfl"', 'federation.transport.kind="distributed"',
                                        "train.dagger.iterations=1"])
    with pytest.raises(ConfigError, match="in-process simulator"):
        check_closed_loop_training(run)


def test_dagger_trains_the_models_it_names_and_keeps_the_behaviour_cloned_one_beside(tmp_path):
    import json

    from tiny import TINY_MODEL, TINY_WORLD, run_cli

    args = ["--scenario", "cll", *TINY_WORLD, *TINY_MODEL, "--models", "single_frame,lttd", "--set", "train.epochs=1",
            "--set", "train.dagger.iterations=1", "--set", "train.dagger.models=['lttd']",
            "--set", "model.fusion.history_provenance=true", "--set", f"data.cache_dir={tmp_path}/cache",
            "--no-progress"]
    code, out = run_cli("train", *args, "--out", str(tmp_path / "runs"), "--name", "r")
    assert code == 0, out
    rows = json.loads((tmp_path / "runs" / "r" / "results.json").read_text())
    assert [r["model"] for r in rows] == ["single_frame", "lttd-bc", "lttd"]
    by_name = {r["model"]: r for r in rows}
    assert "dagger_history" not in by_name["single_frame"] and "dagger_history" not in by_name["lttd-bc"]
    assert by_name["lttd"]["dagger_iterations"] == 1 and by_name["lttd"]["behaviour_cloned"] == "lttd-bc"
    assert (tmp_path / "runs" / "r" / "lttd-bc.safetensors").is_file()
    # a resumed run finds both rows of the finished model
    code, out = run_cli("train", "--resume", str(tmp_path / "runs" / "r"), "--no-progress")
    assert code == 0, out
    assert [r["model"] for r in json.loads((tmp_path / "runs" / "r" / "results.json").read_text())] == \
        ["single_frame", "lttd-bc", "lttd"]


def test_dagger_models_must_be_known_and_lttd_provenance_needs_lttd_in_them():
    from ltfed.config import load_config
    from ltfed.run.config import RunConfig

    with pytest.raises(ConfigError, match="train.dagger.models"):
        load_config(RunConfig, None, ["train.dagger.models=['lttdd']"])
    with pytest.raises(ConfigError, match="history_provenance"):
        load_config(RunConfig, None, ["train.dagger.iterations=1", "train.dagger.models=['gru']",
                                      "model.fusion.history_provenance=true"])


def provenance_model(seed: int = 0):
    """A tiny LTTD reading provenance bits, every weight drawn at random (an untrained one predicts a constant)."""
    from ltfed.config import from_dict

    torch.manual_seed(seed)
    model = build(from_dict(ModelConfig, {**TINY, "name": "lttd",
                                          "fusion": {**TINY["fusion"], "history_provenance": True}}))
    model.set_steering_statistics(0.01, 0.1)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.2 * torch.randn_like(parameter))
    return model


def test_refitting_the_measured_readout_fits_recorded_steering_and_leaves_driving_on_own_history_unchanged():
    from dataclasses import replace

    from ltfed.train.evaluate import evaluate
    from ltfed.train.readout import refit_measured_readout

    recording = generate_world(WORLD, workers=1).select_episodes([0, 1])
    model = provenance_model()
    runs = tile_runs(recording, targets_per_run=8)
    batch = load_runs(recording, runs, history_len=model.history_len, targets_per_run=8, with_images=True)
    own_history = replace(batch, own=batch.valid.clone())  # the same angles, read as the model's own

    def on_own_history():
        with torch.no_grad():
            return model.eval().forward_batch(own_history)

    before, own_before = evaluate(model, recording).rmse, on_own_history()
    assert refit_measured_readout(model, [recording])
    assert evaluate(model, recording).rmse < 0.9 * before  # the recorded history's read-out, least squares
    # on a history of its own angles the model reads the own-history read-out, which the refit does not touch;
    # only a target with no history yet (an episode's first frame) reads the measured one
    frames = runs[:, :1] + np.arange(8)[None, :]
    starts = np.isin(frames, [a for a, _ in recording.episode_bounds()])
    later = batch.target_valid.numpy() & ~starts
    torch.testing.assert_close(on_own_history()[later], own_before[later], rtol=0, atol=1e-6)


def test_a_federation_refits_the_readout_from_its_silos_summed_moments_as_on_their_pooled_frames():
    from ltfed.train.readout import refit_measured_readout

    world = generate_world(WORLD, workers=1)
    silos = [world.select_episodes([0]), world.select_episodes([1, 2])]
    federated, pooled = provenance_model(), provenance_model()
    refit_measured_readout(federated, silos)
    refit_measured_readout(pooled, [concatenate(silos)])
    for (name, a), b in zip(federated.state_dict().items(), pooled.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)


def test_a_model_without_a_measured_readout_is_not_refitted():
    from ltfed.train.readout import refit_measured_readout

    model = tiny_model("lttd")  # no provenance bits: one read-out for every history
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert not refit_measured_readout(model, [generate_world(WORLD, workers=1).select_episodes([0])])
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_a_longer_test_drive_goes_on_along_the_same_held_out_road():
    from types import SimpleNamespace

    from ltfed.run import pipeline
    from ltfed.config import from_dict
    from ltfed.run.config import RunConfig
    from ltfed.train.dagger import drive_alone

    world = {"seed": 2, "n_episodes": 4, "frames_per_episode": 30, "height": 16, "width": 32, "fps": 5.0}
    splits = SimpleNamespace(test=SimpleNamespace(episode_ids=lambda: np.array([1, 3])))
    model = tiny_model("single_frame")
    drives = {}
    for frames in (None, 75):
        run = from_dict(RunConfig, {"data": {"world": world},
                                    "drive": {"test_episodes": 2, "frames_per_episode": frames}})
        drives[frames] = pipeline.test_drive(model, run, splits)
    assert drives[None]["frames"] == 2 * 30 and drives[75]["frames"] == 2 * 75
    assert drives[75]["km"] == pytest.approx(2.5 * drives[None]["km"], rel=0.02)
    # the first 30 frames of the longer drive are the shorter drive, frame for frame
    short = drive_alone(model, WorldConfig(**world), [1]).logs[0]
    long = drive_alone(model, WorldConfig(**world), [1], max_frames=75).logs[0]
    np.testing.assert_allclose(long.lateral_offset_m[:30], short.lateral_offset_m, atol=1e-9)
    np.testing.assert_allclose(long.steering_rad[:30], short.steering_rad, atol=1e-6)
