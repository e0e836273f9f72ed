"""`runtime.device`: auto, cpu, cuda, cuda:N; CUDA where there is none is one line, before anything is written."""

from __future__ import annotations

import platform
import resource
import subprocess
import sys

import numpy as np
import pytest
import torch
from tiny import TINY_MODEL, TINY_WORLD, run_cli

from ltfed.data.windows import RunBatch
from ltfed.devices import RuntimeConfig, check_device_name, model_device, resolve_device, to_device
from ltfed.errors import ConfigError
from ltfed.federated.config import FederationConfig
from ltfed.run.config import RunConfig
from ltfed.train.loop import TrainConfig

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.parametrize("name", ["auto", "cpu", "cuda", "cuda:0", "cuda:3"])
def test_device_names_are_auto_cpu_cuda_and_cuda_n(name):
    check_device_name("runtime.device", name)
    assert RuntimeConfig(device=name).device == name


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:x", "CPU", "", "mps"])
def test_other_names_are_refused_naming_the_field(name):
    with pytest.raises(ConfigError, match="runtime.device: .* is not a device; use auto, cpu, cuda or cuda:N"):
        RuntimeConfig(device=name)


def test_auto_and_cpu_resolve_to_a_device_torch_has():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@NO_CUDA
def test_cuda_without_a_gpu_is_one_clear_error():
    with pytest.raises(ConfigError, match="runtime.device = cuda: torch .* sees no CUDA device here"):
        resolve_device("cuda")


@NO_CUDA
def test_ltfed_train_on_cuda_without_a_gpu_exits_2_in_one_line_and_writes_nothing(tmp_path, capsys):
    code, _ = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", "runtime.device=cuda", "--out", str(tmp_path),
                      "--name", "gpu", "--models", "lttd", "--no-progress")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "runtime.device = cuda" in err
    assert not (tmp_path / "gpu").exists()


def test_federated_scenarios_take_a_cuda_device_like_centralised_runs():
    """The federated engines and transports honour runtime.device (tests/federated/test_federated_devices.py);
    whether the device exists is checked where it is used, before any work."""
    for scenario in ("cll", "sfl", "dfl"):
        assert RunConfig(runtime=RuntimeConfig(device="cuda"), federation=FederationConfig(scenario=scenario))


def test_on_the_cpu_a_batch_and_a_tensor_stay_where_they_are():
    batch = RunBatch(images=None, steering_rad=torch.zeros(2, 4), valid=torch.ones(2, 4, dtype=torch.bool),
                     history_len=1)
    assert batch.to(torch.device("cpu")) is batch
    tensor = torch.ones(3)
    assert to_device(tensor, torch.device("cpu")) is tensor and to_device(None, torch.device("cpu")) is None
    assert model_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    assert model_device(torch.nn.Identity()) == torch.device("cpu")


@CUDA
def test_a_tiny_run_trains_and_evaluates_on_cuda_and_its_checkpoint_loads_on_the_cpu(tmp_path):
    from ltfed.checkpoint import load_model

    code, out = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", "runtime.device=cuda", "--set", "train.epochs=1",
                        "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path), "--name", "gpu",
                        "--models", "lttd", "--no-progress")
    assert code == 0, out
    model, _, extra = load_model(tmp_path / "gpu" / "lttd")
    assert model_device(model).type == "cpu" and extra["summary"]["test_ground_truth"]["rmse"] > 0


def test_precisions_are_fp32_bf16_and_auto_and_auto_picks_bf16_only_where_it_is_fast():
    from ltfed.devices import has_fast_bf16, resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("auto", cpu) == ("bf16" if has_fast_bf16(cpu) else "fp32")
    with pytest.raises(ConfigError, match="runtime.precision"):
        RuntimeConfig(precision="fp16")


def test_bf16_training_runs_its_products_in_bfloat16_and_keeps_an_fp32_loss_and_fp32_weights(tmp_path):
    from ltfed.data.world import WorldConfig, generate_world
    from ltfed.devices import autocast
    from ltfed.models import ModelConfig, build
    from ltfed.models.backbones import BackboneConfig
    from ltfed.train.loop import masked_mse, sample_batches, tile_runs, train_model

    world = generate_world(WorldConfig(n_episodes=3, frames_per_episode=24, height=16, width=32))
    config = ModelConfig(name="lttd", history_len=3, backbone=BackboneConfig(image_height=16, image_width=32,
                                                                             embed_dim=16, cnn_channels=(8, 8, 16, 16)))
    torch.manual_seed(0)
    model = build(config)
    model.set_steering_statistics(0.0, 0.1)
    train = TrainConfig(epochs=1, runs_per_batch=4, targets_per_run=8)
    batch = next(iter(sample_batches(world, tile_runs(world, targets_per_run=8), train, 3,
                                     np.random.default_rng(0), with_images=True)))
    frames = batch.images[:, 0]
    full = model.encode(frames)[0]
    with autocast("bf16"):
        reduced = model.encode(frames)[0].float()
        assert masked_mse(model, batch).dtype == torch.float32
    assert not torch.equal(full, reduced) and torch.allclose(full, reduced, atol=0.05)  # products in bfloat16
    result = train_model(model, world, None, train, progress=False,
                         runtime=RuntimeConfig(precision="bf16", device="cpu"))
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert torch.isfinite(torch.tensor(result.history[-1]["train_loss"]))


HEAP_PROBE = """
import resource, sys
import torch
from ltfed.devices import configure_cpu_heap
retained = configure_cpu_heap(sys.argv[1])
faults = []
for _ in range(8):  # a step's large tensors (40 to 80 MiB) allocated, written and freed together, as training's
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    step = [torch.empty(n << 20).fill_(1.0) for n in (10, 16, 20)]
    del step
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(retained, sum(faults[1:]))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="runtime.cpu_heap acts on glibc's malloc only")
def test_a_retained_cpu_heap_reuses_freed_large_blocks_instead_of_faulting_in_fresh_pages():
    """glibc unmaps each freed block above 32 MiB and maps fresh zero pages for the next (a page fault per 4
    KiB, every step); with runtime.cpu_heap = retain later steps reuse the freed memory (not all of it: an
    aligned block does not always fit the hole a freed one left)."""
    counts = {}
    for mode in ("system", "retain"):
        out = subprocess.run([sys.executable, "-c", HEAP_PROBE, mode], capture_output=True, text=True, check=True)
        retained, faults = out.stdout.split()
        counts[mode] = int(faults)
        assert retained == str(mode == "retain")
    pages = 7 * (46 << 20) * 4 // resource.getpagesize()  # 7 steps of 46 Mi floats
    assert counts["system"] > pages * 0.9  # the premise: every block faulted in again
    assert counts["retain"] < counts["system"] / 2


def test_cpu_heap_is_retain_or_system():
    from ltfed.devices import configure_cpu_heap

    assert RuntimeConfig().cpu_heap == "retain"
    with pytest.raises(ConfigError, match="runtime.cpu_heap"):
        RuntimeConfig(cpu_heap="jemalloc")
    with pytest.raises(ConfigError, match="runtime.cpu_heap"):
        configure_cpu_heap("never")
    assert configure_cpu_heap("system") in (False, True)  # "system" changes nothing: the earlier state stays


# ----------------------------------------------------------------------------- runtime.compile


def test_compile_is_off_or_on_and_off_leaves_the_step_as_it_is():
    from ltfed.devices import compiled

    assert RuntimeConfig().compile == "off"
    with pytest.raises(ConfigError, match="runtime.compile"):
        RuntimeConfig(compile="yes")
    step = lambda x: x + 1  # noqa: E731
    assert compiled(step, "off", "cpu", "the step") is step


def test_compile_on_gives_the_eager_values():
    from ltfed.devices import compiled, compiler_works

    x = torch.randn(4, 8)
    step = lambda x: torch.softmax(x, dim=-1) * torch.sigmoid(x)  # noqa: E731
    fast = compiled(step, "on", "cpu", "the step")
    assert fast is not step and compiler_works("cpu") is None  # this machine has gcc
    torch.testing.assert_close(fast(x), step(x))


NO_COMPILER = """
import warnings, torch, torch._inductor.config as inductor_config
inductor_config.cpp.cxx = ("/nonexistent/c++",)  # as on a machine with no C++ compiler
from ltfed.devices import compiled
step = lambda x: x + 1
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    assert compiled(step, "on", "cpu", "the step") is step
    assert compiled(step, "on", "cpu", "the other step") is step  # probed once: the same answer
print("|".join(str(w.message) for w in caught if str(w.message).startswith("runtime.compile")))
"""


def test_without_a_working_compiler_compile_on_warns_and_runs_the_step_eagerly():
    """In a process of its own: inductor remembers a compiler it found broken."""
    out = subprocess.run([sys.executable, "-c", NO_COMPILER], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().split("|")
    assert first.startswith("runtime.compile: torch.compile does not work here (InvalidCxxCompiler: No working "
                            "C++ compiler found") and first.endswith("the step runs eagerly")
    assert second.endswith("the other step runs eagerly")
