"""Self-describing checkpoints: `<stem>.safetensors` (tensors) + `<stem>.json` (how to rebuild).

Loading never unpickles: the JSON names the model config, safetensors holds only tensors.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from ltfed.config import from_dict, to_dict, upgrade_stored
from ltfed.errors import CheckpointError, ConfigError
from ltfed.io import atomic_path, write_json
from ltfed.models import ModelConfig, SteeringModel, build

FORMAT_VERSION = 1


def _beside(stem: Path, suffix: str) -> Path:
    """`stem` + suffix (a label may contain dots, so never `with_suffix`)."""
    return stem.parent / f"{stem.name}{suffix}"


def checkpoint_stems(folder: Path) -> list[Path]:
    """Every checkpoint in `folder`: the stems with both a .safetensors and a .json file."""
    stems = [p.parent / p.name[: -len(".safetensors")] for p in folder.glob("*.safetensors")]
    return sorted(s for s in stems if _beside(s, ".json").is_file())


def save_model(model: SteeringModel, config: ModelConfig, stem: str | Path,
               extra: dict[str, Any] | None = None) -> None:
    """Write `stem.safetensors` and `stem.json` atomically."""
    stem = Path(stem)
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    with atomic_path(_beside(stem, ".safetensors")) as tmp:
        save_file(tensors, str(tmp))
    write_json(_beside(stem, ".json"), {"format_version": FORMAT_VERSION, "model": to_dict(config),
                                            **(extra or {})})


def load_model(stem: str | Path) -> tuple[SteeringModel, ModelConfig, dict[str, Any]]:
    """Rebuild the model described by `stem.json` and fill it from `stem.safetensors`."""
    stem = Path(stem)
    meta_path, weights_path = _beside(stem, ".json"), _beside(stem, ".safetensors")
    for path in (meta_path, weights_path):
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        meta = json.loads(meta_path.read_text())
        if not isinstance(meta, dict) or not isinstance(meta.get("model"), dict):
            raise KeyError("a JSON object with a 'model' table")
        config = from_dict(ModelConfig, upgrade_stored(ModelConfig, meta["model"]), prefix="model")
    except (json.JSONDecodeError, KeyError, ConfigError) as error:
        raise CheckpointError(f"{meta_path}: not a valid ltfed checkpoint description ({error})") from None
    model = build(config)
    try:
        state = load_file(str(weights_path))
    except Exception as error:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{weights_path}: cannot read safetensors file ({error})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    resized = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if resized:
        raise CheckpointError(f"{weights_path}: tensor shapes do not match the model in {meta_path.name} "
                              f"(e.g. {resized[0]}: {tuple(state[resized[0]].shape)} in the file, "
                              f"{tuple(expected[resized[0]].shape)} expected)")
    if missing or unexpected:
        raise CheckpointError(f"{weights_path}: weights do not match the model in {meta_path.name} "
                              f"(missing: {missing[:5]}, unexpected: {unexpected[:5]})")
    broken = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if broken:  # a diverged or damaged model would evaluate, export and drive as NaN with exit 0
        raise CheckpointError(f"{weights_path}: {len(broken)} tensor(s) hold NaN or infinite values "
                              f"(e.g. {broken[0]}): "
                              f"the model diverged or the file is damaged; retrain it (a lower train.lr)")
    model.load_state_dict(state)
    model.eval()
    return model, config, meta
