"""The reference federated simulator: SFL and DFL rounds over per-silo models."""

import numpy as np
import pytest
import torch

from ltfed.config import load_config
from ltfed.data.recording import DrivingRecording
from ltfed.devices import RuntimeConfig
from ltfed.errors import ConfigError
from ltfed.federated.config import AvailabilityConfig, CostConfig, FederationConfig, MonitorConfig, SFLConfig
from ltfed.federated.cycle_time import Stragglers
from ltfed.federated.rounds import Mixing
from ltfed.federated.silo import federation_steering_statistics
from ltfed.federated.simulator import run_federation
from ltfed.models import ModelConfig, build
from ltfed.models.backbones import BackboneConfig
from ltfed.models.lttd import LTTDConfig
from ltfed.train.loop import TrainConfig

TINY = ModelConfig(
    name="lttd", history_len=3,
    backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=16, cnn_channels=(8, 8, 16, 16)),
    fusion=LTTDConfig(hidden_dim=32, slices=4, joint_dim=32, dropout=0.0),
)
TRAIN = TrainConfig(optimizer="adam", lr=3e-3, runs_per_batch=4, targets_per_run=8, augment_flip=False,
                    augment_shift_px=0, warmup_steps=0, schedule="constant")
EVERY_ROUND = MonitorConfig(checkpoint_every=1)  # a resumable state after every round


def brightness_world(n_silos: int, episodes: int = 2, frames: int = 30, seed: int = 0) -> list[DrivingRecording]:
    """Per silo, episodes whose steering is the left-minus-right brightness of the frame: learnable."""
    rng = np.random.default_rng(seed)
    silos = []
    for s in range(n_silos):
        n = episodes * frames
        left, right = rng.random(n), rng.random(n)
        images = np.zeros((n, 16, 32, 3), dtype=np.uint8)
        images[:, :, :16] = (left * 255).astype(np.uint8)[:, None, None, None]
        images[:, :, 16:] = (right * 255).astype(np.uint8)[:, None, None, None]
        silos.append(DrivingRecording(frames=images, steering_rad=(0.3 * (left - right)).astype(np.float32),
                                      episode=np.repeat(np.arange(episodes), frames), name=f"silo{s}"))
    return silos


def final_parameters(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_dfl_on_a_complete_overlay_with_uniform_weights_equals_sfl_fedavg():
    """Gossip with A = 11ᵀ/S is a server average: the two transports end with the same model."""
    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(TINY)
    fed = dict(rounds=2, local_steps=2)
    sfl = run_federation(build_copy(template), silos, None, FederationConfig(scenario="sfl", **fed), TRAIN,
                         progress=False)
    dfl = run_federation(build_copy(template), silos, None, FederationConfig(scenario="dfl", **fed), TRAIN,
                         mixing=Mixing(matrix=torch.full((3, 3), 1 / 3)), progress=False)
    for (name, a), b in zip(final_parameters(sfl).items(), final_parameters(dfl).values()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)


def build_copy(model):
    import copy

    return copy.deepcopy(model)


def test_federation_is_deterministic_and_learns():
    silos = brightness_world(3)
    logs = [[], []]
    models = []
    for run in range(2):
        torch.manual_seed(0)
        models.append(run_federation(build(TINY), silos[:2], silos[2], FederationConfig(scenario="dfl", rounds=12,
                                     local_steps=4), TRAIN,
                                     mixing=Mixing(matrix=torch.tensor([[0.5, 0.5], [0.5, 0.5]])),
                                     progress=False, log=logs[run].append))
    for a, b in zip(final_parameters(models[0]).values(), final_parameters(models[1]).values()):
        assert torch.equal(a, b)
    rmse = [entry["test_rmse"] for entry in logs[0]]
    assert rmse[-1] < 0.5 * rmse[0]
    assert all(entry["consensus_distance"] < 1e-10 for entry in logs[0])  # complete mixing: silos agree


def test_without_mixing_silos_drift_apart():
    silos = brightness_world(2)
    log = []
    torch.manual_seed(0)
    run_federation(build(TINY), silos, None, FederationConfig(scenario="dfl", rounds=2, local_steps=2), TRAIN,
                   mixing=Mixing(matrix=torch.eye(2)), progress=False, log=log.append)
    assert log[-1]["consensus_distance"] > 0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_silo_outside_the_round_has_no_influence(seed):
    """With participation 1/2 of 2 silos, changing the non-participant's frames changes nothing.

    (Its steering labels stay: the federation-wide steering statistics are shared by design.)"""
    silos = brightness_world(2)
    changed = DrivingRecording(frames=255 - silos[1].frames, steering_rad=silos[1].steering_rad,
                               episode=silos[1].episode, name="changed")
    results = []
    for second in (silos[1], changed):
        torch.manual_seed(0)
        results.append(run_federation(build(TINY), [silos[0], second], None,
                                      FederationConfig(scenario="sfl", rounds=1, local_steps=2, participation=0.5,
                                                       seed=seed), TRAIN, progress=False))
    # the round's single participant is drawn from the seed: silo 1's frames matter only if it is drawn
    picked = np.random.default_rng(seed).choice(2, size=1, replace=False)[0]
    same = all(torch.equal(a, b) for a, b in zip(final_parameters(results[0]).values(),
                                                  final_parameters(results[1]).values()))
    assert same == (picked == 0)


def test_fedprox_pulls_silos_towards_the_global_model():
    silos = brightness_world(2)
    distances = {}
    for mu in (0.0, 10.0):
        log = []
        torch.manual_seed(0)
        fedprox = SFLConfig(algorithm="fedprox", fedprox_mu=mu)
        run_federation(build(TINY), silos, None, FederationConfig(scenario="sfl", sfl=fedprox, rounds=1, local_steps=4),
                       TRAIN,
                       progress=False, log=log.append)
        distances[mu] = log[-1]["train_loss"]
    assert distances[0.0] != distances[10.0]


def test_shared_steering_statistics_are_those_of_the_union():
    silos = brightness_world(3)
    union = np.concatenate([s.steering_rad for s in silos]).astype(np.float64)
    mean, std = federation_steering_statistics(silos)
    assert mean == pytest.approx(union.mean()) and std == pytest.approx(union.std())


@pytest.mark.parametrize("field, value", [("scenario", "gossip"), ("sfl.algorithm", "scaffold"), ("rounds", -1),
                                          ("participation", 0.0), ("partition", "random")])
def test_bad_federation_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        load_config(FederationConfig, overrides=[f"{field}={value}"])


# The paper's layout without the highway: the engine tests below compare 4 optimisers x 3 scenarios at tight
# tolerances, and the library's default layout (one global image token, the steering history as one vector,
# the highway's output layer starting at zero) gives some attention weights near-zero gradients early on,
# which Adam's normalisation amplifies from float rounding (the engines sum in different orders) to 1e-5.
# The default layout's own engine equality: `test_batched_engine_equals_the_loop_with_rollouts`.
FROZEN = ModelConfig(
    name="lttd", history_len=3,
    backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=16, cnn_channels=(8, 8, 16, 16), frozen=True),
    fusion=LTTDConfig(hidden_dim=32, slices=4, joint_dim=32, dropout=0.0, highway="none", image_tokens="all",
                      steering_tokens="per_step"),
)


@pytest.mark.parametrize("optimizer, momentum", [("rmsprop", 0.0), ("adam", 0.0), ("sgd", 0.9), ("rmsprop", 0.5)])
@pytest.mark.parametrize("scenario, algorithm", [("dfl", "fedavg"), ("sfl", "fedavg"), ("sfl", "fedprox")])
def test_batched_engine_equals_the_reference_loop(scenario, algorithm, optimizer, momentum):
    """All silos in one vmapped pass with stacked optimisers = one module and torch.optim per silo."""
    from dataclasses import replace

    from ltfed.data.features import encode_recording

    silos = brightness_world(4)
    torch.manual_seed(0)
    template = build(FROZEN)
    features = [encode_recording(template, s) for s in silos]
    ring = torch.tensor([[0.5, 0, 0, 0.5], [0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0.5, 0.5]])
    lr = 0.05 if optimizer == "sgd" else TRAIN.lr
    train = replace(TRAIN, optimizer=optimizer, momentum=momentum, lr=lr,
                    grad_clip=0.05)  # small: clipping is exercised
    finals = {}
    for engine in ("loop", "batched"):
        fed = FederationConfig(scenario=scenario, sfl=SFLConfig(algorithm=algorithm, fedprox_mu=0.5), rounds=3,
                               local_steps=2, engine=engine, participation=0.75)
        finals[engine] = final_parameters(run_federation(build_copy(template), silos, None, fed, train,
                                                         mixing=Mixing(matrix=ring), features=features, progress=False))
    # atol: the engines sum in different orders, and RMSprop's normalisation amplifies that rounding: the largest
    # difference measured is 2.6e-5 with the lag embedding before the activation and 3.8e-5 after it (the
    # default since it projects each frame once, in other sums), 6.5e-5 (one element of 1024, in
    # joint_proj.frames.weight) since the lag rows go through the frames' product with the frames, where the
    # median parameter moves by 9e-4 and 3e-3 in these 6 steps (sfl fedprox, rmsprop 0.5): a wrong update
    # would differ by about that much, 30x the tolerance
    for name in finals["loop"]:
        torch.testing.assert_close(finals["batched"][name], finals["loop"][name], rtol=1e-4, atol=1e-4, msg=name)
    initial = final_parameters(template)
    moved = [k for k, p in template.named_parameters() if p.requires_grad
             and not torch.allclose(finals["batched"][k], initial[k])]
    assert len(moved) == sum(p.requires_grad for p in template.parameters())  # every trainable tensor trained


@pytest.mark.parametrize("highway, start", [("none", "recorded"), ("ar", "recorded"), ("ar", "cold")])
def test_batched_engine_equals_the_loop_with_rollouts(highway, start):
    """Closed-loop training (own-prediction rollouts) and the highway run under vmap exactly as in the loop."""
    from dataclasses import replace

    from ltfed.data.features import encode_recording

    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(replace(FROZEN, fusion=replace(FROZEN.fusion, highway=highway, image_tokens="global",
                                                    steering_tokens="vector",  # the library's layout
                                                    history_provenance=start == "cold")))  # the recipe
    features = [encode_recording(template, s) for s in silos]
    train = replace(TRAIN, history_rollout_fraction=0.5, history_rollout_start=start)
    finals = {}
    for engine in ("loop", "batched"):
        fed = FederationConfig(scenario="sfl", rounds=3, local_steps=2, engine=engine)
        finals[engine] = final_parameters(run_federation(build_copy(template), silos, None, fed, train,
                                                         features=features, progress=False))
    for name in finals["loop"]:
        torch.testing.assert_close(finals["batched"][name], finals["loop"][name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize("history", [{}, {"history_noise_rad": 0.05}, {"history_dropout": 0.5}])
def test_batched_engine_equals_the_loop_with_per_frame_labels_provenance_and_weights(history):
    """DAgger's aggregate (a label, a provenance bit and a loss weight per frame) trains under vmap as in the loop,
    also where only some silos carry them, with noise on the history (whose targets stay clean) and with runs that
    read no history (history dropout)."""
    from dataclasses import replace

    from ltfed.data.features import encode_recording
    from ltfed.data.windows import LABEL, OWN_STEERING, WEIGHT

    silos = brightness_world(3)
    rng = np.random.default_rng(4)
    for s in silos[:2]:  # the third silo carries none: its batches stand for label = steering, own = 0, weight 1
        s.extras.update({LABEL: s.steering_rad + rng.normal(0, 0.05, s.n_frames).astype(np.float32),
                         OWN_STEERING: rng.random(s.n_frames) < 0.5,
                         WEIGHT: rng.uniform(0.2, 1.0, s.n_frames).astype(np.float32)})
    torch.manual_seed(0)
    template = build(replace(FROZEN, fusion=replace(FROZEN.fusion, history_provenance=True)))
    features = [encode_recording(template, s) for s in silos]
    train = replace(TRAIN, **history)
    finals = {}
    for engine in ("loop", "batched"):
        fed = FederationConfig(scenario="dfl", rounds=3, local_steps=2, engine=engine)
        finals[engine] = final_parameters(run_federation(build_copy(template), silos, None, fed, train,
                                                         mixing=Mixing(matrix=torch.full((3, 3), 1 / 3)),
                                                         features=features, progress=False))
    for name in finals["loop"]:
        torch.testing.assert_close(finals["batched"][name], finals["loop"][name], rtol=1e-4, atol=1e-5, msg=name)
    plain = final_parameters(run_federation(build_copy(template), [replace(s, extras={}) for s in silos], None,
                                            FederationConfig(scenario="dfl", rounds=3, local_steps=2, engine="batched"),
                                            train, mixing=Mixing(matrix=torch.full((3, 3), 1 / 3)),
                                            features=features, progress=False))
    assert any(not torch.allclose(plain[k], finals["batched"][k]) for k in plain)  # the extras change training


def test_batched_engine_refuses_a_trainable_backbone():
    silos = brightness_world(2)
    with pytest.raises(ConfigError, match="frozen"):
        run_federation(build(TINY), silos, None, FederationConfig(scenario="sfl", rounds=1, engine="batched"), TRAIN,
                       progress=False)


class Killed(Exception):
    pass


@pytest.mark.parametrize("engine, scenario", [("loop", "dfl"), ("loop", "sfl"), ("batched", "dfl")])
def test_a_killed_run_resumes_to_exactly_the_uninterrupted_parameters(tmp_path, engine, scenario):
    """Kill after round 3 (state saved at round 2), resume: the final parameters are bit-identical."""
    from ltfed.data.features import encode_recording

    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(FROZEN if engine == "batched" else replace_dropout(TINY))
    features = [encode_recording(template, s) for s in silos] if engine == "batched" else None
    fed = FederationConfig(scenario=scenario, rounds=5, local_steps=2, engine=engine, participation=0.67,
                           monitor=MonitorConfig(checkpoint_every=2))
    ring = torch.tensor([[0.5, 0, 0.5], [0.5, 0.5, 0], [0, 0.5, 0.5]])
    uninterrupted, resumed, rounds = kill_after_round_3_and_resume(tmp_path, template, silos, fed, ring, features)
    assert rounds == [3, 4, 5]
    for name in uninterrupted:
        assert torch.equal(resumed[name], uninterrupted[name]), name


def kill_after_round_3_and_resume(tmp_path, template, silos, fed, ring, features):
    """(the final parameters of an uninterrupted run, of a run killed after round 3 and resumed, the rounds
    the resumed run logged)."""

    def run(state_path, log=None, resume=False):
        return run_federation(build_copy(template), silos, None, fed, TRAIN, mixing=Mixing(matrix=ring),
                              features=features, progress=False, log=log, state_path=state_path, resume=resume)

    uninterrupted = final_parameters(run(tmp_path / "a.safetensors"))

    def kill_after_round_3(entry):
        if entry["round"] == 3:
            raise Killed

    with pytest.raises(Killed):
        run(tmp_path / "b.safetensors", log=kill_after_round_3)
    rounds = []
    resumed = final_parameters(run(tmp_path / "b.safetensors", log=lambda e: rounds.append(e["round"]), resume=True))
    return uninterrupted, resumed, rounds


def replace_dropout(config):
    from dataclasses import replace

    return replace(config, fusion=replace(config.fusion, dropout=0.1))  # dropout: the torch rng is restored too


def test_resuming_with_a_different_config_is_refused(tmp_path):
    silos = brightness_world(2)
    torch.manual_seed(0)
    path = tmp_path / "state.safetensors"
    run_federation(build(TINY), silos, None, FederationConfig(scenario="sfl", rounds=2, monitor=EVERY_ROUND), TRAIN,
                   progress=False, state_path=path)
    from ltfed.errors import CheckpointError

    with pytest.raises(CheckpointError, match="local_steps"):
        run_federation(build(TINY), silos, None, FederationConfig(scenario="sfl", rounds=3, local_steps=7,
                                                                  monitor=EVERY_ROUND), TRAIN,
                       progress=False, state_path=path, resume=True)


def test_a_damaged_federation_state_is_refused_in_one_error_naming_it(tmp_path):
    from safetensors.torch import load_file, save_file

    from ltfed.errors import CheckpointError

    silos = brightness_world(2)
    torch.manual_seed(0)
    path = tmp_path / "state.safetensors"
    fed = FederationConfig(scenario="sfl", rounds=2, monitor=EVERY_ROUND)
    run_federation(build(TINY), silos, None, fed, TRAIN, progress=False, state_path=path)
    from safetensors import safe_open

    with safe_open(str(path), "pt") as handle:
        metadata = handle.metadata()
    tensors = {k: (v.fill_(float("nan")) if v.is_floating_point() else v) for k, v in load_file(str(path)).items()}
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(CheckpointError, match=r"state\.safetensors: .*NaN or infinite"):
        run_federation(build(TINY), silos, None, replace_rounds(fed, 3), TRAIN, progress=False, state_path=path,
                       resume=True)


def replace_rounds(fed, rounds):
    from dataclasses import replace

    return replace(fed, rounds=rounds)


def test_batched_engine_gives_the_same_result_whatever_its_pass_size(monkeypatch):
    """Silos are processed SILOS_PER_PASS at a time; splitting 4 silos into passes of 3 + 1 changes nothing."""
    import ltfed.federated.engines as engines
    from ltfed.data.features import encode_recording

    silos = brightness_world(4)
    torch.manual_seed(0)
    template = build(FROZEN)
    features = [encode_recording(template, s) for s in silos]
    fed = FederationConfig(scenario="sfl", rounds=2, local_steps=2, engine="batched")
    results = []
    for per_pass in (64, 3):
        monkeypatch.setattr(engines, "SILOS_PER_PASS", per_pass)
        results.append(final_parameters(run_federation(build_copy(template), silos, None, fed, TRAIN,
                                                       features=features, progress=False)))
    for name in results[0]:
        torch.testing.assert_close(results[1][name], results[0][name], rtol=1e-5, atol=1e-6, msg=name)


def test_silo_training_takes_a_share_of_the_batch_and_a_sqrt_scaled_lr_for_adaptive_optimisers():
    from ltfed.federated.silo import silo_train_config

    train = TrainConfig(runs_per_batch=16, lr=1e-3)
    silo = silo_train_config(train, FederationConfig(), n_silos=11)
    assert silo.runs_per_batch == 2  # ceil(16 / 11): the silos' batches together ~ the centralised batch
    assert silo.lr == pytest.approx(1e-3 * (16 / 2) ** 0.5)
    assert silo.epochs == train.epochs and silo.optimizer == train.optimizer  # the rest of the recipe is kept
    assert silo_train_config(train, FederationConfig(), n_silos=79).runs_per_batch == 1
    explicit = silo_train_config(train, FederationConfig(silo_runs_per_batch=4, lr_scaling="none"), n_silos=11)
    assert (explicit.runs_per_batch, explicit.lr) == (4, 1e-3)
    sgd = silo_train_config(TrainConfig(runs_per_batch=16, optimizer="sgd", lr=0.1), FederationConfig(), n_silos=8)
    assert (sgd.runs_per_batch, sgd.lr) == (2, 0.1)  # averaging already restores a linear optimiser's signal
    with pytest.raises(ConfigError, match="federation.lr_scaling"):
        FederationConfig(lr_scaling="linear")
    with pytest.raises(ConfigError, match="federation.silo_runs_per_batch"):
        FederationConfig(silo_runs_per_batch=-1)


def test_rounds_for_epochs_give_the_silos_together_the_centralised_data_budget():
    from ltfed.federated.silo import rounds_for_epochs

    def silo(episodes: int) -> DrivingRecording:
        n = episodes * 40
        return DrivingRecording(frames=np.zeros((n, 4, 4, 3), dtype=np.uint8), steering_rad=np.zeros(n, np.float32),
                                episode=np.repeat(np.arange(episodes), 40))

    silos = [silo(2), silo(4)]  # 6 episodes x 40 frames = 30 runs of 8 targets per epoch
    train = TrainConfig(epochs=3, runs_per_batch=2, targets_per_run=8)
    # 3 epochs x 30 runs / (2 silos x 2 runs per step) = 22.5 -> 23 steps per silo -> 12 rounds of 2 steps
    assert rounds_for_epochs(train, silos, local_steps=2) == 12
    assert rounds_for_epochs(train, silos, local_steps=1) == 23
    with pytest.raises(ConfigError, match="federation.rounds"):
        FederationConfig(rounds=-1)


# --------------------------------------------------------------------------- model selection


@pytest.mark.parametrize("selection", ["best_val", "last"])
def test_the_global_model_is_the_best_validation_round_or_the_last(selection):
    from ltfed.federated.rounds import BestRound
    from ltfed.train.evaluate import evaluate

    silos, validation = brightness_world(2), brightness_world(1, seed=5)[0]
    torch.manual_seed(0)
    fed = FederationConfig(scenario="sfl", rounds=6, local_steps=1,
                           monitor=MonitorConfig(eval_every=2, model_selection=selection))
    train = TrainConfig(optimizer="adam", lr=0.05, runs_per_batch=4, targets_per_run=8, augment_flip=False,
                        augment_shift_px=0, warmup_steps=0, schedule="constant",  # a noisy, large lr
                        history_rollout_fraction=0.5)  # closed-loop training: the score mixes both histories
    log, chosen = [], BestRound()

    model = run_federation(build(TINY), silos, None, fed, train, progress=False, log=log.append, validation=validation,
                           selection=chosen)

    scored = [(e["round"], e["val_score"], e["val_rmse"]) for e in log if "val_rmse" in e]
    assert [r for r, _, _ in scored] == [2, 4, 6]  # every eval_every rounds and the last
    final_rmse = evaluate(model, validation).rmse
    # the score mixes ground-truth and closed-loop validation RMSE as the training mixes its runs
    assert all(score != rmse for _, score, rmse in scored)
    if selection == "best_val":
        best_round, best_score, best_rmse = min(scored, key=lambda item: item[1])
        assert (chosen.round, chosen.val_rmse) == (best_round, pytest.approx(best_score))
        assert final_rmse == pytest.approx(best_rmse, rel=1e-6)
    else:
        assert chosen.state is None and final_rmse == pytest.approx(scored[-1][2], rel=1e-6)


def test_a_resumed_run_selects_the_same_round_as_an_uninterrupted_one(tmp_path):
    from ltfed.federated.rounds import BestRound

    silos, validation = brightness_world(2), brightness_world(1, seed=5)[0]
    torch.manual_seed(0)
    template = build(TINY)
    fed = FederationConfig(scenario="sfl", rounds=5, monitor=MonitorConfig(checkpoint_every=2))
    train = TrainConfig(optimizer="adam", lr=0.05, runs_per_batch=4, targets_per_run=8, augment_flip=False,
                        augment_shift_px=0, warmup_steps=0, schedule="constant")

    def run(path, log=None, resume=False):
        chosen = BestRound()
        model = run_federation(build_copy(template), silos, None, fed, train, progress=False, log=log,
                               state_path=path, resume=resume, validation=validation, selection=chosen)
        return final_parameters(model), chosen.round

    uninterrupted, round_a = run(tmp_path / "a.safetensors")

    def kill_after_round_3(entry):
        if entry["round"] == 3:
            raise Killed

    with pytest.raises(Killed):
        run(tmp_path / "b.safetensors", log=kill_after_round_3)
    resumed, round_b = run(tmp_path / "b.safetensors", resume=True)
    assert round_a == round_b
    for name in uninterrupted:
        assert torch.equal(resumed[name], uninterrupted[name]), name


def test_the_simulator_fits_the_highway_on_the_silos_summed_moments(recording_factory):
    from dataclasses import replace

    from ltfed.train.loop import fit_closed_form

    silos = brightness_world(3)
    config = replace(TINY, fusion=replace(TINY.fusion, highway="ar_fixed"))
    torch.manual_seed(0)
    model = run_federation(build(config), silos, None, FederationConfig(scenario="sfl", rounds=2), TRAIN,
                           progress=False)

    reference = build(config)
    reference.set_steering_statistics(*federation_steering_statistics(silos))
    fit_closed_form(reference, silos)
    torch.testing.assert_close(model.highway.weights, reference.highway.weights)
    torch.testing.assert_close(model.highway.bias, reference.highway.bias)


# --- silos that drop out and lag -----------------------------------------------------------------------

RING3 = torch.tensor([[0.5, 0, 0.5], [0.5, 0.5, 0], [0, 0.5, 0.5]])


@pytest.mark.parametrize("scenario", ["dfl", "sfl"])
def test_every_silo_always_up_ends_bit_identical_to_a_run_without_availability(tmp_path, scenario):
    """An all-ones trace, and a deadline every silo meets, go through the availability code paths
    (present sets, the masked consensus matrix, masked engine steps) and change no bit."""
    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(replace_dropout(TINY))
    trace = tmp_path / "up.csv"
    trace.write_text("1,1,1\n")
    timed = Stragglers(step_ms=np.full(3, 5.0), link_ms=np.ones(3), local_steps=2, deadline_ms=1e6, spread=0.3)
    runs = {}
    for name, availability, stragglers in [("plain", AvailabilityConfig(), None),
                                           ("trace", AvailabilityConfig(trace=str(trace)), None),
                                           ("deadline", AvailabilityConfig(deadline_ms=1e6), timed)]:
        fed = FederationConfig(scenario=scenario, rounds=3, local_steps=2, availability=availability,
                               cost=CostConfig(compute_ms=5.0))
        log = []
        runs[name] = final_parameters(run_federation(build_copy(template), silos, None, fed, TRAIN,
                                                     mixing=Mixing(matrix=RING3), progress=False, log=log.append,
                                                     stragglers=stragglers))
        assert "present" not in log[0] if name == "plain" else log[0]["present"] == 3
    for name in ("trace", "deadline"):
        assert all(torch.equal(runs[name][k], runs["plain"][k]) for k in runs["plain"]), name


@pytest.mark.parametrize("scenario", ["dfl", "sfl"])
def test_a_round_nobody_takes_part_in_leaves_every_model_as_it_was(tmp_path, scenario):
    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(TINY)
    trace = tmp_path / "down.csv"
    trace.write_text("0,0,0\n0,0,0\n1,1,1\n")  # a trace where nobody ever is up is refused
    fed = FederationConfig(scenario=scenario, rounds=2, local_steps=2,
                           availability=AvailabilityConfig(trace=str(trace)))
    log = []
    final = final_parameters(run_federation(template, silos, None, fed, TRAIN, mixing=Mixing(matrix=RING3),
                                            progress=False, log=log.append))
    start = final_parameters(template)  # the initial model (steering statistics, the highway's fit) every silo held
    for k in start:  # the global model is the silos' average: (θ + θ + θ)/3 is θ up to float rounding
        torch.testing.assert_close(final[k], start[k], rtol=1e-6, atol=1e-7, msg=k)
    assert [e["present"] for e in log] == [0, 0]


@pytest.mark.parametrize("engine", ["loop", "batched"])
def test_an_absent_silo_neither_trains_nor_draws_a_batch(engine):
    from ltfed.data.features import encode_recording
    from ltfed.federated.engines import ENGINES
    from ltfed.federated.silo import silo_stream

    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(FROZEN)
    features = [encode_recording(template, s) for s in silos]
    streams = [silo_stream(s, TRAIN, template, 0, i, features[i]) for i, s in enumerate(silos)]
    runner = ENGINES[engine](template, streams, TRAIN)
    runner.local_steps(1, TRAIN.lr, None)  # every silo has optimiser state
    before, optimiser = runner.stacked_state(), runner.optimizer_state()
    before = {k: v.clone() for k, v in before.items()}
    stream_state = streams[1].state()
    losses = runner.local_steps(2, TRAIN.lr, None, torch.tensor([True, False, True]))
    after, optimiser_after = runner.stacked_state(), runner.optimizer_state()
    assert np.isnan(losses[1]) and not np.isnan(losses[0]) and not np.isnan(losses[2])
    trained = [k for k, v in template.named_parameters() if v.requires_grad]
    assert all(torch.equal(after[k][1], before[k][1]) for k in before)
    assert any(not torch.equal(after[k][0], before[k][0]) for k in trained)
    assert streams[1].state()[1].tolist() == stream_state[1].tolist()
    assert streams[1].state()[0] == stream_state[0]
    if engine == "batched":
        assert all(torch.equal(optimiser_after[k][1], optimiser[k][1]) for k in optimiser if optimiser[k].dim())
    else:
        assert all(torch.equal(optimiser_after[k], optimiser[k]) for k in optimiser if k.startswith("silo1/"))


@pytest.mark.parametrize("optimizer, momentum", [("rmsprop", 0.0), ("adam", 0.0), ("sgd", 0.9)])
@pytest.mark.parametrize("scenario", ["dfl", "sfl"])
def test_batched_engine_equals_the_loop_with_silos_absent(scenario, optimizer, momentum):
    from dataclasses import replace

    from ltfed.data.features import encode_recording

    silos = brightness_world(4)
    torch.manual_seed(0)
    template = build(FROZEN)
    features = [encode_recording(template, s) for s in silos]
    ring = torch.tensor([[0.5, 0, 0, 0.5], [0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0.5, 0.5]])
    train = replace(TRAIN, optimizer=optimizer, momentum=momentum, lr=0.05 if optimizer == "sgd" else TRAIN.lr)
    finals, logs = {}, {}
    for engine in ("loop", "batched"):
        fed = FederationConfig(scenario=scenario, rounds=4, local_steps=2, engine=engine, seed=1,
                               availability=AvailabilityConfig(probability=0.5))
        logs[engine] = []
        finals[engine] = final_parameters(run_federation(build_copy(template), silos, None, fed, train,
                                                         mixing=Mixing(matrix=ring), features=features, progress=False,
                                                         log=logs[engine].append))
    present = [e["present"] for e in logs["loop"]]
    assert present == [e["present"] for e in logs["batched"]] and min(present) < 4  # seed 1: someone is absent
    for name in finals["loop"]:
        torch.testing.assert_close(finals["batched"][name], finals["loop"][name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize("engine, scenario", [("batched", "dfl"), ("loop", "sfl")])
def test_a_killed_run_with_absent_silos_resumes_to_exactly_the_uninterrupted_parameters(tmp_path, engine, scenario):
    from ltfed.data.features import encode_recording

    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(FROZEN if engine == "batched" else replace_dropout(TINY))
    features = [encode_recording(template, s) for s in silos] if engine == "batched" else None
    fed = FederationConfig(scenario=scenario, rounds=5, local_steps=2, engine=engine,
                           availability=AvailabilityConfig(probability=0.6), monitor=MonitorConfig(checkpoint_every=2))
    uninterrupted, resumed, _ = kill_after_round_3_and_resume(tmp_path, template, silos, fed, RING3, features)
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)


def test_a_state_saved_before_availability_existed_resumes_and_a_changed_availability_is_refused(tmp_path):
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    from ltfed.errors import CheckpointError

    silos = brightness_world(2)
    torch.manual_seed(0)
    path = tmp_path / "state.safetensors"
    fed = FederationConfig(scenario="sfl", rounds=2, monitor=EVERY_ROUND)
    run_federation(build(TINY), silos, None, fed, TRAIN, progress=False, state_path=path)
    with safe_open(str(path), framework="pt") as handle:
        meta, tensors = json.loads(handle.metadata()["ltfed"]), {k: handle.get_tensor(k) for k in handle.keys()}
    del meta["federation"]["availability"]  # as written before the section existed
    save_file(tensors, str(path), metadata={"ltfed": json.dumps(meta)})
    longer = FederationConfig(scenario="sfl", rounds=3, monitor=EVERY_ROUND)
    rounds = []
    run_federation(build(TINY), silos, None, longer, TRAIN, progress=False, state_path=path, resume=True,
                   log=lambda e: rounds.append(e["round"]))
    assert rounds == [3]
    dropping = FederationConfig(scenario="sfl", rounds=4, monitor=EVERY_ROUND,
                                availability=AvailabilityConfig(probability=0.5))
    with pytest.raises(CheckpointError, match="availability"):
        run_federation(build(TINY), silos, None, dropping, TRAIN, progress=False, state_path=path, resume=True)


def test_a_compiled_step_federates_as_the_eager_one(compile_without_codegen):
    """runtime.compile = on: the batched engine's vmapped gradients, compiled, give the eager run's parameters, to
    rounding (SGD: no normalisation to amplify it). Captured and differentiated as for inductor, run by torch's
    kernels (`compile_without_codegen`): inductor itself took 45 s here on a fresh machine."""
    from dataclasses import replace

    from torch._dynamo.utils import counters

    from ltfed.data.features import encode_recording

    silos = brightness_world(4)
    torch.manual_seed(0)
    template = build(FROZEN)
    features = [encode_recording(template, s) for s in silos]
    train = replace(TRAIN, optimizer="sgd", lr=0.05)
    fed = FederationConfig(scenario="dfl", rounds=2, local_steps=2, engine="batched")
    finals = {}
    for mode in ("off", "on"):
        counters.clear()
        ring = torch.tensor([[0.5, 0, 0, 0.5], [0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0.5, 0.5]])
        finals[mode] = final_parameters(run_federation(build_copy(template), silos, None, fed,
                                                       train, mixing=Mixing(matrix=ring), features=features,
                                                       progress=False, runtime=RuntimeConfig(compile=mode)))
        graphs = counters["stats"]["unique_graphs"]
        assert graphs == 0 if mode == "off" else graphs > 0
    initial = final_parameters(template)
    for name, value in finals["off"].items():
        torch.testing.assert_close(finals["on"][name], value, rtol=1e-5, atol=1e-6, msg=name)
    assert not all(torch.equal(finals["on"][k], initial[k]) for k in initial)


def test_the_loop_engine_computes_every_silos_loss_through_one_compiled_step(monkeypatch):
    """One `compiled(masked_mse)` for all silos: torch.compile takes a module's parameters as inputs, so the silos'
    modules share its graphs (checked by hand: 79 silos, one graph) instead of compiling once per silo."""

    import ltfed.federated.engines as engines

    calls = []
    monkeypatch.setattr(engines, "compiled", lambda fn, mode, device, what: (calls.append((fn, mode)), fn)[1])
    silos = brightness_world(3)
    run_federation(build(TINY), silos, None, FederationConfig(scenario="sfl", rounds=1, local_steps=1,
                                                                    engine="loop"),
                   TRAIN, progress=False, runtime=RuntimeConfig(compile="on"))
    assert calls == [(engines.masked_mse, "on")]
