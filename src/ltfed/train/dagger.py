"""DAgger (Ross, Gordon and Bagnell, AISTATS 2011): learn to recover from the states one's own errors lead to.

Behaviour cloning trains on the states the recorded driver visited, who never strays far from the lane centre:
no frame shows how to come back from a metre off. And a model that reads its own past angles learns to repeat
them (the copycat problem, Wen et al. 2020). DAgger fixes both where an expert can name the right command at
any state (the embedded world: pure pursuit at the car's actual pose, `ltfed.data.world_env.WorldEnv`):

    start from the behaviour-cloned model; for iteration i = 1 .. `iterations`:
      roll out, in the training episodes, the mixture that executes the expert's command with probability
      beta_i = `beta_decay` ** i and the model's otherwise, each step (the car put back at each intervention);
      label every visited state with the expert's label for that state (`label`, below);
      aggregate the new frames with all before, and retrain the model warm on the aggregate.

What the rollouts record, per frame: the rendered frame, the executed angle as the steering the later frames
read as history, marked by `OWN_STEERING` (the provenance bit), and the expert's label (`LABEL`). Each drive
between two interventions is an episode of its own (the history is cleared at a reset, as when the car
drives). Choices, named:
* the provenance bit marks every angle executed in a rollout, the expert's steps of the mixture too: it says
  that the angle is a command the car followed as given, not a recording's measured wheel angle, which lags the
  command through the actuator and carries the driver's noise. A model that reads the bits (LTTD with
  `model.fusion.history_provenance`) then learns the recorded steering's dynamics from recorded histories only.
  Marking the expert's steps as measured taught that measured-history path the command's dynamics and cost it
  offline RMSE (docs/driving.md "How the models drive");
* the label (`label`): "command", the expert's pure-pursuit command at the visited state (`WorldEnv`'s
  `expert_action_rad`), which the car executes without lag, as it executes the model's angle; or "actuator",
  the angle the recorded driver's wheels would show there had its noise-free command driven them along this
  drive (`expert_actuator_rad`: the command through the episode's actuator lag), which is what the recorded
  steering means but lags the state: a model taught it steers late and, executed directly, weaves (docs/driving.md "How
  the models drive" measures both). The recorded frames keep their recorded steering as label
  (`relabel_recorded = False`: a model that reads its history's provenance bits, as LTTD does with
  `model.fusion.history_provenance`, then still predicts what a recording measures where its history is
  recorded), or are relabelled with the command the world records for
  them (`driver_command_rad`);
* rollouts start perturbed (`start_offset_m`, `start_heading_rad`: about twice the recorded spread), and
  the expert's executed steps may carry DART's noise (`expert_noise_rad`; the label stays clean);
* the rolled-out frames may weigh less than the recorded ones in the loss (`rollout_weight`);
* after each retraining the read-out that only a measured history reaches (`has_measured_readout`: LTTD's
  output layer and highway weights on measured angles) is refitted in closed form on the recorded frames
  (`ltfed.train.readout.refit_measured_readout`; a federation sums its silos' moments). How the model drives on
  its own history does not change; where its history is measured (a recording, shadow mode) it predicts the
  recorded steering as well as the features it learnt allow, so DAgger does not trade offline RMSE for driving;
* each iteration's model is scored by how it drives the validation episodes (from the recorded start, the model
  alone): the fewest interventions per km, then the smallest mean |lateral offset| (a model that weaves
  without leaving its lane drives off the centre), and the best iteration's weights are kept
  (`select = "best_drive"`; the behaviour-cloned model is iteration 0 and competes too).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from typing import Any, Callable, ClassVar, Protocol

import numpy as np
import torch

from ltfed.checks import check_at_least, check_between, check_choice
from ltfed.contract import frames_to_tensor
from ltfed.data.drives import DriveLog, drive_summary
from ltfed.data.recording import DrivingRecording, concatenate
from ltfed.data.windows import LABEL, OWN_STEERING, WEIGHT
from ltfed.data.world import WorldConfig
from ltfed.data.world_env import WorldEnv
from ltfed.devices import model_device
from ltfed.errors import DataError
from ltfed.models.steering import SteeringModel
from ltfed.train.readout import refit_measured_readout

LABELS = ("actuator", "command")
SELECTIONS = ("best_drive", "last")
EXPERT_COMMAND = "driver_command_rad"  # the world's extra: the expert's command at each recorded frame's state


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger after behaviour cloning, where the data come from a world with an expert (the embedded world)."""

    iterations: int = 0  # 0: behaviour cloning alone
    beta_decay: float = 0.5  # the expert's share of executed steps in iteration i is beta_decay ** i (0: none)
    episodes_per_iteration: int = 0  # training episodes rolled out per iteration (0: every one)
    epochs_per_iteration: int = 2  # warm retraining on the aggregate after each collection
    expert_noise_rad: float = 0.0  # DART: std of the noise on the expert's executed command (labels stay clean)
    start_offset_m: float = 0.6  # a rollout starts up to this far from the lane centre (uniform)
    start_heading_rad: float = 0.02  # ... and up to this far from the road's heading (uniform)
    # what the expert labels a visited state with (module docstring): "actuator" (the noise-free recorded driver's
    # wheel angle there, the recorded steering's meaning: recorded frames keep their label) | "command" (its
    # pure-pursuit command: recorded frames are relabelled with the command the world records for them)
    label: str = "command"
    # label "command": whether the recorded frames are relabelled with the command the world records for them
    # (True) or keep their recorded steering (False: a model that reads its history's provenance bits then
    # still predicts what a recording measures where the history is recorded, and steers by the command where
    # the history is its own)
    relabel_recorded: bool = False
    # the loss weight of each rolled-out frame, a recorded frame weighing 1 (`ltfed.data.windows.WEIGHT`): below 1
    # the recorded frames keep more of the loss than their share of the aggregate
    rollout_weight: float = 1.0
    parallel_episodes: int = 16  # cars driven at once (one batched model step for all of them)
    # the models of a run DAgger trains on after behaviour cloning (empty: every trained model of `models`)
    models: tuple[str, ...] = ()
    # also keep the behaviour-cloned model DAgger started from, as its own row and checkpoint `<model>-bc`
    keep_behaviour_cloned: bool = True
    select: str = "best_drive"  # which iteration's weights to keep: the best validation drive | the last

    # a stored config without this section (older ltfed) trained without DAgger: today's defaults, no iterations
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {}

    def __post_init__(self) -> None:
        for name in ("iterations", "episodes_per_iteration"):
            check_at_least(f"train.dagger.{name}", getattr(self, name), 0)
        for name in ("epochs_per_iteration", "parallel_episodes"):
            check_at_least(f"train.dagger.{name}", getattr(self, name), 1)
        check_between("train.dagger.beta_decay", self.beta_decay, 0, 1, include_high=True)
        check_between("train.dagger.rollout_weight", self.rollout_weight, 0, math.inf, include_low=False)
        for name in ("expert_noise_rad", "start_offset_m", "start_heading_rad"):
            check_between(f"train.dagger.{name}", getattr(self, name), 0, math.inf)
        check_choice("train.dagger.label", self.label, LABELS)
        check_choice("train.dagger.select", self.select, SELECTIONS)


DaggerConfig.STORED_DEFAULTS = {f.name: f.default for f in fields(DaggerConfig)} | {"iterations": 0}


class BatchedDriver:
    """`model` driving `cars` cars at once: per car the history a drive keeps (the previous frames' pooled
    features, standardised executed angles, validity, provenance), as `ltfed.deploy.step.StreamingStep` keeps it
    for one car. `predict` reads the history, `record` appends the angle the car executed."""

    def __init__(self, model: SteeringModel, cars: int) -> None:
        self.model = model.eval()
        self.device = model_device(model)
        hist = model.history_len
        backbone = model.image_backbone
        dim = backbone.out_dim if model.uses_images and backbone is not None else 1
        self.pooled = torch.zeros(cars, hist, dim, device=self.device)
        self.steering = torch.zeros(cars, hist, device=self.device)
        self.valid = torch.zeros(cars, hist, dtype=torch.bool, device=self.device)
        self.own = torch.zeros(cars, hist, dtype=torch.bool, device=self.device)
        self._current: torch.Tensor | None = None

    def reset(self, rows: np.ndarray) -> None:
        """Clear the history of cars `rows` (a drive's start, or after an intervention)."""
        for buffer in (self.pooled, self.steering, self.valid, self.own):
            buffer[torch.as_tensor(rows, dtype=torch.long)] = 0

    @torch.no_grad()
    def predict(self, frames: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """frames (len(rows), height, width, 3) uint8 of cars `rows` -> their angles (len(rows),) radians."""
        model, index = self.model, torch.as_tensor(rows, dtype=torch.long)
        tokens = history_pooled = None
        if model.uses_images:
            tokens, self._current = model.encode(frames_to_tensor(frames).to(self.device))
            if model.uses_history_frames:
                history_pooled = self.pooled[index]
        valid = self.valid[index]
        prediction = model.head(tokens, history_pooled, self.steering[index] * valid, valid, self.own[index] & valid)
        return model.to_radians(prediction).float().cpu().numpy().astype(np.float64)

    def record(self, rows: np.ndarray, executed_rad: np.ndarray, own: np.ndarray | bool = True) -> None:
        """Append what cars `rows` executed after the last `predict` (radians; own: the angle was commanded in
        this drive, the provenance bit, rather than measured by a recording's steering sensor)."""
        index = torch.as_tensor(rows, dtype=torch.long)
        if self._current is not None:
            self.pooled[index] = torch.cat([self.pooled[index, 1:], self._current[:, None].to(self.pooled.dtype)], 1)
        angle = self.model.standardise(torch.as_tensor(executed_rad, dtype=torch.float32, device=self.device))
        self.steering[index] = torch.cat([self.steering[index, 1:], angle[:, None]], 1)
        self.valid[index] = torch.cat([self.valid[index, 1:], torch.ones_like(self.valid[index, :1])], 1)
        own_now = torch.as_tensor(own, dtype=torch.bool, device=self.device).expand(len(rows))[:, None]
        self.own[index] = torch.cat([self.own[index, 1:], own_now], 1)


@dataclass
class Rollouts:
    """What `roll_out` visited: the recording (None when not kept) and a `DriveLog` per episode driven."""

    recording: DrivingRecording | None
    logs: list[DriveLog]
    seconds: float

    @property
    def frames(self) -> int:
        return sum(len(log.distance_m) for log in self.logs)

    @property
    def interventions(self) -> int:
        return sum(len(log.interventions_at_m) for log in self.logs)

    @property
    def interventions_per_km(self) -> float:
        return drive_summary(self.logs)["interventions_per_km"] if self.logs else 0.0


def roll_out(model: SteeringModel, world: WorldConfig, episodes: list[int], *, beta: float = 0.0,
             expert_noise_rad: float = 0.0, start_offset_m: float = 0.0, start_heading_rad: float = 0.0,
             rng: np.random.Generator | None = None, parallel: int = 16, keep: bool = True, keep_frames: int = 0,
             departure_offset_m: float | None = None, iteration: int = 0, label: str = "command",
             name: str = "rollouts", max_frames: int | None = None) -> Rollouts:
    """Drive `episodes` of `world` with the mixture of the expert (probability `beta` per step, its command plus
    N(0, expert_noise_rad²)) and `model`, `parallel` cars at once. keep: return the visited frames as a
    recording (module docstring: executed steering, `LABEL` (the expert's `label`), `OWN_STEERING`, one
    episode per drive);
    keep_frames: the first frames of each drive's log, for an animation. Without perturbation (`start_*` 0) a
    car starts where the recorded driver did; with beta 0 this is the model driving alone, as `ltfed drive` does."""
    rng = np.random.default_rng(0) if rng is None else rng
    started = time.perf_counter()
    parts: list[DrivingRecording] = []
    logs: list[DriveLog] = []
    for first in range(0, len(episodes), parallel):
        group = [int(e) for e in episodes[first:first + parallel]]
        envs = [WorldEnv(world, departure_offset_m=departure_offset_m, max_frames=max_frames) for _ in group]
        observations, infos = [], []
        for env, episode in zip(envs, group):
            options: dict[str, Any] = {"episode": episode}
            if start_offset_m > 0 or start_heading_rad > 0:
                options.update(offset_m=float(rng.uniform(-start_offset_m, start_offset_m)),
                               heading_rad=float(rng.uniform(-start_heading_rad, start_heading_rad)))
            obs, info = env.reset(options=options)
            observations.append(obs)
            infos.append(info)
        group_logs = [DriveLog(episode=episode, dt_s=info["dt_s"]) for episode, info in zip(group, infos)]
        driver = BatchedDriver(model, len(group))
        alive = np.ones(len(group), dtype=bool)
        drives: list[list[tuple]] = [[] for _ in group]  # per car: the current drive's (frame, executed, label, own)
        finished: list[list[DrivingRecording]] = [[] for _ in group]  # per car: its drives so far, in order
        while alive.any():
            rows = np.flatnonzero(alive)
            predicted = driver.predict(np.stack([observations[r] for r in rows]), rows)
            expert = np.array([infos[r]["expert_action_rad"] for r in rows])
            labels = expert if label == "command" else np.array([infos[r]["expert_actuator_rad"] for r in rows])
            by_expert = rng.random(len(rows)) < beta
            noise = rng.standard_normal(len(rows)) * expert_noise_rad if expert_noise_rad > 0 else 0.0
            executed = np.clip(np.where(by_expert, expert + noise, predicted), -world.max_steering_rad,
                               world.max_steering_rad)
            driver.record(rows, executed)
            for k, r in enumerate(rows):
                log, info = group_logs[r], infos[r]
                sign = -1.0 if info["mirrored"] else 1.0
                log.distance_m.append(info["distance_m"])
                log.lateral_offset_m.append(info["lateral_offset_m"])
                log.heading_error_rad.append(info["heading_error_rad"])
                log.steering_rad.append(sign * float(executed[k]))
                log.driver_command_rad.append(sign * float(expert[k]))
                if len(log.frames) < keep_frames:
                    log.frames.append(observations[r])
                if keep:
                    drives[r].append((observations[r], executed[k], labels[k]))
                obs, _, terminated, truncated, info = envs[r].step(executed[k])
                observations[r], infos[r] = obs, info
                ended = terminated or truncated
                if info["intervention"]:
                    log.interventions_at_m.append(info["distance_m"])
                    driver.reset(np.array([r]))
                if (info["intervention"] or ended) and keep and drives[r]:
                    finished[r].append(_drive_recording(drives[r], envs[r], iteration))
                    drives[r] = []
                if ended:
                    alive[r] = False
        parts.extend(drive for car in finished for drive in car)  # by episode, each car's drives in time order
        logs.extend(group_logs)
    recording = concatenate(parts, name=name) if keep and parts else None
    return Rollouts(recording, logs, time.perf_counter() - started)


def drive_alone(model: SteeringModel, world: WorldConfig, episodes: list[int], *,
                departure_offset_m: float | None = None, keep_frames: int = 0,
                max_frames: int | None = None) -> Rollouts:
    """`model` driving `episodes` of `world` by itself from the recorded starts, every car at once, nothing
    recorded (a run's test and validation drives, `ltfed drive`); max_frames: each drive's length (None: the
    world's frames_per_episode; longer goes on along the same road, `WorldEnv`)."""
    return roll_out(model, world, episodes, keep=False, parallel=max(1, len(episodes)), keep_frames=keep_frames,
                    departure_offset_m=departure_offset_m, max_frames=max_frames)


def _drive_recording(drive: list[tuple], env: WorldEnv, iteration: int) -> DrivingRecording:
    """One drive between interventions as a one-episode recording (id 0)."""
    frames, executed, label = zip(*drive)
    conditions = dict(env.scene.conditions)
    if env.scene.mirrored:
        conditions.update(mirrored=True, condition=f"{conditions['condition']}_mirrored")
    conditions.update(source_episode=int(env.episode), dagger_iteration=int(iteration))
    n = len(frames)
    return DrivingRecording(frames=np.stack(frames), steering_rad=np.asarray(executed, dtype=np.float32),
                            episode=np.zeros(n, dtype=np.int64), conditions=[conditions],
                            extras={LABEL: np.asarray(label, dtype=np.float32),
                                    OWN_STEERING: np.ones(n, dtype=bool)},
                            name="drive")


def with_labels(recording: DrivingRecording, label: str) -> DrivingRecording:
    """`recording` (frames shared, not copied) with the `LABEL` and `OWN_STEERING` extras DAgger's aggregate
    holds: the label is the recorded steering ("actuator") or the expert's command recorded with each frame
    ("command")."""
    if label == "command":
        if EXPERT_COMMAND not in recording.extras:
            raise DataError(f"{recording.name}: train.dagger.label = command needs the expert's command per frame "
                            f"(extras[{EXPERT_COMMAND!r}], which the embedded world records)")
        labels = np.asarray(recording.extras[EXPERT_COMMAND], dtype=np.float32)
    else:
        labels = recording.steering_rad.astype(np.float32)
    extras = {**recording.extras, LABEL: labels, OWN_STEERING: np.zeros(recording.n_frames, dtype=bool)}
    return replace(recording, extras=extras)


def weighted(recording: DrivingRecording, weight: float, rollout_weight: float) -> DrivingRecording:
    """`recording` with every frame's loss weight `weight` (`WEIGHT`), where DAgger weighs rollouts other than
    recorded frames (`rollout_weight` != 1); else `recording` itself, unweighted."""
    if rollout_weight == 1.0:
        return recording
    extras = {**recording.extras, WEIGHT: np.full(recording.n_frames, weight, dtype=np.float32)}
    return replace(recording, extras=extras)


class Learner(Protocol):
    """What DAgger trains: `model`, the model scored and kept (the one model in CLL; a federation's global model);
    `drivers()`, per silo the model it rolls out with (CLL: one silo, `model`; DFL: each silo's own);
    `retrain(aggregates, config)`, warm training on each silo's aggregate (a list, one per silo)."""

    model: SteeringModel

    def drivers(self) -> list[SteeringModel]: ...

    def retrain(self, aggregates: list[DrivingRecording], config) -> None: ...


@dataclass
class CentralLearner:
    """CLL: one model, retrained warm by `retrain(model, recording, validation, config)`
    (`ltfed.train.loop.train_model(..., warm=True)`)."""

    model: SteeringModel
    validation: DrivingRecording | None
    train_fn: Callable

    def drivers(self) -> list[SteeringModel]:
        return [self.model]

    def retrain(self, aggregates: list[DrivingRecording], config) -> None:
        self.train_fn(self.model, aggregates[0], self.validation, config)


def recorded_part(recording: DrivingRecording, settings: DaggerConfig) -> DrivingRecording:
    """The recorded frames as the aggregate holds them: labelled (`with_labels`) and weighted (`weighted`)."""
    labelled = with_labels(recording, settings.label if settings.relabel_recorded else "actuator")
    return weighted(labelled, 1.0, settings.rollout_weight)


def dagger(learner: Learner | SteeringModel, train: DrivingRecording | list[DrivingRecording],
           validation: DrivingRecording | None, world: WorldConfig, config, *, retrain: Callable | None = None,
           log: Callable[[dict], None] | None = None, label: str = "dagger") -> dict[str, Any]:
    """`config.dagger.iterations` of DAgger on `learner` (behaviour-cloned already), in place; `train` is the
    recording of each silo (one, or a list: silo i rolls out `learner.drivers()[i]` in its own episodes only, and
    its rollouts join its own aggregate alone), `validation` a recording of `world`'s episodes (their ids are the
    world's). A plain model with `retrain(model, recording, validation, train_config)` is a `CentralLearner`.
    Returns what the run's summary keeps: per iteration the rollouts' and the validation drive's interventions
    per km."""
    if isinstance(learner, SteeringModel):
        learner = CentralLearner(learner, validation, retrain)
    silos = train if isinstance(train, list) else [train]
    settings = config.dagger
    # silo i draws from its own stream (the first silo's is the centralised run's)
    rngs = [np.random.default_rng([config.seed, 2011, *([silo] if silo else [])]) for silo in range(len(silos))]
    aggregates = [[recorded_part(silo, settings)] for silo in silos]
    val_episodes = validation.episode_ids().tolist() if validation is not None else []

    def validation_drive() -> dict[str, float]:
        """What selects an iteration: the validation drive's interventions per km, then mean |offset|."""
        if not val_episodes:
            return {"val_drive_interventions_per_km": math.nan, "val_drive_mean_abs_offset_m": math.nan}
        summary = drive_summary(drive_alone(learner.model, world, val_episodes).logs)
        return {"val_drive_interventions_per_km": summary["interventions_per_km"],
                "val_drive_mean_abs_offset_m": summary["mean_abs_offset_m"]}

    def selection_key(scores: dict[str, float]) -> tuple[float, float]:
        return scores["val_drive_interventions_per_km"], scores["val_drive_mean_abs_offset_m"]

    scores = validation_drive()
    best_key, best_iteration = selection_key(scores), 0
    best_state = {k: v.detach().clone() for k, v in learner.model.state_dict().items()}
    history = [{"dagger_iteration": 0, **scores}]
    if log:
        log(history[0])
    for iteration in range(1, settings.iterations + 1):
        started = time.perf_counter()
        beta = settings.beta_decay ** iteration
        drives = [collect(driver, world, silo, settings, iteration, rng, f"{label} rollouts {iteration}")
                  for driver, silo, rng in zip(learner.drivers(), silos, rngs)]
        for parts, rollouts in zip(aggregates, drives):
            if rollouts.recording is not None:
                parts.append(rollouts.recording)
        grown = [concatenate(parts, name=f"{silo.name} + DAgger {iteration}")
                 for parts, silo in zip(aggregates, silos)]
        learner.retrain(grown, replace(config, epochs=settings.epochs_per_iteration, seed=config.seed + iteration))
        refit_measured_readout(learner.model, silos)
        scores = validation_drive()
        score = scores["val_drive_interventions_per_km"]
        frames = sum(r.frames for r in drives)
        driven = Rollouts(None, [log for r in drives for log in r.logs], 0.0).interventions_per_km
        entry = {"dagger_iteration": iteration, "beta": beta, "aggregate_frames": sum(g.n_frames for g in grown),
                 "rollout_frames": frames, "rollout_interventions_per_km": driven,
                 "rollout_seconds": sum(r.seconds for r in drives), **scores,
                 "seconds": time.perf_counter() - started}
        history.append(entry)
        if log:
            log(entry)
        # one line per iteration, as training prints one per model
        print(f"  {label}: DAgger iteration {iteration}: beta {beta:.3g}, {frames} frames rolled out "
              f"({driven:.2f} interventions/km), validation drive {score:.2f} interventions/km", flush=True)
        # ties (and no validation episodes: NaN) go to the later iteration, which has seen more of its own states
        if settings.select == "last" or not selection_key(scores) > best_key:
            best_key, best_iteration = selection_key(scores), iteration
            best_state = {k: v.detach().clone() for k, v in learner.model.state_dict().items()}
    learner.model.load_state_dict(best_state)
    return {"dagger_iterations": settings.iterations, "dagger_best_iteration": best_iteration,
            "dagger_history": history}


def collect(model: SteeringModel, world: WorldConfig, recording: DrivingRecording, settings: DaggerConfig,
            iteration: int, rng: np.random.Generator, name: str) -> Rollouts:
    """One iteration's rollouts of `model` in `recording`'s episodes (`settings.episodes_per_iteration` of them
    drawn from `rng`, 0: all), mixed with the expert by beta = beta_decay ** iteration; the visited frames
    (`Rollouts.recording`) labelled and weighted as the aggregate holds them."""
    episodes = recording.episode_ids().tolist()
    if 0 < settings.episodes_per_iteration < len(episodes):
        episodes = sorted(rng.choice(episodes, settings.episodes_per_iteration, replace=False).tolist())
    rollouts = roll_out(model, world, episodes, beta=settings.beta_decay ** iteration,
                        expert_noise_rad=settings.expert_noise_rad, start_offset_m=settings.start_offset_m,
                        start_heading_rad=settings.start_heading_rad, rng=rng, parallel=settings.parallel_episodes,
                        iteration=iteration, label=settings.label, name=name)
    if rollouts.recording is not None:
        rollouts.recording = weighted(rollouts.recording, settings.rollout_weight, settings.rollout_weight)
    return rollouts
