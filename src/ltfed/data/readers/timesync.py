"""Time synchronisation of a camera stream with a steering stream, each at its own rate and clock ticks.

A recording from a robot holds the camera's frames and the steering on separate topics (or a video and a
log), each message with its own timestamp. `synchronise` gives every frame the steering at the frame's
time, by `nearest` (the steering message closest in time) or `linear` (interpolated between the messages
just before and just after the frame), within a tolerance: a frame without steering that close (a gap in
the steering topic, a frame before the first steering message) is dropped and counted, never given a stale
value. `stream_stats` describes one stream (rate, jitter, gaps) and `SyncReport` the pairing (drops, the
offset between the topics), which `ltfed data inspect` prints.

Units (`steering_angle_rad`): a steering topic in other units than the front-wheel angle in radians is
converted by a named formula with the vehicle's parameters (`data.reader.steering_ratio`, `wheelbase_m`):

    rad                 the front-wheel angle itself
    deg                 degrees of the front-wheel angle:        delta = value * pi / 180
    steering_wheel_rad  the steering-wheel angle:                delta = value / steering_ratio
    steering_wheel_deg  the steering-wheel angle in degrees:     delta = value * pi / 180 / steering_ratio
    curvature           path curvature kappa (1/m), bicycle:     delta = atan(wheelbase_m * kappa)
    yaw_rate            yaw rate omega (rad/s) at speed v (m/s): delta = atan(wheelbase_m * omega / v)

A yaw rate says nothing about the steering when the car stands: below `min_speed_mps` the frame has no
steering and is dropped (counted with the frames outside the tolerance).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

SYNC_METHODS = ("nearest", "linear")
STEERING_UNITS = ("rad", "deg", "steering_wheel_rad", "steering_wheel_deg", "curvature", "yaw_rate")


@dataclass(frozen=True)
class StreamStats:
    """One stream's timing: messages, rate (Hz, of the median interval), jitter (std of the intervals that are
    not gaps, ms), gaps (intervals longer than `gap_factor` x the median interval) and the longest interval (ms)."""

    name: str
    messages: int
    rate_hz: float
    jitter_ms: float
    gaps: int
    longest_gap_ms: float

    def line(self) -> str:
        gaps = f", {self.gaps} gap(s), longest {self.longest_gap_ms:.0f} ms" if self.gaps else ", no gaps"
        return f"{self.name}: {self.messages} messages at {self.rate_hz:.2f} Hz, jitter {self.jitter_ms:.2f} ms{gaps}"


def stream_stats(name: str, times_ns: np.ndarray, gap_factor: float) -> StreamStats:
    """`StreamStats` of increasing timestamps (ns)."""
    times = np.asarray(times_ns, dtype=np.int64)
    if len(times) < 2:
        return StreamStats(name, len(times), 0.0, 0.0, 0, 0.0)
    steps = np.diff(times).astype(np.float64) / 1e6
    median = float(np.median(steps))
    long = steps > gap_factor * median
    return StreamStats(name, len(times), 1e3 / median if median > 0 else 0.0, float(np.std(steps[~long])),
                       int(long.sum()), float(steps.max()))


@dataclass(frozen=True)
class SyncReport:
    """How a camera stream was paired with its steering: the method and tolerance, the frames kept and dropped
    (outside the tolerance, or without a defined steering such as a yaw rate at standstill), the signed median
    offset from each frame to its nearest steering message and the offset between the streams' first
    messages (ms; positive: the steering comes later)."""

    method: str
    tolerance_ms: float
    frames: int
    kept: int
    dropped: int
    median_offset_ms: float
    start_offset_ms: float

    def line(self) -> str:
        return (f"synchronised by {self.method} within {self.tolerance_ms:g} ms: {self.kept} of {self.frames} frames "
                f"kept, {self.dropped} dropped; nearest steering {self.median_offset_ms:+.1f} ms from a frame "
                f"(median), steering starts {self.start_offset_ms:+.0f} ms after the camera")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def synchronise(frame_ns: np.ndarray, steer_ns: np.ndarray, steer_values: np.ndarray, *, method: str,
                tolerance_ns: int) -> tuple[np.ndarray, np.ndarray, SyncReport]:
    """(steering per frame (n,) float64, NaN where dropped; kept (n,) bool; the report).

    frame_ns (n,) and steer_ns (m,) increasing int64 nanoseconds on one clock; steer_values (m,) float (NaN where a
    message has no defined steering: such a message counts as absent). nearest: the closest message within
    tolerance_ns; linear: the messages just before and just after the frame, both within tolerance_ns, the value
    interpolated between them (a frame at a message's time takes its value; nothing is extrapolated)."""
    frames = np.asarray(frame_ns, dtype=np.int64)
    defined = np.isfinite(np.asarray(steer_values, dtype=np.float64))
    times = np.asarray(steer_ns, dtype=np.int64)[defined]
    values = np.asarray(steer_values, dtype=np.float64)[defined]
    out = np.full(len(frames), np.nan)
    if len(times) and len(frames):
        after = np.searchsorted(times, frames, side="left")  # first message at or after the frame
        before = after - 1
        has_after, has_before = after < len(times), before >= 0
        t_after = np.where(has_after, times[np.minimum(after, len(times) - 1)], np.iinfo(np.int64).max)
        t_before = np.where(has_before, times[np.maximum(before, 0)], np.iinfo(np.int64).min)
        d_after = np.where(has_after, t_after - frames, np.iinfo(np.int64).max).astype(np.float64)
        d_before = np.where(has_before, frames - t_before, np.iinfo(np.int64).max).astype(np.float64)
        if method == "nearest":
            use_after = d_after <= d_before
            index = np.where(use_after, after, before)
            distance = np.minimum(d_after, d_before)
            ok = distance <= tolerance_ns
            out[ok] = values[index[ok]]
        elif method == "linear":
            exact = has_after & (d_after == 0)
            ok = exact | (has_after & has_before & (d_after <= tolerance_ns) & (d_before <= tolerance_ns))
            both = ok & ~exact
            a, b = before[both], after[both]
            weight = (frames[both] - times[a]) / (times[b] - times[a])
            out[both] = values[a] + weight * (values[b] - values[a])
            out[exact] = values[after[exact]]
        else:
            raise ValueError(f"synchronise: method {method!r} is not one of {list(SYNC_METHODS)}")
    kept = np.isfinite(out)
    offsets = _nearest_offsets_ms(frames, times)
    start = (times[0] - frames[0]) / 1e6 if len(times) and len(frames) else math.nan
    report = SyncReport(method, tolerance_ns / 1e6, len(frames), int(kept.sum()), int((~kept).sum()),
                        float(np.median(offsets)) if len(offsets) else math.nan, float(start))
    return out, kept, report


def _nearest_offsets_ms(frames: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Signed (nearest message time - frame time) in ms for every frame."""
    if not len(times) or not len(frames):
        return np.zeros(0)
    after = np.clip(np.searchsorted(times, frames), 0, len(times) - 1)
    before = np.clip(after - 1, 0, len(times) - 1)
    candidates = np.stack([times[before] - frames, times[after] - frames])
    pick = np.abs(candidates).argmin(axis=0)
    return candidates[pick, np.arange(len(frames))] / 1e6


def steering_angle_rad(values: np.ndarray, unit: str, *, steering_ratio: float, wheelbase_m: float,
                       speed_mps: np.ndarray | None = None, min_speed_mps: float = 0.5) -> np.ndarray:
    """Front-wheel angles (rad) of steering values in `unit` (module docstring); NaN where a yaw rate comes at
    |speed| below min_speed_mps."""
    values = np.asarray(values, dtype=np.float64)
    if unit == "rad":
        return values
    if unit == "deg":
        return np.radians(values)
    if unit == "steering_wheel_rad":
        return values / steering_ratio
    if unit == "steering_wheel_deg":
        return np.radians(values) / steering_ratio
    if unit == "curvature":
        return np.arctan(wheelbase_m * values)
    if unit == "yaw_rate":
        if speed_mps is None:
            raise ValueError("steering_angle_rad: a yaw rate needs the speed")
        speed = np.asarray(speed_mps, dtype=np.float64)
        moving = np.abs(speed) >= min_speed_mps
        return np.where(moving, np.arctan(wheelbase_m * values / np.where(moving, speed, 1.0)), np.nan)
    raise ValueError(f"steering_angle_rad: unit {unit!r} is not one of {list(STEERING_UNITS)}")
