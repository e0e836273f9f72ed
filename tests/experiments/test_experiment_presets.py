"""The table presets: every row and column the paper's tables need, the trivial baselines, both
test modes, and cell configs that resolve (and fit their topologies) in every budget."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError
from ltfed.experiments.presets import (BUDGETS, METHODS, TABLE1, TABLE2, TABLE3, TABLES, budget_overrides,
                                       trivial_cells)
from ltfed.experiments.runner import plan, resolve_cell
from ltfed.federated.topology import TOPOLOGY_DIR_ENV
from ltfed.data.splits import split_episodes

TRIVIAL_MODELS = {"constant", "previous_steering", "steering_ar"}
REFERENCE_TOPOLOGIES = Path("/work/shared/topologies")


def cells_by_label(table):
    return {(c.row, c.column): c for c in table.cells}


def test_the_federated_methods_are_scenario_algorithm_overlay_combinations():
    expected = {
        "fedavg": {"federation.scenario": "sfl", "federation.sfl.algorithm": "fedavg"},
        "fedprox": {"federation.scenario": "sfl", "federation.sfl.algorithm": "fedprox"},
        "star": {"federation.scenario": "dfl", "federation.dfl.overlay": "star"},
        "matcha": {"federation.scenario": "dfl", "federation.dfl.overlay": "matcha"},
        "mbst": {"federation.scenario": "dfl", "federation.dfl.overlay": "mbst"},
        "ring_dpasgd": {"federation.scenario": "dfl", "federation.dfl.overlay": "ring"},
    }
    for name, overrides in expected.items():
        assert METHODS[name].overrides == overrides, name


def test_table1_has_every_method_in_its_scenario_and_ours_in_all_three():
    cells = cells_by_label(TABLE1)
    expected = {
        ("MobileNet-V2", "CLL"): ("mobilenet", "cll"), ("DroNet", "CLL"): ("dronet", "cll"),
        ("Full fusion (HPO-like)", "CLL"): ("full_fusion", "cll"),
        ("FedAvg", "SFL"): ("dronet", "fedavg"), ("FedProx", "SFL"): ("dronet", "fedprox"),
        ("STAR", "SFL"): ("dronet", "star"),
        ("MATCHA", "DFL"): ("dronet", "matcha"), ("MBST", "DFL"): ("dronet", "mbst"),
        ("FADNet-like", "DFL"): ("fadnet", "ring_dpasgd"),
        ("LTTD (ours)", "CLL"): ("lttd", "cll"), ("LTTD (ours)", "SFL"): ("lttd", "fedavg"),
        ("LTTD (ours)", "DFL"): ("lttd", "ring_dpasgd"),
    }
    for label, (model, method) in expected.items():
        assert label in cells, label
        assert (cells[label].model, cells[label].method) == (model, method), label
    assert {c.column for c in TABLE1.cells} == {"CLL", "SFL", "DFL", "closed form"}
    for key in ("rmse_gt", "mae_gt", "params", "cycle_time_ms"):
        assert key in TABLE1.metrics


def test_table2_crosses_lttd_and_full_fusion_with_the_three_input_sets():
    for inputs in ("image+frames", "image+steering", "all"):
        lttd = cells_by_label(TABLE2)[("LTTD (ours)", inputs)]
        full = cells_by_label(TABLE2)[("Full fusion (HPO-like)", inputs)]
        for budget in ("small", "full"):
            assert resolve_cell(lttd, table="table2", budget=budget).model.fusion.inputs == inputs
            assert resolve_cell(full, table="table2", budget=budget).model.full_fusion.inputs == inputs
    assert {"rmse_gt", "params", "latency_ms"} <= set(TABLE2.metrics)


def test_table3_crosses_the_three_topologies_with_the_three_architectures():
    cells = TABLE3.cells
    pairs = {(c.overrides.get("federation.topology"), c.model) for c in cells if c.model not in TRIVIAL_MODELS}
    assert pairs == {(t, m) for t in ("gaia", "nws", "exodus") for m in ("fadnet", "single_frame", "lttd")}
    assert all(c.method == "ring_dpasgd" for c in cells if c.model not in TRIVIAL_MODELS)


@pytest.mark.parametrize("name", sorted(TABLES))
def test_every_table_shows_the_trivial_baselines_and_both_test_modes(name):
    table = TABLES[name]
    assert TRIVIAL_MODELS <= {c.model for c in table.cells}
    assert {"rmse_gt", "rmse_cl"} <= set(table.metrics)  # ground-truth history and closed loop
    assert len({c.id for c in table.cells}) == len(table.cells)


@pytest.mark.parametrize("budget", ["small", "full"])
def test_the_table3_world_leaves_a_train_episode_for_each_of_exoduss_79_silos(budget):
    run = resolve_cell(TABLE3.cells[0], table="table3", budget=budget)
    n = run.data.world.n_episodes
    stand_in = DrivingRecording(frames=np.zeros((n, 1, 1, 3), np.uint8), steering_rad=np.zeros(n, np.float32),
                                episode=np.arange(n, dtype=np.int64), conditions=[{} for _ in range(n)])
    assert split_episodes(stand_in, run.data).train.n_episodes >= 79


@pytest.mark.parametrize("budget", ["small", "medium", "full", "tiny"])
@pytest.mark.parametrize("name", ["table1", "table2", "regimes", "driving"])
def test_every_cell_resolves_and_fits_its_topology(name, budget, tmp_path):
    runs = plan(TABLES[name], budget=budget, seeds=2, out=tmp_path)

    assert len(runs) == 2 * len(TABLES[name].cells)
    seeds = {(r.run.train.seed, r.run.federation.seed, r.run.data.world.seed, r.run.data.split_seed) for r in runs}
    assert seeds == {(0, 0, 0, 0), (1, 1, 1, 1)}  # a seed is another world and split, not only another init
    assert len({r.run_dir for r in runs}) == len(runs)  # one run directory per cell and seed


def test_the_regimes_table_crosses_both_regimes_and_scenarios_with_every_baseline():
    from ltfed.experiments.presets import REGIME_TABLE

    columns = {"2 fps CLL", "2 fps DFL", "10 fps CLL", "10 fps DFL"}
    assert {c.column for c in REGIME_TABLE.cells} == columns
    for column in columns:
        models = {c.model for c in REGIME_TABLE.cells if c.column == column}
        assert models == {"lttd", "gru", "concat_mlp", "single_frame", "steering_ar", "previous_steering",
                          "constant"}, column
    for c in REGIME_TABLE.cells:
        run = resolve_cell(c, table="regimes", budget="medium")
        assert run.data.world.fps == (10.0 if c.column.startswith("10 fps") else 2.0)
        assert run.federation.scenario == ("cll" if c.column.endswith("CLL") else "dfl")
    assert BUDGETS["medium"].seeds == 3


def test_table3_plans_with_exodus_when_the_topology_folder_is_set(monkeypatch, tmp_path):
    if not (REFERENCE_TOPOLOGIES / "exodus.gml").is_file():
        pytest.skip(f"reference topology {REFERENCE_TOPOLOGIES / 'exodus.gml'} is not available")
    monkeypatch.setenv(TOPOLOGY_DIR_ENV, str(REFERENCE_TOPOLOGIES))

    runs = plan(TABLE3, budget="small", seeds=1, out=tmp_path)

    assert {r.run.federation.topology for r in runs} == {"gaia", "nws", "exodus"}


def test_table3_without_the_topology_folder_fails_before_training_naming_it(monkeypatch, tmp_path):
    monkeypatch.delenv(TOPOLOGY_DIR_ENV, raising=False)

    with pytest.raises(ConfigError, match=TOPOLOGY_DIR_ENV):
        plan(TABLE3, budget="small", seeds=1, out=tmp_path)


def test_a_world_too_small_for_the_topology_is_refused_naming_the_field(tmp_path):
    with pytest.raises(ConfigError, match="data.world.n_episodes"):
        plan(TABLE2, budget="small", seeds=1, out=tmp_path, overrides=["data.world.n_episodes=8"])


def test_user_overrides_reach_every_cell_and_win_over_the_budget(tmp_path):
    runs = plan(TABLE2, budget="small", seeds=1, out=tmp_path, overrides=["federation.rounds=3", "train.seed=7"])

    assert {r.run.federation.rounds for r in runs} == {3}
    assert {r.run.train.seed for r in runs} == {7}
    assert all(r.run_dir.name == "seed7" for r in runs)


def test_unknown_budget_and_bad_seed_count_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="budget"):
        budget_overrides("huge", "table1")
    with pytest.raises(ConfigError, match="--seeds"):
        plan(TABLE2, budget="small", seeds=0, out=tmp_path)


def test_the_small_budget_trains_end_to_end_with_the_data_budget_of_its_epochs():
    small = budget_overrides("small", "table1")
    assert "model.backbone.frozen" not in small  # backbones train, as in the paper
    assert small["federation.rounds"] == 0 and small["train.epochs"] == 6  # federated: the epochs' data budget
    assert "end to end" in BUDGETS["small"].note
    assert all(c.model in TRIVIAL_MODELS for c in trivial_cells("x"))


def test_the_driving_table_drives_each_model_after_behaviour_cloning_and_after_dagger_in_both_regimes():
    from ltfed.experiments.presets import DRIVING_TABLE

    trained = [c for c in DRIVING_TABLE.cells if c.model not in TRIVIAL_MODELS]
    assert {(c.model, c.column) for c in trained} == {(m, r) for m in ("lttd", "gru", "single_frame")
                                                      for r in ("2 fps", "10 fps")}
    for c in DRIVING_TABLE.cells:
        run = resolve_cell(c, table="driving", budget="medium")
        assert run.data.world.fps == (10.0 if c.column == "10 fps" else 2.0)
        # at least 4 km of held-out test drives per seed in each regime
        assert run.drive.test_episodes == (10 if c.column == "10 fps" else 4)
        assert run.drive.frames_per_episode == (600 if c.column == "10 fps" else None)
        assert run.train.dagger.iterations == (2 if c.row.endswith("DAgger") else 0)
        # LTTD reads its history's provenance where DAgger's rollouts teach it what its own angles are
        assert run.model.fusion.history_provenance == (c.model == "lttd" and c.row.endswith("DAgger"))
        assert run.federation.scenario == "cll"
    assert {"drive_ipk", "autonomy", "rmse_gt"} <= set(DRIVING_TABLE.metrics)


def test_a_dagger_cell_reads_its_models_row_not_the_behaviour_cloned_one_kept_before_it():
    from ltfed.config import load_config
    from ltfed.experiments.runner import cell_row
    from ltfed.run.config import RunConfig

    run = load_config(RunConfig, None, ['model.name="lttd"'])
    rows = [{"model": "lttd-bc", "test_drive": 14.0}, {"model": "lttd", "test_drive": 0.5}]
    assert cell_row(rows, run)["model"] == "lttd"
    assert cell_row([{"model": "gru"}], load_config(RunConfig, None, ['model.name="gru"']))["model"] == "gru"
