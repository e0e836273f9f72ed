"""Federated method presets, the paper's tables as data, and the compute budgets.

A `Method` is a named combination of `federation.*` settings (scenario + algorithm + overlay);
a `Cell` is one entry of a table: (row label, column label, model, method, extra overrides);
a `Table` is its cells plus how to label and caption them. Every table also carries the trivial
baselines (constant, previous steering, steering autoregression), so a reader sees how much of a
score the steering history alone explains.

Overrides are flat `{"section.key": value}` dicts (the `--set` keys), applied in this order:
budget base -> budget per-table -> cell -> the user's `--set` -> `--data` -> the seed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from ltfed.errors import ConfigError

# ----------------------------------------------------------------------------- federated methods


@dataclass(frozen=True)
class Method:
    """How a cell is trained: `federation.*` overrides; `label` is what the table prints."""

    name: str
    label: str
    overrides: dict[str, Any]
    note: str = ""


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("cll", "centralised", {"federation.scenario": "cll"}),
    Method("fedavg", "FedAvg", {"federation.scenario": "sfl", "federation.sfl.algorithm": "fedavg"}),
    Method("fedprox", "FedProx", {"federation.scenario": "sfl", "federation.sfl.algorithm": "fedprox"}),
    # A = 11^T/n on the star overlay: with full participation this is FedAvg's average; the paper's
    # STAR (Sattler et al.) also compresses the updates, which ltfed does not implement.
    Method("star", "DPASGD, star overlay", {"federation.scenario": "dfl", "federation.dfl.overlay": "star"},
           note="STAR = DPASGD on the star overlay (A = 11ᵀ/n), i.e. FedAvg's average with full participation; "
                "the update compression of Sattler et al. is not implemented"),
    Method("matcha", "DPASGD, MATCHA", {"federation.scenario": "dfl", "federation.dfl.overlay": "matcha"}),
    Method("mbst", "DPASGD, MBST overlay", {"federation.scenario": "dfl", "federation.dfl.overlay": "mbst"}),
    Method("ring_dpasgd", "DPASGD, ring overlay", {"federation.scenario": "dfl", "federation.dfl.overlay": "ring"}),
    Method("complete_dpasgd", "DPASGD, complete overlay",
           {"federation.scenario": "dfl", "federation.dfl.overlay": "complete"}),
)}

# ----------------------------------------------------------------------------- cells and tables


@dataclass(frozen=True)
class Cell:
    """One table entry: `model` trained with `method` (a METHODS key) plus `overrides`."""

    row: str
    column: str
    model: str
    method: str = "cll"
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"cell {self.row!r}: unknown method {self.method!r}; valid: {sorted(METHODS)}")

    @property
    def id(self) -> str:
        """The cell's folder name: row and column, lower case, runs of other characters as '-'."""
        return slug(f"{self.row}--{self.column}")

    def config_overrides(self) -> dict[str, Any]:
        """Flat `section.key` overrides of this cell (model, method, then its own)."""
        return {"model.name": self.model, **METHODS[self.method].overrides, **self.overrides}


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9+]+", "-", text.lower()).strip("-").replace("+", "_")


def cell(row: str, column: str, model: str, method: str = "cll", **overrides: Any) -> Cell:
    """`Cell` with overrides as keyword arguments whose `__` stands for a dot: model__fusion__inputs=..."""
    return Cell(row, column, model, method, {k.replace("__", "."): v for k, v in overrides.items()})


def trivial_cells(column: str) -> tuple[Cell, ...]:
    """The steering-only baselines (fitted in closed form: the same fit in every scenario)."""
    return (
        cell("Constant (training mean)", column, "constant"),
        cell("Previous steering", column, "previous_steering"),
        cell("Steering AR (previous angles)", column, "steering_ar"),
    )


@dataclass(frozen=True)
class Table:
    """A table preset. `metrics` are the columns printed after the labels (keys of `METRICS`)."""

    name: str
    title: str
    row_header: str
    column_header: str
    cells: tuple[Cell, ...]
    metrics: tuple[str, ...]
    caption: str

    def __post_init__(self) -> None:
        ids = [c.id for c in self.cells]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"table {self.name}: two cells share a folder name: {sorted(ids)}")


# metric key -> (column title, where it sits in a `train_and_evaluate` summary, digits; 0 = integer)
METRICS: dict[str, tuple[str, tuple[str, ...], int]] = {
    "rmse_gt": ("RMSE (gt history)", ("test_ground_truth", "rmse"), 4),
    "rmse_cl": ("RMSE (closed loop)", ("test_closed_loop", "rmse"), 4),
    "mae_gt": ("MAE (gt history)", ("test_ground_truth", "mae"), 4),
    "mae_cl": ("MAE (closed loop)", ("test_closed_loop", "mae"), 4),
    "params": ("trainable params", ("trainable_parameters",), 0),
    "latency_ms": ("inference ms/frame (p50)", ("latency", "p50_ms"), 2),
    "cycle_time_ms": ("avg cycle time (ms, simulated)", ("cycle_time_ms",), 1),
    "train_seconds": ("train wall-clock (s)", ("train_seconds",), 0),
    # closed-loop test drives (`drive.test_episodes` of the embedded world, the model driving by itself)
    "drive_ipk": ("interventions / km (test drives)", ("test_drive", "interventions_per_km"), 2),
    "autonomy": ("autonomy % (test drives)", ("test_drive", "autonomy_pct"), 1),
    "drive_offset": ("mean abs offset m (test drives)", ("test_drive", "mean_abs_offset_m"), 3),
}
CLOSED_LOOP_METRICS = {"rmse_cl": "rmse_gt", "mae_cl": "mae_gt"}

HONESTY = ("Closed loop: the model's own previous predictions fill its steering history, as when it drives "
           "by itself; `=` marks a model that reads no previous steering (closed loop equals ground-truth "
           "history). The constant / previous-steering / steering-AR rows use no image at all: they show how "
           "much of a score the steering history alone explains.")

# ------------------------------------------------------------------------- Table I: methods x scenario

TABLE1 = Table(
    name="table1",
    title="Table I: methods × learning scenario (CLL, SFL, DFL) on one topology",
    row_header="method", column_header="scenario",
    cells=(
        # CLL: single-frame vision and temporal networks, trained centrally
        cell("MobileNet-V2", "CLL", "mobilenet"),
        cell("DroNet", "CLL", "dronet"),
        cell("Full fusion (HPO-like)", "CLL", "full_fusion"),
        cell("Concat-MLP (temporal)", "CLL", "concat_mlp"),
        cell("GRU (temporal)", "CLL", "gru"),
        # SFL: a server averages the silos (DroNet-sized vision model, as the paper's rows)
        cell("FedAvg", "SFL", "dronet", "fedavg"),
        cell("FedProx", "SFL", "dronet", "fedprox"),
        cell("STAR", "SFL", "dronet", "star"),
        # DFL: gossip over an overlay of the topology
        cell("MATCHA", "DFL", "dronet", "matcha"),
        cell("MBST", "DFL", "dronet", "mbst"),
        cell("FADNet-like", "DFL", "fadnet", "ring_dpasgd"),
        # ours, in all three scenarios
        cell("LTTD (ours)", "CLL", "lttd"),
        cell("LTTD (ours)", "SFL", "lttd", "fedavg"),
        cell("LTTD (ours)", "DFL", "lttd", "ring_dpasgd"),
        *trivial_cells("closed form"),
    ),
    metrics=("rmse_gt", "rmse_cl", "mae_gt", "mae_cl", "params", "cycle_time_ms", "train_seconds"),
    caption=("Table I of the paper on one data set: every method trained and tested on the same episodes, "
             "federated ones on `federation.topology` (Gaia unless overridden). The cycle time is Marfoq et "
             "al.'s simulated time of one round on the topology (the model's size, a locally timed step), "
             "not a measured wall-clock. " + METHODS["star"].note + "."),
)

# ------------------------------------------------------------------------- Table II: input ablation

INPUTS = ("image+frames", "image+steering", "all")
TABLE2 = Table(
    name="table2",
    title="Table II: LTTD versus a fully parameterised fusion under multi-modal inputs (DFL)",
    row_header="method", column_header="inputs",
    cells=(
        *(cell("LTTD (ours)", inputs, "lttd", "ring_dpasgd", model__fusion__inputs=inputs) for inputs in INPUTS),
        *(cell("Full fusion (HPO-like)", inputs, "full_fusion", "ring_dpasgd", model__full_fusion__inputs=inputs)
          for inputs in INPUTS),
        *trivial_cells("steering only"),
    ),
    metrics=("rmse_gt", "rmse_cl", "params", "latency_ms"),
    caption=("Table II of the paper: inputs = current image + previous frames, current image + previous "
             "steering, or all three (`all`), trained decentralised (DPASGD on the ring overlay of "
             "`federation.topology`). Inference time is streaming prediction at batch 1 on this machine."),
)

# ------------------------------------------------------------------------- Table III: topologies

TOPOLOGIES = (("gaia", "Gaia (11 silos)"), ("nws", "NWS (22 silos)"), ("exodus", "Exodus (79 silos)"))
TABLE3 = Table(
    name="table3",
    title="Table III: robustness to the number of silos (DFL on Gaia, NWS, Exodus)",
    row_header="topology", column_header="architecture",
    cells=(
        *(c for topology, label in TOPOLOGIES for c in (
            cell(label, "FADNet-like", "fadnet", "ring_dpasgd", federation__topology=topology),
            cell(label, "Single-frame CNN", "single_frame", "ring_dpasgd", federation__topology=topology),
            cell(label, "LTTD (ours)", "lttd", "ring_dpasgd", federation__topology=topology),
        )),
        *trivial_cells("any topology (closed form)"),
    ),
    metrics=("rmse_gt", "rmse_cl", "mae_gt", "mae_cl", "cycle_time_ms"),
    caption=("Table III of the paper: DPASGD on each topology's ring overlay, one silo per node (Exodus's "
             "79 nodes are read from $LTFED_TOPOLOGY_DIR/exodus.gml). The paper's CDL row is not "
             "implemented; a single-frame CNN on the same backbone stands in as the vision-only baseline."),
)

# ------------------------------------------------------------------------- regimes: where the history is weak or strong

# the embedded world at its default 2 fps (the frame explains most of the steering) and at 10 fps (the
# previous angles do: a linear fit of them leaves a few per cent of the variance)
REGIMES = (("2 fps", {}), ("10 fps", {"data.world.fps": 10.0}))
REGIME_MODELS = (("LTTD (ours)", "lttd"), ("GRU (temporal)", "gru"), ("Concat-MLP (temporal)", "concat_mlp"),
                 ("Single-frame CNN", "single_frame"), ("Steering AR (previous angles)", "steering_ar"),
                 ("Previous steering", "previous_steering"), ("Constant (training mean)", "constant"))
# the closed-loop recipe (docs/experiments.md "Closed-loop training, measured"): every trained model also learns on
# runs fed its own predictions (started with no history, as a drive starts); LTTD reads which angles are its own
CLOSED_LOOP_RECIPE = {"train.history_rollout_fraction": 0.5, "model.fusion.history_provenance": True}
# DFL on the complete overlay: on the ring the own-history mode forms too slowly (docs/experiments.md "DFL against CLL")
REGIME_SCENARIOS = (("CLL", "cll"), ("DFL", "complete_dpasgd"))
REGIME_TABLE = Table(
    name="regimes",
    title="LTTD against the simple temporal heads and the steering history alone, in both regimes of the world",
    row_header="method", column_header="regime / scenario",
    # every row in every column (the closed-form rows too: they are instant), so each column pairs its
    # rows with LTTD seed by seed
    cells=tuple(Cell(label, f"{regime} {scenario}", model, method, {**CLOSED_LOOP_RECIPE, **sets})
                for regime, sets in REGIMES
                for scenario, method in REGIME_SCENARIOS
                for label, model in REGIME_MODELS),
    metrics=("rmse_gt", "rmse_cl", "mae_gt", "params", "train_seconds"),
    caption=("The embedded world in its two regimes: 2 fps (the default: the current frame explains most of the "
             "steering) and 10 fps (`data.world.fps = 10`, the regime of real recordings: a linear fit of the "
             "previous angles explains almost all of it). Each model is trained centrally (CLL) and decentralised "
             "(DFL: DPASGD on the complete overlay of `federation.topology`, Gaia's 11 non-IID silos unless "
             "overridden) with the same data budget and the closed-loop recipe (half the training runs fed the "
             "model's own predictions, `train.history_rollout_fraction = 0.5`; LTTD with "
             "`model.fusion.history_provenance`). Seed k shifts the world, the split, the initialisation and "
             "the training by k, so the seeds are different worlds, not only different initialisations."),
)

# ------------------------------------------------------------------------- driving: behaviour cloning against DAgger

# DAgger where the world's expert can label any state: 2 iterations (beta 0.5, then 0.25) of rollouts in every
# training episode, each followed by 2 epochs on the aggregate (`ltfed.train.dagger.DaggerConfig`)
DAGGER_RECIPE = {"train.dagger.iterations": 2, "train.dagger.episodes_per_iteration": 0,
                 "train.dagger.epochs_per_iteration": 2}
DRIVING_RECIPES = (("behaviour cloning", {}), ("DAgger", DAGGER_RECIPE))
# (row label, model, what it sets with DAgger): LTTD reads which history angles are its own (the provenance bits
# its rollouts record), so it can steer by the expert's command on its own history and still predict the
# recorded steering on a recorded one; the GRU and the single-frame CNN read no provenance
DRIVING_MODELS = (("LTTD (ours)", "lttd", {"model.fusion.history_provenance": True}), ("GRU (temporal)", "gru", {}),
                  ("Single-frame CNN", "single_frame", {}))
# at least 4 km of held-out test drives per seed in each regime: 4 episodes at 2 fps (about 1.3 km each at the
# medium budget's 400 frames); a 10 fps episode covers a fifth of that road, so 10 of them, each driven on for
# 600 frames along its road (about 450 m; the recorded 400 cover 300 m)
DRIVING_REGIMES = (("2 fps", {"drive.test_episodes": 4}),
                   ("10 fps", {"data.world.fps": 10.0, "drive.test_episodes": 10, "drive.frames_per_episode": 600}))


def driving_cells(method: str, models=DRIVING_MODELS, recipes=DRIVING_RECIPES, base: dict | None = None,
                  skip=lambda model, recipe_sets: False) -> tuple:
    """Every (regime, model, recipe) cell trained by `method` but those `skip` names (a recipe with settings also
    applies the model's own settings), then the steering-only baselines in both regimes: they drive too, and
    show how far steering without looking gets."""
    learned = tuple(Cell(f"{label}, {recipe}", regime, model, method,
                         {**(base or {}), **recipe_sets, **(model_sets if recipe_sets else {}), **regime_sets})
                    for regime, regime_sets in DRIVING_REGIMES
                    for label, model, model_sets in models
                    for recipe, recipe_sets in recipes if not skip(model, recipe_sets))
    return learned + tuple(Cell(c.row, regime, c.model, c.method, regime_sets)
                           for regime, regime_sets in DRIVING_REGIMES for c in trivial_cells(regime))


DRIVING_TABLE = Table(
    name="driving",
    title="How the models drive: behaviour cloning against DAgger, in both regimes of the world",
    row_header="model, training", column_header="regime",
    cells=driving_cells("cll"),
    metrics=("drive_ipk", "autonomy", "drive_offset", "rmse_gt", "rmse_cl", "train_seconds"),
    caption=("Closed-loop test drives in the embedded world: each model steers the car by itself through held-out "
             "test episodes (4 at 2 fps; 10 at 10 fps, where an episode covers a fifth of the distance, each "
             "driven for 600 frames); an "
             "intervention is the car more than half a lane from the lane centre, then it is put back. Behaviour "
             "cloning trains on the recorded driver's frames only; DAgger (`train.dagger.*`) then rolls the model "
             "out in the training episodes, mixed with the world's expert, labels every visited state with the "
             "expert's command (the recorded frames keep their recorded steering), and retrains on the aggregate; "
             "with DAgger LTTD reads which of its history angles are its own (`model.fusion.history_provenance`). "
             "Offline RMSE is given beside the drives: it does not predict them."),
)

# the same models and recipes trained decentralised: DPASGD on Gaia's ring overlay (11 silos), DAgger in every silo
# (each rolls out its own model in its own episodes, `ltfed.federated.run.federated_dagger`)
DRIVING_DFL_TABLE = Table(
    name="driving_dfl",
    title="How the models drive when trained decentralised (DPASGD, Gaia's ring): behaviour cloning against DAgger",
    row_header="model, training", column_header="regime",
    cells=driving_cells("ring_dpasgd", base={"federation.topology": "gaia"}),
    metrics=("drive_ipk", "autonomy", "drive_offset", "rmse_gt", "rmse_cl", "train_seconds"),
    caption=("Closed-loop test drives as in the `driving` table, the models trained decentralised: DPASGD on "
             "the ring overlay of Gaia (11 silos, one per node, the training episodes partitioned by condition), "
             "the rounds that give 4 epochs of data. With DAgger, every silo then rolls out its own model in its "
             "own episodes (mixed with the world's expert), keeps the visited states, labelled by the expert, in "
             "its own aggregate (no frame leaves its silo), and the federation trains on warm for the rounds of "
             "2 epochs of each aggregate, twice; the global model (the silos' average) drives the tests."),
)

# recovery without an expert (recordings, where nobody can relabel a state): the levers on behaviour cloning.
# Recovery views: half the runs turned by up to 4 pixels (about 0.06 rad) with the corrective label; history
# noise: the recorded driver's own noise level (0.02 rad) on the angles a run reads; history dropout: half the
# runs read no history at all (ChauffeurNet's share)
RECOVERY_LEVERS = (("behaviour cloning", {}),
                   ("+ recovery views", {"train.recovery.shift_px": 4}),
                   ("+ recovery views + history noise", {"train.recovery.shift_px": 4,
                                                         "train.history_noise_rad": 0.02}),
                   ("+ recovery views + history dropout", {"train.recovery.shift_px": 4,
                                                           "train.history_dropout": 0.5}))
READS_NO_HISTORY = ("train.history_noise_rad", "train.history_dropout")  # levers a single-frame model ignores
RECOVERY_TABLE = Table(
    name="recovery",
    title="Recovery without an expert: synthetic turned views, history noise and history dropout on behaviour cloning",
    row_header="model, training", column_header="regime",
    # behaviour cloning alone (no model's DAgger settings); the single-frame CNN reads no history: no history lever
    cells=driving_cells("cll", models=tuple((label, model, {}) for label, model, _ in DRIVING_MODELS if model != "gru"),
                        recipes=RECOVERY_LEVERS,
                        skip=lambda model, sets: model == "single_frame" and any(k in sets for k in READS_NO_HISTORY)),
    metrics=("drive_ipk", "autonomy", "drive_offset", "rmse_gt", "rmse_cl", "train_seconds"),
    caption=("Closed-loop test drives as in the `driving` table, every model trained by behaviour cloning on the "
             "recorded frames alone (CLL), with the levers that need no expert: recovery views "
             "(`train.recovery.shift_px = 4`: half the training runs shown turned by 1-4 pixels, about 0.015-0.06 "
             "rad, labelled with the corrective steering -0.021 rad per pixel), noise on the steering history "
             "(`train.history_noise_rad = 0.02`, the recorded driver's noise level) and history dropout "
             "(`train.history_dropout = 0.5`: half the runs read no history at all)."),
)

TABLES: dict[str, Table] = {t.name: t for t in (TABLE1, TABLE2, TABLE3, REGIME_TABLE, DRIVING_TABLE,
                                                DRIVING_DFL_TABLE, RECOVERY_TABLE)}

# ------------------------------------------------------------------------- decomposition (no training)

# (R, d_z, h): the paper's setting (R = 32, d_z = 1024, h = 256), then one factor at a time around it
DECOMPOSITION_SWEEP: tuple[tuple[int, int, int], ...] = (
    (32, 1024, 256),
    (8, 1024, 256), (16, 1024, 256), (64, 1024, 256),
    (32, 256, 256), (32, 512, 256), (32, 2048, 256),
    (32, 1024, 64), (32, 1024, 128), (32, 1024, 512),
)
DECOMPOSITION_CAPTION = (
    "Trainable parameters of LTTD (`LTTDModel.parameter_report()`, nothing is trained) for a slicing R, a "
    "joint dimension d_z and an embedding size h, against the fully parameterised interaction tensor "
    "T ∈ R^{dM1×dM2×dM3×d_z} (`eq:hypothesis`) for the same inputs; the rate is full / fusion. The paper "
    "reports about 5.9 billion versus 5 million (≈1179×) at R = 32, d_z = 1024. The backbone is the "
    "library default at the data's frame size; `--budget` and `--seeds` do not change these counts.")
EXPERIMENTS = (*TABLES, "decomposition")

# ----------------------------------------------------------------------------- budgets


@dataclass(frozen=True)
class Budget:
    """Config overrides that size every cell of a table; `per_table` adds to `base` for one table."""

    name: str
    seeds: int  # default number of seeds
    base: dict[str, Any]
    per_table: dict[str, dict[str, Any]] = field(default_factory=dict)
    note: str = ""


SMALL = Budget(
    name="small", seeds=1,
    base={
        # 36 episodes x 120 frames at 32x64: 25 train episodes, enough for Gaia's 11 silos
        "data.world.n_episodes": 36, "data.world.frames_per_episode": 120,
        "data.world.height": 32, "data.world.width": 64,
        # small networks, trained end to end (backbones included)
        "model.backbone.embed_dim": 32, "model.backbone.mobilenet_width_mult": 0.35,
        "model.fusion.hidden_dim": 64, "model.fusion.slices": 8, "model.fusion.joint_dim": 128,
        # 6 epochs of data in every scenario: federated runs take the rounds that match
        # (federation.rounds = 0) with the federated recipe's silo batch and lr, 1 local step
        "train.epochs": 6, "federation.rounds": 0, "federation.local_steps": 1, "federation.monitor.eval_every": 10,
        "federation.monitor.checkpoint_every": 10,
    },
    per_table={
        # Exodus needs >= 79 train episodes: 120 x 40 frames gives 84
        "table3": {"data.world.n_episodes": 120, "data.world.frames_per_episode": 40},
    },
    note=("`--budget small` (a smoke run that finishes in minutes on a CPU, not the paper's setting): a small "
          "world (36 x 120 frames at 32x64; 120 x 40 for table3), small networks (h = 64, R = 8, d_z = 128) "
          "trained end to end, 6 epochs of data in every scenario (federated: the rounds that match, 1 local "
          "step, the federated recipe's silo batch and lr)."),
)
FULL = Budget(
    name="full", seeds=3,
    base={
        # the library defaults: the 100 x 500-frame world at 48x96, the paper's fusion (h = 256, R = 32,
        # d_z = 1024), trainable backbones, 6 epochs
        "federation.rounds": 100, "federation.local_steps": 5, "federation.monitor.eval_every": 5,
    },
    per_table={"table3": {"data.world.n_episodes": 120}},  # >= 79 train episodes for Exodus
    note="`--budget full`: the library's paper-like defaults (h = 256, R = 32, d_z = 1024, trainable backbones).",
)
MEDIUM = Budget(
    name="medium", seeds=3,
    base={
        # the demo's networks (h = 128, d_z = 256, R = 32) on a smaller world: 30 episodes x 240 frames at 48x96,
        # 21 train episodes (enough for Gaia's 11 silos), 4 epochs of data in every scenario
        "data.world.n_episodes": 30, "data.world.frames_per_episode": 240,
        "model.fusion.hidden_dim": 128, "model.fusion.joint_dim": 256,
        "train.epochs": 4, "federation.rounds": 0, "federation.local_steps": 1, "federation.monitor.eval_every": 10,
        "federation.monitor.checkpoint_every": 10,
    },
    # learning to drive on its own predictions is a late phase of training: 8 epochs (docs/experiments.md
    # "Closed-loop training, measured")
    # driving: the demo's world (48 x 400 frames: 33 train episodes, 10 test episodes of about 1.5 km at 2 fps)
    per_table={"regimes": {"train.epochs": 8},
               "driving": {"data.world.n_episodes": 48, "data.world.frames_per_episode": 400},
               "driving_dfl": {"data.world.n_episodes": 48, "data.world.frames_per_episode": 400},
               "recovery": {"data.world.n_episodes": 48, "data.world.frames_per_episode": 400}},
    note=("`--budget medium` (3 seeds; the `regimes` table takes about 22 minutes on 2 CPU cores with --jobs 2): "
          "a 30 x 240-frame world at 48x96 (`driving`: the demo's 48 x 400), the demo's networks (h = 128, R = 32, "
          "d_z = 256) trained end to end, 4 epochs of data in every scenario, 8 for `regimes` (federated: the "
          "rounds that match, 1 local step, the federated recipe's silo batch and lr)."),
)
# a registry: a project (or the test suite, with its tiny budget) may add its own Budget under its name
BUDGETS: dict[str, Budget] = {b.name: b for b in (SMALL, MEDIUM, FULL)}


def budget_overrides(budget: str, table: str) -> dict[str, Any]:
    """The flat overrides a budget applies to every cell of `table`."""
    if budget not in BUDGETS:
        raise ConfigError(f"--budget: unknown budget {budget!r}; valid: {list(BUDGETS)}")
    spec = BUDGETS[budget]
    return {**spec.base, **spec.per_table.get(table, {})}
