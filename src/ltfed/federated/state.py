"""A simulated federation's resumable state: ONE safetensors file, written atomically every
`federation.monitor.checkpoint_every` rounds, from which a run continues to exactly the parameters of an
uninterrupted one. Tensors are saved from CPU copies whatever device the engine runs on (a state saved
on a GPU resumes on the CPU and back); a CUDA engine's generator state is saved beside the CPU's."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor

from ltfed.errors import CheckpointError
from ltfed.federated.config import FederationConfig
from ltfed.federated.engines import Engine
from ltfed.federated.rounds import BestRound
from ltfed.federated.silo import BatchStream
from ltfed.io import atomic_path

STATE_VERSION = 1


def save_federation_state(path: Path, *, completed_rounds: int, engine: Engine, rng: np.random.Generator,
                          streams: list[BatchStream], fed: FederationConfig, best: BestRound | None = None) -> None:
    """Everything a run needs to continue bit-identically, in ONE safetensors file (one atomic rename):
    every silo's parameters and buffers, optimiser states, batch-stream and rng states, the round,
    and the best validation round's global model so far; every tensor as a CPU copy."""
    stacked = engine.stacked_state()
    tensors = {f"model/{k}": _cpu(v) for k, v in stacked.items()}
    if best is not None and best.state is not None:
        tensors.update({f"best/{k}": _cpu(v) for k, v in best.state.items()})
    tensors.update({f"optim/{k}": _cpu(v) for k, v in engine.optimizer_state().items()})
    tensors["rng/torch"] = torch.get_rng_state()
    device = _state_device(stacked)
    if device.type == "cuda":  # dropout on the GPU draws from its own generator
        tensors["rng/cuda"] = torch.cuda.get_rng_state(device)
    meta = {"version": STATE_VERSION, "completed_rounds": completed_rounds, "rng": rng.bit_generator.state,
            "streams": [], "federation": dataclasses.asdict(fed),
            "best": None if best is None else {"round": best.round, "val_rmse": best.val_rmse,
                                                  "drive": best.drive}}
    for i, stream in enumerate(streams):
        rng_state, pending = stream.state()
        meta["streams"].append(rng_state)
        tensors[f"stream/{i}"] = torch.from_numpy(pending)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"ltfed": json.dumps(meta)})


def read_state_file(path: Path, what: str) -> tuple[dict, dict[str, Tensor]]:
    """(the JSON under metadata key "ltfed", every tensor) of a state file ltfed wrote with safetensors;
    CheckpointError naming the file and `what` it should hold when it cannot be read."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads(handle.metadata()["ltfed"])
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    except Exception as error:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path}: cannot read the {what} ({error})") from None
    return meta, tensors


def read_federation_state(path: Path) -> tuple[dict, dict[str, Tensor]]:
    """(metadata, tensors) of a `save_federation_state` file; CheckpointError if unreadable."""
    meta, tensors = read_state_file(path, "federation state")
    if meta.get("version") != STATE_VERSION:
        raise CheckpointError(f"{path}: federation state version {meta.get('version')} is not {STATE_VERSION}")
    return meta, tensors


def restore_federation_state(path: Path, engine: Engine, rng: np.random.Generator, streams: list[BatchStream],
             fed: FederationConfig, best: BestRound | None) -> int:
    """Load a `save_federation_state` file into `engine`, `rng`, `streams` and `best`; the completed rounds.
    CheckpointError when it was saved under a federation config that differs in `resumable_view`."""
    meta, tensors = read_federation_state(path)
    current = json.loads(json.dumps(resumable_view(fed)))
    defaults = json.loads(json.dumps(resumable_view(FederationConfig())))
    # older states also hold the sections, and lack keys added since (e.g. availability): those had their default
    saved = {k: meta["federation"].get(k, defaults.get(k)) for k in current}
    if saved != current:
        changed = sorted(k for k in current if saved.get(k) != current[k])
        raise CheckpointError(f"{path}: saved with a different federation config (changed: {changed})")
    broken = [k for k, v in tensors.items() if k.startswith(("model/", "optim/", "best/")) and v.is_floating_point()
              and not bool(torch.isfinite(v).all())]
    if broken:  # a diverged or damaged state would resume into NaN (or fail deep inside numpy's generators)
        raise CheckpointError(f"{path}: {len(broken)} tensor(s) hold NaN or infinite values (e.g. {broken[0]}): the "
                              f"federation state is damaged; start the run again (--overwrite)")
    try:
        engine.load_stacked({k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")})
        engine.load_optimizer_state({k.removeprefix("optim/"): v for k, v in tensors.items()
                                     if k.startswith("optim/")})
        torch.set_rng_state(tensors["rng/torch"])
        device = _state_device(engine.stacked_state())
        if device.type == "cuda" and "rng/cuda" in tensors:  # a state saved on the CPU: the CUDA generator as seeded
            torch.cuda.set_rng_state(tensors["rng/cuda"], device)
        rng.bit_generator.state = meta["rng"]
        for i, stream in enumerate(streams):
            stream.load_state(meta["streams"][i], tensors[f"stream/{i}"].numpy())
    except (KeyError, IndexError, ValueError, TypeError, RuntimeError) as error:
        raise CheckpointError(f"{path}: a federation state this run cannot continue from ({type(error).__name__}: "
                              f"{str(error).splitlines()[0] if str(error) else ''}); start the run again "
                              f"(--overwrite)") from None
    if best is not None and meta.get("best") and meta["best"]["round"]:
        best.round, best.val_rmse = int(meta["best"]["round"]), float(meta["best"]["val_rmse"])
        best.drive = float(meta["best"].get("drive", 0.0))  # a state saved before best_drive: selected by score
        best.state = {k.removeprefix("best/"): v for k, v in tensors.items() if k.startswith("best/")}
    return int(meta["completed_rounds"])


def _cpu(tensor: Tensor) -> Tensor:
    """A contiguous CPU copy (the tensor itself when it is one already), as safetensors saves it."""
    return tensor.detach().cpu().contiguous()


def _state_device(stacked: dict[str, Tensor]) -> torch.device:
    """The device an engine's stacked state lives on (the CPU for an empty one)."""
    return next(iter(stacked.values())).device if stacked else torch.device("cpu")


def resumable_view(fed: FederationConfig) -> dict:
    """What a resumed run must keep: the algorithm (`FederationConfig.algorithm_keys`) except `rounds`
    (a resumed run may extend its budget)."""
    return {k: v for k, v in fed.algorithm_keys().items() if k != "rounds"}


