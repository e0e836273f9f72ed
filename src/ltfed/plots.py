"""PNG plots of a run: training curves and predicted versus true steering on a test episode."""

from __future__ import annotations

from pathlib import Path

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ltfed.data.recording import DrivingRecording
from ltfed.io import atomic_path, read_jsonl


def subplots(*grid: int, **options: Any) -> tuple[Figure, Any]:
    """(figure, axes) like `pyplot.subplots`, on a bare `Figure`: no pyplot state and no GUI backend, so
    plotting never depends on (or changes) the caller's matplotlib backend."""
    figure = Figure(figsize=options.pop("figsize", None))
    return figure, figure.subplots(*grid, **options)


def save_png(figure: Figure, path: str | Path, *, dpi: int = 110) -> None:
    """Write `figure` as a PNG atomically (a temp file, then a rename)."""
    with atomic_path(Path(path)) as tmp:
        figure.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")


def plot_training_curves(metrics_path: Path, out: Path) -> None:
    """Train loss and validation RMSE per epoch, one line per model, from metrics.jsonl."""
    records = read_jsonl(metrics_path)
    fig, (ax_loss, ax_val) = subplots(1, 2, figsize=(10, 3.5))
    for model in dict.fromkeys(r["model"] for r in records):
        rows = [r for r in records if r["model"] == model and r.get("epoch", 0) > 0 and "round" not in r]
        if not rows:
            continue
        epochs = [r["epoch"] for r in rows]
        ax_loss.plot(epochs, [r["train_loss"] for r in rows], marker="o", label=model)
        ax_val.plot(epochs, [r["val_rmse"] for r in rows], marker="o", label=model)
    ax_loss.set(xlabel="epoch", ylabel="train MSE (standardised)", title="training loss")
    ax_val.set(xlabel="epoch", ylabel="validation RMSE (rad)", title="validation RMSE")
    for ax in (ax_loss, ax_val):
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend()
    save_png(fig, out)


def plot_test_episode(test: DrivingRecording, predictions: dict[str, np.ndarray], out: Path,
                      episode_rank: int = 0) -> None:
    """True steering and each model's prediction over one test episode."""
    a, b = test.episode_bounds()[episode_rank]
    fig, ax = subplots(figsize=(10, 3.5))
    t = np.arange(b - a)
    ax.plot(t, test.steering_rad[a:b], color="black", linewidth=2, label="true")
    for name, pred in predictions.items():
        ax.plot(t, pred[a:b], linewidth=1, label=name)
    ax.set(xlabel="frame", ylabel="steering (rad, + = left)",
           title=f"test episode {int(test.episode[a])}: predicted vs true steering")
    ax.grid(alpha=0.3)
    ax.legend(ncol=4)
    save_png(fig, out)


def plot_federated_curves(metrics_path: Path, out: Path) -> bool:
    """Global-model test RMSE against simulated wall-clock (cycle time x rounds); False if no rounds logged."""
    records = read_jsonl(metrics_path)
    rounds = [r for r in records if "round" in r and "test_rmse" in r]
    if not rounds:
        return False
    fig, (ax_time, ax_cons) = subplots(1, 2, figsize=(10, 3.5))
    for model in dict.fromkeys(r["model"] for r in rounds):
        rows = [r for r in rounds if r["model"] == model]
        ax_time.plot([r["simulated_ms"] / 1e3 for r in rows], [r["test_rmse"] for r in rows], marker="o", label=model)
        ax_cons.semilogy([r["round"] for r in rows], [max(r["consensus_distance"], 1e-12) for r in rows],
                         marker="o", label=model)
    ax_time.set(xlabel="simulated wall-clock (s)", ylabel="test RMSE (rad)", title="global model")
    ax_cons.set(xlabel="round", ylabel="consensus distance", title="silo disagreement")
    for ax in (ax_time, ax_cons):
        ax.grid(alpha=0.3)
        ax.legend()
    save_png(fig, out)
    return True


def plot_lateral_offsets(drives: dict[str, tuple[list[float], list[float], list[float]]], limit_m: float,
                         out: Path, title: str = "") -> None:
    """Lateral offset from the lane centre against distance, one line per driver.

    drives: name -> (distance_m, lateral_offset_m, interventions_at_m); limit_m: the departure threshold."""
    fig, ax = subplots(figsize=(10, 3.5))
    for name, (distance, offset, departures) in drives.items():
        line, = ax.plot(distance, offset, label=name, lw=1.2 if name != "recorded driver" else 2.0,
                        color="k" if name == "recorded driver" else None)
        if departures:
            ax.plot(departures, [0.0] * len(departures), "x", color=line.get_color(), ms=8)
    for bound in (-limit_m, limit_m):
        ax.axhline(bound, color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("distance along the road (m)")
    ax.set_ylabel("lateral offset (m, + left)")
    ax.set_title(title or "closed-loop drive: lateral offset from the lane centre (x: intervention)")
    ax.legend(fontsize=8, ncol=4)
    save_png(fig, out)
