"""`runtime.device` on every federated path: the simulator's two engines, the algorithms, the resumable
state, torch.distributed's per-rank device and Flower's vehicles. On the CPU: explicit cpu is bit for bit
the default, CUDA where there is none is one line before any work, and every tensor stays on the model's
device (the algorithms are checked on the `meta` device, which no CPU default can hide). With a GPU: a
2-round simulator run per engine (skipped without one)."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_leaves
from test_simulator import FROZEN, TINY, TRAIN, brightness_world, final_parameters
from tiny import TINY_MODEL, TINY_WORLD, run_cli

from ltfed.data.features import encode_recording
from ltfed.data.windows import RunBatch
from ltfed.devices import RuntimeConfig, rank_device
from ltfed.errors import ConfigError
from ltfed.federated import algorithms as alg
from ltfed.federated.config import FederationConfig, MonitorConfig, TransportConfig
from ltfed.federated.rounds import Mixing
from ltfed.federated.simulator import run_federation
from ltfed.federated.state import read_federation_state
from ltfed.models import build
from ltfed.run.config import RunConfig
from ltfed.train.loop import TrainConfig

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
RING = torch.tensor([[0.5, 0, 0.5], [0.5, 0.5, 0], [0, 0.5, 0.5]])
NO_DROPOUT = dataclasses.replace(TINY, fusion=dataclasses.replace(TINY.fusion, dropout=0.0))


def engine_inputs(engine: str):
    """(template, silos, features) of a small 3-silo federation for `engine` (batched: a frozen backbone)."""
    silos = brightness_world(3)
    torch.manual_seed(0)
    template = build(FROZEN if engine == "batched" else NO_DROPOUT)
    features = [encode_recording(template, s) for s in silos] if engine == "batched" else None
    return template, silos, features


def federate(template, silos, features, fed: FederationConfig, train: TrainConfig, **kwargs):
    """(the global model, the log) of `run_federation` over the ring, from a copy of `template`."""
    log: list[dict] = []
    model = run_federation(copy.deepcopy(template), silos, silos[0], fed, train, mixing=Mixing(matrix=RING),
                           features=features, test_features=features[0] if features else None, progress=False,
                           log=log.append, **kwargs)
    return model, log


# --------------------------------------------------------------------------- explicit cpu is the default


@pytest.mark.parametrize("engine, scenario, optimizer", [("loop", "dfl", "adam"), ("loop", "sfl", "rmsprop"),
                                                         ("batched", "dfl", "adam"), ("batched", "sfl", "rmsprop")])
def test_train_device_cpu_gives_bit_identical_results_to_the_default(engine, scenario, optimizer):
    template, silos, features = engine_inputs(engine)
    fed = FederationConfig(scenario=scenario, rounds=3, local_steps=2, engine=engine, participation=0.67,
                           monitor=MonitorConfig(eval_every=1))
    train = dataclasses.replace(TRAIN, optimizer=optimizer)
    default_model, default_log = federate(template, silos, features, fed, train)
    cpu_model, cpu_log = federate(template, silos, features, fed, train, runtime=RuntimeConfig(device="cpu"))
    for name, value in final_parameters(default_model).items():
        assert torch.equal(final_parameters(cpu_model)[name], value), name
    def lines(log: list[dict]) -> list[str]:  # as metrics.jsonl holds them (NaN for a silo that did not train)
        return [json.dumps({k: v for k, v in e.items() if k != "seconds"}) for e in log]

    assert lines(cpu_log) == lines(default_log)
    assert all(e["test_rmse"] > 0 for e in cpu_log)
    moved = [k for k, v in final_parameters(template).items() if not torch.equal(final_parameters(cpu_model)[k], v)]
    assert moved  # it trained


@pytest.mark.parametrize("engine", ["loop", "batched"])
def test_train_precision_bf16_runs_the_silos_forward_passes_in_bfloat16_close_to_fp32(engine):
    template, silos, features = engine_inputs(engine)
    fed = FederationConfig(scenario="dfl", rounds=2, local_steps=2, engine=engine, monitor=MonitorConfig(eval_every=1))
    fp32_model, fp32_log = federate(template, silos, features, fed, TRAIN)
    bf16_model, bf16_log = federate(template, silos, features, fed, TRAIN, runtime=RuntimeConfig(precision="bf16"))
    fp32, bf16 = final_parameters(fp32_model), final_parameters(bf16_model)
    assert any(not torch.equal(bf16[k], v) for k, v in fp32.items())  # autocast took effect (also under vmap)
    start = final_parameters(template)
    for name, value in [(k, v) for k, v in fp32.items() if v.is_floating_point()]:  # bf16 roundings of the steps
        assert value.dtype == bf16[name].dtype == torch.float32, name  # parameters and state stay fp32
        moved = (value - start[name]).norm()
        assert (bf16[name] - value).norm() <= 0.5 * moved + 1e-6, name
    assert all(abs(b["train_loss"] - f["train_loss"]) < 0.1 * f["train_loss"] for b, f in zip(bf16_log, fp32_log))


# --------------------------------------------------------------------------- CUDA where there is none


@NO_CUDA
@pytest.mark.parametrize("scenario", ["sfl", "dfl"])
def test_ltfed_train_federated_on_cuda_without_a_gpu_exits_2_in_one_line_and_writes_nothing(tmp_path, capsys,
                                                                                           scenario):
    code, _ = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", "runtime.device=cuda", "--set",
                      f"federation.scenario={scenario}", "--set", "federation.topology=synthetic:3",
                      "--out", str(tmp_path), "--name", "gpu", "--models", "lttd", "--no-progress")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "runtime.device = cuda" in err and "sees no CUDA device" in err and "Traceback" not in err
    assert not (tmp_path / "gpu").exists()


@NO_CUDA
def test_the_simulator_refuses_cuda_without_a_gpu_before_any_work(tmp_path):
    template, silos, _ = engine_inputs("loop")
    before = final_parameters(template)
    fed = FederationConfig(scenario="dfl", rounds=2, monitor=MonitorConfig(checkpoint_every=1))
    with pytest.raises(ConfigError, match="runtime.device = cuda:1: torch .* sees no CUDA device here"):
        run_federation(template, silos, None, fed, TRAIN, runtime=RuntimeConfig(device="cuda:1"),
                       mixing=Mixing(matrix=RING), progress=False, state_path=tmp_path / "state.safetensors")
    assert not (tmp_path / "state.safetensors").exists()
    assert all(torch.equal(v, before[k]) for k, v in template.state_dict().items())  # not even the statistics


def test_federated_runs_accept_cuda_and_distributed_runs_refuse_a_fixed_gpu():
    for scenario in ("sfl", "dfl"):  # the device is checked where it is used (`resolve_device`)
        RunConfig(runtime=RuntimeConfig(device="cuda"), federation=FederationConfig(scenario=scenario))
    distributed = FederationConfig(scenario="dfl", transport=TransportConfig(kind="distributed"))
    RunConfig(runtime=RuntimeConfig(device="cuda"), federation=distributed)
    with pytest.raises(ConfigError, match="runtime.device = cuda:1: on torch.distributed each rank trains on its own "
                                          "GPU, cuda:LOCAL_RANK"):
        RunConfig(runtime=RuntimeConfig(device="cuda:1"), federation=distributed)


# --------------------------------------------------------------------------- torch.distributed: a GPU per local rank


def test_a_rank_trains_on_the_gpu_of_its_local_rank(monkeypatch):
    cpu = torch.device("cpu")
    assert rank_device("cpu", 0, 2) == cpu
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert rank_device("auto", 1, 2) == cpu
    with pytest.raises(ConfigError, match="runtime.device = cuda: torch .* sees no CUDA device here"):
        rank_device("cuda", 0, 1)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert rank_device("cuda", 1, 2) == torch.device("cuda", 1) and rank_device("auto", 1, 2) == torch.device("cuda", 1)
    assert rank_device("auto", 1, 4) == cpu  # not every rank of this machine has a GPU: all stay on the CPU
    with pytest.raises(ConfigError, match=r"LOCAL_RANK = 2 has no GPU of its own \(this machine has 2: cuda:0 to "
                                          r"cuda:1; one GPU per local rank\); start at most 2 rank\(s\) per machine"):
        rank_device("cuda", 2, 4)
    with pytest.raises(ConfigError, match=r"LOCAL_RANK 2 to 3 of this machine's 4 ranks have no GPU"):
        rank_device("cuda", 0, 4)  # a rank with a GPU stops with its siblings, not after a timeout
    with pytest.raises(ConfigError, match=r"LOCAL_RANK 2 of this machine's 3 ranks have no GPU"):
        rank_device("cuda", 1, 3)
    with pytest.raises(ConfigError, match="cuda:LOCAL_RANK; set runtime.device = cuda"):
        rank_device("cuda:0", 0, 1)


def test_a_rank_whose_local_rank_has_no_gpu_is_refused_before_it_joins(monkeypatch):
    from ltfed.federated.distributed import run_dfl_rank

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)  # joining would fail with another error (how to launch)
    template, silos, _ = engine_inputs("loop")
    fed = FederationConfig(scenario="dfl", rounds=1, transport=TransportConfig(kind="distributed"))
    with pytest.raises(ConfigError, match="LOCAL_RANK = 1 has no GPU of its own"):
        run_dfl_rank(template, silos[0], None, fed, TRAIN, runtime=RuntimeConfig(device="cuda"),
                     mixing=Mixing(matrix=RING), progress=False)


# --------------------------------------------------------------------------- tensors stay on the model's device


def test_every_batch_is_sent_to_the_models_device_by_both_engines(monkeypatch):
    import ltfed.federated.engines as engines

    sent: list[torch.device] = []
    real_to, real_to_device = RunBatch.to, engines.to_device

    def spy_to(batch, device):
        sent.append(device)
        return real_to(batch, device)

    def spy_to_device(tensor, device):
        sent.append(device)
        return real_to_device(tensor, device)

    monkeypatch.setattr(RunBatch, "to", spy_to)
    monkeypatch.setattr(engines, "to_device", spy_to_device)
    for engine in ("loop", "batched"):
        template, silos, features = engine_inputs(engine)
        sent.clear()
        fed = FederationConfig(scenario="dfl", rounds=2, local_steps=2, engine=engine)
        model = run_federation(copy.deepcopy(template), silos, None, fed, TRAIN, runtime=RuntimeConfig(device="cpu"),
                               mixing=Mixing(matrix=RING), features=features, progress=False)  # no evaluation
        # rounds x local steps x (loop: one batch per silo; batched: tokens, steering, valid and targets stacked)
        assert sent == [torch.device("cpu")] * (2 * 2 * (3 if engine == "loop" else 4)), engine
        assert all(p.device.type == "cpu" for p in model.parameters())


@pytest.mark.parametrize("engine", ["loop", "batched"])
def test_the_engines_keep_their_state_on_the_models_device(engine):
    from ltfed.federated.engines import ENGINES
    from ltfed.federated.silo import silo_stream

    template, silos, features = engine_inputs(engine)
    streams = [silo_stream(s, TRAIN, template, 0, i, features[i] if features else None) for i, s in enumerate(silos)]
    runner = ENGINES[engine](template, streams, TRAIN)
    assert runner.device == torch.device("cpu")
    losses = runner.local_steps(2, 1e-3, None, torch.tensor([True, False, True]))
    assert losses[1] != losses[1] and all(v > 0 for v in (losses[0], losses[2]))  # the absent silo: NaN
    assert {v.device for v in runner.stacked_state().values()} == {torch.device("cpu")}
    assert {v.device for v in runner.optimizer_state().values()} == {torch.device("cpu")}


META = torch.device("meta")
MOVES = {torch.Tensor.to, torch.Tensor.copy_, torch.Tensor.cpu}  # the operations meant to cross devices


class OneDevice(TorchFunctionMode):
    """Fails any torch operation whose tensor arguments (other than 0-d ones, which torch lets cross) are on
    more than one device, as CUDA would, where the meta device alone lets some through."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        leaves = tree_leaves((args, kwargs))
        devices = {t.device for t in leaves if isinstance(t, torch.Tensor) and t.dim() > 0}
        if len(devices) > 1 and func not in MOVES:
            raise AssertionError(f"{getattr(func, '__name__', func)} mixes devices {sorted(map(str, devices))}")
        return func(*args, **kwargs)


def meta_stacked(n: int = 3) -> dict[str, torch.Tensor]:
    return {"w": torch.empty(n, 4, 2, device=META), "b": torch.empty(n, 2, device=META),
            "count": torch.zeros(n, dtype=torch.int64, device=META)}


def test_the_algorithms_return_their_results_on_their_inputs_device():
    """Control tensors (weights, participation, consensus matrices) on the CPU, parameters elsewhere: every
    result is on the parameters' device (`meta` here: a device that is not the CPU, without a GPU)."""
    stacked = meta_stacked()
    weights = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    participation = torch.tensor([True, False, True])
    with OneDevice():
        outputs = [alg.fedavg(stacked, weights, participation), alg.fedavg_round(stacked, weights, participation),
                   alg.robust_average(stacked, participation), alg.robust_average(stacked, method="trimmed_mean"),
                   alg.mix(stacked, RING.double()), alg.broadcast(alg.fedavg(stacked), 3),
                   alg.unflatten(*alg.flatten(stacked))]
        flat, _ = alg.flatten(stacked)
        mixed_row = alg.mix_one({0: flat[0], 2: flat[2]}, RING[0].double())
        global_params = {k: v[0] for k, v in stacked.items()}
        penalty = alg.fedprox_penalty({k: stacked[k] for k in ("w", "b")}, global_params, 0.1)
    for out in outputs:
        assert {v.device for v in out.values()} == {META}
    assert mixed_row.device == META and penalty.device == META
    assert alg.fedprox_penalty({}, {}, 0.1).device == torch.device("cpu")
    with pytest.raises(AssertionError, match="mixes devices"), OneDevice():  # the detector detects
        torch.ones(2) + torch.ones(2, device=META)


@pytest.mark.parametrize("optimizer", [alg.StackedSGD(lr=0.1, momentum=0.9), alg.StackedAdam(lr=0.1),
                                       alg.StackedRMSprop(lr=0.1, momentum=0.5),
                                       alg.StackedAdam(lr=torch.tensor([0.1, 0.2, 0.3]))],
                         ids=["sgd", "adam", "rmsprop", "adam-per-silo-lr"])
def test_the_stacked_optimisers_keep_their_buffers_on_the_parameters_device(optimizer):
    params = {k: v for k, v in meta_stacked().items() if k != "count"}
    grads = {k: torch.empty_like(v) for k, v in params.items()}
    with OneDevice():
        optimizer.step(params, grads)
        optimizer.step(params, grads, active=torch.tensor([True, False, True]))  # silos on different clocks (Adam)
        optimizer.step(params, grads)
    for kind, store in optimizer.state.items():
        expected = torch.device("cpu") if kind == "step" else META  # Adam's counters: on the CPU, as torch.optim's
        assert all(v.device == expected for v in store.values()), kind
    if isinstance(optimizer, alg.StackedAdam):
        assert optimizer.state["step"]["w"].tolist() == [3, 2, 3]
    saved = {k: torch.zeros(v.shape, dtype=v.dtype) if v.is_meta else v for k, v in optimizer.state_dict().items()}
    optimizer.load_state_dict(saved)  # as a state file gives it back: on the CPU
    optimizer.to(META)
    for kind, store in optimizer.state.items():
        assert all(v.device == (torch.device("cpu") if kind == "step" else META) for v in store.values()), kind


def test_a_federation_state_is_saved_from_cpu_tensors_without_a_cuda_generator(tmp_path):
    template, silos, features = engine_inputs("batched")
    fed = FederationConfig(scenario="dfl", rounds=2, engine="batched", monitor=MonitorConfig(checkpoint_every=1))
    federate(template, silos, features, fed, TRAIN, runtime=RuntimeConfig(device="cpu"),
             state_path=tmp_path / "state.safetensors")
    _, tensors = read_federation_state(tmp_path / "state.safetensors")
    assert "rng/cuda" not in tensors and {v.device.type for v in tensors.values()} == {"cpu"}
    assert tensors["model/steering_mean"].shape[0] == 3  # every silo's state


# --------------------------------------------------------------------------- Flower: the vehicle's device


def test_a_vehicle_asked_for_cuda_without_a_gpu_refuses_before_it_reads_its_data(tmp_path, monkeypatch):
    pytest.importorskip("flwr", reason="Flower is not installed")
    from flwr.app import Context, RecordDict

    from ltfed.config import to_dict
    from ltfed.federated.flower.app import client_train

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    run = RunConfig(model=NO_DROPOUT, train=TRAIN, runtime=RuntimeConfig(device="cuda"),
                    federation=FederationConfig(scenario="sfl", rounds=1))
    context = Context(run_id=1, node_id=7, state=RecordDict(), run_config={"run": json.dumps(to_dict(run))},
                      node_config={"data": f"folder:{tmp_path}/missing", "silo": 0})
    with pytest.raises(ConfigError, match="runtime.device = cuda: torch .* sees no CUDA device here"):
        client_train(None, context)  # the message is not even read: the device comes first


def test_flower_vehicles_on_an_explicit_cpu_end_with_the_defaults_model_bit_for_bit(tmp_path, monkeypatch):
    pytest.importorskip("flwr", reason="Flower is not installed")
    from test_flower import flower_run, in_process_run, make_world, server_context, set_task_identity

    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main

    set_task_identity(monkeypatch)
    sources, cache = make_world(tmp_path / "world")
    states = []
    for device in ("auto", "cpu"):
        run = flower_run(cache)
        run = dataclasses.replace(run, runtime=RuntimeConfig(device=device))
        grid, run_config = in_process_run(run, sources, tmp_path / device)
        server_main(grid, server_context(run_config))
        states.append(load_model(tmp_path / device / run.model.name)[0].state_dict())
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


# --------------------------------------------------------------------------- on a GPU


@CUDA
@pytest.mark.parametrize("engine, scenario", [("loop", "dfl"), ("batched", "dfl"), ("loop", "sfl"),
                                              ("batched", "sfl")])
def test_a_two_round_federation_runs_on_cuda_close_to_the_cpu_and_its_state_resumes_on_the_cpu(tmp_path, engine,
                                                                                              scenario):
    template, silos, features = engine_inputs(engine)
    fed = FederationConfig(scenario=scenario, rounds=2, local_steps=2, engine=engine, participation=0.67,
                           monitor=MonitorConfig(checkpoint_every=1, eval_every=1))
    cuda_model, cuda_log = federate(template, silos, features, fed, TRAIN, runtime=RuntimeConfig(device="cuda"),
                                    state_path=tmp_path / "cuda.safetensors")
    cpu_model, cpu_log = federate(template, silos, features, fed, TRAIN, runtime=RuntimeConfig(device="cpu"))
    assert all(p.device.type == "cuda" for p in cuda_model.parameters())
    for name, value in final_parameters(cpu_model).items():  # cuDNN/TF32 reorder sums: close, not bit for bit
        torch.testing.assert_close(final_parameters(cuda_model)[name].cpu(), value, rtol=1e-2, atol=1e-3, msg=name)
    assert [e["round"] for e in cuda_log] == [1, 2] and all(e["test_rmse"] > 0 for e in cuda_log)
    _, tensors = read_federation_state(tmp_path / "cuda.safetensors")
    assert "rng/cuda" in tensors and {v.device.type for v in tensors.values()} == {"cpu"}
    resumed_fed = dataclasses.replace(fed, rounds=3)  # the GPU's state goes on on the CPU
    resumed, _ = federate(template, silos, features, resumed_fed, TRAIN, runtime=RuntimeConfig(device="cpu"),
                          state_path=tmp_path / "cuda.safetensors", resume=True)
    assert all(p.device.type == "cpu" for p in resumed.parameters())


@CUDA
def test_ltfed_train_dfl_on_cuda_trains_and_its_checkpoint_loads_on_the_cpu(tmp_path):
    from ltfed.checkpoint import load_model
    from ltfed.devices import model_device

    code, out = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", "runtime.device=cuda", "--set",
                        "federation.scenario=dfl", "--set", "federation.topology=synthetic:3", "--set",
                        "federation.rounds=2", "--set", "model.backbone.frozen=true", "--set",
                        f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path), "--name", "gpu", "--models",
                        "lttd", "--no-progress")
    assert code == 0, out
    model, _, extra = load_model(tmp_path / "gpu" / "lttd")
    assert model_device(model).type == "cpu" and extra["summary"]["test_ground_truth"]["rmse"] > 0
    assert extra["summary"]["engine"] == "batched"
