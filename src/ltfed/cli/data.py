"""`ltfed data inspect KIND:PATH` and `ltfed data split KIND:PATH`: look at real data, federate it.

* inspect: silos (or splits), sequences, frames, steering statistics (mean, std, range, lag-1
  autocorrelation within sequences), source image sizes and the problems found; `--plot DIR`
  writes one PNG per silo: a contact sheet of frames and the steering histogram.
* split: writes the official LTTD layout `<root>/<network>_iros2025/{train/<k>.npz, train/train.npz,
  test/test.npz}` for any reader's input: a held-out test fraction of whole recorded sequences,
  the rest partitioned into N silos by `ltfed.federated.partition.partition_episodes`.

`register(subparsers)` adds the `data` command; handlers raise `LtfedError`s.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ltfed.config import apply_overrides, from_dict
from ltfed.data.groups import episode_groups, take_groups
from ltfed.data.readers import KINDS, ReaderConfig, list_source, read_source
from ltfed.data.readers.base import EpisodeSpec
from ltfed.data.readers.lttd_split import SUFFIX
from ltfed.data.recording import DrivingRecording
from ltfed.errors import ConfigError, DataError
from ltfed.federated.partition import PARTITION_SCHEMES, partition_episodes
from ltfed.io import atomic_path, write_json


def reader_config(settings: list[str] | None) -> ReaderConfig:
    """ReaderConfig from `KEY=VALUE` strings (its field names, TOML values)."""
    values = apply_overrides({}, [s[len("data.reader."):] if s.startswith("data.reader.") else s
                                  for s in settings or []])
    return from_dict(ReaderConfig, values, prefix="data.reader")


# --- statistics -------------------------------------------------------------------------------

def steering_stats(recording: DrivingRecording, ids: list[int]) -> dict[str, Any]:
    """Frames, sequences and steering mean/std/min/max and lag-1 autocorrelation (pairs of
    consecutive frames inside one sequence) of the given episodes."""
    bounds = dict(zip(recording.episode_ids().tolist(), recording.episode_bounds()))
    parts = [recording.steering_rad[slice(*bounds[e])].astype(np.float64) for e in ids]
    values = np.concatenate(parts) if parts else np.zeros(0)
    prev = np.concatenate([p[:-1] for p in parts]) if parts else np.zeros(0)
    nxt = np.concatenate([p[1:] for p in parts]) if parts else np.zeros(0)
    lag1 = float("nan")
    if prev.size > 1 and prev.std() > 0 and nxt.std() > 0:
        lag1 = float(np.corrcoef(prev, nxt)[0, 1])
    nan = float("nan")
    return {"sequences": len(ids), "frames": int(values.size),
            "mean": float(values.mean()) if values.size else nan, "std": float(values.std()) if values.size else nan,
            "min": float(values.min()) if values.size else nan, "max": float(values.max()) if values.size else nan,
            "lag1_autocorrelation": lag1}


def groups_of(recording: DrivingRecording) -> dict[str, list[int]]:
    """Named sets of episodes to report: "silo k" and "test" for split data, else "all"."""
    named: dict[str, list[int]] = {}
    for e in recording.episode_ids().tolist():
        info = recording.conditions[e]
        if "silo" in info:
            name = f"silo {info['silo']}"
        elif "split" in info:
            name = str(info["split"])
        else:
            name = "all"
        named.setdefault(name, []).append(e)
    return dict(sorted(named.items(), key=lambda kv: (kv[0] == "test", len(kv[0]), kv[0])))


def inspect_report(recording: DrivingRecording, report) -> dict[str, Any]:
    groups = groups_of(recording)
    return {
        "source": report.source,
        "root": report.root,
        "frames": recording.n_frames,
        "sequences": recording.n_episodes,
        "image_size": list(recording.image_size),
        "source_sizes": report.source_sizes,
        "silos": sum(1 for g in groups if g.startswith("silo ")),
        "groups": {name: {**steering_stats(recording, ids),
                          "conditions": dict(Counter(str(recording.conditions[e].get("condition")) for e in ids))}
                   for name, ids in groups.items()},
        "problems": {"skipped": report.skipped, "by_reason": report.skipped_by_reason, "examples": report.examples,
                     "converted": report.converted, "notes": report.notes},
        "decoded": report.decoded,
        "cache": report.cache,
        **({"streams": report.streams, "sync": report.sync, "stream_lines": report.stream_lines}
           if report.streams else {}),
    }


def format_inspect(info: dict[str, Any]) -> str:
    h, w = info["image_size"]
    sizes = ", ".join(f"{k} x{v}" for k, v in sorted(info["source_sizes"].items()))
    lines = [f"{info['source']} (data root {info['root']})",
             f"{info['frames']} frames in {info['sequences']} sequences; source images {sizes}; resized to {h}x{w}",
             f"silos: {info['silos'] or 'none defined by the data (partitioned at training time)'}",
             f"{'':>8}  {'seqs':>5}  {'frames':>7}  {'mean':>8}  {'std':>7}  {'min':>8}  {'max':>8}  {'lag-1 r':>7}"]
    for name, g in info["groups"].items():
        lines.append(f"{name:>8}  {g['sequences']:>5}  {g['frames']:>7}  {g['mean']:>+8.4f}  {g['std']:>7.4f}  "
                     f"{g['min']:>+8.4f}  {g['max']:>+8.4f}  {g['lag1_autocorrelation']:>7.3f}")
    if info.get("stream_lines"):
        lines.append("streams:")
        lines += [f"  {line}" for line in info["stream_lines"]]
    p = info["problems"]
    problems = []
    if p["skipped"]:
        reasons = ", ".join(f"{k} {v}" for k, v in p["by_reason"].items())
        problems.append(f"skipped {p['skipped']} bad frames ({reasons})")
        problems += [f"  {e}" for e in p["examples"]]
    if p["converted"]:
        problems.append("converted to RGB: " + ", ".join(f"{v} {k} frames" for k, v in p["converted"].items()))
    problems += p["notes"]
    lines.append("problems: " + ("none" if not problems else ""))
    lines += [f"  {line}" for line in problems]
    lines.append(f"frames cache: {info['cache']} ({info['decoded']} frames decoded this run)")
    return "\n".join(lines)


def plot_group(recording: DrivingRecording, ids: list[int], title: str, path: Path, *, tiles: int = 16) -> None:
    """A PNG: a contact sheet of `tiles` frames spread over the episodes, and the steering histogram."""
    from ltfed.plots import save_png, subplots

    bounds = dict(zip(recording.episode_ids().tolist(), recording.episode_bounds()))
    index = np.concatenate([np.arange(*bounds[e]) for e in ids])
    picks = index[np.linspace(0, len(index) - 1, min(tiles, len(index))).round().astype(int)]
    cols = int(np.ceil(np.sqrt(len(picks))))
    rows = int(np.ceil(len(picks) / cols))
    h, w = recording.image_size
    sheet = np.full((rows * (h + 2), cols * (w + 2), 3), 255, dtype=np.uint8)
    for k, i in enumerate(picks):
        r, c = divmod(k, cols)
        sheet[r * (h + 2):r * (h + 2) + h, c * (w + 2):c * (w + 2) + w] = recording.frames[i]
    fig, (left, right) = subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [1.6, 1]})
    left.imshow(sheet)
    left.set_axis_off()
    left.set_title(f"{title}: {len(picks)} of {len(index)} frames")
    right.hist(recording.steering_rad[index], bins=40, color="tab:blue")
    right.set_xlabel("steering (rad)")
    right.set_ylabel("frames")
    right.set_title("steering")
    save_png(fig, path, dpi=100)


def cmd_inspect(args: argparse.Namespace) -> int:
    if args.plot:
        from ltfed.io import check_writable_folder

        check_writable_folder(args.plot, "--plot")  # before the source is read
    config = reader_config(args.set)
    recording, report = read_source(args.source, config, args.cache_dir, progress=not args.no_progress)
    info = inspect_report(recording, report)
    if args.plot:
        plots = []
        for name, ids in groups_of(recording).items():
            path = Path(args.plot) / f"inspect_{re.sub(r'[^A-Za-z0-9]+', '', name)}.png"
            plot_group(recording, ids, name, path)
            plots.append(str(path))
        info["plots"] = plots
    if args.json:
        print(json.dumps(info))
    else:
        print(format_inspect(info))
        for path in info.get("plots", []):
            print(f"wrote {path}")
    return 0


# --- split ------------------------------------------------------------------------------------

def _pieces(specs: list[EpisodeSpec]) -> list[EpisodeSpec]:
    """Each listed sequence cut at its bad frames (skip policy) into runs of good frames."""
    out = []
    for spec in specs:
        good = [i for i in range(len(spec)) if i not in spec.bad]
        run: list[int] = []
        for i in good + [-2]:
            if run and i != run[-1] + 1:
                out.append(spec.take(np.asarray(run)))
                run = []
            if i >= 0:
                run.append(i)
    return out


def _write_npz(path: Path, names: list[str], steering: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:  # a handle: np.savez would append .npz to the temporary name
            np.savez(handle, file_names=np.asarray(names, dtype=str),
                     ground_truths=np.asarray(steering, dtype=np.float32))


def cmd_split(args: argparse.Namespace) -> int:
    if (args.silos is None) == (args.topology is None):
        raise ConfigError("data split: give exactly one of --silos N or --topology NAME")
    if args.silos is not None:
        n_silos = args.silos
    else:
        from ltfed.federated.topology import load_topology

        n_silos = load_topology(args.topology).n_nodes
    if not 0 < args.test_fraction < 1:
        raise ConfigError(f"data split: --test-fraction must be in (0, 1), got {args.test_fraction}")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.network):
        raise ConfigError(f"data split: --network {args.network!r} must be a plain folder name")
    config = reader_config(args.set)
    listing = list_source(args.source, config)
    root = Path(args.root or listing.root).resolve()
    specs = _pieces(listing.episodes)
    names = []
    for spec in specs:
        rel = []
        for f in spec.files:
            full = Path(f).resolve()
            if not full.is_relative_to(root):
                raise DataError(f"{f}: outside the data root {root}; pass --root with a folder holding every image")
            rel.append(full.relative_to(root).as_posix())
        names.append(rel)
    n = sum(len(s) for s in specs)
    conditions = [{k: v for k, v in s.info.items() if k not in ("silo", "split")} for s in specs]
    index = DrivingRecording(frames=np.zeros((n, 1, 1, 3), dtype=np.uint8),
                             steering_rad=np.concatenate([s.steering for s in specs]).astype(np.float32),
                             episode=np.concatenate([np.full(len(s), e, dtype=np.int64) for e, s in enumerate(specs)]),
                             conditions=conditions, name=args.source)
    rng = np.random.default_rng(args.seed)
    test, train = take_groups(episode_groups(index, np.arange(len(specs))), args.test_fraction, rng)
    if len(train) < n_silos:
        raise ConfigError(f"data split: {len(train)} train sequences are too few for {n_silos} silos "
                          f"({len(test)} went to the test split); lower --silos or --test-fraction")
    train_rec = index.select_episodes(np.asarray(sorted(train), dtype=np.int64))
    parts = partition_episodes(train_rec, n_silos, scheme=args.scheme, alpha=args.alpha, seed=args.seed)

    net = root / f"{args.network}{SUFFIX}"
    if net.exists() and not args.force:
        raise DataError(f"{net}: already exists; pass --force to overwrite it")
    for stale in (net / "train").glob("*.npz") if net.exists() else []:
        if re.fullmatch(r"\d+", stale.stem) and int(stale.stem) >= n_silos:
            stale.unlink()

    def gather(ids) -> tuple[list[str], np.ndarray]:
        ids = [int(e) for e in ids]
        return ([f for e in ids for f in names[e]],
                np.concatenate([specs[e].steering for e in ids]) if ids else np.zeros(0))

    silos = []
    for k, ids in enumerate(parts):
        files, steering = gather(ids)
        _write_npz(net / "train" / f"{k}.npz", files, steering)
        silos.append({"silo": k, "sequences": len(ids), "frames": len(files)})
    files, steering = gather(sorted(train))
    _write_npz(net / "train" / "train.npz", files, steering)
    files, steering = gather(sorted(test))
    _write_npz(net / "test" / "test.npz", files, steering)
    manifest = {"source": args.source, "root": str(root), "silos": silos,
                "test": {"sequences": len(test), "frames": len(files)}, "scheme": args.scheme,
                "alpha": args.alpha, "test_fraction": args.test_fraction, "seed": args.seed}
    write_json(net / "split.json", manifest)
    print(f"wrote {net}/: {n_silos} silos ({args.scheme}), {len(train)} train and {len(test)} test sequences")
    for s in silos:
        print(f"  silo {s['silo']:>3}: {s['sequences']:>4} sequences, {s['frames']:>7} frames")
    print(f"  test    : {len(test):>4} sequences, {len(files):>7} frames")
    print(f"train on it with: ltfed train --data ltfed-split:{net}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `data inspect` and `data split` to ltfed's subcommands."""
    parser = subparsers.add_parser("data", help="real driving data: inspect a source, or write it as an LTTD split")
    sub = parser.add_subparsers(dest="data_command", required=True)
    kinds = ", ".join(sorted(KINDS))

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("source", metavar="KIND:PATH", help=f"the data, KIND one of {kinds}")
        p.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="a data.reader option, e.g. --set image_height=66 --set on_bad_frame=skip (repeatable)")

    p = sub.add_parser("inspect", help="silos, sequences, frames, steering statistics, image sizes, problems")
    common(p)
    p.add_argument("--cache-dir", default=".ltfed_cache", help="where decoded frames are cached (default .ltfed_cache)")
    p.add_argument("--plot", metavar="DIR", help="write a contact sheet and steering histogram per silo to DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("split", help="write a source as the LTTD split layout (N silos + a test split)")
    common(p)
    p.add_argument("--silos", type=int, help="number of silos")
    p.add_argument("--topology", help="as many silos as this topology has nodes: gaia | nws | exodus | synthetic:N")
    p.add_argument("--scheme", default="condition", choices=PARTITION_SCHEMES,
                   help="condition (default: each episode folder/experiment/drive is a condition unless meta.json "
                        "says otherwise), iid or dirichlet")
    p.add_argument("--alpha", type=float, default=0.5, help="Dirichlet concentration (default 0.5)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="held-out sequences (default 0.2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--network", default="custom", help="writes <root>/<network>_iros2025/ (default custom)")
    p.add_argument("--root", help="the data root file names are relative to (default: the source's root)")
    p.add_argument("--force", action="store_true", help="overwrite an existing <network>_iros2025/ folder")
    p.set_defaults(func=cmd_split)
