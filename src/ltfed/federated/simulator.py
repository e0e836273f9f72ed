"""The in-process federated simulator: every silo in this process, the round protocol over their
stacked states.

A round is `local_steps` optimiser steps on every silo's own data (an `Engine`), then the
protocol's aggregation (`ltfed.federated.rounds`): SFL averages the silos that answered (λ, up and
on time; FedProx adds the proximal term to the local loss), DFL mixes every present silo with its
present overlay neighbours (DPASGD `eq:skipbatch_DFL`; an absent silo neither trains nor mixes).
The evaluated global model is the silos' average (`eq:aggr_model`). This module only moves state
between the engine and the protocol, and saves the resumable state (`ltfed.federated.state`).

Everything of the rounds runs on `runtime.device` (`ltfed.devices.resolve_device`; a CUDA device this
machine lacks is refused before any work): the engine's silos, the aggregation or mixing, the global
model and its evaluation. The steering statistics and the closed-form fit are computed on the CPU first.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from ltfed.data.recording import DrivingRecording
from ltfed.devices import RuntimeConfig, configure_cpu_heap, resolve_device
from ltfed.errors import CheckpointError
from ltfed.federated.algorithms import StackedState, consensus_distance, fedavg, unstack_state
from ltfed.federated.config import FederationConfig
from ltfed.federated.cycle_time import Stragglers
from ltfed.federated.engines import ENGINES, resolve_engine
from ltfed.federated.rounds import BestRound, Mixing, RoundMonitor, RoundProtocol
from ltfed.federated.silo import federation_steering_statistics, silo_stream
from ltfed.federated.state import restore_federation_state, save_federation_state
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import TrainConfig, fit_closed_form


@dataclass
class SiloStates:
    """The silos' own models from one federation to the next over the same silos (federated DAgger's phases):
    `run_federation` starts every silo from `stacked` (name -> (S, ...)) when it is set, warm (the template's
    steering statistics and closed-form fit kept as they are), and leaves the silos' last-round states in it."""

    stacked: StackedState | None = None

    def silo_model(self, template: SteeringModel, silo: int) -> SteeringModel:
        """Silo `silo`'s model: a copy of `template` (its architecture and device) with that silo's weights."""
        if self.stacked is None:
            raise ValueError("SiloStates.silo_model: no federation has run yet")
        model = copy.deepcopy(template)
        model.load_state_dict(unstack_state(self.stacked, silo))
        return model.eval()


def run_federation(template: SteeringModel, silo_data: list[DrivingRecording], test: DrivingRecording | None,
                   fed: FederationConfig, train: TrainConfig, *, mixing: Mixing | None = None,
                   features: list[np.ndarray] | None = None, test_features: np.ndarray | None = None,
                   progress: bool = True, log: Callable[[dict], None] | None = None, state_path: Path | None = None,
                   resume: bool = False, validation: DrivingRecording | None = None,
                   validation_features: np.ndarray | None = None, selection: BestRound | None = None,
                   stragglers: Stragglers | None = None, silo_states: SiloStates | None = None,
                   drive_score: Callable[[SteeringModel], float] | None = None,
                   runtime: RuntimeConfig | None = None) -> SteeringModel:
    """Train `template`'s architecture across `silo_data`; returns the global model (the silos' average):
    with `validation` and `fed.monitor.model_selection = "best_val"`, that of the evaluated round (every
    `fed.monitor.eval_every` rounds and the last) with the lowest validation RMSE, else the last round's.

    mixing: DFL's overlay (`Mixing.of(overlay)`, or `Mixing(matrix=A)`).
    features: per silo, cached backbone tokens (n_frames, n_tokens, d) to train on instead of frames;
    test_features: the same for `test`, so each round's evaluation does not re-encode its frames.
    Every silo starts from `template`'s parameters (one initialisation, as in FedAvg/DPASGD).
    state_path: where to save the resumable state every `fed.monitor.checkpoint_every` rounds (and at the end);
    resume: continue from it, ending with exactly the parameters of an uninterrupted run.
    validation_features: cached backbone tokens of `validation`, as `test_features`;
    selection: a `BestRound` to fill (the selected round and its validation RMSE) under "best_val".
    stragglers: the silos' round times, for `fed.availability.deadline_ms` (`ltfed.federated.run` builds them).
    silo_states: where the silos start from and their last round's states are left (`SiloStates`).
    drive_score: the global model's interventions per km driving the validation episodes, which
    `fed.monitor.model_selection = "best_drive"` selects rounds by (required then).
    Silos absent from a round (`RoundPlan.present`) do not train in DFL and are not averaged in SFL.
    The rounds run on `runtime.device` (`ltfed.devices.RuntimeConfig`; default: its defaults), and so do
    `template` and the returned model; the features stay on the CPU (numpy), each batch copied to the device.
    """
    runtime = runtime or RuntimeConfig()
    device = resolve_device(runtime.device)  # a missing CUDA device: one line, before any work
    configure_cpu_heap(runtime.cpu_heap)
    weights = torch.tensor([d.n_frames for d in silo_data], dtype=torch.float64) if fed.sfl.weight_by_data else None
    protocol = RoundProtocol(fed, train, len(silo_data), mixing=mixing, weights=weights, stragglers=stragglers)
    torch.manual_seed(fed.seed)
    warm = silo_states is not None and silo_states.stacked is not None
    if not warm:
        template.cpu()  # the statistics and the least-squares moments are computed on the CPU
        template.set_steering_statistics(*federation_steering_statistics(silo_data))
        fit_closed_form(template, silo_data)  # from the silos' summed least-squares moments
    template.to(device)
    streams = [silo_stream(data, train, template, fed.seed, i, features[i] if features is not None else None)
               for i, data in enumerate(silo_data)]
    engine = ENGINES[resolve_engine(fed, template)](template, streams, train, runtime)
    if warm:
        engine.load_stacked({k: v.to(device) for k, v in silo_states.stacked.items()})
        template.load_state_dict(fedavg(engine.stacked_state()))
    global_model = copy.deepcopy(template)
    monitor = RoundMonitor(fed, train, validation=validation, validation_features=validation_features, test=test,
                           test_features=test_features, drive_score=drive_score, selection=selection, log=log)
    best = monitor.best
    start_round = 0
    if resume:
        if state_path is None or not Path(state_path).is_file():
            raise CheckpointError(f"cannot resume: no federation state at {state_path}")
        start_round = restore_federation_state(Path(state_path), engine, protocol.rng, streams, fed, best)
        global_model.load_state_dict(fedavg(engine.stacked_state()))
    for round_index in tqdm(range(start_round, protocol.rounds), desc=f"{fed.scenario} rounds",
                            disable=not progress, initial=start_round, total=protocol.rounds):
        started = time.perf_counter()
        plan = protocol.plan(round_index)
        losses = engine.local_steps(fed.local_steps, plan.lr, protocol.proximal(global_model), plan.trains)
        stacked = protocol.combine(engine.stacked_state(), plan, previous=global_model.state_dict())
        engine.load_stacked(stacked)
        global_model.load_state_dict(fedavg(stacked))
        monitor.observe(plan, protocol.entry(plan, losses, started, silo_train_loss=[float(v) for v in losses],
                                             consensus_distance=consensus_distance(stacked)), global_model)
        if state_path is not None and protocol.saves_state(plan.number):
            save_federation_state(Path(state_path), completed_rounds=plan.number, engine=engine, rng=protocol.rng,
                                  streams=streams, fed=fed, best=best)
    if silo_states is not None:
        silo_states.stacked = {k: v.detach().clone() for k, v in engine.stacked_state().items()}
    return monitor.finish(global_model)
