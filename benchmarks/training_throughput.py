"""Training throughput (samples/s) of the LTTD model in three set-ups, one optimiser step at a time.

(a) head only on cached features: the backbone frozen, every frame's tokens precomputed once
    (that precomputation is timed separately); batches of 16 runs x 16 targets = 256 targets
    gathered from the cache with the same run/window layout, through the same `forward_runs`
    and `masked_mse` (the cached tokens stand in for the images, the encoder is a pass-through);
(b) end to end: `masked_mse(model, batch)` on RunBatches of 16 runs x 16 targets from
    `load_runs` (each frame of a run encoded once: 21 frames for 16 targets);
(c) naive end to end: runs with targets_per_run = 1, 256 of them per step, so every sample
    re-encodes its history_len + 1 frames (what the run layout saves).

`--setups a,b` picks set-ups (default all three). The process retains its heap as a run does
(`runtime.cpu_heap = retain`, which spares (b) tens of thousands of page faults a step; `--cpu-heap system`
measures glibc's default). To measure against an earlier release, run this script in that release's own
environment beside this one: `benchmarks/compare.sh REV training_throughput.py ARGS`.
`--history-len 2,10` measures one model per length;
`--reference-config` measures the authors' released configuration (a frozen MobileNetV2 at 224x224, h 512,
R 32, d_z 1024, 2 glimpses) at history 2 and 10, (a) and (b) by default: (c) then encodes 256 x
(history_len + 1) frames of 224x224 at once every step (at history 10, 2816 frames: 256 x 11 x 3 x 224 x 224
float32 = 1.7 GB of images per batch, the epoch's batches gathered before timing, and the backbone's
activations over all 2816 frames), so it runs only when `--setups` names it. The
backbone is frozen in every set-up of the reference configuration: (b) and (c) then run it forward on every
step (as the reference implementation does) and train the fusion alone.

Every step is zero_grad + loss + backward + gradient clipping (1.0) + RMSprop step, as in
`ltfed.train.loop.train_model`; batches are gathered before timing (data loading is not timed).
A sample is a real (non-padding) target position. samples/s is all samples over all timed
seconds; "@p50 step" is samples per step over the median step time (robust to load spikes).
The recording is seeded random frames (4 episodes x 200 frames): the cost does not depend on
what the frames show.

Hygiene: the load average, torch's threads and the cores are printed at the start and the end (with a
warning when the machine is oversubscribed); the FLOPs of one step (forward + backward on the first
batch, counted once by `torch.utils.flop_counter` before timing) over the p50 step time are printed as a
fraction of the fp32 matmul peak measured in this run at the same thread count.

    python benchmarks/training_throughput.py [--quick] [--threads N] [--setups a,b,c] [--history-len 2,10]
                                             [--reference-config] [--device cpu|cuda] [--json out.json]
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from _common import (build_lttd, config_label, count_flops, fraction_text, machine_info, machine_load, measure_peaks,
                     parse_args, parser, peak_fraction, percentile_ms, print_header, print_load, print_peaks,
                     print_table, random_frames, setup, time_steps, timed, write_json)
from ltfed.contract import frames_to_tensor
from ltfed.data.recording import DrivingRecording
from ltfed.data.windows import RunBatch, load_runs, run_indices, tile_runs
from ltfed.models.steering import SteeringModel
from ltfed.train.loop import TrainConfig, make_optimizer, masked_mse

N_EPISODES, FRAMES_PER_EPISODE = 4, 200
SAMPLES_PER_STEP = 256  # (a), (b): 16 runs x 16 targets; (c): 256 runs x 1 target
SETUPS = {"a": "(a) head, cached features", "b": "(b) end to end, runs 16x16", "c": "(c) naive, runs 256x1"}
REFERENCE_SETUPS = "a,b"


class PassThrough(nn.Module):
    """Stands in for the backbone when the 'images' are already its output tokens."""

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        return tokens, tokens[:, 0]


def make_recording(args) -> DrivingRecording:
    frames, steering = random_frames(N_EPISODES * FRAMES_PER_EPISODE, args.height, args.width, args.seed)
    episode = np.repeat(np.arange(N_EPISODES, dtype=np.int64), FRAMES_PER_EPISODE)
    return DrivingRecording(frames=frames, steering_rad=steering, episode=episode, name="benchmark")


def batch_runs(recording: DrivingRecording, targets_per_run: int, seed: int) -> list[np.ndarray]:
    """Run rows of one epoch in random order (as `sample_batches` tiles them), SAMPLES_PER_STEP targets a batch."""
    rng = np.random.default_rng(seed)
    runs = tile_runs(recording, targets_per_run=targets_per_run, rng=rng)
    runs = runs[rng.permutation(len(runs))]
    per_batch = SAMPLES_PER_STEP // targets_per_run
    return [runs[i:i + per_batch] for i in range(0, len(runs) - per_batch + 1, per_batch)]


def to_device(batch: RunBatch, device: torch.device) -> RunBatch:
    images = batch.images.to(device) if batch.images is not None else None
    return RunBatch(images, batch.steering_rad.to(device), batch.valid.to(device), batch.history_len)


def image_batches(recording: DrivingRecording, targets_per_run: int, seed: int, device: torch.device,
                  history_len: int) -> list[RunBatch]:
    return [to_device(load_runs(recording, runs, history_len=history_len, targets_per_run=targets_per_run), device)
            for runs in batch_runs(recording, targets_per_run, seed)]


def precompute_tokens(model: SteeringModel, recording: DrivingRecording, device: torch.device,
                      chunk: int = 256) -> Tensor:
    """Tokens (n_frames, n_tokens, d) of every frame, the frozen backbone run once over the recording."""
    model.eval()
    with torch.no_grad():
        parts = [model.encode(frames_to_tensor(recording.frames[i:i + chunk]).to(device))[0]
                 for i in range(0, recording.n_frames, chunk)]
    return torch.cat(parts)


def feature_batches(tokens: Tensor, recording: DrivingRecording, seed: int, device: torch.device,
                    history_len: int) -> list[RunBatch]:
    """RunBatches (16 runs x 16 targets) whose 'images' are the cached tokens (runs, 16 + history_len,
    n_tokens, d) of each run position."""
    batches = []
    for runs in batch_runs(recording, 16, seed):
        index, valid = run_indices(runs, history_len=history_len, targets_per_run=16)
        steering = np.where(valid, recording.steering_rad[np.where(valid, index, 0)], 0.0).astype(np.float32)
        valid_t = torch.from_numpy(valid).to(device)
        images = tokens[torch.from_numpy(np.where(valid, index, 0)).to(device)] * valid_t[..., None, None]
        batches.append(RunBatch(images, torch.from_numpy(steering).to(device), valid_t, history_len))
    return batches


def optimiser_step(model: SteeringModel, batches: list[RunBatch]) -> Callable[[int], None]:
    """Step i: zero_grad + `masked_mse` on `batches[i % len(batches)]` + backward + gradient clipping (1.0) +
    RMSprop, as in `ltfed.train.loop.train_model`, on the model's trainable parameters (the model in train mode)."""
    config = TrainConfig()
    model.train()
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(config, parameters)

    def step(i: int) -> None:
        loss = masked_mse(model, batches[i % len(batches)])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(parameters, config.grad_clip)
        optimizer.step()

    return step


def train_steps(model: SteeringModel, batches: list[RunBatch], *, warmup: int, steps: int,
                device: torch.device) -> dict:
    """Time `steps` optimiser steps (after `warmup`), cycling over `batches`."""
    step = optimiser_step(model, batches)
    # the first warm-up step, its FLOPs counted: forward + backward of the first batch (clipping and the
    # optimiser are element-wise work, which the counter does not count)
    flops = count_flops(lambda: step(0))
    seconds = time_steps(lambda i: step(i + 1), warmup=warmup - 1, iterations=steps, device=device)
    samples = sum(int(batches[i % len(batches)].target_valid.sum()) for i in range(warmup, warmup + steps))
    p50_ms = percentile_ms(seconds, 50)
    return {"samples_per_s": samples / sum(seconds), "samples_per_s_at_p50_step": samples / steps / (p50_ms / 1e3),
            "step_p50_ms": p50_ms, "flops_per_step": flops,
            "steps": steps, "samples": samples, "trainable_parameters": model.count_parameters(),
            "frames_encoded_per_sample": frames_per_sample(batches[0])}


def frames_per_sample(batch: RunBatch) -> float:
    """Backbone passes per real target of a batch (the images forward_runs encodes: valid positions)."""
    return float(batch.valid.sum() / batch.target_valid.sum())


def cached_features_setup(args, recording, device, history_len: int) -> tuple[SteeringModel, list[RunBatch], float]:
    """(a)'s model (the frozen backbone replaced by a pass-through), its batches of cached tokens, and the
    seconds the cache took to fill."""
    model = build_lttd(args, device, frozen=True, history_len=history_len)
    model.set_steering_statistics(float(recording.steering_rad.mean()), float(recording.steering_rad.std()))
    tokens, precompute_s = timed(lambda: precompute_tokens(model, recording, device), device)
    model.backbone = PassThrough()  # the head now reads cached tokens in place of images
    return model, feature_batches(tokens, recording, args.seed, device, history_len), precompute_s


def end_to_end_setup(args, recording, device, targets_per_run: int,
                     history_len: int) -> tuple[SteeringModel, list[RunBatch]]:
    """(b)'s (or with targets_per_run 1, (c)'s) model and its batches of images."""
    model = build_lttd(args, device, history_len=history_len)
    model.set_steering_statistics(float(recording.steering_rad.mean()), float(recording.steering_rad.std()))
    return model, image_batches(recording, targets_per_run, args.seed, device, history_len)


def head_on_cached_features(args, recording, device, warmup, steps, history_len: int) -> dict:
    model, batches, precompute_s = cached_features_setup(args, recording, device, history_len)
    result = train_steps(model, batches, warmup=warmup, steps=steps, device=device)
    result["frames_encoded_per_sample"] = 0.0  # the cache is filled once: precompute_s
    return {**result, "precompute_s": precompute_s, "precompute_frames": recording.n_frames}


def end_to_end(args, recording, device, warmup, steps, targets_per_run: int, history_len: int) -> dict:
    model, batches = end_to_end_setup(args, recording, device, targets_per_run, history_len)
    return train_steps(model, batches, warmup=warmup, steps=steps, device=device)


def parse_setups(text: str) -> list[str]:
    """"b,a" -> ["a", "b"] (keys of SETUPS, in SETUPS' order); SystemExit names an unknown one."""
    keys = {k.strip() for k in text.split(",") if k.strip()}
    if not keys or keys - set(SETUPS):
        raise SystemExit(f"--setups: comma-separated, of {list(SETUPS)}; got {text!r}")
    return [k for k in SETUPS if k in keys]


def ratios_of(results: dict) -> dict[str, float]:
    """(a)/(b) and (b)/(c) of both samples/s columns, for the pairs of set-ups that were run."""
    ratios = {}
    for key, label in (("samples_per_s", "samples/s"), ("samples_per_s_at_p50_step", "samples/s @p50 step")):
        for x, y in (("a", "b"), ("b", "c")):
            if SETUPS[x] in results and SETUPS[y] in results:
                ratios[f"({x})/({y}) {label}"] = results[SETUPS[x]][key] / results[SETUPS[y]][key]
    return ratios


def report(results: dict, ratios: dict, skipped: dict[str, str]) -> None:
    rows = [[name, r["samples_per_s"], r["samples_per_s_at_p50_step"], r["step_p50_ms"], r["steps"],
             r["frames_encoded_per_sample"], f"{r['trainable_parameters']:,}", r["flops_per_step"] / 1e9,
             f"{100 * r['at_p50_step']['fraction_of_peak']:.1f} %"] for name, r in results.items()]
    print_table(["set-up (256 samples/step)", "samples/s", "samples/s @p50 step", "step p50 ms", "steps",
                 "frames enc./sample", "trainable params", "GFLOP/step", "of fp32 peak @p50"], rows)
    for name, r in results.items():
        print(f"{name} at the p50 step: {fraction_text(r['at_p50_step'])}")
    a = results.get(SETUPS["a"])
    if a is not None:
        print(f"(a) precomputation: {a['precompute_frames']} frames encoded once in {a['precompute_s'] * 1e3:.1f} ms "
              f"({a['precompute_frames'] / a['precompute_s']:,.0f} frames/s), not included in (a)")
    for name, value in ratios.items():
        print(f"ratio {name}: {value:.2f}x")
    for name, why in skipped.items():
        print(f"{name}: {why}")


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--setups", default=None,
                   help=f"comma-separated, of {list(SETUPS)} (default a,b,c; with --reference-config "
                        f"{REFERENCE_SETUPS})")
    args = parse_args(p)
    setups = parse_setups(args.setups or (REFERENCE_SETUPS if args.reference else ",".join(SETUPS)))
    device = setup(args)
    warmup, steps = (1, 3) if args.quick else (3, 20)
    recording = make_recording(args)
    info = machine_info(args, device)
    info["setups"] = setups
    print_header("training throughput: LTTD model", info)
    peaks = measure_peaks(device, quick=args.quick)
    print_peaks(peaks)
    measured = []
    for history_len in args.history_lens:
        measure = {
            "a": lambda: head_on_cached_features(args, recording, device, warmup, 4 * steps, history_len),
            "b": lambda: end_to_end(args, recording, device, warmup, steps, 16, history_len),
            "c": lambda: end_to_end(args, recording, device, warmup, steps, 1, history_len),
        }
        measured.append({SETUPS[k]: measure[k]() for k in setups})
    runs = []
    for history_len, results in zip(args.history_lens, measured):
        label = config_label(args, history_len)
        print(f"\n{label}")
        skipped = {SETUPS[k]: "not run (pass --setups " + ",".join(parse_setups(",".join([*setups, k])))
                   + " to run it)" for k in SETUPS if k not in setups}
        for r in results.values():
            r["at_p50_step"] = peak_fraction(r["flops_per_step"], r["step_p50_ms"] / 1e3, peaks)
        ratios = ratios_of(results)
        report(results, ratios, skipped)
        runs.append({"config": label, "history_len": history_len, "results": results, "ratios": ratios,
                     "skipped": skipped})
    if len(runs) > 1:
        print("\ntraining samples/s (256 samples per optimiser step)")
        print_table(["configuration", "set-up", "samples/s", "samples/s @p50 step", "of fp32 peak @p50"],
                    [[r["config"], name, x["samples_per_s"], x["samples_per_s_at_p50_step"],
                      f"{100 * x['at_p50_step']['fraction_of_peak']:.1f} %"]
                     for r in runs for name, x in r["results"].items()])
    info["load_at_end"] = machine_load()
    print_load(info["load_at_end"], "at end")
    write_json(args.json, {"benchmark": "training_throughput", "machine": info, "peaks": peaks, "runs": runs})


if __name__ == "__main__":
    main()
