"""Server-based FL (SFL) on Flower (`flwr`, Message API): ltfed's strategy, Flower's transport.

Like `ltfed.federated.distributed`, this package only moves tensors; the strategy is the
simulator's (`run_federation`, scenario sfl):

- the server (`app.server_app`) first asks every SuperNode for its silo id and its steering
  moments (count, sum, sum of squares: `steering_moments`), sets the federation's statistics on
  the template (built with `torch.manual_seed(train.seed)`, as `train_and_evaluate` does), then
  runs `federation.rounds` rounds: every silo gets the global model and trains `local_steps`
  steps, the server draws the participation λ_i exactly as the simulator does
  (`ltfed.federated.algorithms.draw_participation`, one `default_rng(federation.seed)`) and aggregates with
  `fedavg_round` (optional data-size weights: `federation.weight_by_data`). Non-participating
  silos also train (their optimiser and batch stream advance), as in the simulator; they only
  have no influence on the aggregate. It evaluates the global model on a held-out set it holds
  (`test-data` in the run config), writes `metrics.jsonl`, and saves the final model as ltfed's
  checkpoint (`<out>/<model>.safetensors` + `.json`).
- a client (`app.client_app`) trains silo `silo` (node config `data=KIND:PATH silo=ID`) with
  the simulator's `silo_stream`, `silo_train_config` and optimiser (`LoopEngine` with one silo).
  A ClientApp is a fresh process per message, so the optimiser state and the batch stream's
  state travel in the node's `context.state` (kept by the SuperNode across rounds).

This module holds the plain functions (no flwr import); `ltfed.federated.flower.app` holds the
Flower apps and `ltfed.federated.flower.cli` the `ltfed flower` helpers.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from torch import Tensor

from ltfed.errors import ConfigError
from ltfed.federated.algorithms import fedavg_round, stack_states, unstack_state

FLWR_VERSION = "1.42.0"
# what every Flower process of a run needs in its environment: no telemetry, no update check,
# no dependency install at run time (the SuperLink would otherwise `uv sync` torch)
QUIET_ENV = {"FLWR_TELEMETRY_ENABLED": "0", "FLWR_DISABLE_UPDATE_CHECK": "1",
             "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1"}


def require_flwr() -> Any:
    """The `flwr` module, or a ConfigError that says how to install it."""
    try:
        import flwr
    except ImportError:
        raise ConfigError("Flower is not installed: pip install 'ltfed[flower]' "
                          f"(flwr=={FLWR_VERSION})") from None
    return flwr


def aggregate(states: list[dict[str, Tensor]], weights: Tensor | None, participation: Tensor) -> dict[str, Tensor]:
    """The new global model from every silo's trained state (in silo order): `fedavg_round`'s row
    (every silo receives the same one)."""
    return unstack_state(fedavg_round(stack_states(states), weights, participation), 0)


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
