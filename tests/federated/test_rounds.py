"""The round protocol (`ltfed.federated.rounds`): what every transport's round does, as a specification."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ltfed.errors import ConfigError
from ltfed.federated.algorithms import draw_participation, fedavg_round, mix
from ltfed.federated.config import FederationConfig, MonitorConfig
from ltfed.federated.rounds import Mixing, RoundProtocol, initial_model, round_learning_rate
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
    prox = RoundProtocol(FederationConfig(scenario="sfl", algorithm="fedprox", fedprox_mu=0.1, rounds=1), TRAIN, 2)
    term = prox.proximal(model)
    with torch.no_grad():
        model.weight.add_(1.0)
    assert term.mu == 0.1 and not torch.equal(term.anchor["weight"], model.weight)
    assert RoundProtocol(FederationConfig(scenario="sfl", rounds=1), TRAIN, 2).proximal(model) is None
    dfl = RoundProtocol(FederationConfig(scenario="dfl", algorithm="fedprox", rounds=1), TRAIN, 3,
                        mixing=Mixing(matrix=RING))
    assert dfl.proximal(model) is None


def test_the_resumable_state_is_saved_every_checkpoint_every_rounds_and_after_the_last():
    protocol = RoundProtocol(FederationConfig(scenario="sfl", rounds=7, monitor=MonitorConfig(checkpoint_every=3)), TRAIN, 2)
    assert [n for n in range(1, 8) if protocol.saves_state(n)] == [3, 6, 7]
    never = RoundProtocol(FederationConfig(scenario="sfl", rounds=7, monitor=MonitorConfig(checkpoint_every=0)), TRAIN, 2)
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
