"""Checkpoints: `<stem>.safetensors` + `<stem>.json` round trips, clear errors, atomic overwrite."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import ltfed.checkpoint as checkpoint_module
from ltfed.checkpoint import load_model, save_model
from ltfed.errors import CheckpointError
from ltfed.models import MODELS, build
from ltfed.train.evaluate import predict

MODEL_NAMES = sorted(MODELS)


def _trained_looking(model):
    """Move BatchNorm running statistics off their defaults so the round trip has something to keep."""
    if model.uses_images:
        model.train()
        with torch.no_grad():
            model.encode(torch.rand(4, 3, 16, 32, generator=torch.Generator().manual_seed(3)))
    return model.eval()


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_round_trip_gives_identical_predictions_and_config(model_factory, tiny_model_config, tiny_recording,
                                                           tmp_path, name):
    config = replace(tiny_model_config, name=name)
    model = _trained_looking(model_factory(name))
    stem = tmp_path / name

    save_model(model, config, stem, extra={"label": name})
    loaded, loaded_config, meta = load_model(stem)

    assert (tmp_path / f"{name}.safetensors").is_file() and (tmp_path / f"{name}.json").is_file()
    assert loaded_config == config
    assert type(loaded) is type(model)
    assert meta["label"] == name and meta["format_version"] == checkpoint_module.FORMAT_VERSION
    assert not loaded.training
    original_state, loaded_state = model.state_dict(), loaded.state_dict()
    assert original_state.keys() == loaded_state.keys()
    for key in original_state:
        assert torch.equal(original_state[key], loaded_state[key]), key
    for mode in ("ground_truth", "closed_loop"):
        np.testing.assert_array_equal(predict(loaded, tiny_recording, history_mode=mode),
                                      predict(model, tiny_recording, history_mode=mode))


@pytest.fixture
def saved(model_factory, tiny_model_config, tmp_path) -> Path:
    """A valid LTTD checkpoint at `tmp_path / "model"`; returns the stem."""
    stem = tmp_path / "model"
    save_model(model_factory("lttd"), tiny_model_config, stem)
    return stem


@pytest.mark.parametrize("suffix", [".json", ".safetensors"])
def test_a_missing_file_raises_checkpoint_error_naming_it(saved, suffix):
    missing = saved.with_suffix(suffix)
    missing.unlink()

    with pytest.raises(CheckpointError, match="missing") as caught:
        load_model(saved)

    assert str(missing) in str(caught.value)


def test_a_corrupt_safetensors_file_raises_checkpoint_error_naming_it(saved):
    weights = saved.with_suffix(".safetensors")
    weights.write_bytes(b"\x00\x01 this is not a safetensors file" * 10)

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    assert str(weights) in str(caught.value)


def test_a_truncated_safetensors_file_raises_checkpoint_error(saved):
    weights = saved.with_suffix(".safetensors")
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    assert str(weights) in str(caught.value)


def test_a_description_naming_an_unknown_model_raises_checkpoint_error_naming_it(saved):
    meta_path = saved.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta["model"]["name"] = "no_such_model"
    meta_path.write_text(json.dumps(meta))

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    message = str(caught.value)
    assert str(meta_path) in message and "no_such_model" in message


def test_a_description_that_is_not_json_raises_checkpoint_error(saved):
    meta_path = saved.with_suffix(".json")
    meta_path.write_text("{ not json")

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    assert str(meta_path) in str(caught.value)


def test_weights_of_another_architecture_raise_checkpoint_error(saved, model_factory, tiny_model_config, tmp_path):
    """The JSON says LTTD but the tensors are the AR baseline's: refuse rather than half-load."""
    other = tmp_path / "other"
    save_model(model_factory("steering_ar"), replace(tiny_model_config, name="steering_ar"), other)
    saved.with_suffix(".safetensors").write_bytes(other.with_suffix(".safetensors").read_bytes())

    with pytest.raises(CheckpointError, match="do not match"):
        load_model(saved)


def test_failure_mid_write_leaves_the_old_checkpoint_intact(saved, model_factory, tiny_model_config,
                                                            tiny_recording, monkeypatch):
    """Saving over a checkpoint and crashing halfway keeps the previous files, with no temporary left over."""
    old_model, _, _ = load_model(saved)
    old_predictions = predict(old_model, tiny_recording)
    before = {p.name: p.read_bytes() for p in saved.parent.iterdir()}
    real_save_file = checkpoint_module.save_file

    def half_then_crash(tensors, filename, *args, **kwargs):
        real_save_file(tensors, filename, *args, **kwargs)
        data = Path(filename).read_bytes()
        Path(filename).write_bytes(data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module, "save_file", half_then_crash)

    with pytest.raises(OSError, match="disk full"):
        save_model(model_factory("lttd", seed=1), tiny_model_config, saved)

    after = {p.name: p.read_bytes() for p in saved.parent.iterdir()}
    assert after == before
    reloaded, _, _ = load_model(saved)
    np.testing.assert_array_equal(predict(reloaded, tiny_recording), old_predictions)


def test_weights_of_another_size_raise_checkpoint_error(saved, model_factory, tiny_model_config, tmp_path):
    """Same architecture, other widths (e.g. a JSON edited after training): a CheckpointError, not a RuntimeError."""
    narrow = replace(tiny_model_config, backbone=replace(tiny_model_config.backbone, embed_dim=8))
    other = tmp_path / "narrow"
    save_model(build(narrow), narrow, other)
    weights = saved.with_suffix(".safetensors")
    weights.write_bytes(other.with_suffix(".safetensors").read_bytes())

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    assert str(weights) in str(caught.value)


@pytest.mark.parametrize("text", ["[]", '{"model": 5}', '{"model": null}'])
def test_a_description_of_the_wrong_shape_raises_checkpoint_error(saved, text):
    meta_path = saved.with_suffix(".json")
    meta_path.write_text(text)

    with pytest.raises(CheckpointError) as caught:
        load_model(saved)

    assert str(meta_path) in str(caught.value)


def test_a_checkpoint_written_before_a_default_changed_keeps_its_meaning(tiny_model_config, tiny_recording, tmp_path):
    """`model.fusion.lag_embedding` became "after_activation" by default; a checkpoint written before the key
    existed has no such key. Its weights would load under either meaning, so the description must say which:
    it reads as "before_activation" (`LTTDConfig.STORED_DEFAULTS`) and predicts exactly as it did."""
    from conftest import make_model

    config = replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, lag_embedding="before_activation"))
    model = make_model(config)
    with torch.no_grad():  # a trained lag embedding: the two meanings give different predictions
        model.fusion.lag_embedding["frames"].normal_(generator=torch.Generator().manual_seed(5))
    stem = tmp_path / "old"
    save_model(model, config, stem)
    meta = json.loads(stem.with_suffix(".json").read_text())
    del meta["model"]["fusion"]["lag_embedding"]  # as an ltfed before the key wrote it
    stem.with_suffix(".json").write_text(json.dumps(meta))

    loaded, loaded_config, _ = load_model(stem)

    assert loaded_config.fusion.lag_embedding == "before_activation" and loaded_config == config
    np.testing.assert_array_equal(predict(loaded, tiny_recording), predict(model, tiny_recording))
    other = build(replace(config, fusion=replace(config.fusion, lag_embedding="after_activation")))
    other.load_state_dict(model.state_dict())  # the same weights, today's default meaning
    assert not np.allclose(predict(other.eval(), tiny_recording), predict(model, tiny_recording))


def test_a_checkpoint_with_non_finite_weights_is_refused_naming_the_file(model_factory, tiny_model_config, tmp_path):
    import torch

    from ltfed.checkpoint import load_model, save_model
    from ltfed.errors import CheckpointError

    model = model_factory()
    with torch.no_grad():
        next(p for p in model.parameters() if p.is_floating_point()).fill_(float("nan"))
    save_model(model, tiny_model_config, tmp_path / "diverged")
    with pytest.raises(CheckpointError, match=r"diverged\.safetensors: .*NaN or infinite"):
        load_model(tmp_path / "diverged")
