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
  the SuperNode across rounds). A vehicle trains on its `train.device` (a GPU it lacks is one
  line); what it sends and keeps is copied to the CPU. The server aggregates and evaluates on the CPU.

What the server trusts (`app`): a vehicle is admitted only when its SuperNode's public key is one of
the run's `node-keys` (fingerprints of `node<i>.pub`, bound to silo i; run config
`insecure-no-node-auth = true` admits any); every reply is screened before it is combined
(`check_state`, `check_train_metrics`: the node's own silo, finite parameters of the global model's
names, shapes and dtypes, a plausible sample count) and a bad one is dropped from that round with
a logged warning. Resume: the server's state (`<out>/flower_state.safetensors`) and each vehicle's
(`silo<i>-round<r>.safetensors` in its state folder) are written atomically every
`federation.monitor.checkpoint_every` rounds; see `app`.

This module holds the plain functions (no flwr, no torch import); `app` holds the Flower apps,
`files` the files a deployment needs, and `ltfed.cli.flower` the `ltfed flower` command.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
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


# --------------------------------------------------------------------------- who may join

# the key types `flwr supernode register` accepts: OpenSSH ECDSA keys on a NIST curve
NODE_KEY_TYPES = ("ecdsa-sha2-nistp256", "ecdsa-sha2-nistp384", "ecdsa-sha2-nistp521")


def openssh_fingerprint(public_key_line: str, where: str = "public key") -> str:
    """`SHA256:<base64>` of an OpenSSH public key line (`ecdsa-sha2-nistp384 AAAA... comment`): what
    `ssh-keygen -lf node0.pub` prints. ConfigError naming `where` unless it is a NIST ECDSA key."""
    fields = public_key_line.strip().split()
    if len(fields) < 2 or fields[0] not in NODE_KEY_TYPES:
        raise ConfigError(f"flower: {where} is not an OpenSSH ECDSA public key ({', '.join(NODE_KEY_TYPES)}): "
                          "write one with `ltfed flower keys` or `ssh-keygen -t ecdsa -b 384`")
    try:
        blob = base64.b64decode(fields[1], validate=True)
    except (binascii.Error, ValueError):
        raise ConfigError(f"flower: {where}: the key is not valid base64") from None
    return "SHA256:" + base64.b64encode(hashlib.sha256(blob).digest()).decode().rstrip("=")


def pem_fingerprint(pem: bytes) -> str | None:
    """The `openssh_fingerprint` of a PEM SubjectPublicKeyInfo key (how the SuperLink stores a SuperNode's
    key, `NodeInfo.public_key`); None when it is not a readable EC key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    try:
        key = serialization.load_pem_public_key(bytes(pem))
    except (ValueError, TypeError):
        return None
    if not isinstance(key, ec.EllipticCurvePublicKey):
        return None
    line = key.public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH).decode()
    try:
        return openssh_fingerprint(line)
    except ConfigError:  # an EC key on a curve SuperNodes cannot use
        return None


def node_keys_of(run_config: dict[str, Any]) -> list[str] | None:
    """The vehicles' key fingerprints, silo i's at index i, from the run config's `node-keys` (comma-separated);
    None when `insecure-no-node-auth` is true. ConfigError when it has neither, or both."""
    text = str(run_config.get("node-keys") or "").strip()
    insecure = flag_of(run_config, "insecure-no-node-auth")
    if text and insecure:
        raise ConfigError("flower: the run config sets both node-keys and insecure-no-node-auth = true: keep one")
    if insecure:
        return None
    if not text:
        raise ConfigError("flower: no SuperNode authentication: the run config has no node-keys (the vehicles' "
                          "public-key fingerprints; `ltfed flower app --node-keys DIR`); set "
                          "insecure-no-node-auth = true only if any SuperNode that reaches the SuperLink may join")
    keys = [k.strip() for k in text.split(",")]
    if any(not k.startswith("SHA256:") for k in keys) or len(set(keys)) != len(keys):
        raise ConfigError(f"flower: run config node-keys = {text!r}: expected distinct SHA256:... fingerprints, "
                          "one per silo, comma-separated")
    return keys


def flag_of(run_config: dict[str, Any], key: str) -> bool:
    """A boolean of the Flower run config (TOML true/false, or the text `-c key=true` may leave)."""
    value = run_config.get(key, False)
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    raise ConfigError(f"flower: run config {key} = {value!r}: set true or false")


# --------------------------------------------------------------------------- what vehicles report

MAX_FRAMES = 2**31  # far above any recording: a silo claiming more frames than this is lying


def check_silo_record(record: dict[str, Any]) -> str | None:
    """Why a vehicle's answer to the silo query (silo, count, sum, squares, frames) is implausible, or None:
    integer counts, count == frames in [1, MAX_FRAMES], finite sums, squares >= sum² / count (Cauchy-Schwarz)."""
    try:
        silo, frames, count = record["silo"], float(record["frames"]), float(record["count"])
        total, squares = float(record["sum"]), float(record["squares"])
    except (KeyError, TypeError, ValueError) as error:
        return f"a malformed silo record ({type(error).__name__}: {error})"
    if isinstance(silo, bool) or not isinstance(silo, int):
        return f"silo id {silo!r} is not an integer"
    if not (math.isfinite(frames) and frames.is_integer() and 1 <= frames <= MAX_FRAMES):
        return f"frames = {frames:g} is not an integer in [1, {MAX_FRAMES}]"
    if count != frames:
        return f"its steering count {count:g} is not its frames {frames:g}"
    if not (math.isfinite(total) and math.isfinite(squares)) or squares < 0:
        return f"steering sum {total:g} / sum of squares {squares:g} are not finite and non-negative"
    if total * total / count > squares * (1 + 1e-9) + 1e-12:
        return f"steering sum {total:g} and sum of squares {squares:g} cannot come from {count:g} values"
    return None


def check_state(received: dict[str, Tensor], like: dict[str, Tensor]) -> str | None:
    """Why a received state dict does not fit the global model `like` (names, shapes, dtypes) or holds a
    NaN/inf, or None."""
    import torch

    if list(received) != list(like):
        missing, extra = sorted(set(like) - set(received)), sorted(set(received) - set(like))
        if missing or extra:
            return f"parameter names differ (missing {missing[:3]}, unexpected {extra[:3]})"
    for name, value in like.items():
        got = received[name]
        if not isinstance(got, torch.Tensor):
            return f"{name} is not a tensor"
        if got.dtype != value.dtype or tuple(got.shape) != tuple(value.shape):
            return (f"{name} is {str(got.dtype).removeprefix('torch.')} {tuple(got.shape)}, the global model's "
                    f"{str(value.dtype).removeprefix('torch.')} {tuple(value.shape)}")
        if got.is_floating_point() and not bool(torch.isfinite(got).all()):
            return f"{name} holds NaN or inf"
    return None


def check_packed(packed: dict[str, Tensor], like: dict[str, Tensor]) -> str | None:
    """Why a received `pack_state` (dtype name -> (n,)) cannot be the global model `like`'s, or None."""
    needed: dict[str, int] = {}
    for value in like.values():
        needed[_dtype_name(value)] = needed.get(_dtype_name(value), 0) + value.numel()
    if sorted(packed) != sorted(needed):
        return f"packed arrays {sorted(packed)}, the global model's {sorted(needed)}"
    for dtype, array in packed.items():
        if _dtype_name(array) != dtype or array.dim() != 1 or array.numel() != needed[dtype]:
            return (f"packed {dtype} array is {_dtype_name(array)} {tuple(array.shape)}, the global model's "
                    f"{dtype} ({needed[dtype]},)")
    return None


def check_train_metrics(metrics: dict[str, Any], silo: int, evaluates: bool, frames: int) -> str | None:
    """Why a training reply's metrics are implausible, or None: the silo it claims is `silo` (the one its
    node holds), a finite training loss and, on evaluation rounds, 1 <= count <= frames (the silo's
    frames from the silo query) and a finite sum of squared errors >= 0."""
    def number(key: str) -> float | None:
        value = metrics.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None
        return float(value)

    claimed = number("silo")
    if claimed is None or claimed != silo:
        return f"it claims silo {metrics.get('silo')!r}, but its node holds silo {silo}"
    loss = number("train-loss")
    if loss is None or not math.isfinite(loss):
        return f"training loss {metrics.get('train-loss')!r} is not a finite number"
    if evaluates:
        count, sse = number("count"), number("sse")
        if count is None or not count.is_integer() or not 1 <= count <= frames:
            return f"evaluation count {metrics.get('count')!r} is not an integer in [1, {frames}] (its frames)"
        if sse is None or not math.isfinite(sse) or sse < 0:
            return f"sum of squared errors {metrics.get('sse')!r} is not finite and >= 0"
    return None


def changed_keys(saved: Any, current: Any, defaults: Any = None, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two nested JSON-able dicts (a key on one side only too).
    `defaults` (the same layout): a key `saved` lacks counts as its default (saved before the key existed)."""
    if not isinstance(saved, dict) or not isinstance(current, dict):
        return [] if saved == current else [prefix.rstrip(".") or "(all)"]
    defaults = defaults if isinstance(defaults, dict) else {}
    out = []
    for key in sorted(set(saved) | set(current), key=str):
        if key not in saved and key in defaults:
            saved = {**saved, key: defaults[key]}
        if key not in saved or key not in current:
            out.append(f"{prefix}{key}")
        else:
            out.extend(changed_keys(saved[key], current[key], defaults.get(key), f"{prefix}{key}."))
    return out
