"""Federated algorithms over stacked parameters, pinned on known arrays and against torch.optim."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load, save
from torch import nn
from torch.func import functional_call, grad, vmap

from ltfed.federated.algorithms import (StackedAdam, StackedRMSprop, StackedSGD, broadcast, consensus_distance,
                                        dpasgd_should_mix, draw_availability, fedavg, fedavg_round, fedprox_gradient,
                                        fedprox_penalty, flatten, mask_consensus, mix, mix_method, stack_states,
                                        unflatten, unstack_state)
from ltfed.federated.algorithms.gossip import held_alike, neighbour_slots
from ltfed.federated.algorithms.optimizers import rmsprop_update, silo_blocks


def random_stacked(n_silos: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "w": torch.randn(n_silos, 3, 2, generator=g),
        "b": torch.randn(n_silos, 2, generator=g),
        "scale": torch.randn(n_silos, generator=g).double(),  # a () parameter in float64
    }


def ring_matrix(n: int) -> torch.Tensor:
    """(Adj + I)/2 on a directed ring i <- i-1: doubly stochastic and connected."""
    A = torch.eye(n) / 2
    for i in range(n):
        A[i, (i - 1) % n] += 0.5
    return A


def assert_states_close(a: dict, b: dict, **tol) -> None:
    assert list(a) == list(b)
    for name in a:
        torch.testing.assert_close(a[name], b[name], **tol)


# --- layout -----------------------------------------------------------------------------------

def test_stack_unstack_round_trip_on_a_batchnorm_model():
    states = []
    for seed in range(3):
        torch.manual_seed(seed)
        model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
        model(torch.randn(5, 3))  # train mode: updates running stats and num_batches_tracked
        states.append({k: v.clone() for k, v in model.state_dict().items()})
    stacked = stack_states(states)
    assert stacked["0.weight"].shape == (3, 4, 3)
    assert stacked["1.num_batches_tracked"].shape == (3,)
    for silo in range(3):
        assert_states_close(unstack_state(stacked, silo), states[silo], rtol=0, atol=0)


def test_stack_states_rejects_mismatched_entries():
    with pytest.raises(ValueError, match="missing"):
        stack_states([{"a": torch.zeros(2)}, {"b": torch.zeros(2)}])
    with pytest.raises(ValueError, match="shapes"):
        stack_states([{"a": torch.zeros(2)}, {"a": torch.zeros(3)}])


def test_flatten_is_one_contiguous_buffer_and_unflatten_inverts_it():
    stacked = random_stacked()
    stacked["count"] = torch.tensor([3, 5, 7, 9])
    flat, spec = flatten(stacked)
    assert flat.shape == (4, 3 * 2 + 2 + 1) and flat.is_contiguous()
    assert flat.dtype == torch.float64  # promoted: one entry is float64
    assert [f.name for f in spec.fields] == ["w", "b", "scale"] and "count" in spec.kept
    back = unflatten(flat, spec)
    assert list(back) == list(stacked)
    for name in stacked:
        assert back[name].dtype == stacked[name].dtype
        torch.testing.assert_close(back[name], stacked[name], rtol=0, atol=0)


def test_broadcast_gives_each_silo_its_own_copy():
    stacked = broadcast({"w": torch.tensor([1.0, 2.0])}, 3)
    assert stacked["w"].shape == (3, 2)
    stacked["w"][0] += 10  # an in-place update of one silo must not leak into the others
    assert stacked["w"][1].tolist() == [1.0, 2.0]


# --- FedAvg (eq:aggr_model) -------------------------------------------------------------------

def test_fedavg_unweighted_and_weighted_on_hand_computed_values():
    stacked = {"w": torch.tensor([[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]])}
    assert fedavg(stacked)["w"].tolist() == [3.0, 6.0]
    # weights 1, 1, 2: (1 + 3 + 2·5)/4 = 3.5, (2 + 6 + 20)/4 = 7
    assert fedavg(stacked, weights=torch.tensor([1.0, 1.0, 2.0]))["w"].tolist() == [3.5, 7.0]
    # λ = (1, 0, 1): (1 + 5)/2 = 3, (2 + 10)/2 = 6 — silo 1 is left out
    part = torch.tensor([True, False, True])
    assert fedavg(stacked, participation=part)["w"].tolist() == [3.0, 6.0]
    # both: weights 3, _, 1 over silos 0 and 2: (3 + 5)/4 = 2, (6 + 10)/4 = 4
    assert fedavg(stacked, torch.tensor([3.0, 9.0, 1.0]), part)["w"].tolist() == [2.0, 4.0]


def test_a_non_participating_silo_has_no_influence():
    stacked = random_stacked()
    part = torch.tensor([True, False, True, True])
    weights = torch.tensor([1.0, 5.0, 2.0, 3.0])
    before = fedavg(stacked, weights, part)
    changed = {k: v.clone() for k, v in stacked.items()}
    changed["w"][1] = 1e6
    changed["b"][1] = float("nan")
    assert_states_close(fedavg(changed, weights, part), before, rtol=0, atol=0)
    round_ = fedavg_round(changed, weights, part)
    for silo in range(4):  # every silo, the absent one included, receives the new global model
        assert_states_close(unstack_state(round_, silo), before, rtol=0, atol=0)


def test_fedavg_without_participants_is_an_error():
    with pytest.raises(ValueError, match="participation is all-zero"):
        fedavg(random_stacked(), participation=torch.zeros(4, dtype=torch.bool))


def test_integer_buffers_are_maxed_by_fedavg_and_kept_by_mix():
    stacked = {"w": torch.ones(3, 2), "num_batches_tracked": torch.tensor([4, 9, 6])}
    assert int(fedavg(stacked)["num_batches_tracked"]) == 9
    assert int(fedavg(stacked, participation=torch.tensor([1, 0, 1]))["num_batches_tracked"]) == 6
    mixed = mix(stacked, torch.full((3, 3), 1 / 3))
    assert mixed["num_batches_tracked"].tolist() == [4, 9, 6]


def test_fedavg_after_one_local_sgd_step_equals_one_centralised_sgd_step():
    torch.manual_seed(0)
    model = nn.Linear(3, 1)
    n_silos, per_silo, lr = 4, 5, 0.1
    x = torch.randn(n_silos, per_silo, 3)
    y = torch.randn(n_silos, per_silo, 1)
    params0 = {k: v.detach() for k, v in model.named_parameters()}

    def loss(params, xb, yb):
        return nn.functional.mse_loss(functional_call(model, params, (xb,)), yb)

    stacked = broadcast(params0, n_silos)
    silo_grads = vmap(grad(loss))(stacked, x, y)  # per-silo gradients, (S, *shape)
    StackedSGD(lr).step(stacked, silo_grads)
    federated = fedavg(stacked)

    central_grads = grad(loss)(params0, x.reshape(-1, 3), y.reshape(-1, 1))  # the union batch
    central = {k: params0[k] - lr * central_grads[k] for k in params0}
    assert_states_close(federated, central, rtol=1e-6, atol=1e-7)


# --- FedProx ----------------------------------------------------------------------------------

def test_fedprox_gradient_is_the_gradient_of_the_penalty():
    stacked = {k: v.requires_grad_() for k, v in random_stacked().items()}
    global_params = {k: v[0].detach() + 0.5 for k, v in stacked.items()}
    mu = 0.3
    penalty = fedprox_penalty(stacked, global_params, mu)
    expected = 0.5 * mu * sum(((stacked[k] - global_params[k]) ** 2).sum() for k in stacked)
    torch.testing.assert_close(penalty, expected.to(penalty.dtype))
    autograd = torch.autograd.grad(penalty, list(stacked.values()))
    analytic = fedprox_gradient(stacked, global_params, mu)
    for g_auto, name in zip(autograd, stacked):
        torch.testing.assert_close(analytic[name], g_auto)
    torch.testing.assert_close(analytic["b"], mu * (stacked["b"].detach() - global_params["b"]))


# --- gossip mixing and DPASGD (eq:skipbatch_DFL) ----------------------------------------------

def test_mixing_with_uniform_matrix_on_a_complete_overlay_equals_fedavg():
    stacked = random_stacked(n_silos=5)
    mixed = mix(stacked, torch.full((5, 5), 1 / 5))
    assert_states_close(mixed, broadcast(fedavg(stacked), 5))


def test_doubly_stochastic_mixing_preserves_the_mean():
    stacked = random_stacked(n_silos=6)
    mixed = mix(stacked, ring_matrix(6))
    for name in stacked:
        torch.testing.assert_close(mixed[name].mean(0), stacked[name].mean(0))


def test_the_matmul_mix_equals_the_per_parameter_per_neighbour_loop():
    n = 5
    stacked = random_stacked(n_silos=n, seed=3)
    g = torch.Generator().manual_seed(1)
    A = torch.rand(n, n, generator=g) * (torch.rand(n, n, generator=g) > 0.4)  # sparse, arbitrary
    A = A + torch.eye(n)
    A = A / A.sum(1, keepdim=True)
    reference = {}
    for name, value in stacked.items():  # the reference implementation's way
        rows = []
        for i in range(n):
            acc = torch.zeros_like(value[i])
            for j in range(n):
                if A[i, j] != 0:
                    acc = acc + A[i, j].to(value.dtype) * value[j]
            rows.append(acc)
        reference[name] = torch.stack(rows)
    assert_states_close(mix(stacked, A), reference, rtol=1e-6, atol=1e-6)


def test_neighbour_slots_list_each_rows_non_zeros_in_column_order_padded_with_the_silo_itself():
    n = 12  # rows of at most 12 / 4 = 3 non-zeros get slots
    A = torch.eye(n, dtype=torch.float64)
    A[3] = 0.0
    A[3, 1], A[3, 3], A[3, 6] = 0.25, 0.5, 0.25  # three non-zeros: the longest row
    A[5, 4], A[5, 5] = 0.5, 0.5
    index, weight = neighbour_slots(A)
    assert index.shape == weight.shape == (n, 3) and index.dtype == torch.int64
    assert index[3].tolist() == [1, 3, 6] and weight[3].tolist() == [0.25, 0.5, 0.25]
    assert index[5].tolist() == [4, 5, 5] and weight[5].tolist() == [0.5, 0.5, 0.0]
    assert index[0].tolist() == [0, 0, 0] and weight[0].tolist() == [1.0, 0.0, 0.0]


def test_auto_mixes_a_sparse_matrix_over_many_silos_by_neighbours_and_the_rest_by_matmul():
    n = 24  # a ring's 2 non-zeros a row: neighbours from 2 x SPARSE_MIX_MIN_SILOS_PER_NEIGHBOUR = 24 silos
    assert mix_method(ring_matrix(n)) == "neighbours" and mix_method(ring_matrix(n - 1)) == "matmul"
    assert mix_method(torch.full((n, n), 1 / n)) == "matmul"  # the complete overlay
    star = torch.eye(n)
    star[0] = 1 / n  # one hub row is enough: every row pads to the longest
    assert mix_method(star) == "matmul"
    assert mix_method(ring_matrix(n), "matmul") == "matmul" and mix_method(star, "neighbours") == "neighbours"
    with pytest.raises(ValueError, match="'sparse' is not one of"):
        mix_method(star, "sparse")


def test_a_sparse_matrix_is_mixed_neighbour_by_neighbour_in_column_blocks_as_the_matmul_mixes(monkeypatch):
    """24 silos on a ring with a chord each (3 non-zeros a row), blocks of 5 columns (monkeypatched: a (3, 7)
    entry spans 5 blocks, the last one short): the matmul's result, in each entry's dtype."""
    import ltfed.federated.algorithms.gossip as gossip

    n = 24
    g = torch.Generator().manual_seed(4)
    A = torch.eye(n, dtype=torch.float64)
    A[torch.arange(n), (torch.arange(n) - 1) % n] = 1.0
    A[torch.arange(n), (torch.arange(n) + 7) % n] = 1.0
    A = A * (0.5 + torch.rand(n, n, generator=g, dtype=torch.float64))
    A = A / A.sum(1, keepdim=True)
    stacked = {"w": torch.randn(n, 3, 7, generator=g), "scale": torch.randn(n, generator=g).double()}
    monkeypatch.setattr(gossip, "MIX_BLOCK_ELEMENTS", n * 5)
    mixed = mix(stacked, A, "neighbours")
    assert_states_close(mix(stacked, A, "matmul"), mixed, rtol=1e-6, atol=1e-6)
    assert mixed["scale"].dtype == torch.float64 and mixed["w"].dtype == torch.float32
    torch.testing.assert_close(mixed["w"], (A.float() @ stacked["w"].reshape(n, -1)).view_as(stacked["w"]),
                               rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(mixed["scale"], A @ stacked["scale"], rtol=0, atol=1e-15)


def test_mixing_neighbour_by_neighbour_reads_only_each_silos_in_neighbours():
    """A silo whose weights went NaN reaches the silos that mix it in, not the rest of a 12-silo ring (a dense
    matmul's 0 x NaN would have spread it to every silo)."""
    n = 12
    stacked = random_stacked(n_silos=n)
    stacked["w"][5] = float("nan")
    A = ring_matrix(n)  # silo i mixes i and i - 1
    mixed = mix(stacked, A, "neighbours")["w"].reshape(n, -1)
    nan_rows = torch.isnan(mixed).any(dim=1)
    assert nan_rows.tolist() == [i in (5, 6) for i in range(n)]
    assert torch.isnan(mix(stacked, A, "matmul")["w"]).all()


def test_mix_keeps_each_entry_dtype_and_leaves_an_entry_every_silo_holds_alike_as_it_is():
    """An entry every silo holds alike (broadcast: the batched engine's frozen weights; or equal rows: the
    steering statistics) stays bit for bit: on the complete overlay of 11 silos the weighted sum of 0.1s is
    not 0.1 in float32. A float64 entry mixes in float64."""
    n = 11
    stacked = random_stacked(n_silos=n)
    shared = torch.randn(3, 3).unsqueeze(0).expand(n, 3, 3)
    stacked["frozen"] = shared
    stacked["steering_std"] = torch.full((n,), 0.1)
    stacked["bias"] = torch.full((n, 300), 0.1)
    A = torch.full((n, n), 1 / n, dtype=torch.float64)
    assert not torch.equal(A.float() @ stacked["bias"], stacked["bias"])  # what mixing would do to it
    mixed = mix(stacked, A)
    assert mixed["frozen"] is shared
    assert torch.equal(mixed["steering_std"], stacked["steering_std"]) and torch.equal(mixed["bias"], stacked["bias"])
    assert mixed["scale"].dtype == torch.float64 and mixed["w"].dtype == torch.float32
    torch.testing.assert_close(mixed["scale"], A @ stacked["scale"], rtol=0, atol=1e-15)
    torch.testing.assert_close(mixed["w"], (A.float() @ stacked["w"].reshape(n, -1)).view_as(stacked["w"]))


def test_held_alike_is_equal_rows_or_a_broadcast():
    assert held_alike(torch.ones(3, 4)) and held_alike(torch.randn(1, 5)) and held_alike(torch.zeros(4, 0))
    assert held_alike(torch.randn(2).unsqueeze(0).expand(6, 2))
    rows = torch.ones(3, 40)
    rows[2, 39] = 2.0  # differs after the probed elements
    assert not held_alike(rows) and not held_alike(torch.randn(3, 4))


def test_mix_rejects_a_matrix_of_the_wrong_size():
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        mix(random_stacked(n_silos=4), torch.eye(3))


def test_consensus_distance_is_zero_iff_all_silos_agree_and_shrinks_under_mixing():
    assert consensus_distance(broadcast({"w": torch.randn(3, 2)}, 4)) == 0.0
    stacked = {"w": torch.tensor([[0.0, 0.0], [2.0, 0.0]]), "b": torch.tensor([1.0, 3.0])}
    # mean (1, 0) and 2: each silo is at squared distance 1 + 1 = 2
    assert consensus_distance(stacked) == pytest.approx(2.0)
    stacked = random_stacked(n_silos=6)
    A = ring_matrix(6)
    distances = [consensus_distance(stacked)]
    for _ in range(5):
        stacked = mix(stacked, A)
        distances.append(consensus_distance(stacked))
    assert distances[0] > 0
    assert all(later < earlier for earlier, later in zip(distances, distances[1:]))


def test_dpasgd_schedule_is_u_local_steps_then_one_mix():
    u = 3
    pattern = [dpasgd_should_mix(k, u) for k in range(0, 13)]
    #           k: 0      1      2      3      4     5      6      7      8     9      10     11     12
    assert pattern == [False, False, False, False, True, False, False, False, True, False, False, False, True]
    assert [dpasgd_should_mix(k, 1) for k in range(1, 5)] == [False, True, False, True]
    with pytest.raises(ValueError):
        dpasgd_should_mix(1, 0)


# --- stacked optimisers = one torch.optim optimiser per silo ----------------------------------

OPTIMIZER_CASES = [
    (StackedSGD, torch.optim.SGD, dict(lr=0.1)),
    (StackedSGD, torch.optim.SGD, dict(lr=0.05, momentum=0.9, weight_decay=0.01)),
    (StackedAdam, torch.optim.Adam, dict(lr=0.01)),
    (StackedAdam, torch.optim.Adam, dict(lr=0.02, betas=(0.8, 0.95), eps=1e-6, weight_decay=0.1)),
    (StackedRMSprop, torch.optim.RMSprop, dict(lr=0.01)),
    (StackedRMSprop, torch.optim.RMSprop, dict(lr=0.01, alpha=0.9, eps=1e-6, momentum=0.5, weight_decay=0.05)),
]


def quadratic_grads(params: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
    """Deterministic gradients that depend on the parameters (so the trajectories differ)."""
    return {k: torch.sin(3 * v + step) + 0.1 * step for k, v in params.items()}


def run_torch_per_silo(torch_cls, kwargs, stacked, n_steps, lrs=None):
    results = []
    for silo in range(next(iter(stacked.values())).shape[0]):
        params = {k: v[silo].clone().requires_grad_() for k, v in stacked.items()}
        opt_kwargs = dict(kwargs, lr=float(lrs[silo])) if lrs is not None else kwargs
        opt = torch_cls(list(params.values()), **opt_kwargs)
        for step in range(n_steps):
            grads = quadratic_grads({k: v.detach() for k, v in params.items()}, step)
            for k, p in params.items():
                p.grad = grads[k]
            opt.step()
        results.append({k: v.detach() for k, v in params.items()})
    return stack_states(results)


def run_stacked(opt, stacked, steps):
    for step in steps:
        opt.step(stacked, quadratic_grads(stacked, step))


@pytest.mark.parametrize("stacked_cls, torch_cls, kwargs", OPTIMIZER_CASES,
                         ids=[f"{c.__name__}-{i}" for i, (c, _, _) in enumerate(OPTIMIZER_CASES)])
def test_stacked_optimizer_equals_torch_optim_per_silo(stacked_cls, torch_cls, kwargs):
    start = {k: v.float() for k, v in random_stacked(n_silos=3).items()}
    stacked = {k: v.clone() for k, v in start.items()}
    run_stacked(stacked_cls(**kwargs), stacked, range(6))
    assert_states_close(stacked, run_torch_per_silo(torch_cls, kwargs, start, 6), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("stacked_cls, torch_cls, kwargs", OPTIMIZER_CASES[1::2],
                         ids=lambda v: getattr(v, "__name__", ""))
def test_stacked_optimizer_with_per_silo_learning_rates(stacked_cls, torch_cls, kwargs):
    lrs = torch.tensor([0.01, 0.05, 0.2])
    start = {k: v.float() for k, v in random_stacked(n_silos=3).items()}
    stacked = {k: v.clone() for k, v in start.items()}
    run_stacked(stacked_cls(**dict(kwargs, lr=lrs)), stacked, range(4))
    assert_states_close(stacked, run_torch_per_silo(torch_cls, kwargs, start, 4, lrs), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("stacked_cls, _torch_cls, kwargs", OPTIMIZER_CASES[1::2],
                         ids=lambda v: getattr(v, "__name__", ""))
def test_optimizer_state_dict_round_trip_through_safetensors_continues_identically(stacked_cls, _torch_cls, kwargs):
    params = {k: v.float() for k, v in random_stacked(n_silos=3).items()}
    opt = stacked_cls(**kwargs)
    run_stacked(opt, params, range(3))

    saved = save(opt.state_dict())  # bytes, as a checkpoint file would hold
    resumed = stacked_cls(**kwargs)
    resumed.load_state_dict(load(saved))
    resumed_params = {k: v.clone() for k, v in params.items()}

    run_stacked(opt, params, range(3, 6))
    run_stacked(resumed, resumed_params, range(3, 6))
    assert_states_close(resumed_params, params, rtol=0, atol=0)


@pytest.mark.parametrize("block_elements", [1, 7])
@pytest.mark.parametrize("stacked_cls, torch_cls, kwargs", OPTIMIZER_CASES,
                         ids=[f"{c.__name__}-{i}" for i, (c, _, _) in enumerate(OPTIMIZER_CASES)])
def test_an_update_in_blocks_of_silos_equals_one_over_all_silos(stacked_cls, torch_cls, kwargs, block_elements):
    """The CPU's cache-sized blocks (`block_elements`: here one silo, or a few, per block) reorder the memory
    traffic, not the arithmetic: the same parameters and state, bit for bit, with per-silo learning rates and
    idle silos too."""
    start = {k: v.float() for k, v in random_stacked(n_silos=5).items()}
    lrs = torch.tensor([0.01, 0.05, 0.2, 0.1, 0.02])
    idle_first = torch.tensor([True, False, True, True, False])  # silos 1 and 4 miss the first step
    results = []
    for blocks in (None, block_elements):
        for lr in (kwargs["lr"], lrs):
            opt = stacked_cls(**dict(kwargs, lr=lr), block_elements=blocks)
            params = {k: v.clone() for k, v in start.items()}
            opt.step(params, quadratic_grads(params, 0), idle_first)
            run_stacked(opt, params, range(1, 4))
            results.append((params, opt.state_dict()))
    for (params, state), (blocked_params, blocked_state) in zip(results[:2], results[2:]):
        assert_states_close(blocked_params, params, rtol=0, atol=0)
        assert state.keys() == blocked_state.keys()
        assert_states_close(blocked_state, state, rtol=0, atol=0)


@pytest.mark.parametrize("momentum", [0.0, 0.5])
def test_rmsprops_whole_tensor_kernel_steps_as_its_blocked_update(momentum, compile_without_codegen):
    """runtime.compile's fused update (`use_kernel`: `rmsprop_update` over whole tensors, here compiled with torch's
    own kernels) gives the blocked eager update's parameters and state, with per-silo learning rates and idle
    silos, to rounding (lr * (g / avg) where the eager update divides in addcdiv_)."""
    start = {k: v.float() for k, v in random_stacked(n_silos=5).items()}
    idle_first = torch.tensor([True, False, True, True, False])
    for lr in (0.05, torch.tensor([0.01, 0.05, 0.2, 0.1, 0.02])):
        results = []
        for fused in (False, True):
            opt = StackedRMSprop(lr=lr, momentum=momentum, weight_decay=0.01, block_elements=7)
            if fused:
                opt.use_kernel(torch.compile(rmsprop_update))
                assert opt.block_elements is None
            params = {k: v.clone() for k, v in start.items()}
            opt.step(params, quadratic_grads(params, 0), idle_first)
            run_stacked(opt, params, range(1, 4))
            results.append((params, opt.state_dict()))
        # a step moves a parameter by about lr (RMSprop's normalised steps): rounding is 3e-6 relative after four
        assert_states_close(results[1][0], results[0][0], rtol=1e-5, atol=1e-5)
        assert_states_close(results[1][1], results[0][1], rtol=1e-5, atol=1e-5)
        assert not torch.equal(results[1][0]["w"], start["w"])
    with pytest.raises(ValueError, match="StackedSGD has no whole-tensor update"):
        StackedSGD(lr=0.1).use_kernel(rmsprop_update)


def test_silo_blocks_cover_the_silos_in_order_within_the_budget():
    tensor = torch.zeros(10, 3, 4)  # 12 elements per silo
    assert silo_blocks(tensor, None) == [slice(0, 10)]
    assert silo_blocks(tensor, 30) == [slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8), slice(8, 10)]
    assert silo_blocks(tensor, 5) == [slice(i, i + 1) for i in range(10)]  # at least one silo per block
    assert silo_blocks(tensor, 1000) == [slice(0, 10)]


def test_optimizer_load_state_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown optimiser state key"):
        StackedAdam().load_state_dict({"step": torch.tensor(1), "velocity/w": torch.zeros(2)})


def test_adam_counts_steps_per_parameter_like_torch():
    """A parameter without a gradient on some step keeps its own bias-correction clock."""
    start = {"a": torch.tensor([[1.0, -2.0]]), "b": torch.tensor([[0.5]])}
    stacked = {k: v.clone() for k, v in start.items()}
    reference = {k: v[0].clone().requires_grad_() for k, v in start.items()}
    ours, theirs = StackedAdam(lr=0.1), torch.optim.Adam(list(reference.values()), lr=0.1)
    for step in range(4):
        grads = quadratic_grads(stacked, step)
        if step < 2:
            grads["b"] = None
        ours.step(stacked, grads)
        for k, p in reference.items():
            p.grad = None if grads[k] is None else grads[k][0]
        theirs.step()
    for k in start:
        torch.testing.assert_close(stacked[k][0], reference[k].detach())


# --- who takes part: availability and the consensus matrix over the present silos ---------------

def random_consensus(n: int, seed: int) -> torch.Tensor:
    """A row-stochastic (n, n) float64 matrix with a positive diagonal and some zero weights."""
    g = torch.Generator().manual_seed(seed)
    A = torch.rand(n, n, generator=g, dtype=torch.float64) * (torch.rand(n, n, generator=g) < 0.5)
    A += torch.eye(n, dtype=torch.float64)
    return A / A.sum(dim=1, keepdim=True)


@pytest.mark.parametrize("seed", range(8))
def test_mask_consensus_is_row_stochastic_over_the_present_and_identity_for_the_absent(seed):
    A = random_consensus(7, seed)
    present = torch.from_numpy(np.random.default_rng(seed).random(7) < 0.6)
    masked = mask_consensus(A, present)
    torch.testing.assert_close(masked.sum(dim=1), torch.ones(7, dtype=torch.float64))
    assert (masked >= 0).all()
    for i in range(7):
        if not present[i]:
            assert torch.equal(masked[i], torch.eye(7, dtype=torch.float64)[i])  # keeps its model
        else:
            assert (masked[i, ~present] == 0).all()  # nobody mixes an absent silo's model
            if (A[i, ~present] == 0).all():
                assert torch.equal(masked[i], A[i])  # lost no neighbour: its row, bit for bit
            elif (masked[i, present] != 0).sum() > 1:  # renormalised over the present in-neighbours
                kept = A[i] * present
                torch.testing.assert_close(masked[i], kept / kept.sum())


def test_mask_consensus_on_a_ring_by_hand():
    A = ring_matrix(4).double()  # silo i mixes itself and i-1, half each
    masked = mask_consensus(A, torch.tensor([True, False, True, True]))
    expected = torch.tensor([[0.5, 0, 0, 0.5],  # silo 0's in-neighbour 3 is present: unchanged
                             [0, 1, 0, 0],      # absent: keeps its model
                             [0, 0, 1, 0],      # its only in-neighbour (1) is absent: alone, keeps its own
                             [0, 0, 0.5, 0.5]], dtype=torch.float64)
    assert torch.equal(masked, expected)


def test_mask_consensus_with_every_silo_present_is_A_bit_for_bit():
    A = random_consensus(5, 0)
    assert torch.equal(mask_consensus(A, torch.ones(5, dtype=torch.bool)), A)
    assert torch.equal(mix(random_stacked(5), mask_consensus(A, torch.ones(5, dtype=torch.bool)))["w"],
                       mix(random_stacked(5), A)["w"])


def test_mask_consensus_of_the_star_average_is_the_average_of_the_present():
    J = torch.full((4, 4), 0.25, dtype=torch.float64)
    present = torch.tensor([True, True, False, True])
    stacked = random_stacked(4)
    mixed = mix(stacked, mask_consensus(J, present))
    torch.testing.assert_close(mixed["b"][0], stacked["b"][present].mean(dim=0))
    assert torch.equal(mixed["b"][2], stacked["b"][2])


def test_mask_consensus_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="present"):
        mask_consensus(torch.eye(3), torch.ones(4, dtype=torch.bool))


def test_availability_is_one_draw_of_independent_silos_and_no_draw_when_everyone_is_up():
    rng = np.random.default_rng(5)
    up = draw_availability(rng, 6, 0.7)
    assert torch.equal(up, torch.from_numpy(np.random.default_rng(5).random(6) < 0.7))
    untouched = np.random.default_rng(5)
    assert draw_availability(untouched, 6, 1.0).all()
    assert untouched.random() == np.random.default_rng(5).random()  # nothing was drawn
    many = torch.stack([draw_availability(rng, 100, 0.3) for _ in range(50)]).double().mean()
    assert abs(float(many) - 0.3) < 0.03
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        draw_availability(rng, 3, 0.0)


@pytest.mark.parametrize("stacked_cls, torch_cls, kwargs", OPTIMIZER_CASES,
                         ids=[f"{c.__name__}-{i}" for i, (c, _, _) in enumerate(OPTIMIZER_CASES)])
def test_a_silo_absent_from_a_step_is_a_silo_whose_own_optimiser_was_not_called(stacked_cls, torch_cls, kwargs):
    """Masked stacked steps = torch.optim per silo, stepped only when the silo is active (its own
    momentum, moments and Adam's bias-correction clock)."""
    active = torch.tensor([[1, 0, 1], [0, 0, 1], [1, 1, 1], [1, 0, 0], [0, 1, 1], [1, 1, 0]], dtype=torch.bool)
    start = {k: v.float() for k, v in random_stacked(n_silos=3).items()}
    stacked = {k: v.clone() for k, v in start.items()}
    opt = stacked_cls(**kwargs)
    for step in range(len(active)):
        opt.step(stacked, quadratic_grads(stacked, step), active[step])
    for silo in range(3):
        params = {k: v[silo].clone().requires_grad_() for k, v in start.items()}
        reference = torch_cls(list(params.values()), **kwargs)
        for step in range(len(active)):
            if not active[step, silo]:
                continue
            grads = quadratic_grads({k: v.detach() for k, v in params.items()}, step)
            for k, p in params.items():
                p.grad = grads[k]
            reference.step()
        for k in start:
            torch.testing.assert_close(stacked[k][silo], params[k].detach(), rtol=1e-5, atol=1e-6, msg=f"{silo} {k}")


def test_an_all_active_mask_steps_exactly_like_no_mask():
    params = {k: v.float() for k, v in random_stacked(n_silos=3).items()}
    masked = {k: v.clone() for k, v in params.items()}
    plain, with_mask = StackedAdam(lr=0.01), StackedAdam(lr=0.01)
    for step in range(3):
        plain.step(params, quadratic_grads(params, step))
        with_mask.step(masked, quadratic_grads(masked, step), torch.ones(3, dtype=torch.bool))
    assert all(torch.equal(params[k], masked[k]) for k in params)
