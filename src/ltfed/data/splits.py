"""The data a run trains and tests on: where frames come from (`DataConfig`) and the whole-episode
train/val/test split (`split_episodes` -> `Splits`), so that no test frame reaches training."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ltfed.checks import check_at_least, check_choice
from ltfed.data.groups import episode_groups, take_groups
from ltfed.data.readers import KINDS, ReaderConfig, parse_source, read_source
from ltfed.data.recording import DrivingRecording
from ltfed.data.reference import WINDOWINGS, ReferenceWindowing, apply_windowing
from ltfed.data.world import WorldConfig, load_or_generate_world
from ltfed.errors import ConfigError

DATA_SOURCES = ("embedded", *(f"{kind}:PATH" for kind in KINDS))


@dataclass(frozen=True)
class DataConfig:
    """Where frames come from and how episodes are split (whole episodes: no leakage between splits).

    source: "embedded" (the procedural world, `world`) or "KIND:PATH" read with `reader`
    (`ltfed.data.readers`: ltfed-split, udacity, dronet, folder, rosbag, mcap, video, lerobot).
    windowing: "sequence" (samples inside true sequences) or "reference" (the paper's reference
    implementation: each split's file lists cut into `reference_windowing.chunk_len`-frame chunks,
    training on every `train_stride`-th frame; `ltfed.data.reference`), to compare with its numbers.
    """

    source: str = "embedded"
    world: WorldConfig = field(default_factory=WorldConfig)
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    cache_dir: str = ".ltfed_cache"  # generated worlds, decoded frames and backbone features are cached here
    val_fraction: float = 0.1  # share of the episodes held out for validation (model selection)
    test_fraction: float = 0.2  # share of the episodes held out for the test
    split_seed: int = 0  # fixes which episodes go to which split
    windowing: str = "sequence"
    reference_windowing: ReferenceWindowing = field(default_factory=ReferenceWindowing)

    def __post_init__(self) -> None:
        check_at_least("data.split_seed", self.split_seed, 0)
        if self.source != "embedded":
            parse_source(self.source)  # ConfigError listing the valid kinds
        check_choice("data.windowing", self.windowing, WINDOWINGS)
        fractions_ok = 0 <= self.val_fraction < 1 and 0 < self.test_fraction < 1
        if not (fractions_ok and self.val_fraction + self.test_fraction < 1):
            raise ConfigError("data.val_fraction and data.test_fraction must be in [0, 1) and sum below 1")


@dataclass
class Splits:
    train: DrivingRecording
    val: DrivingRecording
    test: DrivingRecording


def load_recording(config: DataConfig, *, progress: bool = True) -> DrivingRecording:
    """The embedded world, or the recording read from `config.source` (its read report printed:
    frames skipped by `reader.on_bad_frame = "skip"`, conversions, notes)."""
    if config.source == "embedded":
        return load_or_generate_world(config.world, config.cache_dir, progress=progress)
    recording, report = read_source(config.source, config.reader, config.cache_dir, progress=progress)
    for line in report.lines():
        print(f"data: {line}")
    return recording


def split_episodes(recording: DrivingRecording, config: DataConfig) -> Splits:
    """Whole-episode train/val/test split, fixed by `config.split_seed`.

    A recording whose episodes carry a predefined "split" (ltfed-split data) keeps its test
    episodes; validation is carved from the train episodes (whole "group"s, per "silo" when
    the episodes have silo labels, never a silo's last group). Otherwise a random split of whole
    episodes, or of whole groups when the episodes have "group" labels (real data: side cameras
    and pieces of one recorded sequence stay together).
    """
    ids = recording.episode_ids()
    infos = [recording.conditions[e] if 0 <= e < len(recording.conditions) else {} for e in ids.tolist()]
    rng = np.random.default_rng(config.split_seed)
    if any("split" in info for info in infos):
        test = [int(e) for e, info in zip(ids, infos) if info.get("split") == "test"]
        train_ids = np.array([int(e) for e, info in zip(ids, infos) if info.get("split") != "test"], dtype=np.int64)
        if not test or not len(train_ids):
            raise ConfigError(f"data: the predefined split holds {len(train_ids)} train and {len(test)} test episodes; "
                              f"both need at least one")
        by_silo: dict[Any, list[int]] = {}
        for e in train_ids.tolist():
            by_silo.setdefault(recording.conditions[e].get("silo"), []).append(e)
        silo_groups = {silo: episode_groups(recording, by_silo[silo]) for silo in sorted(by_silo, key=str)}
        val: list[int] = []
        for groups in silo_groups.values():
            val += take_groups(groups, config.val_fraction, rng, minimum=0)[0]
        if config.val_fraction > 0 and not val:  # small silos: one group from the silo with the most
            groups = max(silo_groups.values(), key=len)
            if len(groups) < 2:
                raise ConfigError("data: cannot carve validation episodes from the train episodes without emptying "
                                  "a silo (each holds one sequence); set data.val_fraction=0 or add sequences")
            val = take_groups(groups, config.val_fraction, rng)[0]
        train = [e for e in train_ids.tolist() if e not in set(val)]
    elif any("group" in info for info in infos):
        groups = episode_groups(recording, ids)
        if len(groups) < (3 if config.val_fraction > 0 else 2):
            raise ConfigError(f"data: {len(groups)} recorded sequences are too few for a train/val/test split")
        test, rest = take_groups(groups, config.test_fraction, rng, keep=2 if config.val_fraction > 0 else 1)
        val, train = take_groups(episode_groups(recording, rest), config.val_fraction, rng)
    else:
        order = rng.permutation(ids)
        n_test = max(1, round(len(ids) * config.test_fraction))
        n_val = max(1, round(len(ids) * config.val_fraction)) if config.val_fraction > 0 else 0
        if n_test + n_val >= len(ids):
            raise ConfigError(f"data: {len(ids)} episodes are too few for a train/val/test split")
        test, val, train = order[:n_test], order[n_test:n_test + n_val], order[n_test + n_val:]
    return Splits(train=recording.select_episodes(np.sort(np.asarray(train, dtype=np.int64)), name="train"),
                  val=recording.select_episodes(np.sort(np.asarray(val, dtype=np.int64)), name="val"),
                  test=recording.select_episodes(np.sort(np.asarray(test, dtype=np.int64)), name="test"))


def windowed_splits(recording: DrivingRecording, config: DataConfig) -> Splits:
    """`split_episodes` then the configured windowing (`config.windowing`, `ltfed.data.reference`)."""
    return apply_windowing(split_episodes(recording, config), config.windowing, config.reference_windowing)
