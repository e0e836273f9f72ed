"""A federated run's orchestration: topology -> silos -> overlay -> cycle time -> simulator.

Per round the log holds the silos' training loss, the global model's test RMSE/MAE, the
consensus distance and the simulated wall-clock (cycle time × rounds, Marfoq et al.'s model
with the model's real size and a measured local step time).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch

from ltfed.data.features import load_or_encode
from ltfed.federated.cycle_time import CycleTimeConfig, cycle_time_ms
from ltfed.federated.overlays import build_overlay
from ltfed.federated.partition import (GIVEN, partition_episodes, partition_summary, resolve_scheme,
                                       silo_recordings)
from ltfed.federated.simulator import BatchStream, resolve_engine, run_federation
from ltfed.federated.topology import load_topology
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import gradient_step, make_optimizer, masked_mse

if TYPE_CHECKING:
    from ltfed.pipeline import RunConfig, Splits


def measure_step_ms(model: SteeringModel, run: "RunConfig", data, features=None, repeats: int = 3) -> float:
    """Wall-clock of one local optimiser step (forward, backward, update) on this machine (ms)."""
    probe = copy.deepcopy(model).train()  # a copy: the step must not touch the model about to be trained
    params = [p for p in probe.parameters() if p.requires_grad]
    optimizer = make_optimizer(run.train, params)
    batches = BatchStream(data, run.train, probe.history_len, np.random.default_rng(0), probe.uses_images, features)
    times = []
    for i in range(repeats + 1):
        batch = next(batches)
        start = time.perf_counter()
        gradient_step(optimizer, masked_mse(probe, batch), params, run.train.grad_clip)
        if i:  # the first step warms up
            times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times))


def train_federated(model: SteeringModel, run: "RunConfig", splits: "Splits", *, progress: bool = True,
                    log: Callable[[dict], None] | None = None, state_path: Path | None = None,
                    resume: bool = False) -> tuple[SteeringModel, dict[str, Any]]:
    """Train `model` federated per `run.federation` on the training episodes; test on `splits.test`.

    A frozen backbone's features are computed once per silo (cached under data.cache_dir) and
    the silos train on them; state_path/resume: see `run_federation`."""
    fed = run.federation
    topology = load_topology(fed.topology)
    parts = partition_episodes(splits.train, topology.n_nodes, scheme=fed.partition, alpha=fed.dirichlet_alpha,
                               seed=fed.seed)
    silos = silo_recordings(splits.train, parts)
    scheme = resolve_scheme(splits.train, fed.partition)
    used = f"{GIVEN} (from the data's silo files)" if scheme == GIVEN else scheme
    print(f"{fed.scenario} on {topology.name}: {topology.n_nodes} silos, partition {used}")
    print(partition_summary(splits.train, parts))
    features = test_features = None
    if model.uses_images and not model.encodes_while_training:
        features = [load_or_encode(model, silo, run.data.cache_dir, progress=progress) for silo in silos]
        test_features = load_or_encode(model, splits.test, run.data.cache_dir, progress=progress)
    model_bits = fed.model_bits or 32 * sum(p.numel() for p in model.parameters() if p.requires_grad)
    step_ms = fed.compute_ms if fed.compute_ms is not None else measure_step_ms(model, run, silos[0],
                                                                                 features[0] if features else None)
    timing = CycleTimeConfig(model_bits=model_bits, compute_ms=step_ms, local_steps=fed.local_steps)
    overlay = build_overlay("star" if fed.scenario == "sfl" else fed.overlay, topology, timing)
    cycle_ms = cycle_time_ms(topology, overlay, timing, seed=fed.seed)

    def log_round(entry: dict) -> None:
        entry["simulated_ms"] = cycle_ms * entry["round"]
        if log:
            log(entry)

    sampler = None
    if overlay.matchings:
        def sampler(round_index: int, rng: np.random.Generator) -> np.ndarray:
            return overlay.sample_matrix(round_index, rng)

    started = time.perf_counter()
    global_model = run_federation(model, silos, splits.test, fed, run.train, consensus=torch.from_numpy(overlay.A),
                                  consensus_sampler=sampler, features=features, test_features=test_features,
                                  progress=progress, log=log_round,
                                  state_path=state_path, resume=resume)
    info = {
        "topology": topology.name, "silos": topology.n_nodes, "overlay": overlay.name, "rounds": fed.rounds,
        "local_steps": fed.local_steps, "cycle_time_ms": cycle_ms, "model_bits": model_bits,
        "measured_step_ms": step_ms, "simulated_training_ms": cycle_ms * fed.rounds,
        "simulator_seconds": time.perf_counter() - started, "engine": resolve_engine(fed, model),
    }
    return global_model, info
