"""One silo's share of the recipe: its batch and learning rate (`silo_train_config`), the rounds a
data budget buys (`rounds_for_epochs`), its endless batches (`BatchStream`, `silo_stream`) and the
three numbers it shares for the federation's steering statistics (`steering_moments`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import RunBatch, tile_runs
from ltfed.federated.config import FederationConfig
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import TrainConfig, epoch_runs, sample_batches

def silo_train_config(train: TrainConfig, fed: FederationConfig, n_silos: int) -> TrainConfig:
    """The optimisation each silo runs: `train` (the centralised recipe) with the silo's batch and lr.

    A silo holds about 1/n_silos of the data, so the centralised batch would leave it a handful
    of steps per epoch: by default a silo's batch is ceil(train.runs_per_batch / n_silos) runs,
    and the silos' batches of one step together are about the centralised batch.
    Why the lr grows as the batch shrinks (`lr_scaling = "auto"`, RMSprop and Adam): an adaptive
    optimiser divides each coordinate by the root mean square of its gradient, which for a small,
    noisy batch is mostly noise, so the signal in a silo's normalised step shrinks like sqrt(batch).
    Averaging the silos (FedAvg, or gossip once it has mixed) cancels their noise but keeps that
    shrunken signal; scaling the lr by sqrt(train batch / silo batch) makes the silos' average move
    like the centralised model (docs/federated.md "Federated learning" measures the rule and the warmup that keeps
    the silos from drifting apart early). Plain SGD's step is linear in the gradient, so averaging
    already restores the signal: no scaling.
    """
    runs = fed.silo_runs_per_batch or math.ceil(train.runs_per_batch / n_silos)
    lr = train.lr
    if fed.lr_scaling == "auto" and train.optimizer in ("rmsprop", "adam"):
        lr = train.lr * math.sqrt(train.runs_per_batch / runs)
    return dataclasses.replace(train, runs_per_batch=runs, lr=lr)


def rounds_for_epochs(train: TrainConfig, silos: list[DrivingRecording], local_steps: int) -> int:
    """Rounds in which the silos together see their data `train.epochs` times: the same data
    budget as `train.epochs` of centralised training. `train` is the silos' (`silo_train_config`);
    every silo takes the same number of steps, so a small silo sees its own data more often.
    """
    runs_per_epoch = sum(len(tile_runs(silo, targets_per_run=train.targets_per_run)) for silo in silos)
    steps = math.ceil(train.epochs * runs_per_epoch / (len(silos) * train.runs_per_batch))
    return max(1, math.ceil(steps / local_steps))


class BatchStream:
    """Endless RunBatches of exactly `config.runs_per_batch` runs over a silo's recording.

    Epoch after epoch (each epoch: every training target once, in random order: every frame, or
    those of the recording's target mask, `ltfed.data.windows.TARGET_MASK`); a batch may span
    two epochs, so every silo's batches have the same shape and can be stacked. Its whole state
    (the rng and the runs not yet served) can be saved and restored, so a resumed run draws
    exactly the batches an uninterrupted one would.
    """

    def __init__(self, recording: DrivingRecording, config: TrainConfig, history_len: int,
                 rng: np.random.Generator, with_images: bool, features: np.ndarray | None = None) -> None:
        self.recording, self.config, self.history_len = recording, config, history_len
        self.rng, self.with_images, self.features = rng, with_images, features
        self.pending = np.zeros((0, 3), dtype=np.int64)

    def __iter__(self) -> "BatchStream":
        return self

    def __next__(self) -> RunBatch:
        size = self.config.runs_per_batch
        while len(self.pending) < size:
            self.pending = np.concatenate([self.pending, epoch_runs(self.recording, self.config, self.rng)])
        chunk, self.pending = self.pending[:size], self.pending[size:]
        return next(sample_batches(self.recording, chunk, self.config, self.history_len, self.rng,
                                   with_images=self.with_images, features=self.features))

    def state(self) -> tuple[dict, np.ndarray]:
        """(the rng's JSON-able state, the pending runs (n, 3))."""
        return self.rng.bit_generator.state, self.pending.copy()

    def load_state(self, rng_state: dict, pending: np.ndarray) -> None:
        self.rng.bit_generator.state = rng_state
        self.pending = np.asarray(pending, dtype=np.int64).reshape(-1, 3)


def steering_moments(silo: DrivingRecording) -> tuple[float, float, float]:
    """(count, sum, sum of squares) of one silo's steering, float64: all a silo shares for the statistics."""
    return (float(silo.n_frames), float(np.sum(silo.steering_rad, dtype=np.float64)),
            float(np.sum(np.square(silo.steering_rad, dtype=np.float64))))


def statistics_from_moments(count: float, total: float, squares: float) -> tuple[float, float]:
    """Mean and std from the silos' summed `steering_moments`."""
    mean = total / count
    return mean, float(np.sqrt(max(squares / count - mean**2, 0.0)))


def federation_steering_statistics(silos: list[DrivingRecording]) -> tuple[float, float]:
    """Mean and std of steering over all silos from each silo's count, sum and sum of squares.

    Every silo's model must standardise steering the same way or averaging them is meaningless;
    these three numbers per silo are all that is shared (no frames, no labels).
    """
    moments = [steering_moments(s) for s in silos]
    return statistics_from_moments(*(sum(m[k] for m in moments) for k in range(3)))


def silo_stream(recording: DrivingRecording, train: TrainConfig, template: SteeringModel, seed: int, silo: int,
                features: np.ndarray | None = None) -> BatchStream:
    """Silo `silo`'s endless batches, drawn with its own rng `default_rng([seed, silo])`: the same
    batches whichever transport (this simulator or one torch.distributed rank per silo) runs it."""
    return BatchStream(recording, train, template.history_len, np.random.default_rng([seed, silo]),
                       template.uses_images, features)

