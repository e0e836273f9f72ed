"""Runs that cannot fit the machine are refused from their config, before anything is allocated or written."""

from __future__ import annotations

from dataclasses import replace

import pytest
from tiny import TINY_MODEL, TINY_WORLD, run_cli

from ltfed.config import load_config
from ltfed.errors import ConfigError
from ltfed.models import ModelConfig, build
from ltfed.run.resources import BYTES_PER_FROZEN_PARAMETER, BYTES_PER_TRAINED_PARAMETER, check_fits, model_bytes
from ltfed.run.config import RunConfig


def run_config(*overrides: str) -> RunConfig:
    return load_config(RunConfig, None, list(overrides))


def test_model_bytes_counts_trained_and_frozen_parameters_without_allocating_them():
    config = ModelConfig(name="lttd", backbone=replace(ModelConfig().backbone, frozen=True))
    model = build(config)
    trained = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    buffers = sum(b.numel() * b.element_size() for b in model.buffers())
    assert frozen > 0
    assert model_bytes(config)[0] == (trained * BYTES_PER_TRAINED_PARAMETER + frozen * BYTES_PER_FROZEN_PARAMETER
                                      + buffers)
    huge = ModelConfig(name="lttd", history_len=10**9)
    assert model_bytes(huge)[0] > 10**12  # counted on the meta device: this line allocates nothing


@pytest.mark.parametrize("override, named", [
    ("model.history_len=1000000000", "model.history_len=1000000000"),
    ("model.fusion.joint_dim=100000000", "model.fusion.joint_dim=100000000"),
    ("data.world.n_episodes=1000000000", "data.world.n_episodes"),
])
def test_a_config_larger_than_the_machine_is_refused_naming_the_value(override, named):
    with pytest.raises(ConfigError, match=rf"needs at least .* of memory, more than this machine's .*{named}"):
        check_fits(run_config(override, 'models=["lttd"]'))


def test_the_check_is_against_the_memory_given(tmp_path):
    run = run_config('models=["lttd"]')
    check_fits(run, memory_bytes=64 * 2**30)
    with pytest.raises(ConfigError, match="more than this machine's 1 MB"):
        check_fits(run, memory_bytes=10**6)


def test_more_silos_than_training_episodes_is_refused_without_drawing_the_topology():
    run = run_config('federation.scenario="dfl"', 'federation.topology="synthetic:20000"')
    with pytest.raises(ConfigError, match="synthetic:20000 has 20000 silos .* 70 training episodes"):
        check_fits(run)


@pytest.mark.parametrize("override, named", [
    ("model.history_len=1000000000", "model.history_len"),
    ("train.epochs=100000000000000000000", "train.epochs=100000000000000000000"),
])
def test_the_cli_refuses_with_one_line_and_writes_no_folder(tmp_path, capsys, override, named):
    code, _ = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", override, "--set", f"data.cache_dir={tmp_path}/c",
                      "--out", str(tmp_path / "runs"), "--name", "big", "--models", "lttd", "--no-progress")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and named in err
    assert not (tmp_path / "runs" / "big").exists()


def test_a_machine_with_fewer_gpus_than_its_ranks_is_refused_before_anything_is_written(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    for key, value in {"RANK": "0", "WORLD_SIZE": "11", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"}.items():
        monkeypatch.setenv(key, value)  # a torchrun rank of Gaia's 11
    distributed = ("federation.scenario=dfl", "federation.transport.kind=distributed", "runtime.device=cuda")
    with pytest.raises(ConfigError, match="runtime.device"):
        check_fits(run_config(*distributed))  # rank 0 has its GPU; its sibling has none: both stop here
    check_fits(run_config(*distributed[:2], "runtime.device=auto"))  # auto: every rank of the machine on the CPU
