"""Per-frame inference latency of the LTTD model at batch 1 (history_len 5 by default): streaming vs recompute.

* streaming: `StreamingPredictor.step(frame, previous_steering_rad=...)`, one backbone pass per
  new frame (the previous frames' pooled features come from its ring buffer);
* recompute: what the paper's reference implementation does, re-encoding all history_len + 1
  frames at every step: `model.forward_runs(images (1, 6, 3, H, W), steering (1, 6), valid (1, 6))`
  (at history_len 5).

`--history-len 2,10` measures one model per length; `--reference-config` measures the authors' released
configuration (frozen MobileNetV2 at 224x224, h 512, R 32, d_z 1024, 2 glimpses) at history 2 and 10.

Both modes start from the same uint8 frames (the float conversion is inside each timed step)
and are timed interleaved, frame by frame, so machine noise hits both alike. The first
history_len + warm-up frames are not timed. Both modes must predict the same steering for the
same frames; the largest difference is printed as a correctness check (it is not asserted).
The whole loop runs in eval mode under `torch.inference_mode()`, at `--threads` torch threads: the
way `ltfed.run.pipeline.measure_latency_ms` measures the latency a run's results.json records.

Hygiene: the load average, torch's threads and the cores are printed at the start and the end (with a
warning when the machine is oversubscribed); the FLOPs of one step of each mode (counted once by
`torch.utils.flop_counter`, outside the timed loop) over its p50 time are printed as a fraction of the
fp32 matmul peak measured in this run at the same thread count.

    python benchmarks/streaming_latency.py [--quick] [--threads N] [--backbone vit] [--history-len 2,10]
                                           [--reference-config] [--device cpu|cuda] [--json out.json]
"""

from __future__ import annotations

import numpy as np
import torch

from _common import (build_lttd, config_label, count_flops, fraction_text, machine_info, machine_load, measure_peaks,
                     parse_args, parser, peak_fraction, percentile_ms, print_header, print_load, print_peaks,
                     print_table, random_frames, setup, timed, write_json)
from ltfed.contract import frames_to_tensor
from ltfed.deploy.streaming import StreamingPredictor
from ltfed.models.steering import SteeringModel


def recompute_step(model: SteeringModel, frames, steering: torch.Tensor, valid: torch.Tensor, t: int) -> float:
    """The reference implementation's step: encode frames t - history_len .. t, predict frame t."""
    hist = model.history_len
    window = frames_to_tensor(frames[t - hist:t + 1])[None]  # (1, history_len + 1, 3, H, W)
    with torch.no_grad():
        prediction = model.forward_runs(window, steering[:, t - hist:t + 1], valid)
    return float(prediction[0, 0])


def run_both(model: SteeringModel, frames_np: np.ndarray, steering_np: np.ndarray, device: torch.device,
             warmup: int) -> dict[str, list[float]]:
    """Feed every frame to both modes in turn; per-frame seconds and predictions of the timed frames."""
    with torch.inference_mode():
        return _run_both(model, frames_np, steering_np, device, warmup)


def _run_both(model: SteeringModel, frames_np: np.ndarray, steering_np: np.ndarray, device: torch.device,
              warmup: int) -> dict[str, list[float]]:
    model.eval()
    predictor = StreamingPredictor(model)
    # on CUDA the frames sit on the device already (no host-to-device copy is timed)
    frames = frames_np if device.type == "cpu" else torch.from_numpy(frames_np).to(device)
    steering = torch.from_numpy(steering_np)[None].to(device)
    valid = torch.ones(1, model.history_len + 1, dtype=torch.bool, device=device)
    out = {"streaming_s": [], "recompute_s": [], "streaming_pred": [], "recompute_pred": []}
    for t in range(len(frames_np)):
        previous = float(steering_np[t - 1]) if t > 0 else None
        s_pred, s_sec = timed(lambda: predictor.step(frames[t], previous_steering_rad=previous), device)
        if t < model.history_len:  # the ring buffer is not full yet: nothing to compare
            continue
        r_pred, r_sec = timed(lambda: recompute_step(model, frames, steering, valid, t), device)
        if t >= model.history_len + warmup:
            for key, value in (("streaming_s", s_sec), ("recompute_s", r_sec),
                               ("streaming_pred", s_pred), ("recompute_pred", r_pred)):
                out[key].append(value)
    return out


def step_flops(model: SteeringModel, frames_np: np.ndarray, steering_np: np.ndarray,
               device: torch.device) -> dict[str, int]:
    """FLOPs of one step of each mode at a full history, counted once on a predictor of its own."""
    model.eval()
    predictor = StreamingPredictor(model)
    frames = frames_np if device.type == "cpu" else torch.from_numpy(frames_np).to(device)
    steering = torch.from_numpy(steering_np)[None].to(device)
    valid = torch.ones(1, model.history_len + 1, dtype=torch.bool, device=device)
    with torch.inference_mode():
        for t in range(model.history_len):
            predictor.step(frames[t], previous_steering_rad=float(steering_np[t - 1]) if t else None)
        t = model.history_len
        return {"streaming": count_flops(lambda: predictor.step(frames[t], float(steering_np[t - 1]))),
                "recompute": count_flops(lambda: recompute_step(model, frames, steering, valid, t))}


def summarise(measured: dict[str, list[float]]) -> dict:
    modes = {}
    for mode in ("streaming", "recompute"):
        seconds = measured[f"{mode}_s"]
        modes[mode] = {"p50_ms": percentile_ms(seconds, 50), "p90_ms": percentile_ms(seconds, 90),
                       "mean_ms": float(np.mean(seconds) * 1e3), "frames": len(seconds)}
    ratios = {f"recompute/streaming {q}": modes["recompute"][f"{q}_ms"] / modes["streaming"][f"{q}_ms"]
              for q in ("p50", "p90")}
    difference = np.abs(np.asarray(measured["streaming_pred"]) - np.asarray(measured["recompute_pred"]))
    return {"modes": modes, "ratios": ratios, "max_abs_prediction_difference_rad": float(difference.max()),
            "prediction_std_rad": float(np.std(measured["streaming_pred"]))}  # a constant model would pass trivially


def add_peak_fractions(summary: dict, flops: dict[str, int], peaks: dict) -> None:
    """Each mode's FLOPs per step and its GFLOP/s at the p50 step against the fp32 matmul peak."""
    for mode, m in summary["modes"].items():
        m["flops_per_step"] = flops[mode]
        m["at_p50"] = peak_fraction(flops[mode], m["p50_ms"] / 1e3, peaks)


def report(summary: dict, parameters: dict) -> None:
    rows = [[mode, m["p50_ms"], m["p90_ms"], m["mean_ms"], m["frames"], m["flops_per_step"] / 1e9,
             f"{100 * m['at_p50']['fraction_of_peak']:.1f} %"] for mode, m in summary["modes"].items()]
    print_table(["mode (batch 1)", "p50 ms", "p90 ms", "mean ms", "frames", "GFLOP/step", "of fp32 peak @p50"],
                rows)
    for mode, m in summary["modes"].items():
        print(f"{mode} at p50: {fraction_text(m['at_p50'])}")
    for name, value in summary["ratios"].items():
        print(f"ratio {name}: {value:.2f}x")
    frames = summary["modes"]["streaming"]["frames"]
    print(f"same prediction check: max |streaming - recompute| = {summary['max_abs_prediction_difference_rad']:.2e} "
          f"rad over {frames} frames (predictions vary with std {summary['prediction_std_rad']:.2e} rad)")
    print("parameters: " + ", ".join(f"{k}={v:,.1f}" if isinstance(v, float) else f"{k}={v:,}"
                                      for k, v in parameters.items()))


def measure(args, model: SteeringModel, device: torch.device, peaks: dict, warmup: int, timed_frames: int) -> dict:
    """One configuration: the FLOPs of a step, both modes timed, and their fractions of the peak."""
    hist = model.history_len
    frames, steering = random_frames(hist + warmup + timed_frames, args.height, args.width, args.seed)
    flops = step_flops(model, frames, steering, device)
    summary = summarise(run_both(model, frames, steering, device, warmup))
    add_peak_fractions(summary, flops, peaks)
    return summary


def main() -> None:
    args = parse_args(parser(__doc__.splitlines()[0]))
    device = setup(args)
    warmup, timed_frames = (10, 60) if args.quick else (30, 400)
    info = machine_info(args, device)
    print_header("streaming latency: LTTD model, batch 1", info)
    peaks = measure_peaks(device, quick=args.quick)
    print_peaks(peaks)
    runs = []
    for history_len in args.history_lens:
        label = config_label(args, history_len)
        print(f"\n{label}")
        model = build_lttd(args, device, history_len=history_len)
        with torch.no_grad():  # an untrained LTTD is its highway alone (output layer zero): give the fusion a voice
            torch.nn.init.normal_(model.output[-1].weight, std=0.1)
        summary = measure(args, model, device, peaks, warmup, timed_frames)
        parameters = model.parameter_report()
        report(summary, parameters)
        runs.append({"config": label, "history_len": history_len, **summary, "parameters": parameters})
        del model
    if len(runs) > 1:
        print("\nper frame, batch 1 (ms)")
        print_table(["configuration", "streaming p50", "streaming p90", "recompute p50", "recompute p90",
                     "of fp32 peak @p50 (streaming)"],
                    [[r["config"], r["modes"]["streaming"]["p50_ms"], r["modes"]["streaming"]["p90_ms"],
                      r["modes"]["recompute"]["p50_ms"], r["modes"]["recompute"]["p90_ms"],
                      f"{100 * r['modes']['streaming']['at_p50']['fraction_of_peak']:.1f} %"] for r in runs])
    info["load_at_end"] = machine_load()
    print_load(info["load_at_end"], "at end")
    write_json(args.json, {"benchmark": "streaming_latency", "machine": info, "peaks": peaks, "runs": runs})


if __name__ == "__main__":
    main()
