"""What travels between the Flower server and a vehicle, as plain arrays and config values: a state dict
packed by dtype (`pack_state` / `unpack_state`), the optimiser's and the batch stream's state, the pooled RMSE
of the silos' replies. No flwr and no torch import."""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ltfed.errors import ConfigError

if TYPE_CHECKING:  # these plain functions need no torch: `ltfed flower certs` stays light
    from torch import Tensor


def pooled_rmse(squared_error_sums: list[float], counts: list[float]) -> float:
    """sqrt(Σ SSE_i / Σ n_i): the RMSE over every silo's samples together (not a mean of RMSEs)."""
    total = float(sum(counts))
    if total <= 0:
        raise ValueError("pooled_rmse: no samples (all counts are zero)")
    return math.sqrt(float(sum(squared_error_sums)) / total)


def optimizer_arrays(flat: dict[str, Tensor]) -> dict[str, Tensor]:
    """`LoopEngine.optimizer_state()` (keys `silo0/<index>/<key>`) with 0-d tensors kept as (1,):
    ready for an ArrayRecord (CPU copies); `optimizer_from_arrays` undoes it."""
    return {k: v.detach().cpu().reshape(1) if v.dim() == 0 else v.detach().cpu() for k, v in flat.items()}


def optimizer_from_arrays(arrays: dict[str, Tensor]) -> dict[str, Tensor]:
    """Inverse of `optimizer_arrays` (torch.optim keeps Adam's `step` as a 0-d tensor)."""
    return {k: v.reshape(()) if k.endswith("/step") and v.numel() == 1 else v for k, v in arrays.items()}


def stream_state_config(rng_state: dict, pending: np.ndarray) -> dict[str, Any]:
    """A `BatchStream.state()` as ConfigRecord values: the rng state and the pending runs as JSON."""
    return {"rng": json.dumps(rng_state), "pending": json.dumps([int(x) for x in np.asarray(pending).reshape(-1)])}


def stream_state_from_config(config: dict[str, Any]) -> tuple[dict, np.ndarray]:
    """Inverse of `stream_state_config`: (rng state, pending (n, 3))."""
    pending = np.asarray(json.loads(str(config.get("pending", "[]"))), dtype=np.int64).reshape(-1, 3)
    return json.loads(str(config["rng"])), pending




def payload_bytes(state: dict[str, Tensor]) -> int:
    """Bytes of a state dict's tensors: what one model costs on the wire, framing aside."""
    return sum(v.numel() * v.element_size() for v in state.values())


def dtype_name(tensor: Tensor) -> str:
    return str(tensor.dtype).removeprefix("torch.")  # "float32", "int64": the packed arrays' keys


def pack_state(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A state dict as one flat array per dtype (`{"float32": (P,), "int64": (Q,)}`, entries in the
    state dict's order): Flower sends every array of a record as its own object, with its own RPCs
    at each hop, so a model of 54 tensors costs 54 objects a message; packed it costs one or two."""
    import torch

    groups: dict[str, list[Tensor]] = {}
    for value in state.values():
        groups.setdefault(dtype_name(value), []).append(value.detach().reshape(-1))
    return {dtype: torch.cat(parts) for dtype, parts in groups.items()}


def unpack_state(packed: dict[str, Tensor], like: dict[str, Tensor]) -> dict[str, Tensor]:
    """Inverse of `pack_state`, given a state dict `like` of the same model (names, shapes, dtypes)."""
    needed: dict[str, int] = {}
    for value in like.values():
        dtype = dtype_name(value)
        needed[dtype] = needed.get(dtype, 0) + value.numel()
    sizes = {dtype: int(array.numel()) for dtype, array in packed.items()}
    if sizes != needed:
        raise ConfigError(f"flower: the packed model holds {sizes} elements per dtype, this node's model {needed}: "
                          f"the nodes run different models")
    offsets = dict.fromkeys(packed, 0)
    out = {}
    for name, value in like.items():
        dtype = dtype_name(value)
        start, offsets[dtype] = offsets[dtype], offsets[dtype] + value.numel()
        out[name] = packed[dtype][start:offsets[dtype]].view(value.shape)  # views: the caller loads or stacks them
    return out


# --------------------------------------------------------------------------- who may join

# the key types `flwr supernode register` accepts: OpenSSH ECDSA keys on a NIST curve
