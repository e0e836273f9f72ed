"""What the Flower server trusts: a vehicle's public key among the run's `node-keys` (fingerprints of
`node<i>.pub`, bound to silo i), and every reply screened before it is combined (the node's own silo, finite
parameters of the global model's names, shapes and dtypes, a plausible sample count)."""

from __future__ import annotations

import base64
import binascii
import hashlib
import math
from typing import TYPE_CHECKING, Any


from ltfed.errors import ConfigError
from ltfed.federated.flower.wire import dtype_name

if TYPE_CHECKING:  # these plain functions need no torch: `ltfed flower certs` stays light
    from torch import Tensor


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
        needed[dtype_name(value)] = needed.get(dtype_name(value), 0) + value.numel()
    if sorted(packed) != sorted(needed):
        return f"packed arrays {sorted(packed)}, the global model's {sorted(needed)}"
    for dtype, array in packed.items():
        if dtype_name(array) != dtype or array.dim() != 1 or array.numel() != needed[dtype]:
            return (f"packed {dtype} array is {dtype_name(array)} {tuple(array.shape)}, the global model's "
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
