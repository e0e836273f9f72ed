"""What several `ltfed` commands share: a run's config from the command line."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ltfed.run.config import RunConfig

# `ltfed train --<flag>` is a shortcut for --set federation.<key>=...
FEDERATION_FLAGS = {"scenario": "scenario", "topology": "topology", "overlay": "dfl.overlay", "rounds": "rounds",
                    "local_steps": "local_steps", "transport": "transport.kind"}


def writing_beside(run_dir: str, args: argparse.Namespace):
    """The lock on a finished run's folder while a command adds its outputs there (export, drive): a run
    still writing it, or a second such command, is refused naming the holder."""
    from ltfed.run.folder import RunFolder

    return RunFolder.open(run_dir, command="ltfed " + " ".join(args.argv), mode="add")


def run_config_from_args(args: argparse.Namespace, base: dict | None = None) -> RunConfig:
    """The run's config from defaults, `base`, --config, --set and the shortcut flags (--scenario, --data, ...)."""
    from ltfed.config import load_config
    from ltfed.run.config import RunConfig

    overrides = list(args.set or [])
    for flag, key in FEDERATION_FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            overrides.append(f"federation.{key}={json.dumps(value)}")
    if getattr(args, "data", None):
        overrides.append(f"data.source={json.dumps(args.data)}")
    if getattr(args, "windowing", None):
        overrides.append(f"data.windowing={json.dumps(args.windowing)}")
    if getattr(args, "name", None):
        overrides.append(f"name={json.dumps(args.name)}")
    if getattr(args, "out", None):
        overrides.append(f"out_dir={json.dumps(args.out)}")
    if getattr(args, "models", None):
        overrides.append(f"models={json.dumps(args.models.split(','))}")
    return load_config(RunConfig, getattr(args, "config", None), overrides, base=base)
