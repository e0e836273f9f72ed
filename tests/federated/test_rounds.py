"""The round protocol (`ltfed.federated.rounds`): what every transport's round does, as a specification."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ltfed.errors import ConfigError, DataError
from ltfed.federated.algorithms import draw_participation, fedavg, fedavg_round, mask_consensus, mix
from ltfed.federated.config import AvailabilityConfig, CostConfig, FederationConfig, MonitorConfig, SFLConfig
from ltfed.federated.cycle_time import Stragglers
from ltfed.federated.rounds import Mixing, RoundProtocol, initial_model, read_availability_trace, round_learning_rate
from ltfed.models import ModelConfig
from ltfed.train.loop import TrainConfig

TRAIN = TrainConfig(lr=1e-2, warmup_steps=2, schedule="cosine")
RING = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])


def stacked(seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {"w": torch.randn(3, 4, generator=generator), "b": torch.randn(3, generator=generator)}


def test_a_plan_gives_the_schedules_learning_rate_and_evaluates_every_eval_every_rounds_and_the_last():
    fed = FederationConfig(scenario="dfl", rounds=7, local_steps=2, monitor=MonitorConfig(eval_every=3))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING))
    plans = [protocol.plan(r) for r in range(7)]
    assert [p.number for p in plans if p.evaluates] == [3, 6, 7]
    assert [p.lr for p in plans] == [round_learning_rate(TRAIN, fed, r) for r in range(7)]
    assert plans[0].lr < plans[1].lr  # the warmup over the first local steps
    assert all(torch.equal(p.matrix, RING.double()) for p in plans) and plans[0].participation is None


def test_sfl_participation_is_drawn_from_one_rng_of_the_federation_seed_in_round_order():
    fed = FederationConfig(scenario="sfl", rounds=5, participation=0.5, seed=3)
    protocol = RoundProtocol(fed, TRAIN, 6)
    rng = np.random.default_rng(3)
    for r in range(5):
        assert torch.equal(protocol.plan(r).participation, draw_participation(rng, 6, 0.5))


def test_a_time_varying_overlay_draws_its_matrix_every_round_from_the_protocols_rng():
    drawn = []

    def sampler(round_index, rng):
        drawn.append(round_index)
        return np.eye(3) * rng.uniform()

    protocol = RoundProtocol(FederationConfig(scenario="dfl", rounds=3, seed=1), TRAIN, 3,
                             mixing=Mixing(sampler=sampler))
    values = [float(protocol.plan(r).matrix[0, 0]) for r in range(3)]
    expected = np.random.default_rng(1).uniform(size=3)
    assert drawn == [0, 1, 2] and np.allclose(values, expected)


def test_combine_is_fedavg_for_sfl_and_mixing_for_dfl():
    state = stacked()
    weights = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    sfl = RoundProtocol(FederationConfig(scenario="sfl", rounds=1), TRAIN, 3, weights=weights)
    plan = sfl.plan(0)
    for k, v in sfl.combine(state, plan).items():
        assert torch.equal(v, fedavg_round(state, weights, plan.participation)[k])
        assert torch.allclose(v[0], v[2])  # every silo receives the one global model
    dfl = RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 3, mixing=Mixing(matrix=RING))
    mixed = dfl.combine(state, dfl.plan(0))
    assert all(torch.equal(mixed[k], mix(state, RING.double())[k]) for k in state)
    assert not torch.allclose(mixed["w"][0], mixed["w"][1])  # a ring mixes neighbours only


def test_fedprox_anchors_a_copy_of_the_global_parameters_and_fedavg_and_dfl_have_no_proximal_term():
    model = torch.nn.Linear(2, 1)
    fedprox = SFLConfig(algorithm="fedprox", fedprox_mu=0.1)
    prox = RoundProtocol(FederationConfig(scenario="sfl", sfl=fedprox, rounds=1), TRAIN, 2)
    term = prox.proximal(model)
    with torch.no_grad():
        model.weight.add_(1.0)
    assert term.mu == 0.1 and not torch.equal(term.anchor["weight"], model.weight)
    assert RoundProtocol(FederationConfig(scenario="sfl", rounds=1), TRAIN, 2).proximal(model) is None
    dfl = RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 3, mixing=Mixing(matrix=RING))
    assert dfl.proximal(model) is None


def test_the_resumable_state_is_saved_every_checkpoint_every_rounds_and_after_the_last():
    protocol = RoundProtocol(FederationConfig(scenario="sfl", rounds=7, monitor=MonitorConfig(checkpoint_every=3)),
                             TRAIN, 2)
    assert [n for n in range(1, 8) if protocol.saves_state(n)] == [3, 6, 7]
    never = RoundProtocol(FederationConfig(scenario="sfl", rounds=7, monitor=MonitorConfig(checkpoint_every=0)),
                          TRAIN, 2)
    assert not any(never.saves_state(n) for n in range(1, 8))


def test_the_log_entry_holds_the_round_the_lr_the_mean_loss_and_the_metrics():
    protocol = RoundProtocol(FederationConfig(scenario="sfl", rounds=2), TRAIN, 2)
    plan = protocol.plan(1)
    entry = protocol.entry(plan, [1.0, 3.0], 0.0, bytes_sent=5.0)
    assert entry["round"] == 2 and entry["lr"] == plan.lr and entry["train_loss"] == 2.0
    assert entry["bytes_sent"] == 5.0 and entry["seconds"] > 0


@pytest.mark.parametrize("make, message", [
    (lambda: RoundProtocol(FederationConfig(scenario="cll"), TRAIN, 2), "sfl or dfl"),
    (lambda: RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 3), "consensus matrix"),
    (lambda: RoundProtocol(FederationConfig(scenario="sfl", rounds=0), TRAIN, 3), "rounds must be >= 1"),
    (lambda: RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 2, mixing=Mixing(matrix=RING)),
     r"must be \(2, 2\)"),
    (lambda: Mixing(), "exactly one"),
    (lambda: Mixing(matrix=RING, sampler=lambda r, rng: RING.numpy()), "exactly one"),
])
def test_a_protocol_refuses_what_it_cannot_run(make, message):
    with pytest.raises(ConfigError, match=message):
        make()


def test_a_mixing_keeps_its_own_copy_of_the_matrix():
    matrix = RING.double().clone()
    mixing = Mixing(matrix=matrix)
    matrix.fill_(0.0)
    assert torch.equal(mixing.matrix, RING.double())


def test_every_transport_starts_from_the_same_initial_model():
    config = ModelConfig(name="gru", history_len=3)
    a, b = initial_model(config, 5), initial_model(config, 5)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    c = initial_model(config, 6)
    assert any(not torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


# --- who takes part: availability, participation in DFL, stragglers ------------------------------

def test_without_dropouts_a_plan_draws_exactly_what_it_drew_before():
    sfl = RoundProtocol(FederationConfig(scenario="sfl", rounds=3, participation=0.5, seed=2), TRAIN, 3)
    rng = np.random.default_rng(2)
    for r in range(3):
        plan = sfl.plan(r)
        chosen = draw_participation(rng, 3, 0.5)
        assert torch.equal(plan.participation, chosen) and torch.equal(plan.present, chosen)
        assert plan.trains is None and plan.round_ms is None
    assert sfl.rng.random() == rng.random()  # λ only: nothing else was drawn
    dfl = RoundProtocol(FederationConfig(scenario="dfl", rounds=3, seed=2), TRAIN, 3, mixing=Mixing(matrix=RING))
    plans = [dfl.plan(r) for r in range(3)]
    assert all(p.present is None and p.trains is None and torch.equal(p.matrix, RING.double()) for p in plans)
    assert dfl.rng.random() == np.random.default_rng(2).random()  # DFL with a static A draws nothing at all


def test_sfl_averages_who_answered_lambda_and_up_drawn_in_that_order():
    fed = FederationConfig(scenario="sfl", rounds=4, participation=0.5, seed=7,
                           availability=AvailabilityConfig(probability=0.6))
    protocol = RoundProtocol(fed, TRAIN, 6)
    rng = np.random.default_rng(7)
    for r in range(4):
        plan = protocol.plan(r)
        chosen = draw_participation(rng, 6, 0.5)
        up = torch.from_numpy(rng.random(6) < 0.6)
        assert torch.equal(plan.participation, chosen & up) and torch.equal(plan.present, chosen & up)
        assert plan.trains is None  # every silo trains; the absent ones' updates never reach the server


def test_dfl_mixes_over_the_present_and_the_absent_do_not_train():
    fed = FederationConfig(scenario="dfl", rounds=5, seed=3, availability=AvailabilityConfig(probability=0.5))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING))
    rng = np.random.default_rng(3)
    for r in range(5):
        plan = protocol.plan(r)
        up = torch.from_numpy(rng.random(3) < 0.5)
        assert torch.equal(plan.present, up) and torch.equal(plan.trains, up)
        assert torch.equal(plan.matrix, mask_consensus(RING, up)) and plan.participation is None


def test_a_plan_restricted_to_the_silos_still_up_is_the_plan_that_drew_the_others_absent():
    fed = FederationConfig(scenario="dfl", rounds=4, seed=3, availability=AvailabilityConfig(probability=0.8))
    full = torch.full((4, 4), 0.25)
    protocol = RoundProtocol(fed, TRAIN, 4, mixing=Mixing(matrix=full))
    up = torch.tensor([True, True, False, True])  # a transport lost silo 2 during the round
    for r in range(4):
        plan = protocol.plan(r)
        restricted = protocol.restrict(plan, up)
        assert torch.equal(restricted.present, plan.present & up)
        assert torch.equal(restricted.matrix, mask_consensus(full, plan.present & up))  # masked once, from A_t
        assert restricted.lr == plan.lr and restricted.index == plan.index
        assert protocol.restrict(plan, torch.ones(4, dtype=torch.bool)) is plan  # nothing lost: the plan itself
    ring = Mixing(matrix=RING, tour=(0, 1, 2))  # a ring re-forms over who is left: 0 and 2 mix with each other
    plain = RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 3, mixing=ring).plan(0)
    assert plain.present is None
    reformed = RoundProtocol(FederationConfig(scenario="dfl", rounds=1), TRAIN, 3, mixing=ring).restrict(
        plain, torch.tensor([True, False, True]))
    assert reformed.matrix[0, 2] > 0 and reformed.matrix[2, 0] > 0 and reformed.matrix[1].tolist() == [0, 1, 0]


def test_dfl_participation_draws_exactly_k_present_silos_every_round():
    fed = FederationConfig(scenario="dfl", rounds=6, participation=0.5, seed=1)
    protocol = RoundProtocol(fed, TRAIN, 4, mixing=Mixing(matrix=torch.full((4, 4), 0.25)))
    rng = np.random.default_rng(1)
    for r in range(6):
        plan = protocol.plan(r)
        chosen = draw_participation(rng, 4, 0.5)
        assert torch.equal(plan.present, chosen) and int(plan.present.sum()) == 2
        assert torch.equal(plan.matrix, mask_consensus(torch.full((4, 4), 0.25), chosen))


def test_a_trace_says_who_is_up_in_each_round_and_repeats(tmp_path):
    trace = tmp_path / "up.csv"
    trace.write_text("# who is up: one line per round\n1,1,0\n\n0 1 1  # spaces work too\n")
    assert read_availability_trace(trace, 3).tolist() == [[True, True, False], [False, True, True]]
    fed = FederationConfig(scenario="dfl", rounds=3, availability=AvailabilityConfig(trace=str(trace)))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING))
    assert [protocol.plan(r).present.tolist() for r in range(3)] == [[True, True, False], [False, True, True],
                                                                     [True, True, False]]


@pytest.mark.parametrize("text, message", [
    ("1,1\n", r"line 1: expected 3 values 0 or 1"),
    ("1,1,1\n1,2,1\n", r"line 2: expected 3 values"),
    ("# nothing\n", "no rounds"),
    ("0,0,0\n0 0 0\n", "no silo is ever up"),
])
def test_a_bad_trace_is_one_data_error_naming_the_file_and_line(tmp_path, text, message):
    trace = tmp_path / "up.csv"
    trace.write_text(text)
    with pytest.raises(DataError, match=message) as error:
        read_availability_trace(trace, 3)
    assert str(trace) in str(error.value)


def test_a_missing_trace_names_the_file(tmp_path):
    fed = FederationConfig(scenario="sfl", rounds=1, availability=AvailabilityConfig(trace=str(tmp_path / "no.csv")))
    protocol = RoundProtocol(fed, TRAIN, 3)  # a Flower client builds one for FedProx's anchor, without the file
    with pytest.raises(DataError, match="no.csv is not a file"):
        protocol.plan(0)


def stragglers(deadline_ms: float, spread: float = 0.0) -> Stragglers:
    return Stragglers(step_ms=np.array([10.0, 20.0, 40.0]), link_ms=np.array([5.0, 5.0, 5.0]), local_steps=2,
                      deadline_ms=deadline_ms, spread=spread)


def test_a_silo_whose_model_arrives_after_the_deadline_is_dropped_from_the_round():
    fed = FederationConfig(scenario="dfl", rounds=2, availability=AvailabilityConfig(deadline_ms=50.0),
                           cost=CostConfig(compute_ms=10.0))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING), stragglers=stragglers(50.0))
    plan = protocol.plan(0)  # arrivals 2*10+5 = 25, 45, 85 ms
    assert plan.present.tolist() == [True, True, False] and plan.round_ms == 50.0
    assert torch.equal(plan.matrix, mask_consensus(RING, plan.present))
    relaxed = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING), stragglers=stragglers(100.0))
    plan = relaxed.plan(0)
    assert plan.present.all() and plan.round_ms == 85.0  # nobody late: the round ends with the last arrival
    assert torch.equal(plan.matrix, RING.double())


def test_a_deadline_needs_the_silos_round_times():
    fed = FederationConfig(scenario="sfl", rounds=1, availability=AvailabilityConfig(deadline_ms=50.0),
                           cost=CostConfig(compute_ms=10.0))
    with pytest.raises(ConfigError, match="round times"):
        RoundProtocol(fed, TRAIN, 3)
    with pytest.raises(ConfigError, match="3 silo compute times for 4 silos"):
        RoundProtocol(fed, TRAIN, 4, stragglers=stragglers(50.0))


def test_sfl_with_nobody_answering_keeps_the_global_model():
    fed = FederationConfig(scenario="sfl", rounds=1, availability=AvailabilityConfig(probability=1e-9))
    protocol = RoundProtocol(fed, TRAIN, 3)
    plan = protocol.plan(0)
    assert not plan.participation.any()
    previous = {"w": torch.ones(4), "b": torch.zeros(())}
    combined = protocol.combine(stacked(), plan, previous=previous)
    assert all(torch.equal(combined["w"][i], previous["w"]) for i in range(3))
    with pytest.raises(ValueError, match="no silo answered"):
        protocol.combine(stacked(), plan)


def test_combine_with_absent_silos_averages_the_present_only():
    state = stacked()
    fed = FederationConfig(scenario="sfl", rounds=1, availability=AvailabilityConfig(probability=0.5), seed=4)
    protocol = RoundProtocol(fed, TRAIN, 3)
    plan = protocol.plan(0)
    assert 0 < int(plan.participation.sum()) < 3  # seed 4: some silos up, some not
    combined = protocol.combine(state, plan)
    assert torch.equal(combined["w"][0], fedavg(state, participation=plan.participation)["w"])


def test_the_log_entry_counts_the_present_and_averages_the_loss_of_those_that_trained():
    fed = FederationConfig(scenario="dfl", rounds=1, availability=AvailabilityConfig(deadline_ms=50.0),
                           cost=CostConfig(compute_ms=10.0))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING), stragglers=stragglers(50.0))
    entry = protocol.entry(protocol.plan(0), [1.0, 3.0, float("nan")], 0.0)
    assert entry["present"] == 2 and entry["round_ms"] == 50.0 and entry["train_loss"] == 2.0


def poisoned(n_silos: int = 5, attacker: int = 3, value: float = 1e6) -> dict[str, torch.Tensor]:
    """Honest silos near 1.0 (w) and 0.0 (b); the attacker sends `value` everywhere (finite: it passes any
    check of shapes and finiteness)."""
    generator = torch.Generator().manual_seed(0)
    state = {"w": 1 + 0.01 * torch.randn(n_silos, 4, generator=generator),
             "b": 0.01 * torch.randn(n_silos, generator=generator), "steps": torch.arange(n_silos)}
    state["w"][attacker], state["b"][attacker] = value, value
    return state


@pytest.mark.parametrize("aggregation", ["median", "trimmed_mean"])
def test_a_vehicle_sending_poisoned_parameters_moves_fedavg_but_not_a_robust_aggregation(aggregation):
    state = poisoned()
    honest = torch.tensor([0, 1, 2, 4])
    mean = RoundProtocol(FederationConfig(scenario="sfl", rounds=1), TRAIN, 5)
    assert (mean.combine(state, mean.plan(0))["w"][0] > 1e5).all()  # one vehicle of five drags FedAvg to 2e5
    fed = FederationConfig(scenario="sfl", rounds=1, sfl=SFLConfig(aggregation=aggregation, trim_fraction=0.2))
    protocol = RoundProtocol(fed, TRAIN, 5)
    combined = protocol.combine(state, protocol.plan(0))
    for name in ("w", "b"):
        low, high = state[name][honest].amin(dim=0), state[name][honest].amax(dim=0)
        assert ((combined[name][0] >= low) & (combined[name][0] <= high)).all(), name
        assert all(torch.equal(combined[name][i], combined[name][0]) for i in range(5))  # every silo gets it
    assert int(combined["steps"][0]) == 4  # integer entries: the maximum, as FedAvg


def test_robust_averages_by_hand():
    from ltfed.federated.algorithms import robust_average

    state = {"x": torch.tensor([[1.0], [2.0], [10.0], [4.0]])}
    assert robust_average(state, method="median")["x"].item() == 3.0  # the two middle values' mean
    assert robust_average(state, torch.tensor([1, 1, 1, 0]), method="median")["x"].item() == 2.0
    assert robust_average(state, method="trimmed_mean", trim_fraction=0.25)["x"].item() == 3.0  # drops 1 and 10
    assert robust_average(state, method="trimmed_mean", trim_fraction=0.0)["x"].item() == 4.25  # the mean
    with pytest.raises(ValueError, match="no silo"):
        robust_average(state, torch.zeros(4, dtype=torch.bool))


@pytest.mark.parametrize("make, message", [
    (lambda: FederationConfig(scenario="dfl", sfl=SFLConfig(aggregation="median")), "is how SFL's server combines"),
    (lambda: SFLConfig(aggregation="median", weight_by_data=True), "weighs every silo alike"),
    (lambda: SFLConfig(aggregation="mode"), "federation.sfl.aggregation"),
    (lambda: SFLConfig(aggregation="trimmed_mean", trim_fraction=0.5), "trim_fraction"),
])
def test_robust_aggregation_is_refused_where_it_means_nothing(make, message):
    with pytest.raises(ConfigError, match=message):
        make()


def test_a_silo_whose_loss_diverged_stops_the_run_in_one_line_but_an_absent_silo_does_not():
    from ltfed.errors import TrainingDiverged

    fed = FederationConfig(scenario="dfl", rounds=1, availability=AvailabilityConfig(deadline_ms=50.0),
                           cost=CostConfig(compute_ms=10.0))
    protocol = RoundProtocol(fed, TRAIN, 3, mixing=Mixing(matrix=RING), stragglers=stragglers(50.0))
    plan = protocol.plan(0)  # silo 2 is late: absent, it reports NaN for not training
    assert protocol.entry(plan, [1.0, 3.0, float("nan")], 0.0)["train_loss"] == 2.0
    with pytest.raises(TrainingDiverged, match=r"round 1: the training loss is inf .*lower train\.lr"):
        protocol.entry(plan, [1.0, float("inf"), float("nan")], 0.0)
    sfl = RoundProtocol(FederationConfig(scenario="sfl", rounds=1), TRAIN, 3)
    with pytest.raises(TrainingDiverged, match="nan"):
        sfl.entry(sfl.plan(0), [float("nan")], 0.0)  # a transport's mean over silos
