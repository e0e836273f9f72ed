"""A federated run's orchestration: topology -> silos -> overlay -> cycle time -> simulator.

Per round the log holds the silos' training loss, the global model's test RMSE/MAE, the
consensus distance and the simulated wall-clock (cycle time × rounds, Marfoq et al.'s model
with the model's real size and a measured local step time; under `federation.availability.deadline_ms`
the sum of the rounds' own lengths, `round_ms`, since the run (re)started).

`runtime.device` decides where the silos train (`devices.training_device`: the simulator's device, or on
torch.distributed this rank's GPU), where the frozen backbone's features are encoded and where the local
step is timed; it is resolved before any data work, so a missing GPU is one line.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ltfed.data.features import encode_frames, load_or_encode
from ltfed.data.recording import DrivingRecording
from ltfed.data.world import WorldConfig
from ltfed.devices import RuntimeConfig, model_device, training_device
from ltfed.errors import ConfigError
from ltfed.data.splits import Splits
from ltfed.federated.algorithms import broadcast
from ltfed.federated.cycle_time import CycleTimeConfig, Stragglers, cycle_time_ms, silo_link_ms
from ltfed.federated.overlays import build_overlay
from ltfed.federated.partition import (GIVEN, partition_episodes, partition_summary, resolve_scheme,
                                       silo_recordings)
from ltfed.federated.config import FederationConfig
from ltfed.federated.engines import resolve_engine
from ltfed.federated.rounds import BestRound, Mixing, read_availability_trace
from ltfed.federated.silo import BatchStream, rounds_for_epochs, silo_train_config
from ltfed.federated.simulator import SiloStates, run_federation
from ltfed.federated.topology import load_topology
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import TrainConfig, gradient_step, make_optimizer, masked_mse


def measure_step_ms(model: SteeringModel, train: TrainConfig, data, features=None, repeats: int = 3,
                    device: torch.device | None = None) -> float:
    """Wall-clock of one local optimiser step (forward, backward, update) on this machine (ms), on `device`
    (None: the model's); a CUDA step is timed to its end (synchronised)."""
    probe = copy.deepcopy(model).train()  # a copy: the step must not touch the model about to be trained
    if device is not None:
        probe.to(device)
    device = model_device(probe)
    params = [p for p in probe.parameters() if p.requires_grad]
    optimizer = make_optimizer(train, params)
    batches = BatchStream(data, train, probe.history_len, np.random.default_rng(0), probe.uses_images, features)
    times = []
    for i in range(repeats + 1):
        batch = next(batches).to(device)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        gradient_step(optimizer, masked_mse(probe, batch), params, train.grad_clip)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i:  # the first step warms up
            times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times))


def silo_stragglers(fed: FederationConfig, topology, overlay, timing: CycleTimeConfig) -> Stragglers | None:
    """The silos' round times a deadline drops stragglers by (None without `federation.availability.deadline_ms`):
    each silo's step time (`availability.silo_compute_ms`, else `timing.compute_ms` for all) and its
    `silo_link_ms` on `overlay`."""
    availability = fed.availability
    if availability.deadline_ms <= 0:
        return None
    n = topology.n_nodes
    if availability.silo_compute_ms and len(availability.silo_compute_ms) != n:
        raise ConfigError(f"federation.availability.silo_compute_ms: one step time per silo, {n} for "
                          f"{topology.name}, got {len(availability.silo_compute_ms)}")
    step_ms = np.asarray(availability.silo_compute_ms or [timing.compute_ms] * n, dtype=np.float64)
    return Stragglers(step_ms=step_ms, link_ms=silo_link_ms(topology, overlay, timing), local_steps=fed.local_steps,
                      deadline_ms=availability.deadline_ms, spread=availability.compute_spread)


def training_share(fed: FederationConfig, n_silos: int) -> float:
    """The expected share of silos that run their local steps in a round: 1, except in DFL with absent silos
    (participation × availability, or the trace's mean; a deadline's drops are not known in advance). The
    data budget of `train.epochs` then needs 1/share as many rounds: every silo still sees its data that often."""
    if fed.scenario != "dfl":
        return 1.0  # SFL: every silo trains; the server averages who answered
    up = fed.availability.probability
    if fed.availability.trace:
        up = float(read_availability_trace(fed.availability.trace, n_silos).mean())
    return max(fed.participation * up, 1.0 / n_silos)


STATE_SUFFIX = ".federation_state.safetensors"  # <label> + this: a model's resumable state in its run folder


RANK_STATES_FOLDER = "ranks"


def rank_states_dir(state_path: Path) -> Path:
    """Where torch.distributed ranks keep their states, beside the simulator's `state_path`."""
    return Path(state_path).parent / RANK_STATES_FOLDER


class FederatedLearner:
    """Federated DAgger's learner (`ltfed.train.dagger.Learner`): each silo rolls out its own model in its own
    episodes (SFL: the global model every silo received; DFL: its own after the last mixing), and `phase` trains
    the federation on, warm, each silo on its own aggregate alone; `model` is the global model (the silos'
    average), the one scored by validation drives and kept."""

    def __init__(self, model: SteeringModel, states: SiloStates, n_silos: int,
                 phase: Callable[[list[DrivingRecording], TrainConfig], SteeringModel]) -> None:
        self.model, self.states, self.n_silos, self.phase = model, states, n_silos, phase

    def drivers(self) -> list[SteeringModel]:
        return [self.states.silo_model(self.model, silo) for silo in range(self.n_silos)]

    def retrain(self, aggregates: list[DrivingRecording], config: TrainConfig) -> None:
        self.model.load_state_dict(self.phase(aggregates, config).state_dict())


def train_federated(model: SteeringModel, fed: FederationConfig, train: TrainConfig, splits: Splits, *,
                    cache_dir: str, progress: bool = True, log: Callable[[dict], None] | None = None,
                    state_path: Path | None = None, resume: bool = False, simulated_ms: float = 0.0,
                    on_start: Callable[[int], float | None] | None = None, world: WorldConfig | None = None,
                    drive_score: Callable[[SteeringModel], float] | None = None,
                    before_dagger: Callable[[SteeringModel], None] | None = None,
                    runtime: RuntimeConfig | None = None) -> tuple[SteeringModel, dict[str, Any]]:
    """Train `model` federated per `fed` on `splits.train` (`train`: the centralised recipe, which
    `silo_train_config` shares out); test on `splits.test`, select on `splits.val`.

    A frozen backbone's features are computed once per silo (cached under `cache_dir`) and the
    silos train on them; state_path/resume: see `run_federation`. On torch.distributed each rank saves
    its own states in `rank_states_dir(state_path)` instead, and on_start(round) is called once the ranks
    have joined and agreed on the rounds already done (`run_dfl_rank`). simulated_ms: under a deadline, the
    simulated time of the rounds a resumed run already did (on torch.distributed: what on_start returns), so
    that the log's `simulated_ms` goes on from it.
    world: the world `splits` were rendered from, where `train.dagger.iterations` > 0 asks for DAgger after the
    rounds (`federated_dagger`; the in-process simulator); drive_score: the validation drives that
    `fed.monitor.model_selection = "best_drive"` selects rounds by; before_dagger: called with the behaviour-cloned
    global model before DAgger trains on from it. runtime: where and how the silos compute
    (`ltfed.devices.RuntimeConfig`; default: its defaults)."""
    runtime = runtime or RuntimeConfig()
    # a GPU this machine lacks: one line, before anything else
    device = training_device(runtime.device, fed.transport.kind == "distributed")
    topology = load_topology(fed.topology)
    if fed.availability.trace:  # a bad trace fails before any data work
        read_availability_trace(fed.availability.trace, topology.n_nodes)
    train = silo_train_config(train, fed, topology.n_nodes)  # the silos' batch and lr
    peer = None
    if fed.transport.kind == "distributed":  # join first: a wrong process count fails before any data work
        from ltfed.federated.distributed import connect, run_dfl_rank

        peer = connect(fed.transport, topology.n_nodes)
    parts = partition_episodes(splits.train, topology.n_nodes, scheme=fed.partition, alpha=fed.dirichlet_alpha,
                               seed=fed.seed)
    silos = silo_recordings(splits.train, parts)
    scheme = resolve_scheme(splits.train, fed.partition)
    used = f"{GIVEN} (from the data's silo files)" if scheme == GIVEN else scheme
    print(f"{fed.scenario} on {topology.name}: {topology.n_nodes} silos, partition {used}, silo batch "
          f"{train.runs_per_batch} runs x {train.targets_per_run} targets, silo lr {train.lr:.3g}")
    print(partition_summary(splits.train, parts))
    if fed.rounds == 0:  # the centralised recipe's data budget
        share = training_share(fed, topology.n_nodes)
        fed = dataclasses.replace(fed, rounds=math.ceil(rounds_for_epochs(train, silos, fed.local_steps) / share))
        budget = f" with {share:.0%} of the silos training per round" if share < 1 else ""
        print(f"{fed.rounds} rounds of {fed.local_steps} local steps: the data budget of {train.epochs} epochs{budget}")
    own = 0 if peer is None else peer.rank  # a rank encodes (and times a step on) its own silo only
    features = test_features = val_features = None
    validation = splits.val if splits.val.n_frames else None
    if model.uses_images and not model.encodes_while_training:
        encoder = model if device.type == "cpu" else copy.deepcopy(model).to(device)  # encodes on the device
        features = [load_or_encode(encoder, silo, cache_dir, progress=progress) if peer is None or i == own
                    else None for i, silo in enumerate(silos)]
        if own == 0:
            test_features = load_or_encode(encoder, splits.test, cache_dir, progress=progress)
            if validation is not None:
                val_features = load_or_encode(encoder, validation, cache_dir, progress=progress)
        del encoder
    model_bits = fed.cost.model_bits or 32 * sum(p.numel() for p in model.parameters() if p.requires_grad)
    step_ms = fed.cost.compute_ms if fed.cost.compute_ms is not None else measure_step_ms(
        model, train, silos[own], features[own] if features else None, device=device)
    timing = CycleTimeConfig(model_bits=model_bits, compute_ms=step_ms, local_steps=fed.local_steps)
    overlay = build_overlay("star" if fed.scenario == "sfl" else fed.dfl.overlay, topology, timing)
    cycle_ms = cycle_time_ms(topology, overlay, timing, seed=fed.seed)
    stragglers = silo_stragglers(fed, topology, overlay, timing)
    elapsed_ms = [simulated_ms]  # under a deadline: the rounds' own lengths, summed since the first round

    def joined(done: int) -> None:
        resumed_ms = on_start(done) if on_start else None
        if resumed_ms is not None:
            elapsed_ms[0] = resumed_ms

    def log_round(entry: dict) -> None:
        if "round_ms" in entry:
            elapsed_ms[0] += entry["round_ms"]
            entry["simulated_ms"] = elapsed_ms[0]
        else:
            entry["simulated_ms"] = cycle_ms * entry["round"]
        if log:
            log(entry)

    mixing = Mixing.of(overlay) if fed.scenario == "dfl" else None  # MATCHA: A_t drawn every round
    started = time.perf_counter()
    transport: dict[str, Any] = {}
    selection = BestRound()  # filled under best_val (the simulator, torch.distributed's rank 0); else empty
    if peer is not None:
        lead = peer.rank == 0  # rank 0 evaluates and logs
        result = run_dfl_rank(model, silos[own], splits.test if lead else None, fed, train,
                              mixing=mixing,
                              features=features[own] if features else None, test_features=test_features,
                              progress=progress and lead, log=log_round if lead else None,
                              data_key=splits.train.content_key(),
                              state_dir=rank_states_dir(state_path) if state_path is not None else None,
                              label=state_path.name.removesuffix(STATE_SUFFIX) if state_path is not None else "model",
                              resume=resume, on_start=joined, stragglers=stragglers,
                              validation=validation if lead else None, validation_features=val_features,
                              selection=selection, runtime=runtime)
        global_model = result.global_model
        transport = {"transport": "distributed", "engine": "loop", "processes": peer.world_size,
                     "backend": peer.backend, "bytes_sent_per_round": float(np.mean(result.bytes_sent))}
    else:
        dagger_after = world is not None and train.dagger.iterations > 0
        states = SiloStates() if dagger_after else None
        global_model = run_federation(model, silos, splits.test, fed, train,
                                      mixing=mixing,
                                      features=features, test_features=test_features, progress=progress,
                                      log=log_round, state_path=state_path, resume=resume, validation=validation,
                                      validation_features=val_features, selection=selection, stragglers=stragglers,
                                      silo_states=states, drive_score=drive_score, runtime=runtime)
        if dagger_after:
            # DAgger starts from the behaviour-cloned global model (the selected round's) in every silo
            states.stacked = broadcast(global_model.state_dict(), topology.n_nodes)
            if before_dagger is not None:
                before_dagger(global_model)
            transport.update(federated_dagger(
                global_model, silos, features, fed, train, world, states, validation=validation,
                run_phase=lambda data, phase_fed, phase_train, phase_features, phase_log: run_federation(
                    global_model, data, splits.test, phase_fed, phase_train, mixing=mixing, features=phase_features,
                    test_features=test_features, progress=progress, log=phase_log, validation=validation,
                    validation_features=val_features, stragglers=stragglers, silo_states=states,
                    runtime=runtime),
                log_round=log_round, log=log))
    chosen = selection.state is not None
    selected = {"model_selection": fed.monitor.model_selection if chosen else "last",
                "selected_round": selection.round if chosen else fed.rounds,
                **({"selected_val_score": selection.val_rmse} if chosen else {}),
                **({"selected_val_drive_interventions_per_km": selection.drive}
                   if chosen and fed.monitor.model_selection == "best_drive" else {})}
    info = {
        "topology": topology.name, "silos": topology.n_nodes, "overlay": overlay.name, "rounds": fed.rounds,
        "local_steps": fed.local_steps, "silo_runs_per_batch": train.runs_per_batch, "silo_lr": train.lr,
        "cycle_time_ms": cycle_ms, "model_bits": model_bits,
        "measured_step_ms": step_ms, "simulated_training_ms": cycle_ms * fed.rounds,
        "simulator_seconds": time.perf_counter() - started, "engine": resolve_engine(fed, model), **transport,
        **selected,
    }
    return global_model, info


def federated_dagger(global_model: SteeringModel, silos: list[DrivingRecording], features: list[np.ndarray] | None,
                     fed: FederationConfig, train: TrainConfig, world: WorldConfig, states: SiloStates, *,
                     validation: DrivingRecording | None, run_phase: Callable, log_round: Callable[[dict], None],
                     log: Callable[[dict], None] | None) -> dict[str, Any]:
    """DAgger after the federation's rounds (`ltfed.train.dagger.dagger` over a `FederatedLearner`), in place on
    `global_model`: in each iteration every silo rolls out its own model in its own training episodes and keeps
    the frames it visited, labelled by the world's expert, in its own aggregate (no frame leaves its silo);
    then the federation trains on, warm, for the rounds that give every silo `train.dagger.epochs_per_iteration`
    epochs of its aggregate (`rounds_for_epochs`), with the same protocol, overlay and availability.

    Choices, named: a phase returns its last round's global model (`federation.monitor.model_selection`
    chooses among the behaviour-cloning rounds; the iterations are chosen by their validation drives,
    `train.dagger.select`); phases are not resumable (a resumed run redoes DAgger from the behaviour-cloned
    state: the same rollouts, the same result); the rounds go on numbering from the last behaviour-cloning
    round, each log line naming its `dagger_iteration`. run_phase(silos, fed, train, features, log) runs one
    phase (`run_federation` with `states`)."""
    done = [fed.rounds]  # rounds so far, the phases' included
    encoded = list(features) if features is not None else None

    def phase(aggregates: list[DrivingRecording], config: TrainConfig) -> SteeringModel:
        iteration = config.seed - train.seed
        if encoded is not None:  # the frozen backbone's tokens of each silo's new frames, appended to its cache
            for i, aggregate in enumerate(aggregates):
                known = len(encoded[i])
                encoded[i] = np.concatenate([encoded[i], encode_frames(global_model, aggregate.frames[known:])])
        share = training_share(fed, len(aggregates))
        rounds = math.ceil(rounds_for_epochs(config, aggregates, fed.local_steps) / share)
        phase_fed = dataclasses.replace(fed, rounds=rounds, seed=fed.seed + iteration,
                                        monitor=dataclasses.replace(fed.monitor, model_selection="last",
                                                                    checkpoint_every=0))
        offset = done[0]
        done[0] += rounds

        def phase_log(entry: dict) -> None:
            log_round({**entry, "round": offset + entry["round"], "dagger_iteration": iteration})

        return run_phase(aggregates, phase_fed, config, encoded, phase_log)

    from ltfed.train.dagger import dagger

    learner = FederatedLearner(global_model, states, len(silos), phase)
    summary = dagger(learner, silos, validation, world, train, log=log, label=f"{fed.scenario} DAgger")
    return {**summary, "rounds_with_dagger": done[0]}
