"""`ltfed train --transport distributed` inside one torchrun rank (one process per silo).

Rank 0 runs the whole job and writes the run directory as a simulator run would; every other
rank reads the same data and split and only trains its own silo (`ltfed.federated.distributed`
moves the tensors), writing only its resumable states under `<run folder>/ranks/`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from pathlib import Path

from ltfed.config import to_dict
from ltfed.federated.distributed import connect, launched_rank, rank0_says, shutdown
from ltfed.federated.rounds import initial_model
from ltfed.federated.run import RANK_STATES_FOLDER, train_federated
from ltfed.federated.topology import topology_size
from ltfed.io import write_json
from ltfed.run.pipeline import federation_state_path, joins_ranks, run_models
from ltfed.run.resources import check_fits
from ltfed.run.config import RunConfig, load_splits, read_run_config


def run_ranked(run: RunConfig, *, command: str, progress: bool = True, existing: str = "new") -> int:
    """This process's part of the run: rank 0 the whole job (`existing` as in `run_models`), the others
    their silo's training."""
    check_fits(run)  # every rank, before any joins: a run that cannot work stops them all at once
    rank = launched_rank()
    if rank is None:
        connect(run.federation.transport, -1)  # the ConfigError that says how to launch
    if rank == 0:
        run_models(run, command=command, progress=progress, existing=existing)
    else:
        with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
            run_worker(run, resume=existing == "resume")
    shutdown()  # on success only: after a peer failure the process just exits, nothing left to wait for
    return 0


def run_worker(run: RunConfig, *, resume: bool = False) -> None:
    """A rank other than 0: the same data, split and models as `run_models`, each DFL-trained on
    this rank's silo; writes only its own resumable states (and the config they belong to) under
    `<run folder>/ranks/` (errors go to stderr). resume: models rank 0 finished are skipped, the others
    continue from the round every rank saved."""
    run, _, splits = load_splits(run, progress=False)
    run_dir = Path(run.out_dir) / run.name

    def keep_config(start_round: int) -> None:  # once joined, so rank 0 has prepared its folder by then
        write_json(rank_config_path(run_dir), to_dict(run))  # what `--resume` reads where rank 0's folder is not
    for name in run.models or (run.model.name,):
        model_run = dataclasses.replace(run, model=dataclasses.replace(run.model, name=name))
        model = initial_model(model_run.model, model_run.train.seed)
        if not joins_ranks(model_run, model):
            continue  # rank 0 fits it alone (train_and_evaluate): no rounds to join
        if resume and rank0_says(run.federation.transport, topology_size(run.federation.topology), False,
                                 f"resume: whether {name} finished"):
            continue
        train_federated(model, model_run.federation, model_run.train, splits, cache_dir=model_run.data.cache_dir,
                        progress=False, state_path=federation_state_path(run_dir, name), resume=resume,
                        on_start=keep_config, runtime=model_run.runtime)


def rank_config_path(run_dir: Path) -> Path:
    """The run config a rank other than 0 keeps beside its states (`ltfed train --resume` reads it on a
    machine that does not hold rank 0's run folder)."""
    return Path(run_dir) / RANK_STATES_FOLDER / f"config.rank{launched_rank()}.json"


def read_resumed_config(run_dir: str | Path) -> RunConfig:
    """The config `ltfed train --resume run_dir` continues: run_dir/config.json, or on a rank other than 0
    whose machine does not hold rank 0's run folder, the copy that rank kept (`rank_config_path`)."""
    own = rank_config_path(Path(run_dir))
    if launched_rank() not in (None, 0) and not (Path(run_dir) / "config.json").is_file() and own.is_file():
        return read_run_config(own.parent, own.name)
    return read_run_config(run_dir)
