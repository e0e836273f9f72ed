"""Typed configs: unknown keys, type errors naming the dotted field, layering of defaults/base/file/overrides."""

from __future__ import annotations

import json

import pytest

from ltfed.config import apply_overrides, differences, from_dict, load_config, to_dict
from ltfed.devices import RuntimeConfig
from ltfed.errors import ConfigError
from ltfed.run.config import RunConfig
from ltfed.train.loop import TrainConfig


def _write(tmp_path, text: str):
    path = tmp_path / "run.toml"
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ unknown keys


def test_unknown_top_level_key_is_rejected_listing_the_valid_keys():
    with pytest.raises(ConfigError) as caught:
        load_config(RunConfig, overrides=["colour=1"])

    message = str(caught.value)
    assert "colour" in message
    for valid in ("data", "model", "train", "name", "out_dir"):
        assert valid in message


def test_unknown_nested_key_is_rejected_naming_its_section_and_valid_keys(tmp_path):
    path = _write(tmp_path, "[model.backbone]\nembed_dims = 8\n")

    with pytest.raises(ConfigError) as caught:
        load_config(RunConfig, path)

    message = str(caught.value)
    assert "model.backbone" in message and "embed_dims" in message
    assert "embed_dim'" in message and "cnn_channels" in message  # the valid keys are listed


def test_unknown_key_in_an_override_is_rejected():
    with pytest.raises(ConfigError, match=r"train.*'bogus'.*valid keys.*'lr'"):
        load_config(RunConfig, overrides=["train.bogus=1"])


# ------------------------------------------------------------------------------ wrong types


@pytest.mark.parametrize("override, field", [
    ('train.lr="fast"', "train.lr"),
    ("train.epochs=1.5", "train.epochs"),
    ("train.augment_flip=1", "train.augment_flip"),
    ("model.history_len=true", "model.history_len"),
    ("model.backbone.embed_dim=fast", "model.backbone.embed_dim"),
    ('model.backbone.cnn_channels=[8, "a"]', "model.backbone.cnn_channels[1]"),
    ("model.backbone.weights=5", "model.backbone.weights"),
    ("data.world.n_episodes=[1]", "data.world.n_episodes"),
    ("name=3", "name"),
    ("train=5", "train"),
])
def test_a_wrong_type_names_the_dotted_field(override, field):
    with pytest.raises(ConfigError) as caught:
        load_config(RunConfig, overrides=[override])

    assert str(caught.value).startswith(field + ":")


def test_a_wrong_type_in_a_file_names_the_dotted_field(tmp_path):
    path = _write(tmp_path, '[train]\nlr = "fast"\n')

    with pytest.raises(ConfigError, match=r"^train\.lr: expected a number"):
        load_config(RunConfig, path)


def test_out_of_range_values_are_rejected_by_the_section():
    with pytest.raises(ConfigError, match="train.optimizer"):
        load_config(RunConfig, overrides=["train.optimizer=lbfgs"])
    with pytest.raises(ConfigError, match="train.momentum"):
        load_config(RunConfig, overrides=["train.momentum=1.0"])


# ------------------------------------------------------------------------------ layering


def test_precedence_is_defaults_then_base_then_file_then_overrides(tmp_path):
    """Each layer overrides only the keys it names; everything else falls through to the layer below."""
    base = {"name": "from_base", "train": {"lr": 0.1, "epochs": 2, "patience": 7}}
    path = _write(tmp_path, 'name = "from_file"\n[train]\nlr = 0.2\nepochs = 3\n')

    run = load_config(RunConfig, path, ["train.lr=0.3"], base=base)

    assert run.train.lr == 0.3  # override beats file, base and default
    assert run.train.epochs == 3  # file beats base
    assert run.name == "from_file"
    assert run.train.patience == 7  # base beats the default
    assert run.train.optimizer == TrainConfig().optimizer  # nobody set it: the default
    assert run.model == RunConfig().model


def test_a_file_section_merges_with_base_rather_than_replacing_it(tmp_path):
    base = {"data": {"world": {"n_episodes": 6, "height": 16}}}
    path = _write(tmp_path, "[data.world]\nheight = 24\n")

    run = load_config(RunConfig, path, base=base)

    assert run.data.world.n_episodes == 6 and run.data.world.height == 24


def test_later_overrides_win_over_earlier_ones():
    run = load_config(RunConfig, overrides=["train.lr=0.5", "train.lr=0.25"])

    assert run.train.lr == 0.25


def test_no_file_and_no_overrides_gives_the_defaults():
    assert load_config(RunConfig) == RunConfig()


# ------------------------------------------------------------------------------ override values


@pytest.mark.parametrize("text, value", [
    ("adam", "adam"),
    ("/tmp/some dir/cache", "/tmp/some dir/cache"),
    ("runs/out", "runs/out"),
    ('"quoted"', "quoted"),
    ("3", 3),
    ("0.5", 0.5),
    ("true", True),
    ("[8, 16]", [8, 16]),
])
def test_override_values_are_toml_and_bare_words_become_strings(text, value):
    assert apply_overrides({}, [f"section.key={text}"]) == {"section": {"key": value}}


def test_bare_word_overrides_reach_string_fields(tmp_path):
    run = load_config(RunConfig, overrides=["train.optimizer=adam", f"data.cache_dir={tmp_path}/cache"])

    assert run.train.optimizer == "adam"
    assert run.data.cache_dir == f"{tmp_path}/cache"


def test_an_integer_override_of_a_float_field_becomes_a_float():
    run = load_config(RunConfig, overrides=["train.lr=1"])

    assert run.train.lr == 1.0 and isinstance(run.train.lr, float)


def test_a_list_override_of_a_tuple_field_becomes_a_tuple():
    run = load_config(RunConfig, overrides=["model.backbone.cnn_channels=[8, 8, 16]"])

    assert run.model.backbone.cnn_channels == (8, 8, 16)


def test_an_override_without_equals_sign_is_rejected():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides({}, ["train.lr"])


def test_an_override_below_a_plain_value_is_rejected():
    with pytest.raises(ConfigError, match="not a section"):
        apply_overrides({"train": {"lr": 0.1}}, ["train.lr.x=1"])


def test_overrides_do_not_mutate_their_input():
    values = {"train": {"lr": 0.1}}

    apply_overrides(values, ["train.lr=0.2"])

    assert values == {"train": {"lr": 0.1}}


# ------------------------------------------------------------------------------ files


def test_a_missing_config_file_is_a_config_error(tmp_path):
    missing = tmp_path / "nope.toml"

    with pytest.raises(ConfigError, match="does not exist") as caught:
        load_config(RunConfig, missing)

    assert str(missing) in str(caught.value)


def test_a_malformed_toml_file_is_a_config_error_naming_it(tmp_path):
    path = _write(tmp_path, "[train\nlr = \n")

    with pytest.raises(ConfigError) as caught:
        load_config(RunConfig, path)

    assert str(path) in str(caught.value)


def test_to_dict_and_from_dict_round_trip_a_full_config():
    run = load_config(RunConfig, overrides=["model.backbone.cnn_channels=[8, 16]", "train.lr=0.01",
                                            "model.backbone.weights=w.safetensors"])

    assert from_dict(RunConfig, to_dict(run)) == run


# ------------------------------------------------------------------------------ moved keys


def test_a_key_moved_into_a_section_is_refused_with_its_new_place():
    with pytest.raises(ConfigError, match=r"federation.timeout_s is now federation.transport.timeout_s"):
        load_config(RunConfig, overrides=["federation.timeout_s=5"])
    with pytest.raises(ConfigError, match=r"federation.transport is now federation.transport.kind"):
        load_config(RunConfig, overrides=["federation.transport=distributed"])
    with pytest.raises(ConfigError, match=r"federation.overlay is now federation.dfl.overlay"):
        load_config(RunConfig, overrides=["federation.overlay=mst"])
    with pytest.raises(ConfigError, match=r"federation.algorithm is now federation.sfl.algorithm"):
        load_config(RunConfig, overrides=["federation.algorithm=fedprox"])


def test_the_runtime_keys_left_the_train_section_and_name_their_new_place():
    with pytest.raises(ConfigError, match=r"^train.device is now runtime.device$"):
        load_config(RunConfig, overrides=["train.device=cpu"])
    with pytest.raises(ConfigError, match=r"^train.cpu_heap is now runtime.cpu_heap$"):
        load_config(RunConfig, overrides=["train.cpu_heap=system", "train.lr=0.01"])
    run = load_config(RunConfig, overrides=["runtime.device=cpu", "runtime.precision=bf16", "runtime.compile=on"])
    assert (run.runtime.device, run.runtime.precision, run.runtime.compile) == ("cpu", "bf16", "on")


def test_a_retired_key_is_refused_saying_why_and_dropped_from_a_stored_config(tmp_path):
    from ltfed.run.config import read_run_config

    with pytest.raises(ConfigError, match=r"^model.fusion.contraction is no longer a key: the fusion always "
                                          r"contracts the modalities fewest tokens first"):
        load_config(RunConfig, overrides=["model.fusion.contraction=modality_order"])
    old = to_dict(RunConfig())
    old["model"]["fusion"]["contraction"] = "modality_order"  # written when the key existed
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert read_run_config(tmp_path) == RunConfig()


def test_a_run_directory_written_with_the_runtime_in_train_is_read_with_it_in_runtime(tmp_path):
    from ltfed.run.config import read_run_config

    old = to_dict(RunConfig())
    del old["runtime"]
    old["train"].update(device="cpu", precision="bf16", compile="on", cpu_heap="system")
    (tmp_path / "config.json").write_text(json.dumps(old))

    run = read_run_config(tmp_path)

    assert run.runtime == RuntimeConfig(device="cpu", precision="bf16", compile="on", cpu_heap="system")
    assert run.train == RunConfig().train


def test_a_resume_may_change_the_whole_runtime_and_nothing_of_the_recipe():
    from ltfed.run.config import resume_changes

    stored = RunConfig()
    moved = load_config(RunConfig, overrides=["runtime.device=cpu", "runtime.precision=bf16", "runtime.compile=on",
                                              "runtime.cpu_heap=system", "federation.rounds=9"])
    assert resume_changes(stored, moved) == []
    assert resume_changes(stored, load_config(RunConfig, overrides=["train.lr=0.01"])) == ["train.lr: 0.001 -> 0.01"]


def test_a_run_directory_written_before_the_sections_is_read_with_its_keys_moved(tmp_path):
    from ltfed.run.config import read_run_config

    old = to_dict(RunConfig())
    federation = old["federation"]
    for section in ("monitor", "transport", "cost"):
        del federation[section]
    for section in ("sfl", "dfl"):
        del federation[section]
    federation.update(scenario="dfl", transport="distributed", timeout_s=7.0, backend="gloo", eval_every=3,
                      model_selection="last", checkpoint_every=2, model_bits=64.0, compute_ms=None,
                      overlay="mst", algorithm="fedavg", fedprox_mu=0.2, weight_by_data=True, aggregation="mean",
                      trim_fraction=0.3)
    (tmp_path / "config.json").write_text(json.dumps(old))

    fed = read_run_config(tmp_path).federation

    assert (fed.transport.kind, fed.transport.timeout_s, fed.transport.backend) == ("distributed", 7.0, "gloo")
    assert (fed.monitor.eval_every, fed.monitor.model_selection, fed.monitor.checkpoint_every) == (3, "last", 2)
    assert (fed.cost.model_bits, fed.cost.compute_ms) == (64.0, None)
    assert fed.dfl.overlay == "mst" and (fed.sfl.fedprox_mu, fed.sfl.weight_by_data, fed.sfl.trim_fraction) == (
        0.2, True, 0.3)


def test_the_algorithm_keys_leave_out_what_never_changes_the_parameters():
    from ltfed.federated.config import FederationConfig, MonitorConfig, TransportConfig

    base = FederationConfig(scenario="dfl")
    watched = FederationConfig(scenario="dfl", monitor=MonitorConfig(eval_every=9),
                               transport=TransportConfig(kind="distributed", timeout_s=1.0))

    assert base.algorithm_keys() == watched.algorithm_keys()
    assert base.algorithm_keys() != FederationConfig(scenario="dfl", local_steps=2).algorithm_keys()


@pytest.mark.parametrize("name", ["../../x", "/abs", "", ".", "..", "a/b", "a\\b", " padded", "bad\nname", "tab\tbed",
                                  "bell\x07"])
def test_a_run_name_must_be_one_folder_inside_out_dir(name):
    with pytest.raises(ConfigError, match="is not a run name"):
        RunConfig(name=name)


def test_a_run_name_longer_than_a_folder_name_may_be_is_refused():
    with pytest.raises(ConfigError, match="too long"):
        RunConfig(name="r" * 300)
    RunConfig(name="r" * 200)


def test_a_toml_file_that_is_not_utf8_is_a_config_error_naming_it(tmp_path):
    path = tmp_path / "run.toml"
    path.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ConfigError, match="not UTF-8") as caught:
        load_config(RunConfig, path)
    assert str(path) in str(caught.value)


@pytest.mark.parametrize("key", ["train.seed", "federation.seed", "data.split_seed", "data.world.seed"])
def test_a_negative_seed_is_refused_naming_its_key(key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(RunConfig, None, [f"{key}=-1"])


def test_a_non_finite_world_range_is_refused_naming_it():
    with pytest.raises(ConfigError, match="speed_mps"):
        load_config(RunConfig, None, ["data.world.speed_mps=[nan, 5.0]"])


def test_every_model_name_is_checked_before_anything_runs():
    with pytest.raises(ConfigError, match=r"models: unknown 'nope'; valid: \["):
        load_config(RunConfig, overrides=["models=['lttd', 'nope']"])


def test_differences_name_every_changed_leaf_and_nothing_else():
    old = {"a": {"b": 1, "c": 2}, "d": [1, 2]}
    assert differences(old, {"a": {"b": 1, "c": 3}, "d": [1, 2]}) == ["a.c: 2 -> 3"]
    assert differences(old, {"a": {"b": 5, "c": 2}, "d": [2]}) == ["a.b: 1 -> 5", "d: [1, 2] -> [2]"]
    assert differences(old, json.loads(json.dumps(old))) == []
    assert differences({"a": 1}, {}) == ["a: 1 -> null"]


def test_a_stored_config_that_predates_a_key_reads_it_with_the_default_it_was_written_with(tmp_path):
    from ltfed.models.lttd import LTTDConfig
    from ltfed.run.config import read_run_config

    assert LTTDConfig().lag_embedding == "after_activation"  # today's default, for new configs
    assert load_config(RunConfig).model.fusion.lag_embedding == "after_activation"
    old = to_dict(RunConfig())
    del old["model"]["fusion"]["lag_embedding"]  # a run written before the key existed
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert read_run_config(tmp_path).model.fusion.lag_embedding == "before_activation"
    # a stored key is kept, whichever it is
    for value in ("before_activation", "after_activation"):
        old["model"]["fusion"]["lag_embedding"] = value
        (tmp_path / "config.json").write_text(json.dumps(old))
        assert read_run_config(tmp_path).model.fusion.lag_embedding == value
    # a whole section missing predates the key as well
    del old["model"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert read_run_config(tmp_path).model.fusion.lag_embedding == "before_activation"
