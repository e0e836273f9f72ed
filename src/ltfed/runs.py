"""A run's configuration (`RunConfig`: data, model, train, federation), read back from its folder
(`read_run_config`), and the data it trains on (`load_splits`, `run_splits`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

from ltfed.checks import check_choice
from ltfed.config import from_dict, rename_moved_keys
from ltfed.data.recording import DrivingRecording
from ltfed.data.splits import DataConfig, Splits, load_recording, split_episodes, windowed_splits
from ltfed.errors import CheckpointError, ConfigError
from ltfed.federated.config import FederationConfig
from ltfed.models import MODELS, ModelConfig
from ltfed.train.loop import TrainConfig


@dataclass(frozen=True)
class RunConfig:
    name: str = "run"
    out_dir: str = "runs"
    models: tuple[str, ...] = ()  # models trained in this run, one after another (empty: model.name)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    federation: FederationConfig = field(default_factory=FederationConfig)

    def __post_init__(self) -> None:
        check_run_name(self.name)
        for name in self.models:  # every name before anything is trained or written
            check_choice("models", name, sorted(MODELS))
        trains_lttd = "lttd" in (self.models or (self.model.name,))
        if trains_lttd and self.model.fusion.history_provenance and self.train.history_rollout_fraction == 0:
            raise ConfigError("model.fusion.history_provenance = true needs train.history_rollout_fraction > 0: "
                              "a model never trained on its own predictions cannot read them as its own")



def check_run_name(name: str) -> None:
    """A run's name is one folder inside `out_dir`: not empty, not "." or "..", no path separator."""
    if not name or name in (".", "..") or any(c in name for c in "/\\\0") or name != name.strip():
        raise ConfigError(f"name: {name!r} is not a run name: use one folder name inside out_dir (letters, digits, "
                          f"'-', '_', '.'; no path separators, not '.' or '..')")


def read_run_config(run_dir: str | Path) -> RunConfig:
    """The `RunConfig` a run directory was trained with (its config.json)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no config.json)")
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None
    return from_dict(RunConfig, rename_moved_keys(RunConfig, values))  # older runs' keys in today's places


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
