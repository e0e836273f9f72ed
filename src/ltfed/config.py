"""Typed configs: nested frozen dataclasses, loaded from a TOML file plus `key.sub=value` overrides.

Unknown keys are rejected with the list of valid ones; values are checked against the
field's type, so `train.lr = "fast"` fails at load time, naming `train.lr`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from ltfed.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

C = TypeVar("C")


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table of keys, got {value!r}")
        return from_dict(annotation, value, prefix=where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(annotation)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def from_dict(cls: type[C], values: dict[str, Any], prefix: str = "") -> C:
    """Build dataclass `cls` from a (nested) dict; unknown keys raise ConfigError listing the valid ones."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - set(fields))
    retired = sorted(set(values) & set(getattr(cls, "RETIRED_KEYS", {})))
    if retired:  # a key that left the config (a stored config drops it: `upgrade_stored`)
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"{where}{retired[0]} is no longer a key: {cls.RETIRED_KEYS[retired[0]]}")
    moved = [k for k in sorted(getattr(cls, "MOVED_KEYS", {})) if _holds_leaf(values, k)]
    if moved:  # a key a class renamed (old dotted name -> new dotted name; the old name may now be a section)
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"{where}{moved[0]} is now {where}{cls.MOVED_KEYS[moved[0]]}")
    if unknown:
        where = prefix or "config"
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(fields)}")
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = _coerce(value, hints[name], f"{prefix}.{name}" if prefix else name)
    try:
        return cls(**kwargs)
    except ConfigError as error:  # a range check in __post_init__: say where in the config it sits
        if prefix and not str(error).startswith(prefix):
            raise ConfigError(f"{prefix}: {error}") from None
        raise


def upgrade_stored(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """`values` of a config an earlier ltfed wrote (a run's config.json, a checkpoint's model table; a dict
    for dataclass `cls`, nested) in today's terms, so that it still loads and still means what it meant:

    - every key a class lists in `MOVED_KEYS` (old dotted name -> new dotted name, both from that class down:
      `{"runtime.device": "runtime.device"}`) moved to its new place;
    - every key a class lists in `STORED_DEFAULTS` (name -> value) that is missing given that value: the
      default it had when the config was written, where today's default differs. ltfed writes every key of
      every section, so a stored config lacks a key only if it predates the key.

    User configs (TOML, --set) do not go through this: a new config takes today's defaults."""
    out = json.loads(json.dumps(values))  # a deep copy: moves edit nested sections
    hints = typing.get_type_hints(cls)
    moves = getattr(cls, "MOVED_KEYS", {})
    # an old key that became its own section's name first, so its value is moved before the section fills
    for old, new in sorted(moves.items(), key=lambda item: item[0] != item[1].split(".", 1)[0]):
        if _holds_leaf(out, old):
            *old_path, old_key = old.split(".")
            value = _section(out, old_path).pop(old_key)
            *new_path, new_key = new.split(".")
            _section(out, new_path, create=True)[new_key] = value
    for key in getattr(cls, "RETIRED_KEYS", {}):
        out.pop(key, None)
    for key, value in getattr(cls, "STORED_DEFAULTS", {}).items():
        out.setdefault(key, value)
    fields = {f.name for f in dataclasses.fields(cls)}
    for name, hint in hints.items():
        if name not in fields or not dataclasses.is_dataclass(hint):
            continue
        if isinstance(out.get(name), dict):
            out[name] = upgrade_stored(hint, out[name])
        elif name not in out and _has_stored_defaults(hint):
            out[name] = upgrade_stored(hint, {})  # a whole section missing: it too predates today's defaults
    return out


def _section(values: dict[str, Any], path: list[str], create: bool = False) -> dict[str, Any]:
    """The nested dict at `path` of `values` (created on the way where `create`; a non-dict on it is replaced)."""
    node = values
    for part in path:
        if create and not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    return node


def _holds_leaf(values: dict[str, Any], dotted: str) -> bool:
    """Whether `values` has a non-section value at the dotted key."""
    node: Any = values
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return not isinstance(node, dict)


def _has_stored_defaults(cls: type) -> bool:
    if getattr(cls, "STORED_DEFAULTS", None):
        return True
    return any(dataclasses.is_dataclass(h) and _has_stored_defaults(h) for h in typing.get_type_hints(cls).values())


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) dataclass config."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def differences(old: Any, new: Any, where: str = "") -> list[str]:
    """'key.sub: old -> new' for every differing leaf of two JSON values (dicts compared key by key)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [line for key in sorted(set(old) | set(new))
                for line in differences(old.get(key), new.get(key), f"{where}.{key}" if where else key)]
    return [] if old == new else [f"{where}: {json.dumps(old)} -> {json.dumps(new)}"]


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word such as `adam` or a path


def apply_overrides(values: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `section.key=value` strings (values in TOML syntax; bare words are strings)."""
    result = json.loads(json.dumps(values))
    for override in overrides:
        if "=" not in override:
            raise ConfigError(f"override {override!r}: expected KEY=VALUE, e.g. train.lr=0.001")
        key, text = override.split("=", 1)
        parts = key.strip().split(".")
        node = result
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {override!r}: {part} is not a section")
        node[parts[-1]] = _parse_value(text.strip())
    return result


def load_config(cls: type[C], path: str | Path | None = None, overrides: list[str] | None = None,
                base: dict[str, Any] | None = None) -> C:
    """`cls` from defaults, then `base`, then the TOML file at `path`, then `overrides`."""
    values: dict[str, Any] = json.loads(json.dumps(base or {}))
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            loaded = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"config file {path}: {error}") from None
        except UnicodeDecodeError as error:
            raise ConfigError(f"config file {path}: not UTF-8 text (TOML is UTF-8): byte {error.start}") from None
        except OSError as error:
            raise ConfigError(f"config file {path}: cannot read it ({error.strerror or error})") from None
        values = _merge(values, loaded)
    values = apply_overrides(values, overrides or [])
    return from_dict(cls, values)


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for key, value in b.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out
