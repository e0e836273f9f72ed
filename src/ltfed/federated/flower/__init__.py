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
  weights: `federation.sfl.weight_by_data`). Non-participating silos also train (their optimiser and
  batch stream advance), as in the simulator; they only have no influence on the aggregate. It
  evaluates the global model on a held-out set it holds (`test-data` in the run config), selects the best
  round by a validation set it holds (`val-data`, `federation.monitor.model_selection = best_val`), writes
  `metrics.jsonl`, and saves the final model as ltfed's checkpoint (`<out>/<model>.safetensors` +
  `.json`).
- a client (`app.client_app`) trains silo `silo` (node config `data=KIND:PATH silo=ID`) with
  the simulator's `silo_stream`, `silo_train_config` and optimiser (`LoopEngine` with one silo),
  FedProx's anchor from `RoundProtocol.proximal`. A ClientApp is a fresh process per message, so
  the optimiser state and the batch stream's state travel in the node's `context.state` (kept by
  the SuperNode across rounds). A vehicle trains on its `runtime.device` (a GPU it lacks is one
  line); what it sends and keeps is copied to the CPU. The server aggregates and evaluates on the CPU.

What the server trusts (`app`): a vehicle is admitted only when its SuperNode's public key is one of
the run's `node-keys` (fingerprints of `node<i>.pub`, bound to silo i; run config
`insecure-no-node-auth = true` admits any); every reply is screened before it is combined
(`check_state`, `check_train_metrics`: the node's own silo, finite parameters of the global model's
names, shapes and dtypes, a plausible sample count) and a bad one is dropped from that round with
a logged warning. Resume: the server's state (`<out>/flower_state.safetensors`) and each vehicle's
(`silo<i>-round<r>.safetensors` in its state folder) are written atomically every
`federation.monitor.checkpoint_every` rounds; see `app`.

The plain functions (no flwr, no torch import) live in `wire` (what travels: packed states, optimiser and
stream state), `nodes` (which node is which silo, config diffs for resume) and `trust` (node keys, screening of
replies); this module re-exports them. `app` holds the Flower apps, `files` the files a deployment needs, and
`ltfed.cli.flower` the `ltfed flower` command.
"""

from __future__ import annotations

from typing import Any

from ltfed.errors import ConfigError
# the plain functions, re-exported: `from ltfed.federated.flower import pack_state` reads as before
from ltfed.federated.flower.nodes import changed_keys, parse_node_config, silo_order
from ltfed.federated.flower.trust import (MAX_FRAMES, NODE_KEY_TYPES, check_packed, check_silo_record,
                                          check_state, check_train_metrics, flag_of, node_keys_of,
                                          openssh_fingerprint, pem_fingerprint)
from ltfed.federated.flower.wire import (dtype_name, optimizer_arrays, optimizer_from_arrays, pack_state,
                                         payload_bytes, pooled_rmse, stream_state_config, stream_state_from_config,
                                         unpack_state)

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


__all__ = [
    "FLWR_VERSION", "GRID_POLL_S", "MAX_FRAMES", "NODE_KEY_TYPES", "POLL_ENV", "QUIET_ENV", "changed_keys",
    "check_packed", "check_silo_record", "check_state", "check_train_metrics", "dtype_name", "flag_of",
    "node_keys_of", "openssh_fingerprint", "optimizer_arrays", "optimizer_from_arrays", "pack_state",
    "parse_node_config", "payload_bytes", "pem_fingerprint", "pooled_rmse", "require_flwr", "silo_order",
    "stream_state_config", "stream_state_from_config", "unpack_state",
]
