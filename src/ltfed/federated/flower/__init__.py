"""Server-based FL (SFL) on Flower (`flwr`, Message API): ltfed's round protocol, Flower's transport.

Like `ltfed.federated.distributed`, this package only moves tensors; the rounds are the round
protocol's (`ltfed.federated.rounds`), as in the simulator's SFL:

- the server (`app.server_app`) first asks every SuperNode for its silo id and its steering
  moments (count, sum, sum of squares: `steering_moments`), sets the federation's statistics on
  the initial model (`initial_model`, as every transport builds it), then runs
  `federation.rounds` rounds: `RoundProtocol.plan` gives each round's learning rate, evaluation
  and participation λ (drawn exactly as the simulator draws it, from one
  `default_rng(federation.seed)`); every silo gets the global model and trains `local_steps`
  steps; `RoundProtocol.combine` aggregates the replies (`fedavg_round`, optional data-size
  weights: `federation.weight_by_data`). Non-participating silos also train (their optimiser and
  batch stream advance), as in the simulator; they only have no influence on the aggregate. It
  evaluates the global model on a held-out set it holds (`test-data` in the run config), writes
  `metrics.jsonl`, and saves the final model as ltfed's checkpoint (`<out>/<model>.safetensors` +
  `.json`).
- a client (`app.client_app`) trains silo `silo` (node config `data=KIND:PATH silo=ID`) with
  the simulator's `silo_stream`, `silo_train_config` and optimiser (`LoopEngine` with one silo),
  FedProx's anchor from `RoundProtocol.proximal`. A ClientApp is a fresh process per message, so
  the optimiser state and the batch stream's state travel in the node's `context.state` (kept by
  the SuperNode across rounds).

This module holds the plain functions (no flwr, no torch import); `app` holds the Flower apps,
`files` the files a deployment needs, and `ltfed.cli.flower` the `ltfed flower` command.
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ltfed.errors import ConfigError

if TYPE_CHECKING:  # the plain functions below need no torch: `ltfed flower certs` stays light
    from torch import Tensor

FLWR_VERSION = "1.42.0"
# what every Flower process of a run needs in its environment: no telemetry, no update check,
# no dependency install at run time (the SuperLink would otherwise `uv sync` torch)
QUIET_ENV = {"FLWR_TELEMETRY_ENABLED": "0", "FLWR_DISABLE_UPDATE_CHECK": "1",
             "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1"}
# and the SuperExec's task poll: the one the SuperLink (ServerApp) and each SuperNode (ClientApps)
# start inherits it and polls every 1 s by default. 0.2 s: about 11% of a core for an idle loopback
# deployment (one SuperLink, two SuperNodes) against 35% at 0.05 s, measured on 2 cores
POLL_ENV = {"FLWR_SUPEREXEC_TASK_POLL_INTERVAL": "0.2"}
# the server's pause between pulls of the replies (run config `poll-s`; 0: Flower's send_and_receive, 3 s)
GRID_POLL_S = 0.2


def require_flwr() -> Any:
    """The `flwr` module, or a ConfigError that says how to install it."""
    try:
        import flwr
    except ImportError:
        raise ConfigError("Flower is not installed: pip install 'ltfed[flower]' "
                          f"(flwr=={FLWR_VERSION})") from None
    return flwr


def pooled_rmse(squared_error_sums: list[float], counts: list[float]) -> float:
    """sqrt(Σ SSE_i / Σ n_i): the RMSE over every silo's samples together (not a mean of RMSEs)."""
    total = float(sum(counts))
    if total <= 0:
        raise ValueError("pooled_rmse: no samples (all counts are zero)")
    return math.sqrt(float(sum(squared_error_sums)) / total)


def optimizer_arrays(flat: dict[str, Tensor]) -> dict[str, Tensor]:
    """`LoopEngine.optimizer_state()` (keys `silo0/<index>/<key>`) with 0-d tensors kept as (1,):
    ready for an ArrayRecord; `optimizer_from_arrays` undoes it."""
    return {k: v.detach().reshape(1) if v.dim() == 0 else v.detach() for k, v in flat.items()}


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


def parse_node_config(node_config: dict[str, Any]) -> tuple[str, int, str | None]:
    """(data source, silo id, cache dir or None) from a SuperNode's `--node-config`."""
    if "data" not in node_config or "silo" not in node_config:
        raise ConfigError(f"flower: the SuperNode's --node-config must set data=KIND:PATH and silo=ID, got "
                          f"{sorted(node_config)} (e.g. --node-config 'data=\"folder:/data/car0\" silo=0')")
    silo = node_config["silo"]
    if isinstance(silo, bool) or not isinstance(silo, (int, float, str)) or not str(silo).lstrip("-").isdigit():
        raise ConfigError(f"flower: node config silo={silo!r} must be an integer (the silo index, 0..N-1)")
    cache = node_config.get("cache")
    return str(node_config["data"]), int(silo), str(cache) if cache else None


def silo_order(silo_ids: list[int]) -> list[int]:
    """Positions of the replies sorted by silo id; ConfigError unless the ids are exactly 0..N-1."""
    if sorted(silo_ids) != list(range(len(silo_ids))):
        raise ConfigError(f"flower: the SuperNodes' silo ids are {sorted(silo_ids)}; give the N nodes the ids "
                          f"0..{len(silo_ids) - 1}, each once (--node-config 'silo=ID')")
    return sorted(range(len(silo_ids)), key=lambda i: silo_ids[i])


def payload_bytes(state: dict[str, Tensor]) -> int:
    """Bytes of a state dict's tensors: what one model costs on the wire, framing aside."""
    return sum(v.numel() * v.element_size() for v in state.values())


def _dtype_name(tensor: Tensor) -> str:
    return str(tensor.dtype).removeprefix("torch.")  # "float32", "int64": the packed arrays' keys


def pack_state(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A state dict as one flat array per dtype (`{"float32": (P,), "int64": (Q,)}`, entries in the
    state dict's order): Flower sends every array of a record as its own object, with its own RPCs
    at each hop, so a model of 54 tensors costs 54 objects a message; packed it costs one or two."""
    import torch

    groups: dict[str, list[Tensor]] = {}
    for value in state.values():
        groups.setdefault(_dtype_name(value), []).append(value.detach().reshape(-1))
    return {dtype: torch.cat(parts) for dtype, parts in groups.items()}


def unpack_state(packed: dict[str, Tensor], like: dict[str, Tensor]) -> dict[str, Tensor]:
    """Inverse of `pack_state`, given a state dict `like` of the same model (names, shapes, dtypes)."""
    needed: dict[str, int] = {}
    for value in like.values():
        dtype = _dtype_name(value)
        needed[dtype] = needed.get(dtype, 0) + value.numel()
    sizes = {dtype: int(array.numel()) for dtype, array in packed.items()}
    if sizes != needed:
        raise ConfigError(f"flower: the packed model holds {sizes} elements per dtype, this node's model {needed}: "
                          f"the nodes run different models")
    offsets = dict.fromkeys(packed, 0)
    out = {}
    for name, value in like.items():
        dtype = _dtype_name(value)
        start, offsets[dtype] = offsets[dtype], offsets[dtype] + value.numel()
        out[name] = packed[dtype][start:offsets[dtype]].view(value.shape)  # views: the caller loads or stacks them
    return out
