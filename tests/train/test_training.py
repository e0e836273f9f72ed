"""Centralised training and evaluation: determinism, learning, early stopping, schedules, pooled errors."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import ltfed.train.loop as loop
from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError
from ltfed.models.baselines import SteeringAutoregression
from ltfed.train.evaluate import evaluate, pooled_errors, predict
from ltfed.devices import RuntimeConfig
from ltfed.train.loop import OPTIMIZERS, SCHEDULES, TrainConfig, learning_rate_factor, train_model

FAST = dict(runs_per_batch=4, targets_per_run=8, warmup_steps=3)


def _left_right_task(recording_factory, n_episodes: int, seed: int) -> DrivingRecording:
    """Frames whose left and right halves have random brightness L and R; steering = 0.3 (L - R) / 255.

    A learnable task that is consistent with the flip augmentation (mirroring swaps L and R and
    so negates the steering).
    """
    recording = recording_factory([24] * n_episodes, seed=seed)
    rng = np.random.default_rng(seed)
    left, right = rng.integers(0, 256, recording.n_frames), rng.integers(0, 256, recording.n_frames)
    recording.frames[:, :, :16] = left[:, None, None, None]
    recording.frames[:, :, 16:] = right[:, None, None, None]
    recording.steering_rad[:] = 0.3 * (left - right) / 255
    return recording


@pytest.fixture
def task(recording_factory):
    return SimpleNamespace(train=_left_right_task(recording_factory, 6, seed=0),
                           val=_left_right_task(recording_factory, 2, seed=1))


def _state(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


# ------------------------------------------------------------------------------ learning


def test_training_is_deterministic_for_a_fixed_seed(model_factory, task):
    """Two runs with the same seeds (init and TrainConfig.seed) end with bit-identical parameters."""
    config = TrainConfig(epochs=2, **FAST)
    first, second = model_factory("lttd"), model_factory("lttd")

    result_a = train_model(first, task.train, task.val, config, progress=False)
    result_b = train_model(second, task.train, task.val, config, progress=False)

    state_a, state_b = _state(first), _state(second)
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        assert torch.equal(state_a[key], state_b[key]), key
    strip = lambda history: [{k: v for k, v in e.items() if k != "seconds"} for e in history]  # noqa: E731
    assert strip(result_a.history) == strip(result_b.history)


def test_another_training_seed_gives_other_parameters(model_factory, task):
    first, second = model_factory("lttd"), model_factory("lttd")

    train_model(first, task.train, None, TrainConfig(epochs=1, seed=0, **FAST), progress=False)
    train_model(second, task.train, None, TrainConfig(epochs=1, seed=1, **FAST), progress=False)

    assert not torch.equal(first.fusion.cores, second.fusion.cores)


@pytest.mark.parametrize("name", ["lttd", "single_frame"])
def test_loss_decreases_on_a_learnable_task(model_factory, task, name):
    """Steering is a function of the image: training loss falls and validation beats a constant guess."""
    model = model_factory(name)
    config = TrainConfig(epochs=6, lr=3e-3, patience=10, **FAST)

    result = train_model(model, task.train, task.val, config, progress=False)

    losses = [entry["train_loss"] for entry in result.history]
    assert len(losses) == 6
    assert losses[-1] < 0.5 * losses[0]
    assert evaluate(model, task.val).rmse < 0.5 * float(np.std(task.val.steering_rad))


def test_training_sets_the_steering_statistics_from_the_training_split(model_factory, task):
    model = model_factory("single_frame")

    train_model(model, task.train, None, TrainConfig(epochs=1, **FAST), progress=False)

    assert model.steering_mean.item() == pytest.approx(float(np.mean(task.train.steering_rad)), abs=1e-6)
    assert model.steering_std.item() == pytest.approx(float(np.std(task.train.steering_rad)), rel=1e-5)


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
@pytest.mark.parametrize("schedule", SCHEDULES)
def test_every_optimizer_and_schedule_trains(model_factory, task, optimizer, schedule):
    model = model_factory("lttd")
    before = _state(model)
    logged = []

    result = train_model(model, task.train, task.val, TrainConfig(epochs=1, optimizer=optimizer, schedule=schedule,
                                                                  **FAST), progress=False, log=logged.append)

    assert logged == result.history and len(logged) == 1
    entry = logged[0]
    assert math.isfinite(entry["train_loss"]) and math.isfinite(entry["val_rmse"])
    assert entry["lr"] >= 0
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_closed_form_models_are_fitted_without_epochs(task):
    """The AR baseline is solved by least squares: one log entry, epoch 0, no training loss."""
    model = SteeringAutoregression(history_len=3)
    logged = []

    result = train_model(model, task.train, task.val, TrainConfig(), progress=False, log=logged.append)

    assert result.best_epoch == 0 and len(result.history) == 1 and logged == result.history
    assert math.isnan(result.history[0]["train_loss"]) and math.isfinite(result.history[0]["val_rmse"])


def test_steering_autoregression_recovers_known_coefficients(recording_factory):
    """On s_t = 0.8 s_{t-1} - 0.2 s_{t-2} + noise the fitted weights (oldest slot first) are [.., 0, -0.2, 0.8]."""
    rng = np.random.default_rng(0)
    n_episodes, length, noise = 4, 1500, 0.05
    steering = np.zeros((n_episodes, length))
    for e in range(n_episodes):
        for t in range(2, length):
            steering[e, t] = 0.8 * steering[e, t - 1] - 0.2 * steering[e, t - 2] + noise * rng.normal()
    recording = DrivingRecording(
        frames=np.zeros((n_episodes * length, 1, 1, 3), dtype=np.uint8),  # the AR never reads a frame
        steering_rad=steering.reshape(-1).astype(np.float32),
        episode=np.repeat(np.arange(n_episodes), length),
    )
    model = SteeringAutoregression(history_len=4)

    train_model(model, recording, None, TrainConfig(), progress=False)

    np.testing.assert_allclose(model.highway.weights.numpy(), [0.0, 0.0, -0.2, 0.8], atol=0.04)
    assert abs(model.highway.bias.item()) < 0.02
    assert evaluate(model, recording).rmse == pytest.approx(noise, rel=0.05)  # only the noise is left


# ------------------------------------------------------------------------------ early stopping


def _scripted_validation(monkeypatch, rmses: list[float]) -> list[dict[str, torch.Tensor]]:
    """Make the loop's validation return `rmses` in turn; returns the weights seen at each evaluation."""
    seen: list[dict[str, torch.Tensor]] = []

    def fake_evaluate(model, recording, **kwargs):
        seen.append(_state(model))
        return SimpleNamespace(rmse=rmses[len(seen) - 1])

    monkeypatch.setattr(loop, "evaluate", fake_evaluate)
    return seen


def test_early_stopping_restores_the_best_epochs_weights(model_factory, task, monkeypatch):
    seen = _scripted_validation(monkeypatch, [0.5, 0.3, 0.4, 0.45, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1])
    model = model_factory("lttd")

    config = TrainConfig(epochs=10, patience=2, history_rollout_fraction=0.0, **FAST)
    result = train_model(model, task.train, task.val, config, progress=False)

    assert result.best_epoch == 2
    assert len(result.history) < 10  # it stopped early
    assert [entry["val_rmse"] for entry in result.history] == [0.5, 0.3, 0.4, 0.45, 0.6][: len(result.history)]
    final = _state(model)
    assert not all(torch.equal(final[k], seen[-1][k]) for k in final)  # not the last epoch's weights ...
    for key in final:
        assert torch.equal(final[key], seen[1][key]), key  # ... but the best (second) epoch's


@pytest.mark.parametrize("patience", [1, 2])
def test_early_stopping_stops_after_patience_stale_epochs(model_factory, task, monkeypatch, patience):
    """Best at epoch 2, then no improvement: training ends after exactly `patience` stale epochs."""
    _scripted_validation(monkeypatch, [0.5, 0.3, 0.4, 0.45, 0.6, 0.7, 0.8, 0.9])
    model = model_factory("single_frame")

    result = train_model(model, task.train, task.val, TrainConfig(epochs=8, patience=patience, **FAST),
                         progress=False)

    assert len(result.history) == 2 + patience


def test_an_improvement_resets_the_patience(model_factory, task, monkeypatch):
    """Stale, then better: the count starts again, so training reaches the later best epoch."""
    _scripted_validation(monkeypatch, [0.5, 0.6, 0.4, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9])
    model = model_factory("single_frame")

    result = train_model(model, task.train, task.val, TrainConfig(epochs=10, patience=2, **FAST), progress=False)

    assert result.best_epoch == 3 and len(result.history) == 5


def test_without_validation_every_epoch_runs_and_the_last_is_kept(model_factory, task):
    model = model_factory("single_frame")

    result = train_model(model, task.train, None, TrainConfig(epochs=3, patience=0, **FAST), progress=False)

    assert len(result.history) == 3 and result.best_epoch == 3


# ------------------------------------------------------------------------------ learning rate schedule


def test_warmup_rises_linearly_to_the_base_rate():
    config = TrainConfig(schedule="constant", warmup_steps=4)

    factors = [learning_rate_factor(config, step, 100) for step in range(6)]

    assert factors == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0])


def test_cosine_starts_at_one_halves_midway_and_ends_near_zero():
    config = TrainConfig(schedule="cosine", warmup_steps=0)
    total = 200

    factors = [learning_rate_factor(config, step, total) for step in range(total)]

    assert factors[0] == pytest.approx(1.0)
    assert factors[total // 2] == pytest.approx(0.5)
    assert 0 < factors[-1] < 1e-3
    assert all(a >= b for a, b in zip(factors, factors[1:]))


def test_warmup_multiplies_the_cosine():
    config = TrainConfig(schedule="cosine", warmup_steps=10)
    plain = TrainConfig(schedule="cosine", warmup_steps=0)

    assert learning_rate_factor(config, 4, 100) == pytest.approx(0.5 * learning_rate_factor(plain, 4, 100))


def test_step_schedule_drops_tenfold_at_two_thirds():
    config = TrainConfig(schedule="step", warmup_steps=0)

    assert learning_rate_factor(config, 65, 99) == 1.0
    assert learning_rate_factor(config, 66, 99) == pytest.approx(0.1)
    assert learning_rate_factor(config, 98, 99) == pytest.approx(0.1)


def test_the_schedule_horizon_is_the_number_of_steps_taken(model_factory, task, monkeypatch):
    """The cosine reaches 0 at the last step actually taken, never earlier: no step trains at lr 0."""
    calls = []

    def spy(config, step, total_steps):
        calls.append((step, total_steps))
        return learning_rate_factor(config, step, total_steps)

    monkeypatch.setattr(loop, "learning_rate_factor", spy)
    config = TrainConfig(epochs=2, schedule="cosine", runs_per_batch=1, targets_per_run=8, warmup_steps=0)

    train_model(model_factory("single_frame"), task.train, None, config, progress=False)

    steps, totals = zip(*calls)
    assert list(steps) == list(range(len(calls)))
    assert len(calls) == totals[0]
    assert all(learning_rate_factor(config, s, t) > 0 for s, t in calls)


# ------------------------------------------------------------------------------ evaluation


def _constant_model(value: float) -> SteeringAutoregression:
    """A model that predicts `value` radians for every frame (AR with zero weights, bias = value)."""
    model = SteeringAutoregression(history_len=2)
    with torch.no_grad():
        model.highway.bias.fill_(value)
    return model


def test_evaluate_pools_errors_over_all_samples(recording_factory):
    """RMSE = sqrt(mean squared error over every frame), MAE = mean |error|, by hand."""
    recording = recording_factory([5, 3, 9], seed=4)
    model = _constant_model(0.05)

    result = evaluate(model, recording)

    errors = 0.05 - recording.steering_rad.astype(np.float64)
    assert result.n_samples == recording.n_frames == 17
    np.testing.assert_allclose(result.predictions_rad, 0.05, rtol=1e-6)
    assert result.rmse == pytest.approx(math.sqrt(np.mean(errors**2)), rel=1e-6)
    assert result.mae == pytest.approx(np.mean(np.abs(errors)), rel=1e-6)
    assert result.as_dict("test_") == {"test_rmse": result.rmse, "test_mae": result.mae, "test_n_samples": 17}


def test_pooled_rmse_is_not_the_mean_of_per_batch_rmses(recording_factory):
    """Errors 0,0,0,0 in one episode and 1,1 in the other: pooled sqrt(2/6) = 0.577, per-batch mean 0.5."""
    recording = recording_factory([4, 2])
    recording.steering_rad[:] = [0.1, 0.1, 0.1, 0.1, 1.1, 1.1]
    model = _constant_model(0.1)

    result = evaluate(model, recording)

    per_batch = [pooled_errors(result.predictions_rad[a:b], recording.steering_rad[a:b])[0]
                 for a, b in recording.episode_bounds()]
    assert per_batch == pytest.approx([0.0, 1.0], abs=1e-6)
    assert result.rmse == pytest.approx(math.sqrt(2 / 6), rel=1e-6)
    assert result.rmse != pytest.approx(np.mean(per_batch), rel=1e-3)


@pytest.mark.parametrize("name", ["lttd", "steering_ar"])
def test_closed_loop_differs_from_ground_truth_for_a_model_reading_steering(model_factory, tiny_recording, name):
    model = model_factory(name)

    measured = evaluate(model, tiny_recording, history_mode="ground_truth")
    own = evaluate(model, tiny_recording, history_mode="closed_loop")

    assert own.history_mode == "closed_loop" and measured.history_mode == "ground_truth"
    assert not np.allclose(measured.predictions_rad, own.predictions_rad, atol=1e-5)
    # the first frame of each episode has no history either way
    firsts = [a for a, _ in tiny_recording.episode_bounds()]
    np.testing.assert_allclose(measured.predictions_rad[firsts], own.predictions_rad[firsts], rtol=1e-5, atol=1e-6)


def test_closed_loop_is_identical_for_the_single_frame_model(model_factory, tiny_recording):
    model = model_factory("single_frame")

    measured = predict(model, tiny_recording, history_mode="ground_truth")
    own = predict(model, tiny_recording, history_mode="closed_loop")

    np.testing.assert_array_equal(measured, own)


def test_predict_rejects_an_unknown_history_mode(model_factory, tiny_recording):
    with pytest.raises(ValueError, match="history_mode"):
        predict(model_factory("single_frame"), tiny_recording, history_mode="teacher")


# ------------------------------------------------------------------------------ own-prediction rollouts


def test_a_fraction_of_training_runs_is_rolled_out_and_evaluation_never_is(recording_factory):
    from ltfed.data.windows import load_runs, tile_runs

    recording = recording_factory([24] * 50, seed=3)
    config = TrainConfig(runs_per_batch=200, targets_per_run=8, history_rollout_fraction=0.25)
    runs = tile_runs(recording, targets_per_run=8)

    batch = next(loop.sample_batches(recording, runs, config, 3, np.random.default_rng(0), with_images=False))

    assert batch.rollout.dtype == torch.bool and 0.15 < batch.rollout.float().mean() < 0.35
    assert load_runs(recording, runs, history_len=3, targets_per_run=8, with_images=False).rollout is None
    off = TrainConfig(runs_per_batch=200, targets_per_run=8, history_rollout_fraction=0.0)
    plain = next(loop.sample_batches(recording, runs, off, 3, np.random.default_rng(0), with_images=False))
    assert plain.rollout is None  # off: no rollout, and no draw from the rng
    assert TrainConfig().history_rollout_fraction == 0.0 and TrainConfig().history_rollout_start == "cold"


def test_a_history_shift_moves_what_a_model_reads_as_history_in_steering_stds(model_factory, task):
    from ltfed.data.windows import load_runs, tile_runs

    model = model_factory("steering_ar")
    batch = load_runs(task.train, tile_runs(task.train, targets_per_run=8)[:5], history_len=3, targets_per_run=8,
                      with_images=False)

    moved = (model.forward_tokens(None, batch.steering_rad, batch.valid,
                                  history_shift=torch.full_like(batch.steering_rad, 0.5))
             - model.forward_tokens(None, batch.steering_rad, batch.valid))

    # the AR is linear: shifting every real history slot by 0.5 std moves its output by 0.5 std x Σ weights
    full = batch.valid[:, :3].all(dim=1)  # runs whose first target has a whole history
    expected = 0.5 * model.steering_std * model.highway.weights.sum()
    torch.testing.assert_close(moved[full, 0], expected.expand(int(full.sum())), rtol=1e-5, atol=1e-6)


def test_a_cold_rollout_starts_with_no_history_whatever_was_recorded_before_it(model_factory, task):
    from ltfed.data.windows import load_runs, tile_runs

    model = model_factory("lttd")
    runs = tile_runs(task.train, targets_per_run=8)
    runs = runs[runs[:, 0] - runs[:, 1] >= model.history_len][:4]  # runs with a whole recorded history before them
    config = TrainConfig(runs_per_batch=4, targets_per_run=8, history_rollout_fraction=1.0,
                         history_rollout_start="cold", augment_flip=False, augment_shift_px=0)
    batch = next(loop.sample_batches(task.train, runs, config, model.history_len, np.random.default_rng(0),
                                     with_images=True))
    altered = load_runs(task.train, runs, history_len=model.history_len, targets_per_run=8, with_images=True)
    altered.steering_rad[:, :model.history_len] += 0.3  # another recorded past
    altered.images[:, :model.history_len] = 1.0 - altered.images[:, :model.history_len]
    altered.rollout = torch.ones(4, dtype=torch.bool)
    altered.start_cold(altered.rollout)

    assert not batch.valid[:, :model.history_len].any() and batch.valid[:, model.history_len:].all()
    torch.testing.assert_close(model.forward_batch(batch), model.forward_batch(altered))
    with pytest.raises(ConfigError, match="train.history_rollout_start"):
        TrainConfig(history_rollout_start="warm")


@pytest.mark.parametrize("name", ["lttd", "single_frame"])
def test_with_closed_loop_training_validation_scores_the_mix_it_trains_on(model_factory, task, name):
    model = model_factory(name)
    plain = loop.validation_scores(model, task.val, TrainConfig(history_rollout_fraction=0.0))
    mixed = loop.validation_scores(model, task.val, TrainConfig(history_rollout_fraction=0.25))

    gt = evaluate(model, task.val).rmse
    assert plain == {"val_rmse": gt, "val_score": gt}
    if not model.uses_history_steering:  # closed loop is ground truth for it: nothing to mix
        assert mixed == plain
        return
    closed = evaluate(model, task.val, history_mode="closed_loop").rmse
    assert mixed["val_closed_loop_rmse"] == closed != gt
    assert mixed["val_score"] == pytest.approx(math.sqrt(0.75 * gt**2 + 0.25 * closed**2))


def test_early_stopping_and_selection_follow_the_validation_score(model_factory, task):
    model = model_factory("lttd")
    config = TrainConfig(epochs=3, patience=5, runs_per_batch=4, targets_per_run=8, history_rollout_fraction=0.5)

    result = train_model(model, task.train, task.val, config, progress=False)

    best = min(result.history, key=lambda entry: entry["val_score"])
    assert result.best_epoch == best["epoch"]
    assert all("val_closed_loop_rmse" in entry for entry in result.history)


def test_best_drive_keeps_the_epoch_that_drives_best_breaking_ties_by_the_validation_score(model_factory, task,
                                                                                              monkeypatch):
    seen = _scripted_validation(monkeypatch, [0.1, 0.5, 0.4, 0.2, 0.3])
    drives = iter([4.0, 0.0, 0.0, 1.0, 0.0])  # interventions per km of epochs 1..5
    model = model_factory("lttd")
    config = TrainConfig(epochs=5, patience=5, model_selection="best_drive", **FAST)

    result = train_model(model, task.train, task.val, config, progress=False, drive_score=lambda m: next(drives))

    # epoch 1 has the lowest RMSE but drives worst; of the epochs that never leave the lane, 5 has the lowest RMSE
    assert result.best_epoch == 5
    assert [e["val_drive_interventions_per_km"] for e in result.history] == [4.0, 0.0, 0.0, 1.0, 0.0]
    final = _state(model)
    assert all(torch.equal(final[k], seen[4][k]) for k in final)


def test_best_drive_without_a_world_to_drive_in_is_refused(model_factory, task):
    with pytest.raises(ConfigError, match="train.model_selection = best_drive"):
        train_model(model_factory("lttd"), task.train, task.val, TrainConfig(model_selection="best_drive"),
                    progress=False)
    with pytest.raises(ConfigError, match="train.model_selection"):
        TrainConfig(model_selection="fastest")


def test_per_frame_weights_make_the_loss_their_weighted_mean(model_factory, recording_factory):
    from ltfed.data.recording import DrivingRecording
    from ltfed.data.windows import WEIGHT, load_runs, tile_runs

    model = model_factory("lttd")
    plain = recording_factory([12, 10], seed=3)
    weights = np.where(np.arange(plain.n_frames) % 3 == 0, 0.0, 2.5).astype(np.float32)
    heavy = DrivingRecording(plain.frames, plain.steering_rad, plain.episode, plain.conditions,
                             extras={**plain.extras, WEIGHT: weights})
    runs = tile_runs(plain, targets_per_run=4)
    batch = load_runs(plain, runs, history_len=model.history_len, targets_per_run=4)
    weighted_batch = load_runs(heavy, runs, history_len=model.history_len, targets_per_run=4)

    with torch.no_grad():
        error = (model.standardise(model.forward_batch(batch)) - model.standardise(batch.targets)).pow(2)
        valid = batch.target_valid
        w = weighted_batch.weights[:, model.history_len:] * valid
        assert loop.masked_mse(model, batch).item() == pytest.approx((error * valid).sum().item() / valid.sum().item())
        assert loop.masked_mse(model, weighted_batch).item() == pytest.approx((error * w).sum().item() / w.sum().item())
        assert loop.masked_mse(model, weighted_batch).item() != pytest.approx(loop.masked_mse(model, batch).item())


def test_history_noise_perturbs_what_a_model_reads_but_not_what_it_is_trained_towards(recording_factory):
    from ltfed.data.windows import tile_runs

    recording = recording_factory([30, 25], seed=1)
    runs = tile_runs(recording, targets_per_run=4)
    plain = TrainConfig(runs_per_batch=len(runs), targets_per_run=4, augment_flip=False, augment_shift_px=0)
    noisy_config = TrainConfig(**{**plain.__dict__, "history_noise_rad": 0.05})

    clean = next(loop.sample_batches(recording, runs, plain, 3, np.random.default_rng(0), with_images=False))
    noisy = next(loop.sample_batches(recording, runs, noisy_config, 3, np.random.default_rng(0), with_images=False))

    assert torch.equal(noisy.targets, clean.targets)  # the labels stay clean
    moved = (noisy.steering_rad - clean.steering_rad)[clean.valid]
    assert 0.03 < float(moved.std()) < 0.07  # about N(0, 0.05²) per real position
    assert (noisy.steering_rad[~clean.valid] == 0).all()  # padding stays padding
    with pytest.raises(ConfigError, match="train.history_noise_rad"):
        TrainConfig(history_noise_rad=-0.01)


@pytest.mark.parametrize("name", ["lttd", "gru", "steering_ar"])
def test_a_dropped_history_run_predicts_every_target_as_an_episodes_first_frame(model_factory, task, name):
    from ltfed.data.windows import load_runs, tile_runs

    model = model_factory(name).eval()
    hist = model.history_len
    runs = tile_runs(task.train, targets_per_run=8)
    runs = runs[runs[:, 0] - runs[:, 1] >= hist][:3]  # runs with a whole recorded history before them
    config = TrainConfig(runs_per_batch=3, targets_per_run=8, history_dropout=1.0, augment_flip=False,
                         augment_shift_px=0)
    batch = next(loop.sample_batches(task.train, runs, config, hist, np.random.default_rng(0), with_images=True))
    assert batch.hidden.tolist() == [True] * 3
    with torch.no_grad():
        dropped = model.forward_batch(batch)
        seen = model.forward_batch(load_runs(task.train, runs, history_len=hist, targets_per_run=8,
                                             with_images=True))
        for t in range(hist, batch.valid.shape[1]):  # each target alone, with its history slots masked
            window = slice(t - hist, t + 1)
            valid = batch.valid[:, window].clone()
            valid[:, :hist] = False
            alone = model.forward_runs(batch.images[:, window] if model.uses_images else None,
                                       batch.steering_rad[:, window] * valid, valid)
            torch.testing.assert_close(dropped[:, t - hist], alone[:, 0], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(dropped, seen)  # the history mattered: dropping it changed the predictions


def test_history_dropout_hides_a_fraction_of_the_runs_and_draws_nothing_when_off(recording_factory):
    from ltfed.data.windows import tile_runs

    recording = recording_factory([24] * 50, seed=3)
    runs = tile_runs(recording, targets_per_run=8)
    half = TrainConfig(runs_per_batch=200, targets_per_run=8, history_dropout=0.5)
    batch = next(loop.sample_batches(recording, runs, half, 3, np.random.default_rng(0), with_images=False))
    assert batch.hidden.dtype == torch.bool and 0.4 < batch.hidden.float().mean() < 0.6
    off = TrainConfig(runs_per_batch=200, targets_per_run=8)
    assert next(loop.sample_batches(recording, runs, off, 3, np.random.default_rng(0), with_images=False)).hidden \
        is None
    with pytest.raises(ConfigError, match="train.history_dropout"):
        TrainConfig(history_dropout=1.5)


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_a_bad_rollout_fraction_is_refused_naming_the_field(value):
    from ltfed.errors import ConfigError

    with pytest.raises(ConfigError, match="train.history_rollout_fraction"):
        TrainConfig(history_rollout_fraction=value)


@pytest.mark.parametrize("name", ["lttd", "gru", "steering_ar"])
def test_a_rollout_from_an_episodes_first_frame_feeds_back_exactly_the_closed_loop_predictions(model_factory,
                                                                                              recording_factory, name):
    from ltfed.data.windows import load_runs, tile_runs

    model = model_factory(name)
    recording = recording_factory([10, 12], seed=5)
    runs = tile_runs(recording, targets_per_run=8)[[0, 2]]  # each starts at an episode's first frame
    batch = load_runs(recording, runs, history_len=model.history_len, targets_per_run=8,
                      with_images=model.uses_images)
    tokens = model.encode_runs(batch.images, batch.valid)

    own = model.rollout_history_shift(tokens, batch.steering_rad, batch.valid) + model.standardise(batch.steering_rad)

    closed_loop = torch.from_numpy(predict(model, recording, history_mode="closed_loop"))
    for row, (first, _, _) in enumerate(runs):
        expected = model.standardise(closed_loop[first:first + 8])
        torch.testing.assert_close(own[row, model.history_len:], expected, rtol=1e-4, atol=1e-5)


def test_rolled_out_runs_train_on_their_own_histories_the_others_on_the_recorded_ones(model_factory, task):
    from ltfed.data.windows import load_runs, tile_runs

    model = model_factory("lttd")
    batch = load_runs(task.train, tile_runs(task.train, targets_per_run=8)[:4], history_len=3, targets_per_run=8,
                      with_images=True)
    plain = model.forward_batch(batch)
    batch.rollout = torch.tensor([True, False, True, False])

    mixed = model.forward_batch(batch)

    torch.testing.assert_close(mixed[[1, 3]], plain[[1, 3]])
    assert not torch.allclose(mixed[[0, 2]], plain[[0, 2]])


def test_train_compile_sends_the_training_step_through_torch_compile(model_factory, task, monkeypatch):
    """runtime.compile reaches the step: the loss every step computes is `ltfed.devices.compiled(masked_mse, ...)`'s
    (compiling itself is tested on the batched engine, tests/federated/test_simulator.py: it takes a minute)."""
    asked, steps = [], []

    def fake_compiled(fn, mode, device, what):
        asked.append((fn, mode, what))
        return lambda *args: (steps.append(1), fn(*args))[1]

    monkeypatch.setattr(loop, "compiled", fake_compiled)
    train_model(model_factory("lttd"), task.train, None, TrainConfig(epochs=1, **FAST), progress=False,
                runtime=RuntimeConfig(compile="on"))

    assert asked == [(loop.masked_mse, "on", "the training step")] and len(steps) > 1


def test_recovery_views_shift_a_runs_frames_and_correct_its_labels(recording_factory):
    """PilotNet's synthetic views: a turned run's frames are all shifted by dx pixels and its targets labelled
    steering + rad_per_px * dx; the history angles stay as recorded; the other runs are untouched."""
    from dataclasses import replace

    from ltfed.data.windows import load_runs, tile_runs
    from ltfed.train.loop import RecoveryViewsConfig, TrainConfig, sample_batches

    recording = recording_factory([30, 30], seed=3)
    config = TrainConfig(runs_per_batch=8, targets_per_run=4, augment_flip=False, augment_shift_px=0,
                         recovery=RecoveryViewsConfig(shift_px=3, rad_per_px=-0.02, fraction=0.5, weight=0.5))
    runs = tile_runs(recording, targets_per_run=4)[:8]
    batch = next(sample_batches(recording, runs, config, 2, np.random.default_rng(0), with_images=True))
    plain = load_runs(recording, runs, history_len=2, targets_per_run=4)
    turned = (batch.weights[:, 0] == 0.5).numpy()
    assert 0 < turned.sum() < len(runs)
    correction = (batch.labels - plain.steering_rad)[:, 2:]
    for run in range(len(runs)):
        if not turned[run]:
            assert torch.equal(batch.images[run], plain.images[run]) and torch.allclose(correction[run], torch.zeros(4))
            continue
        dx = round(float(correction[run, 0]) / -0.02)
        assert 1 <= abs(dx) <= 3 and torch.allclose(correction[run], torch.full((4,), -0.02 * dx))
        shifted = torch.zeros_like(plain.images[run])
        if dx > 0:
            shifted[..., dx:] = plain.images[run][..., :-dx]
        else:
            shifted[..., :dx] = plain.images[run][..., -dx:]
        assert torch.equal(batch.images[run], shifted)
    assert torch.equal(batch.steering_rad, plain.steering_rad)  # the history reads the recorded angles
    off = next(sample_batches(recording, runs, replace(config, recovery=RecoveryViewsConfig()), 2,
                              np.random.default_rng(0), with_images=True))
    assert off.labels is None and off.weights is None


def test_the_recovery_correction_per_pixel_is_the_worlds_expert_turning_back():
    """The default rad_per_px is what the embedded world's expert commands when the view turns by a pixel: the
    frame rendered at a heading turned by d looks like the frame shifted by dx (the best subpixel match), and
    over several turns the command changes by rad_per_px per pixel of that shift (within 15 %)."""
    from ltfed.data.windows import _shift
    from ltfed.data.world import WorldConfig, episode_scene, pure_pursuit_command, render_view
    from ltfed.train.loop import RecoveryViewsConfig

    config = WorldConfig(n_episodes=4, frames_per_episode=10, camera_jitter_deg=0.0, sensor_noise_levels=0.0)
    scene = episode_scene(config, 3)
    s, e = 20.0, -0.5 * config.lane_width_m
    base = torch.from_numpy(render_view(scene, s, e, 0.0, config).astype(np.float32)).permute(2, 0, 1)
    shifts, changes = [], []
    for turn in (-0.12, -0.08, -0.04, 0.04, 0.08, 0.12):
        view = render_view(scene, s, e, turn, config).astype(np.float32)
        error = np.array([float(np.abs(_shift(base, 0, dx).permute(1, 2, 0).numpy() - view)[16:, 12:-12].mean())
                          for dx in range(-12, 13)])
        k = int(np.argmin(error))
        a, b, c = error[k - 1], error[k], error[k + 1]
        shifts.append(k - 12 + 0.5 * (a - c) / (a - 2 * b + c))  # the parabola through the best three
        changes.append(pure_pursuit_command(scene.road, s, e, turn, config)
                       - pure_pursuit_command(scene.road, s, e, 0.0, config))
    per_px = np.polyfit(shifts, changes, 1)[0]
    assert per_px == pytest.approx(RecoveryViewsConfig().rad_per_px, rel=0.15)
