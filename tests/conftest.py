"""Shared fixtures: one torch thread, tiny recordings and tiny models.

Everything here is small on purpose (16x32 frames, a 20k-parameter LTTD) so the whole suite runs in
minutes on two CPU cores (`make test`: two pytest-xdist workers, one torch thread each).
"""

from __future__ import annotations

import os

# numpy's BLAS with 2 threads on a loaded 2-core machine is up to 100x slower (eigvalsh): one thread
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from dataclasses import replace
from typing import Callable

import numpy as np
import pytest
import torch

from tiny import TINY_BUDGET

from ltfed.data.recording import DrivingRecording
from ltfed.experiments.presets import BUDGETS
from ltfed.models import ModelConfig, SteeringModel, build
from ltfed.models.backbones import BackboneConfig
from ltfed.models.baselines import FullFusionConfig
from ltfed.models.lttd import LTTDConfig

BUDGETS[TINY_BUDGET.name] = TINY_BUDGET  # `ltfed experiment --budget tiny`: the experiment tests' budget

HEIGHT, WIDTH = 16, 32
HISTORY_LEN = 3


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Two-thread runs are erratic on this shared 2-core machine; tiny batches are faster on one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_recording(lengths: list[int], *, height: int = HEIGHT, width: int = WIDTH, seed: int = 0,
                   episode_ids: list[int] | None = None) -> DrivingRecording:
    """Episodes of the given lengths: random uint8 frames, smooth-ish random steering (rad)."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    ids = episode_ids if episode_ids is not None else list(range(len(lengths)))
    frames = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    steering = (0.1 * np.cumsum(rng.normal(size=n)) / np.sqrt(np.arange(1, n + 1))).astype(np.float32)
    episode = np.concatenate([np.full(length, eid, dtype=np.int64) for length, eid in zip(lengths, ids)])
    return DrivingRecording(frames=frames, steering_rad=steering, episode=episode,
                            conditions=[{} for _ in lengths], name="tiny")


@pytest.fixture
def recording_factory() -> Callable[..., DrivingRecording]:
    """`recording_factory([lengths...], height=, width=, seed=, episode_ids=)` -> a DrivingRecording."""
    return make_recording


@pytest.fixture
def tiny_recording() -> DrivingRecording:
    """Three episodes of unequal length (7, 12, 5 frames) with non-sequential ids."""
    return make_recording([7, 12, 5], episode_ids=[4, 0, 9])


@pytest.fixture
def tiny_model_config() -> ModelConfig:
    """A small LTTD (swap `name` with dataclasses.replace for the baselines) at 16x32."""
    return ModelConfig(
        name="lttd",
        history_len=HISTORY_LEN,
        backbone=BackboneConfig(image_height=HEIGHT, image_width=WIDTH, embed_dim=16, cnn_channels=(8, 8, 16, 16),
                                resnet_channels=(8, 8, 16), mobilenet_width_mult=0.25),
        fusion=LTTDConfig(hidden_dim=32, slices=4, joint_dim=32),
        head_hidden_dim=16,
        full_fusion=FullFusionConfig(frames_dim=4, steering_dim=3, image_dim=6, joint_dim=16),
    )


def make_model(config: ModelConfig, name: str | None = None, *, seed: int = 0) -> SteeringModel:
    """A seeded model in eval mode, with non-trivial steering statistics and, as if partway through
    training, non-zero weights where a fresh model has zeros: the steering highway (the AR baseline's
    and LTTD's, fitted in closed form before training, and LTTD's weights on its own predictions) and
    LTTD's output layer (zero while the highway alone predicts)."""
    if name is not None:
        config = replace(config, name=name)
    torch.manual_seed(seed)
    model = build(config)
    model.set_steering_statistics(0.03, 0.2)
    highway = getattr(model, "highway", None)
    if highway is not None:
        with torch.no_grad():
            highway.weights.copy_(torch.linspace(-0.3, 0.6, config.history_len))
            highway.bias.fill_(0.1)
            if highway.own_weights is not None:  # the weights on the model's own predictions (closed loop)
                highway.own_weights.copy_(torch.linspace(0.4, -0.2, config.history_len))
            if hasattr(model, "output"):
                torch.nn.init.normal_(model.output[-1].weight, std=0.1)
    return model.eval()


@pytest.fixture
def model_factory(tiny_model_config) -> Callable[..., SteeringModel]:
    """`model_factory(name, seed=0)` -> a tiny model of that registered name, in eval mode."""
    return lambda name="lttd", seed=0: make_model(tiny_model_config, name, seed=seed)


@pytest.fixture
def compile_without_codegen(monkeypatch):
    """torch.compile with the "aot_eager" backend for the test: dynamo's capture and AOT autograd's joint graph,
    what inductor is handed, run by torch's own kernels. What the runtime.compile tests check is how compiling
    composes with vmap, autograd and the steps; inductor's C++ code generation costs about a minute per model on
    a fresh machine and is exercised by tests/test_devices.py on a small function."""
    import functools

    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend="aot_eager"))
