"""A run's configuration (`RunConfig`: data, model, train, federation, drive, runtime), read back from its folder
(`read_run_config`), what a resume may change of it (`resume_changes`), and the data it trains on
(`load_splits`, `run_splits`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

from ltfed.checks import check_choice
from ltfed.config import differences, from_dict, to_dict, upgrade_stored
from ltfed.data.drives import DriveTestConfig
from ltfed.data.recording import DrivingRecording
from ltfed.data.splits import DataConfig, Splits, load_recording, split_episodes, windowed_splits
from ltfed.devices import MOVED_FROM_TRAIN, RuntimeConfig
from ltfed.errors import CheckpointError, ConfigError
from ltfed.federated.config import FederationConfig
from ltfed.models import MODELS, ModelConfig
from ltfed.train.loop import TrainConfig


@dataclass(frozen=True)
class RunConfig:
    name: str = "run"  # the run folder's name inside out_dir (one folder name)
    out_dir: str = "runs"  # where run folders are made
    models: tuple[str, ...] = ()  # models trained in this run, one after another (empty: model.name)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    federation: FederationConfig = field(default_factory=FederationConfig)
    drive: DriveTestConfig = field(default_factory=DriveTestConfig)
    # where and how it computes (device, precision, compile, CPU heap), never what it learns
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    # keys that moved: a stored config is read in today's terms (`upgrade_stored`), a user's is told the new name
    MOVED_KEYS: ClassVar[dict[str, str]] = MOVED_FROM_TRAIN

    def __post_init__(self) -> None:
        check_run_name(self.name)
        for name in self.models:  # every name before anything is trained or written
            check_choice("models", name, sorted(MODELS))
        distributed = self.federation.scenario != "cll" and self.federation.transport.kind == "distributed"
        if distributed and self.runtime.device.startswith("cuda:"):  # one config for all ranks: no fixed GPU
            raise ConfigError(f"runtime.device = {self.runtime.device}: on torch.distributed each rank trains on its "
                              f"own GPU, cuda:LOCAL_RANK; set runtime.device = cuda (or auto)")
        if self.train.recovery.shift_px > 0 and self.model.backbone.frozen:
            raise ConfigError("train.recovery.shift_px needs the frames at training time: a frozen backbone "
                              "(model.backbone.frozen = true) trains on cached features, which cannot be shifted")
        for name in self.train.dagger.models:
            check_choice("train.dagger.models", name, sorted(MODELS))
        trains_lttd = "lttd" in (self.models or (self.model.name,))
        dagger = self.train.dagger
        lttd_dagger = dagger.iterations > 0 and (not dagger.models or "lttd" in dagger.models)
        own_predictions = self.train.history_rollout_fraction > 0 or lttd_dagger
        if trains_lttd and self.model.fusion.history_provenance and not own_predictions:
            raise ConfigError("model.fusion.history_provenance = true needs train.history_rollout_fraction > 0 or "
                              "train.dagger.iterations > 0: a model never trained on its own predictions cannot "
                              "read them as its own")



RUN_NAME_BYTES = 200  # a run's folder name, in UTF-8 bytes: room under the usual 255 for "<name>.replaced-..."


def check_run_name(name: str) -> None:
    """A run's name is one folder inside `out_dir`: not empty, not "." or "..", no path separator, no control
    character (a newline or tab would make a folder no shell command names safely), at most `RUN_NAME_BYTES`."""
    if not name or name in (".", "..") or any(c in name for c in "/\\\0") or name != name.strip() \
            or any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise ConfigError(f"name: {name!r} is not a run name: use one folder name inside out_dir (letters, digits, "
                          f"'-', '_', '.'; no path separators or control characters, not '.' or '..')")
    if len(name.encode("utf-8")) > RUN_NAME_BYTES:
        raise ConfigError(f"name: {len(name.encode('utf-8'))} bytes is too long for a run's folder name "
                          f"(at most {RUN_NAME_BYTES}): {name[:40]!r}...")


def read_run_config(run_dir: str | Path, file_name: str = "config.json") -> RunConfig:
    """The `RunConfig` a run directory was trained with (its config.json)."""
    path = Path(run_dir) / file_name
    if not path.is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no {file_name})")
    try:
        values = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(values, dict):
        raise CheckpointError(f"{path}: expected a JSON object of config sections, got {type(values).__name__}")
    try:
        return from_dict(RunConfig, upgrade_stored(RunConfig, values))  # an older run's config in today's terms
    except ConfigError as error:
        raise CheckpointError(f"{path}: {error}") from None


# What a resumed run may change: the whole `runtime` section (where and how it computes: numbers agree to
# rounding), where it is written, which models it trains, how long and how it federates (rounds, transport),
# how often it saves, where its cache lives. Everything else would change the training half-way through. The
# backbone's frame size is derived from the data.
RESUMABLE_KEYS = ("runtime", "name", "out_dir", "models", "federation.rounds", "federation.transport",
                  "federation.monitor.checkpoint_every", "data.cache_dir", "model.backbone.image_height",
                  "model.backbone.image_width")


def resume_changes(stored: RunConfig | dict, new: RunConfig) -> list[str]:
    """'key: old -> new' for every key `new` changes from the `stored` run that a resume may not change."""
    old = stored if isinstance(stored, dict) else to_dict(stored)
    return [line for line in differences(old, to_dict(new))
            if not any(line.startswith((f"{key}:", f"{key}.")) for key in RESUMABLE_KEYS)]


def in_folder(run: RunConfig, folder: str | Path) -> RunConfig:
    """`run` written to `folder` itself (out_dir its parent, name its last part): a resume in place."""
    folder = Path(folder).resolve()
    return replace(run, out_dir=str(folder.parent), name=folder.name)


def load_splits(run: RunConfig, *, progress: bool = True) -> tuple[RunConfig, DrivingRecording, Splits]:
    """(`run` with the backbone sized to the data's frames, the recording, its windowed episode splits)."""
    recording = load_recording(run.data, progress=progress)
    splits = windowed_splits(recording, run.data)
    height, width = recording.image_size  # the backbone is built for the data's frame size
    run = replace(run, model=replace(run.model, backbone=replace(run.model.backbone, image_height=height,
                                                                   image_width=width)))
    return run, recording, splits


def run_splits(run_dir: str | Path, *, progress: bool = True, windowed: bool = True) -> tuple[RunConfig, Splits]:
    """A run's config and its train/val/test episodes, as it was trained (`windowed`: with its windowing)."""
    run = read_run_config(run_dir)
    recording = load_recording(run.data, progress=progress)
    return run, (windowed_splits if windowed else split_episodes)(recording, run.data)
