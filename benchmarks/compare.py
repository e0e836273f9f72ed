"""Two JSON results of one benchmark side by side: this tree's ("now") against an earlier release's ("before").

    python benchmarks/compare.py BEFORE.json NOW.json [--before NAME] [--now NAME]

Every number both files hold at the same place whose name says it is a rate (`per_s` in the key: higher is
better) or a duration (a key ending `_ms` or `_s`: lower is better) is printed with its speed-up, now against
before: now / before for a rate, before / now for a duration, so above 1x is faster either way. Lists are
matched by position, dicts by key; what only one side has is counted, not compared. `benchmarks/compare.sh` runs
a script on both sides and then this.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Iterator

from _common import print_table


def kind_of(key: str) -> str | None:
    """"rate", "duration" or None (not compared) for a result's key."""
    if "per_s" in key:
        return "rate"
    if key.endswith(("_ms", "_s")):
        return "duration"
    return None


def paired_numbers(before: Any, now: Any, path: str = "") -> Iterator[tuple[str, float, float]]:
    """(path, before, now) of every finite number both results hold at the same path."""
    if isinstance(before, dict) and isinstance(now, dict):
        for key in before.keys() & now.keys():
            yield from paired_numbers(before[key], now[key], f"{path}.{key}" if path else str(key))
    elif isinstance(before, list) and isinstance(now, list):
        for i, (b, n) in enumerate(zip(before, now)):
            yield from paired_numbers(b, n, f"{path}[{i}]")
    elif all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (before, now)):
        yield path, float(before), float(now)


def speedups(before: Any, now: Any) -> list[tuple[str, float, float, float]]:
    """(path, before, now, speed-up) for every compared rate and duration, in path order."""
    rows = []
    for path, b, n in sorted(paired_numbers(before, now)):
        kind = kind_of(path.rsplit(".", 1)[-1].split("[", 1)[0])
        if kind is None or b <= 0 or n <= 0:
            continue
        rows.append((path, b, n, n / b if kind == "rate" else b / n))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("now", type=Path)
    p.add_argument("--before", dest="before_name", default="before")
    p.add_argument("--now", dest="now_name", default="now")
    args = p.parse_args()
    before, now = (json.loads(path.read_text()) for path in (args.before, args.now))
    rows = speedups(before, now)
    print_table(["result", args.before_name, args.now_name, "speed-up"],
                [[path, f"{b:.4g}", f"{n:.4g}", f"{s:.2f}x"] for path, b, n, s in rows])
    if not rows:
        print("no rate or duration both results hold: nothing compared")


if __name__ == "__main__":
    main()
