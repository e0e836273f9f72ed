"""What a run needs of the machine, checked before anything is allocated or written.

`check_fits(run)` (from the config alone) and `check_fits(run, splits)` (once the data is read)
refuse a run that cannot work, with one line naming the config values behind it:
- a `runtime.device` this machine does not have (CUDA without a GPU);
- more silos than training episodes (every silo needs one whole episode);
- more memory than the machine has, summing what is certain to be held at once: the embedded
  world's frames (uint8), the model (fp32 weights; trained ones also hold a gradient and Adam's two
  moments: 16 bytes each), every silo's copy of it in a federation, DFL's consensus matrix, and the
  epoch schedule centralised training tiles up front.
Activations and caches come on top, so this is a floor: a refused run could never fit, an accepted one
may still need more. The limit is the machine's physical memory (not what is free now, so a busy
machine never refuses a run that fits once it is idle).
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ltfed.config import differences, to_dict
from ltfed.errors import ConfigError

if TYPE_CHECKING:
    from ltfed.data.splits import Splits
    from ltfed.models import ModelConfig
    from ltfed.run.config import RunConfig

BYTES_PER_TRAINED_PARAMETER = 16  # fp32 weight + gradient + Adam's first and second moments
BYTES_PER_FROZEN_PARAMETER = 4
BYTES_PER_SCHEDULED_RUN = 24  # one (first_target, episode_start, episode_stop) int64 row


def physical_memory_bytes() -> int | None:
    """The machine's physical memory (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def model_bytes(config: ModelConfig) -> tuple[int, str]:
    """(bytes to train `config`'s model, its largest parameter 'name (shape)'), counted on the meta
    device: nothing is allocated however large the config."""
    import torch

    from ltfed.models import build

    with torch.device("meta"):
        model = build(config)
    total, largest = 0, (0, "")
    for name, parameter in model.named_parameters():
        total += parameter.numel() * (BYTES_PER_TRAINED_PARAMETER if parameter.requires_grad
                                      else BYTES_PER_FROZEN_PARAMETER)
        if parameter.numel() > largest[0]:
            largest = (parameter.numel(), f"{name} {' x '.join(map(str, parameter.shape))}")
    total += sum(buffer.numel() * buffer.element_size() for buffer in model.buffers())
    return total, largest[1]


def _size(n_bytes: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n_bytes < 1000 or unit == "PB":
            return f"{n_bytes:,.3g} {unit}"
        n_bytes /= 1000
    raise AssertionError


def _model_keys_set(config: ModelConfig) -> str:
    """The model config values this run sets away from the defaults (not the frame size: the data sets it)."""
    from ltfed.models import ModelConfig

    shown = []
    for line in differences(to_dict(ModelConfig(name=config.name)), to_dict(config)):
        key, change = line.split(": ", 1)
        if not key.startswith("backbone.image_"):
            shown.append(f"model.{key}={change.split(' -> ', 1)[1]}")
    return f"; set in this run: {', '.join(shown)}" if shown else ""


def check_fits(run: RunConfig, splits: Splits | None = None, *, memory_bytes: int | None = None) -> None:
    """ConfigError (one line) if `run` cannot work on this machine; `splits`: the data once read
    (then the silos are checked against its training episodes and the epoch schedule is counted)."""
    from ltfed.devices import training_device
    from ltfed.models import MODELS

    # a CUDA device this machine lacks (on torch.distributed: a GPU per local rank): refused before anything else
    training_device(run.runtime.device, run.federation.transport.kind == "distributed")
    memory = physical_memory_bytes() if memory_bytes is None else memory_bytes
    cache = Path(run.data.cache_dir)
    if cache.exists() and not cache.is_dir():
        raise ConfigError(f"data.cache_dir: {cache} is a file, not a folder: choose another --cache-dir")
    fed = run.federation
    n_silos = 1
    if fed.scenario != "cll":
        from ltfed.federated.rounds import read_availability_trace
        from ltfed.federated.topology import topology_size

        n_silos = topology_size(fed.topology)
        if fed.availability.trace:  # a bad trace: one line before any folder or data work
            read_availability_trace(fed.availability.trace, n_silos)
        if fed.transport.kind == "distributed":  # a torchrun launch that cannot work: before any folder
            from ltfed.federated.distributed import check_launch

            check_launch(fed.transport, n_silos)
        n_train = splits.train.n_episodes if splits is not None else _embedded_train_episodes(run)
        if n_train is not None and n_silos > n_train:
            data = ("the data's split" if splits is not None or run.data.source != "embedded"
                    else f"data.world.n_episodes={run.data.world.n_episodes}")
            raise ConfigError(f"federation.topology: {fed.topology} has {n_silos} silos but {data} leaves {n_train} "
                              f"training episodes: every silo needs at least one whole episode")
    needs: list[tuple[int, str]] = []
    if run.data.source == "embedded" and splits is None:
        w = run.data.world
        frames = w.n_episodes * w.frames_per_episode * w.height * w.width * 3
        needs.append((frames, f"data.world: {w.n_episodes:,} episodes x {w.frames_per_episode:,} frames of "
                              f"{w.height} x {w.width} x 3 bytes are {_size(frames)} of frames; lower "
                              f"data.world.n_episodes, frames_per_episode, height or width"))
    for name in run.models or (run.model.name,):
        if name not in MODELS:
            continue  # RunConfig refuses it first
        config = replace(run.model, name=name)
        one, largest = model_bytes(config)
        copies = n_silos if fed.scenario != "cll" else 1
        where = f" x {n_silos} silos" if copies > 1 else ""
        needs.append((one * copies, f"model {name}: {_size(one)} to train (largest parameter {largest}){where}"
                                    f"{_model_keys_set(config)}"))
    if fed.scenario == "dfl":
        needs.append((8 * n_silos ** 2, f"federation.topology: the {n_silos} x {n_silos} consensus matrix"))
    if fed.scenario == "cll" and splits is not None:
        per_epoch = math.ceil(splits.train.n_frames / run.train.targets_per_run) + splits.train.n_episodes
        schedule = float(run.train.epochs) * per_epoch * BYTES_PER_SCHEDULED_RUN
        needs.append((schedule, f"train.epochs={run.train.epochs}: the schedule of every epoch's {per_epoch:,} runs is "
                                f"tiled up front ({_size(schedule)})"))
    if memory is None or not needs:
        return
    total = float(sum(n for n, _ in needs))
    if total > memory:
        biggest = max(needs, key=lambda need: need[0])[1]
        raise ConfigError(f"this run needs at least {_size(total)} of memory, more than this machine's "
                          f"{_size(memory)}: {biggest}")


def _embedded_train_episodes(run: RunConfig) -> int | None:
    """The training episodes the embedded world's split will leave (None for real data: known once read),
    from the same split on a stand-in recording of one 1 x 1 frame per episode."""
    if run.data.source != "embedded":
        return None
    from ltfed.data.recording import DrivingRecording
    from ltfed.data.splits import split_episodes

    n = run.data.world.n_episodes
    if n > 1_000_000:
        return None  # the frames check refuses it without building a stand-in this large
    stand_in = DrivingRecording(frames=np.zeros((n, 1, 1, 3), dtype=np.uint8), steering_rad=np.zeros(n, np.float32),
                                episode=np.arange(n, dtype=np.int64), conditions=[{} for _ in range(n)])
    return split_episodes(stand_in, run.data).train.n_episodes
