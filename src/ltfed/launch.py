"""`ltfed train --transport distributed` inside one torchrun rank (one process per silo).

Rank 0 runs the whole job and writes the run directory as a simulator run would; every other
rank reads the same data and split and only trains its own silo (`ltfed.federated.distributed`
moves the tensors), writing nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os

from ltfed.errors import ConfigError
from ltfed.federated.distributed import connect, launched_rank, shutdown
from ltfed.federated.rounds import initial_model
from ltfed.federated.run import train_federated
from ltfed.pipeline import run_models
from ltfed.resources import check_fits
from ltfed.runs import RunConfig, load_splits


def run_ranked(run: RunConfig, *, command: str, progress: bool = True, existing: str = "new") -> int:
    """This process's part of the run: rank 0 the whole job (`existing` as in `run_models`), the others
    their silo's training."""
    if existing == "resume":
        raise ConfigError("--resume: a distributed run keeps no resumable state; start it again from round 0")
    check_fits(run)  # every rank, before any joins: a run that cannot work stops them all at once
    rank = launched_rank()
    if rank is None:
        connect(run.federation.transport, -1)  # the ConfigError that says how to launch
    if rank == 0:
        run_models(run, command=command, progress=progress, existing=existing)
    else:
        with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
            run_worker(run)
    shutdown()  # on success only: after a peer failure the process just exits, nothing left to wait for
    return 0


def run_worker(run: RunConfig) -> None:
    """A rank other than 0: the same data, split and models as `run_models`, each DFL-trained on
    this rank's silo; writes nothing (errors still go to stderr)."""
    run, _, splits = load_splits(run, progress=False)
    for name in run.models or (run.model.name,):
        model_run = dataclasses.replace(run, model=dataclasses.replace(run.model, name=name))
        model = initial_model(model_run.model, model_run.train.seed)
        if model.fitted_in_closed_form:
            continue  # rank 0 fits it alone (train_and_evaluate): no rounds to join
        train_federated(model, model_run.federation, model_run.train, splits, cache_dir=model_run.data.cache_dir,
                        progress=False)
