"""A run end to end: data -> episode split -> train (CLL, SFL or DFL) -> evaluate -> `runs/<name>/`.

Every run directory holds `config.json`, `metrics.jsonl` (one line per epoch or round and
model), TensorBoard event files, `<model>.safetensors` + `<model>.json` (checkpoints),
`results.json`, `report.md` and PNG plots.
"""

from __future__ import annotations

import copy
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ltfed.checkpoint import load_model, save_model
from ltfed.config import to_dict
from ltfed.data.splits import Splits
from ltfed.data.world import episode_scene
from ltfed.data.windows import training_targets
from ltfed.deploy.streaming import StreamingPredictor
from ltfed.devices import autocast
from ltfed.errors import CheckpointError, ConfigError, RunFolderError, TrainingDiverged
from ltfed.federated.rounds import initial_model
from ltfed.federated.state import read_federation_state
from ltfed.io import append_jsonl, read_jsonl, write_json, write_text
from ltfed.models import SteeringModel
from ltfed.run.resources import check_fits
from ltfed.run.folder import RunFolder, describe
from ltfed.run.config import RunConfig, load_splits, read_run_config, resume_changes, run_splits
from ltfed.tensorboard import ScalarWriter
from ltfed.train.evaluate import HISTORY_MODES, EvalResult, evaluate, pooled_errors
from ltfed.train.loop import train_model


def measure_latency_ms(model: SteeringModel, image_size: tuple[int, int], *, frames: int = 60,
                       warmup: int = 10) -> dict[str, Any]:
    """Per-frame latency (ms) of streaming inference at batch 1, measured as `benchmarks/streaming_latency.py
    --quick` measures it: eval mode, `torch.inference_mode()`, the process's torch threads, the history filled and
    `warmup` more frames untimed, then `frames` timed steps on seeded uint8 frames with the previous angle.

    Returns p50_ms, p90_ms, mean_ms, frames, and how the machine stood: torch_threads, cpu_count, the load
    average before and after (1, 5, 15 minutes) and `oversubscribed` (the load average above the CPUs, or more
    threads than CPUs). Oversubscribed with more than one thread, every parallel op waits for a descheduled
    thread (on 2 loaded CPU cores, 2 threads gave 300 ms where 1 thread gave 3 ms): the same frames are then
    timed again at 1 thread, under `single_thread` (p50_ms, p90_ms)."""
    untimed = model.history_len + warmup
    rng = np.random.default_rng(0)
    video = rng.integers(0, 256, size=(untimed + frames, *image_size, 3), dtype=np.uint8)
    previous = (0.1 * rng.standard_normal(len(video))).astype(np.float32)

    def step_ms() -> list[float]:
        stream = StreamingPredictor(model)  # puts the model in eval mode
        times = []
        with torch.inference_mode():
            for i, frame in enumerate(video):
                start = time.perf_counter()
                stream.step(frame, previous_steering_rad=float(previous[i - 1]) if i else None)
                if i >= untimed:
                    times.append((time.perf_counter() - start) * 1e3)
        return times

    cpus = os.cpu_count() or 1
    load_before = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    threads = torch.get_num_threads()
    was_training = model.training
    try:
        times = step_ms()
        load_after = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
        busiest = max(load_before[0], load_after[0]) if load_before and load_after else 0.0
        oversubscribed = bool(busiest > cpus or threads > cpus)
        result = {"p50_ms": float(np.percentile(times, 50)), "p90_ms": float(np.percentile(times, 90)),
                  "mean_ms": float(np.mean(times)), "frames": frames, "torch_threads": threads, "cpu_count": cpus,
                  "loadavg_before": load_before, "loadavg_after": load_after, "oversubscribed": oversubscribed}
        if oversubscribed and threads > 1:
            torch.set_num_threads(1)
            single = step_ms()
            result["single_thread"] = {"p50_ms": float(np.percentile(single, 50)),
                                       "p90_ms": float(np.percentile(single, 90))}
    finally:
        torch.set_num_threads(threads)
        model.train(was_training)
    return result


def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else the machine type (x86_64, arm64)."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def hardware() -> str:
    """What a measured table was made with: ltfed's and torch's versions, the CPU, the cores and threads."""
    from ltfed import __version__

    return (f"ltfed {__version__}, torch {torch.__version__}, {cpu_name()} ({os.cpu_count()} cores, "
            f"{torch.get_num_threads()} torch threads)")


BEHAVIOUR_CLONED = "-bc"  # <label> + this: the behaviour-cloned model DAgger started from, kept beside it


def train_and_evaluate(run: RunConfig, splits: Splits, run_dir: Path, *, label: str | None = None,
                       progress: bool = True, resume: bool = False) -> list[dict[str, Any]]:
    """Train `run.model` (centrally, or federated per `run.federation.scenario`), evaluate on the
    test split, save the checkpoint; returns its summary row, after the row of the behaviour-cloned
    model (`<label>-bc`) where DAgger trained on from it and `train.dagger.keep_behaviour_cloned` keeps it.

    resume: a model whose checkpoint exists is kept as it is; a federated model with a saved
    federation state continues from it (its log lines after that state are dropped first).
    """
    label = label or run.model.name
    if not dagger_trains(run):  # DAgger for other models only: this one is behaviour-cloned alone
        run = replace(run, train=replace(run.train, dagger=replace(run.train.dagger, iterations=0)))
    model = initial_model(run.model, run.train.seed)
    finished = resume and (run_dir / f"{label}.safetensors").is_file()
    if resume and joins_ranks(run, model):  # the other ranks cannot see this folder: they hear it from rank 0
        from ltfed.federated.distributed import rank0_says
        from ltfed.federated.topology import topology_size

        finished = rank0_says(run.federation.transport, topology_size(run.federation.topology), finished,
                              f"resume: whether {label} finished")
    if finished:
        summary = load_model(run_dir / label)[2]["summary"]
        kept = summary.get("behaviour_cloned")
        return ([load_model(run_dir / kept)[2]["summary"]] if kept else []) + [summary]
    metrics_path = run_dir / "metrics.jsonl"
    board = ScalarWriter(run_dir / "tensorboard" / label)

    def log(entry: dict) -> None:
        append_jsonl(metrics_path, {"model": label, **entry})
        step = int(entry.get("round", entry.get("epoch", 0)))
        board.add_scalars(step, {k: float(v) for k, v in entry.items()
                                 if isinstance(v, (int, float)) and k not in ("round", "epoch")})

    started = time.perf_counter()
    extra: dict[str, Any] = {"scenario": run.federation.scenario}
    cloned: list[tuple[SteeringModel, float]] = []  # the behaviour-cloned model DAgger started from, and when

    def behaviour_cloned(bc_model: SteeringModel) -> None:
        if run.train.dagger.keep_behaviour_cloned:
            kept = copy.deepcopy(bc_model)
            # it never saw its own history: it reads one as measured, as a model without provenance bits does
            # (untrained, its own-history weights would make it a constant driver). DAgger itself goes on from
            # the model as trained: starting its own-history weights from the measured ones drove worse
            kept.own_from_measured()
            cloned.append((kept, time.perf_counter() - started))

    if run.federation.scenario == "cll" or model.fitted_in_closed_form:
        drive_score = validation_drive_score(run, splits)
        try:  # behaviour cloning and DAgger's retrainings alike: a divergence keeps its last finite epoch
            result = train_model(model, splits.train, splits.val, run.train, progress=progress, log=log, label=label,
                                 drive_score=drive_score, runtime=run.runtime)
            extra.update(best_epoch=result.best_epoch, epochs_run=len(result.history))
            if model.fitted_in_closed_form:
                # least squares needs only the silos' summed X^T X and X^T y: the same fit in every scenario
                extra["scenario"] = "closed form"
            elif run.train.dagger.iterations > 0:
                from ltfed.train.dagger import dagger

                def retrain(m, recording, validation, config):
                    train_model(m, recording, validation, config, progress=progress, log=log, label=f"{label} DAgger",
                                warm=True, drive_score=drive_score, runtime=run.runtime)

                behaviour_cloned(model)
                extra.update(dagger(model, splits.train, splits.val, run.data.world, run.train, retrain=retrain,
                                    log=log, label=label))
        except TrainingDiverged as error:
            raise keep_last_finite(error, model, run, run_dir, label) from None
    else:
        from ltfed.federated.run import train_federated  # imports the whole federated layer: only when used

        check_closed_loop_training(run)  # every transport's entry comes here
        state_path = federation_state_path(run_dir, label)
        distributed = run.federation.transport.kind == "distributed"  # its ranks' states: `rank_states_dir`

        def keep_rounds_until(done: int) -> float:
            """Drop the log lines after round `done`; the simulated time that round ended at (0: none logged)."""
            keep_log_lines(metrics_path, lambda e: e.get("model") != label or e.get("round", 0) <= done)
            last = [e for e in read_jsonl(metrics_path) if e.get("model") == label and e.get("round") == done] \
                if metrics_path.is_file() else []
            return float(last[-1].get("simulated_ms", 0.0)) if last else 0.0

        resume_here = resume and (distributed or state_path.is_file())
        simulated_ms = 0.0
        if resume_here and not distributed:
            simulated_ms = keep_rounds_until(read_federation_state(state_path)[0]["completed_rounds"])
        try:
            model, federated = train_federated(model, run.federation, run.train, splits,
                                               cache_dir=run.data.cache_dir, progress=progress, log=log,
                                               state_path=state_path, resume=resume_here, simulated_ms=simulated_ms,
                                               on_start=keep_rounds_until,
                                               world=run.data.world if run.train.dagger.iterations > 0 else None,
                                               drive_score=validation_drive_score(run, splits),
                                               before_dagger=behaviour_cloned, runtime=run.runtime)
        except TrainingDiverged as error:  # the federation's last saved state is its last finite checkpoint
            raise TrainingDiverged(f"{error}; {saved_federation_state(state_path, label, distributed)}") from None
        extra.update(federated)
    seconds = time.perf_counter() - started
    rows = []
    if cloned:  # its row: the run's set-up (scenario, topology, rounds, ...), none of DAgger's
        bc_model, bc_seconds = cloned[0]
        bc_extra = {k: v for k, v in extra.items() if not k.startswith("dagger_") and k != "rounds_with_dagger"}
        rows.append(_evaluate_and_save(bc_model, run, splits, run_dir, label + BEHAVIOUR_CLONED, bc_seconds,
                                       bc_extra, progress))
        extra["behaviour_cloned"] = rows[0]["model"]
    return rows + [_evaluate_and_save(model, run, splits, run_dir, label, seconds, extra, progress)]


DIVERGED_DIR = "diverged"  # a run folder's sub-folder for the last finite weights of a model whose training diverged


def keep_last_finite(error: TrainingDiverged, model: SteeringModel, run: RunConfig, run_dir: Path,
                     label: str) -> TrainingDiverged:
    """The one-line error a diverged training ends the run with, after keeping the weights of its last epoch
    that ended finite (`error.last_finite`) as the checkpoint `<run>/diverged/<label>`, marked diverged in its
    JSON: apart from the run's models (no command lists or drives it as one), loadable by `load_model`."""
    if error.last_finite is None:
        return TrainingDiverged(f"{error}; no epoch ended before it, so nothing of {label} was saved")
    model.load_state_dict(error.last_finite)  # the diverged weights are of no further use
    stem = run_dir / DIVERGED_DIR / label
    stem.parent.mkdir(exist_ok=True)
    save_model(model, run.model, stem, extra={"label": label, "diverged": str(error),
                                             "last_finite_epoch": error.last_finite_epoch})
    return TrainingDiverged(f"{error}; the weights of its last finite epoch ({error.last_finite_epoch}) are kept, "
                            f"marked diverged, as {stem}.safetensors")


def saved_federation_state(state_path: Path, label: str, distributed: bool) -> str:
    """What a diverged federated run leaves: its last saved (and readable, so finite) federation state, or
    nothing."""
    if not distributed and state_path.is_file():
        try:
            rounds = read_federation_state(state_path)[0]["completed_rounds"]
            return f"its last saved federation state (round {rounds}) is kept as {state_path}"
        except CheckpointError:
            pass
    return f"nothing of {label} was saved"


def dagger_trains(run: RunConfig) -> bool:
    """Whether DAgger trains `run.model` on after behaviour cloning (`train.dagger.iterations` and `models`)."""
    dagger = run.train.dagger
    return dagger.iterations > 0 and (not dagger.models or run.model.name in dagger.models)


def _evaluate_and_save(model: SteeringModel, run: RunConfig, splits: Splits, run_dir: Path, label: str,
                       seconds: float, extra: dict[str, Any], progress: bool) -> dict[str, Any]:
    """Evaluate `model` on the test split (both history modes, latency, the test drives), save its checkpoint and
    test predictions as `label`; its summary row."""
    evaluations = {mode: evaluate(model, splits.test, history_mode=mode, progress=progress) for mode in HISTORY_MODES}
    latency = measure_latency_ms(model, splits.test.image_size)
    summary: dict[str, Any] = {
        "model": label,
        "architecture": run.model.name,
        "trainable_parameters": model.count_parameters(),
        "train_seconds": seconds,
        **extra,
        "latency": latency,
        **{f"test_{mode}": evaluations[mode].as_dict() for mode in HISTORY_MODES},
    }
    summary["parameter_report"] = model.parameter_report()
    if drives_in_world(run) and run.drive.test_episodes > 0:
        summary["test_drive"] = test_drive(model, run, splits)
    save_model(model, run.model, run_dir / label, extra={"label": label, "summary": summary})
    np.save(run_dir / f"{label}.test_predictions.npy", evaluations["ground_truth"].predictions_rad)
    return summary


def drives_in_world(run: RunConfig) -> bool:
    """Whether the run's data come from a world a model can drive in (the embedded world, whole episodes)."""
    return run.data.source == "embedded" and run.data.windowing == "sequence"


def test_drive(model: SteeringModel, run: RunConfig, splits: Splits) -> dict[str, Any]:
    """`model` driving the first `run.drive.test_episodes` test episodes by itself, all at once
    (`ltfed.train.dagger.roll_out`): the pooled `drive_summary` and the per-drive mean ± std."""
    from ltfed.data.drives import drive_summary, spread
    from ltfed.train.dagger import drive_alone

    episodes = splits.test.episode_ids()[:run.drive.test_episodes].tolist()
    logs = drive_alone(model, run.data.world, episodes, departure_offset_m=run.drive.departure_offset_m,
                       max_frames=run.drive.frames_per_episode).logs
    return {**drive_summary(logs), "episodes": episodes,
            "spread": spread([log.summary() for log in logs])}


def check_closed_loop_training(run: RunConfig) -> None:
    """ConfigError (one line, before any work) where a run asks for training that drives and cannot have it:
    DAgger needs an expert that labels any state, selection by validation drives a world to drive in (the
    embedded world, split by whole episodes); a federated run has both on the in-process simulator, and selects
    its rounds by drives with `federation.monitor.model_selection` (`train.model_selection` selects CLL epochs)."""
    fed = run.federation
    federated = fed.scenario != "cll"
    asks = [f"train.dagger.iterations = {run.train.dagger.iterations}"] if run.train.dagger.iterations > 0 else []
    if run.train.model_selection == "best_drive":
        if federated:
            raise ConfigError("train.model_selection = best_drive selects CLL epochs; a federated run selects its "
                              "rounds by validation drives with federation.monitor.model_selection = best_drive")
        asks.append("train.model_selection = best_drive")
    if federated and fed.monitor.model_selection == "best_drive":
        asks.append("federation.monitor.model_selection = best_drive")
    if not asks:
        return
    if not drives_in_world(run):
        raise ConfigError(f"{' and '.join(asks)}: training that drives needs the embedded world with "
                          f"data.windowing = sequence (a world "
                          f"to drive in, with an expert that names the right command at any state); this run "
                          f"reads {run.data.source!r} with windowing {run.data.windowing!r}")
    if federated and fed.transport.kind != "simulator":
        raise ConfigError(f"{' and '.join(asks)}: closed-loop training runs centrally or on the in-process "
                          f"simulator (federation.transport.kind = simulator), not over {fed.transport.kind}")


def validation_drive_score(run: RunConfig, splits: Splits):
    """Where `run.train.model_selection` (CLL) or `run.federation.monitor.model_selection` is "best_drive": a
    function of a model giving its interventions per km driving the validation episodes by itself, all at once;
    else None."""
    federated = run.federation.scenario != "cll"
    selects = run.federation.monitor.model_selection if federated else run.train.model_selection
    if selects != "best_drive" or splits.val is None:
        return None
    from ltfed.train.dagger import drive_alone

    episodes = splits.val.episode_ids().tolist()

    def score(model: SteeringModel) -> float:
        return drive_alone(model, run.data.world, episodes,
                           departure_offset_m=run.drive.departure_offset_m).interventions_per_km

    return score


def federation_state_path(run_dir: Path, label: str) -> Path:
    """Where model `label`'s resumable federation state lives in its run folder."""
    from ltfed.federated.run import STATE_SUFFIX

    return Path(run_dir) / f"{label}{STATE_SUFFIX}"


def joins_ranks(run: RunConfig, model: SteeringModel) -> bool:
    """Whether training `model` in `run` is a torch.distributed job every rank takes part in (a model fitted
    in closed form is fitted by rank 0 alone)."""
    return run.federation.transport.kind == "distributed" and not model.fitted_in_closed_form


def keep_log_lines(path: Path, keep) -> None:
    """Rewrite a JSONL log (atomically) with only the records for which keep(record) is true."""
    if path.is_file():
        write_text(path, "".join(json.dumps(r) + "\n" for r in read_jsonl(path) if keep(r)))


BACKENDS = ("torch", "onnxruntime")
PRECISIONS = {"torch": ("fp32", "bf16"), "onnxruntime": ("fp32", "int8")}


def check_backend(backend: str, precision: str) -> None:
    """One line for an unknown backend or a precision the backend does not run."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: unknown backend {backend!r}; valid: {list(BACKENDS)}")
    if precision not in PRECISIONS[backend]:
        raise ConfigError(f"--precision: the {backend} backend runs {list(PRECISIONS[backend])}, got {precision!r}")


def open_predictor(stem: Path, backend: str, precision: str, exported: dict[str, Path]):
    """The streaming predictor of checkpoint `stem` on `backend`: `StreamingPredictor` (torch, `precision`
    fp32/bf16) or `OnnxStreamingPredictor` on its exported graph (`exported[stem.name]`)."""
    if backend == "torch":
        return StreamingPredictor(load_model(stem)[0], precision=precision)
    from ltfed.deploy.runtime import OnnxStreamingPredictor

    return OnnxStreamingPredictor(exported[stem.name])


def evaluate_run(run_dir: str | Path, *, history_mode: str = "ground_truth", progress: bool = True,
                 backend: str = "torch", models: list[str] | None = None, precision: str = "fp32") -> list[dict]:
    """Re-evaluate a run's checkpoints (all, or those named in `models`) on its test split.

    backend "torch": the checkpoints, batched; "onnxruntime": the graphs `ltfed export` wrote
    (RUN_DIR/export/<model>.onnx, or <model>.int8.onnx with precision "int8"), streamed frame by frame
    as on the vehicle."""
    from ltfed.deploy.export import require_exported, select_checkpoints

    check_backend(backend, precision)
    run_dir = Path(run_dir)
    stems = select_checkpoints(run_dir, models)  # checks the folder first: nothing is loaded for a wrong one
    exported = require_exported(run_dir, [s.name for s in stems], precision) if backend == "onnxruntime" else {}
    run, splits = run_splits(run_dir, progress=progress)
    rows = []
    for stem in stems:
        if backend == "torch":
            model, _, _ = load_model(stem)
            with autocast(precision):
                result: EvalResult = evaluate(model, splits.test, history_mode=history_mode, progress=progress)
            rmse, mae, n_samples = result.rmse, result.mae, result.n_samples
        else:
            from ltfed.deploy.streaming import stream_recording

            predictions = stream_recording(open_predictor(stem, backend, precision, exported), splits.test,
                                           history_mode=history_mode)
            rmse, mae = pooled_errors(predictions, splits.test.steering_rad)
            n_samples = splits.test.n_frames
        rows.append({"model": stem.name, "history_mode": history_mode, "backend": f"{backend} {precision}",
                     "rmse": rmse, "mae": mae, "n_samples": n_samples})
    return rows


def drive_run(run_dir: str | Path, *, models: list[str] | None = None, episodes: int = 2, backend: str = "torch",
              out: str | Path | None = None, animation_frames: int = 120, progress: bool = True,
              precision: str = "fp32", departure_offset_m: float | None = None) -> dict[str, Any]:
    """Closed-loop driving (`ltfed.deploy.drive`) of a run's models on its first `episodes` test episodes of
    the embedded world, beside the recorded driver; writes <out>/drive.json, drive.md, lateral_offset.png
    and <model>.gif (default out: RUN_DIR/drive). Returns the report."""
    from ltfed.deploy.drive import (
        DRIVER, EXPERT, DriveConfig, ExpertDriver, drive_episode, drive_report, drive_summary, drive_table,
        recorded_drive, write_animation,
    )
    from ltfed.deploy.export import require_exported, select_checkpoints
    from ltfed.plots import plot_lateral_offsets

    check_backend(backend, precision)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes must be a positive integer, got {episodes!r}")
    run_dir = Path(run_dir)
    stems = select_checkpoints(run_dir, models)
    run = read_run_config(run_dir)
    if not models:  # the order the run trained them in, as its tables list them
        trained = {name: i for i, name in enumerate(run.models)}
        # a behaviour-cloned model right before the DAgger model trained on from it
        stems = sorted(stems, key=lambda stem: (trained.get(stem.name.removesuffix(BEHAVIOUR_CLONED), len(trained)),
                                                not stem.name.endswith(BEHAVIOUR_CLONED)))
    if run.data.source != "embedded":
        raise ConfigError(f"ltfed drive needs the embedded world: {run_dir} was trained on {run.data.source!r}, "
                          f"where no simulator can render what a model's own steering leads to")
    world = run.data.world
    limit = 0.5 * world.lane_width_m if departure_offset_m is None else float(departure_offset_m)
    if not limit > 0:
        raise ConfigError(f"--departure-offset must be a positive distance in metres, got {departure_offset_m!r}")
    exported = require_exported(run_dir, [s.name for s in stems], precision) if backend == "onnxruntime" else {}
    _, splits = run_splits(run_dir, progress=progress, windowed=False)
    chosen = splits.test.episode_ids()[:episodes].tolist()
    config = DriveConfig(keep_frames=animation_frames, departure_offset_m=limit)
    logs = {DRIVER: [recorded_drive(world, e) for e in chosen],
            EXPERT: [drive_episode(ExpertDriver(), world, e, config) for e in chosen]}
    for stem in stems:
        if backend == "torch":  # every episode at once, as a run's test drives (`test_drive`) drive them
            from ltfed.train.dagger import drive_alone

            with autocast(precision):
                logs[stem.name] = drive_alone(load_model(stem)[0], world, chosen, keep_frames=animation_frames,
                                              departure_offset_m=limit).logs
        else:  # frame by frame through the exported graph, as on the vehicle
            predictor = open_predictor(stem, backend, precision, exported)
            logs[stem.name] = [drive_episode(predictor, world, e, config) for e in chosen]
        if progress:
            print(f"drive: {stem.name}: {drive_summary(logs[stem.name])['interventions']} interventions in "
                  f"{len(chosen)} episode(s)", flush=True)
    speeds = [episode_scene(world, e).speed_mps for e in chosen]
    report = {"episodes": chosen, "backend": f"{backend} {precision}",
              "departure_offset_m": limit, "fps": world.fps,
              "speed_mps": {"min": min(speeds), "max": max(speeds)},
              "drivers": drive_report(logs)}
    folder = run_dir / "drive" if out is None else Path(out)
    write_json(folder / "drive.json", report)
    table = drive_table(report["drivers"])
    write_text(folder / "drive.md", f"# Closed-loop drives of `{run_dir.name}`\n\n{drive_caption(report)}\n\n{table}\n")
    plot_lateral_offsets({name: (runs[0].distance_m, runs[0].lateral_offset_m, runs[0].interventions_at_m)
                          for name, runs in logs.items()}, report["departure_offset_m"],
                         folder / "lateral_offset.png", title=f"closed-loop drive, test episode {chosen[0]}")
    if animation_frames > 0:
        for name, runs in logs.items():
            if runs[0].frames:
                write_animation(runs[0], folder / f"{name}.gif", fps=world.fps,
                                max_steering_rad=world.max_steering_rad, name=name)
    return report


def drive_caption(report: dict[str, Any]) -> str:
    """What a drive table's numbers mean: the episodes, the speed (autonomy depends on it), the threshold."""
    speed = report["speed_mps"]
    return (f"Test episodes {report['episodes']} of the embedded world at {report['fps']:g} fps, "
            f"{speed['min']:.1f}-{speed['max']:.1f} m/s, {report['backend']} backend. An intervention is "
            f"|lateral offset| > {report['departure_offset_m']:.2f} m (then the car is put back on the lane "
            f"centre); autonomy = 100 (1 - interventions x 6 s / elapsed s)"
            f"{'; cells with ± are mean ± std over the drives' if len(report['episodes']) > 1 else ''}. "
            f"Offline RMSE does not predict these numbers: rank drivers by how they drive.")


def results_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of `train_and_evaluate` summaries."""
    lines = [
        "| model | scenario | test RMSE (gt history) | test MAE (gt history) | test RMSE (closed loop) "
        "| trainable params | inference ms/frame (p50) | cycle time (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        gt, cl = row["test_ground_truth"], row["test_closed_loop"]
        cycle = f"{row['cycle_time_ms']:.1f}" if "cycle_time_ms" in row else "-"
        lines.append(f"| {row['model']} | {row.get('scenario', 'cll')} | {gt['rmse']:.4f} | {gt['mae']:.4f} | "
                     f"{cl['rmse']:.4f} | {row['trainable_parameters']:,} | {row['latency']['p50_ms']:.2f} | {cycle} |")
    return "\n".join(lines)


def write_report(run_dir: Path, rows: list[dict[str, Any]], *, command: str, extra: str = "",
                 error: BaseException | None = None) -> str:
    """report.md (and, for a finished run, results.json: its presence means the run finished); a failed
    run's report says so first, with the error and the models finished before it."""
    table = results_table(rows) if rows else "(no model finished)"
    status = "finished" if error is None else (
        "interrupted" if isinstance(error, KeyboardInterrupt) else f"**failed**: {error}")
    text = (f"# ltfed run `{run_dir.name}`\n\nStatus: {status}  \nCommand: `{command}`  \nHardware: {hardware()}\n\n"
            f"Test split: held-out episodes; RMSE/MAE pooled over every test frame (radians).\n\n{table}\n{extra}")
    write_text(run_dir / "report.md", text)
    if error is None:
        write_json(run_dir / "results.json", rows)
    return table


def run_models(run: RunConfig, *, command: str, progress: bool = True, existing: str = "new") -> list[dict[str, Any]]:
    """The whole job: data, split, every model of `run.models` trained and evaluated, plots and
    report under `<run.out_dir>/<run.name>/`; returns the summary rows (and prints the table).

    existing: what to do with a run already in that folder: "new" refuses it, "overwrite" replaces it,
    "resume" continues it (finished models are kept, federated ones go on from their saved round; the
    config may differ only in `ltfed.run.config.RESUMABLE_KEYS`). The folder is locked for the whole job
    (`ltfed.run.folder`) and nothing in it is written before the data has loaded."""
    started = time.perf_counter()
    run_dir = Path(run.out_dir) / run.name
    check_closed_loop_training(run)  # before the folder is locked: a run that cannot work touches nothing
    check_fits(run)
    with RunFolder.open(run_dir, command=command, mode=existing) as folder:
        resume = existing == "resume" and folder.holds_run
        if resume:
            changed = resume_changes(read_run_config(run_dir), run)
            if changed:
                raise RunFolderError(f"--resume {run_dir}: a resumed run continues the same training, but this one "
                                     f"changes {'; '.join(changed)}: start a new run (another --name) to change it")
            print(f"resuming {run_dir}: {describe(folder.previous)}")
        run, recording, splits = load_splits(run, progress=progress)
        check_fits(run, splits)
        folder.start(to_dict(run))
        if not resume:
            (run_dir / "metrics.jsonl").unlink(missing_ok=True)
        rows: list[dict[str, Any]] = []
        try:
            table, extra = _train_every_model(run, recording, splits, run_dir, rows, command=command,
                                              progress=progress, resume=resume, saved=folder.commit)
        except BaseException as error:
            write_report(run_dir, rows, command=command, error=error)
            raise
        folder.finish()
    print(f"\n{table}\n{extra}\nwrote {run_dir}/ in {time.perf_counter() - started:.0f} s")
    return rows


def _train_every_model(run: RunConfig, recording, splits: Splits, run_dir: Path, rows: list[dict[str, Any]], *,
                       command: str, progress: bool, resume: bool, saved=lambda: None) -> tuple[str, str]:
    """`run_models`' work inside the locked folder; appends each model's summary to `rows` as it finishes and
    calls `saved()` after each (an overwrite commits at the first: `RunFolder.commit`)."""
    from ltfed.plots import plot_federated_curves, plot_test_episode, plot_training_curves

    if run.data.windowing == "reference":
        ref, targets = run.data.reference_windowing, training_targets(splits.train)
        print(f"data: reference windowing: train/val/test cut into {splits.train.n_episodes}/{splits.val.n_episodes}/"
              f"{splits.test.n_episodes} chunks of up to {ref.chunk_len} frames; training targets one frame in "
              f"{ref.train_stride} ({int(targets.sum())} of {splits.train.n_frames} train frames)")
    print(f"data: {recording.n_frames} frames in {recording.n_episodes} episodes "
          f"(train {splits.train.n_episodes}, val {splits.val.n_episodes}, test {splits.test.n_episodes} episodes)")
    for name in run.models or (run.model.name,):
        model_run = replace(run, models=(), model=replace(run.model, name=name))  # this model's run
        for row in train_and_evaluate(model_run, splits, run_dir, label=name, progress=progress, resume=resume):
            rows.append(row)
            print(f"  {row['model']}: test RMSE {row['test_ground_truth']['rmse']:.4f} rad "
                  f"({row['train_seconds']:.0f} s)")
        saved()
    plot_training_curves(run_dir / "metrics.jsonl", run_dir / "training_curves.png")
    plot_federated_curves(run_dir / "metrics.jsonl", run_dir / "rmse_vs_simulated_time.png")
    predictions = {r["model"]: np.load(run_dir / f"{r['model']}.test_predictions.npy") for r in rows}
    plot_test_episode(splits.test, predictions, run_dir / "test_episode.png")
    extra = ""
    lttd = next((r for r in rows if r.get("architecture") == "lttd" and "parameter_report" in r), None)
    if lttd:
        rep = lttd["parameter_report"]
        extra = (f"\nLTTD fusion: {rep['fusion']:,} parameters versus {rep['full_interaction']:,} for the fully "
                 f"parameterised interaction T (decomposition rate {rep['decomposition_rate']:,.0f}x).\n")
    return write_report(run_dir, rows, command=command, extra=extra), extra
