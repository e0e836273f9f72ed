"""Which SuperNode is which silo: its `--node-config` (`parse_node_config`), the replies' order by silo id,
and what a run config changes against a saved one (`changed_keys`, for resume)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any


from ltfed.errors import ConfigError

if TYPE_CHECKING:  # these plain functions need no torch: `ltfed flower certs` stays light
    pass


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
