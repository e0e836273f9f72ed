"""Latency of one streaming step at batch 1 on the vehicle's runtimes: PyTorch eager (fp32, and bf16 autocast
where the CPU has AMX), torch.compile, onnxruntime fp32 and INT8, at 1 and 2 threads, for the demo model,
the paper-size model and LTTD on MobileNetV2 / ViT backbones at the paper's 224x224 input.

Every runtime runs the same step (`ltfed.deploy.step.StreamingStep`: the new uint8 frame and the state in, the
angle and the next state out; through `StreamingPredictor`, or as the exported graph through
`OnnxStreamingPredictor`), on the same seeded frames with the measured previous angle, one block of frames per
runtime (PyTorch eager first and again last: the two show the machine's drift); warm-up frames
are not timed. The ratio of each runtime to PyTorch eager at the same thread count is measured in the same
run. The INT8 graph is calibrated on the benchmark's own random frames: its latency is representative, its
accuracy is not (the README reports the INT8 RMSE change from `ltfed export --int8` on the demo's real
frames). The models are untrained (seeded): latency does not depend on the weights.

Hygiene: the load average, torch's threads and the cores are printed at the start and the end (with a warning
when the machine is oversubscribed); for each configuration the FLOPs of one step (counted once by
`torch.utils.flop_counter` on the eager step, outside the timed frames) over each runtime's p50 are printed as
a fraction of the matmul peak measured in this run at the same thread count (fp32; bf16 for the bf16 row; the
INT8 row is set against the fp32 peak, its own was not measured). `--quick` runs the demo and paper-size
configurations at 2 threads without torch.compile (well under a minute).

    python benchmarks/deploy_latency.py [--quick] [--configs demo,paper,mobilenet_v2_224,vit_224]
                                        [--threads 1,2] [--no-compile] [--device cpu|cuda] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from _common import (HISTORY_LEN, bf16_is_fast, count_flops, fraction_text, machine_load, measure_peaks,
                     peak_fraction, percentile_ms, print_load, print_peaks, print_table, random_frames, synchronize,
                     write_json)
from ltfed.devices import compiler_works
from ltfed.models import ModelConfig, build
from ltfed.models.backbones import BackboneConfig
from ltfed.models.lttd import LTTDConfig

PAPER_FUSION = LTTDConfig()  # h = 256, R = 32, d_z = 1024 (the library default)
CONFIGS: dict[str, tuple[str, ModelConfig]] = {
    "demo": ("LTTD, demo size (compact CNN 48x96, h 128, d_z 256)",
             ModelConfig(name="lttd", history_len=HISTORY_LEN,
                         backbone=BackboneConfig(image_height=48, image_width=96),
                         fusion=replace(PAPER_FUSION, hidden_dim=128, joint_dim=256))),
    "paper": ("LTTD, paper-size fusion (compact CNN 48x96, h 256, d_z 1024)",
              ModelConfig(name="lttd", history_len=HISTORY_LEN,
                          backbone=BackboneConfig(image_height=48, image_width=96), fusion=PAPER_FUSION)),
    "mobilenet_v2_224": ("LTTD on MobileNetV2 (width 1.0) at 224x224, paper-size fusion",
                         ModelConfig(name="lttd", history_len=HISTORY_LEN,
                                     backbone=BackboneConfig(name="mobilenet_v2", image_height=224, image_width=224,
                                                             mobilenet_width_mult=1.0),
                                     fusion=PAPER_FUSION)),
    "vit_224": ("LTTD on a ViT (patch 16, depth 4, width 128) at 224x224, paper-size fusion",
                ModelConfig(name="lttd", history_len=HISTORY_LEN,
                            backbone=BackboneConfig(name="vit", image_height=224, image_width=224, vit_patch_size=16),
                            fusion=PAPER_FUSION)),
}


def build_runtimes(model_config: ModelConfig, args, threads: int, device: torch.device, folder: Path,
                   frames: np.ndarray, steering: np.ndarray) -> tuple[dict, dict]:
    """{runtime name: a predictor with reset() and step(frame, previous_steering_rad)}, and {runtime: setup
    seconds or why it is missing}."""
    from ltfed.deploy.streaming import StreamingPredictor

    torch.manual_seed(args.seed)
    model = build(model_config).eval()
    model.set_steering_statistics(0.01, 0.1)
    with torch.no_grad():  # an untrained LTTD is its highway alone (output layer zero): give the fusion a voice
        torch.nn.init.normal_(model.output[-1].weight, std=0.1)
    model = model.to(device)
    runtimes, notes = {"torch eager": StreamingPredictor(model)}, {}
    if bf16_is_fast(device):
        runtimes["torch eager bf16"] = StreamingPredictor(model, precision="bf16")
    else:
        notes["torch eager bf16"] = "skipped: no fast bf16 on this device (AMX / a bf16 GPU)"
    if args.quick:
        notes["torch.compile"] = "skipped: --quick"
    elif not args.no_compile and compiler_works(device.type) is not None:  # else StreamingPredictor runs eagerly
        notes["torch.compile"] = f"unavailable: {compiler_works(device.type)}"
    elif not args.no_compile:
        start = time.perf_counter()
        try:
            compiled = StreamingPredictor(model, compiled=True)
            compiled.step(frames[0])  # compiles here, not in the timed frames
            runtimes["torch.compile"] = compiled
            notes["torch.compile"] = f"compiled in {time.perf_counter() - start:.0f} s"
        except Exception as error:  # no C++ compiler, an unsupported op: report and go on
            notes["torch.compile"] = f"unavailable: {type(error).__name__}: {str(error).splitlines()[0][:100]}"
    try:
        from ltfed.deploy.export import export_onnx
        from ltfed.deploy.quantize import calibration_feeds, quantize_int8
        from ltfed.deploy.runtime import OnnxStreamingPredictor

        fp32 = folder / "model.onnx"
        if not fp32.is_file():
            export_onnx(model.cpu(), model_config, fp32)
            model.to(device)
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.type == "cuda" else \
            ["CPUExecutionProvider"]
        runtimes["onnxruntime fp32"] = OnnxStreamingPredictor(fp32, threads=threads, providers=providers)
        int8 = folder / "model.int8.onnx"
        if not int8.is_file():
            quantize_int8(fp32, int8, calibration_feeds(fp32, frames_recording(frames, steering), episodes=1))
        runtimes["onnxruntime int8"] = OnnxStreamingPredictor(int8, threads=threads)
    except Exception as error:  # the deploy extra is missing, or an export failed
        notes["onnxruntime"] = f"unavailable: {type(error).__name__}: {str(error).splitlines()[0][:100]}"
    return runtimes, notes


def step_flops(predictor, frames: np.ndarray, steering: np.ndarray) -> int:
    """FLOPs of one streaming step at a full history (the ring buffer filled first; the predictor is reset)."""
    predictor.reset()
    with torch.inference_mode():
        for t in range(HISTORY_LEN):
            predictor.step(frames[t], previous_steering_rad=float(steering[t - 1]) if t else None)
        flops = count_flops(lambda: predictor.step(frames[HISTORY_LEN], float(steering[HISTORY_LEN - 1])))
    predictor.reset()
    return flops


def frames_recording(frames: np.ndarray, steering: np.ndarray):
    """The benchmark's frames as one episode (what INT8 calibration reads)."""
    from ltfed.data.recording import DrivingRecording

    return DrivingRecording(frames=frames, steering_rad=steering, episode=np.zeros(len(frames), np.int64))


def time_runtimes(runtimes: dict, frames: np.ndarray, steering: np.ndarray, warmup: int,
                  device: torch.device) -> dict[str, dict]:
    """Each runtime drives all frames in its own block (eager first and again last, as a drift check):
    interleaving them frame by frame let the thread pools of one (onnxruntime's spinning workers, torch's
    OpenMP) steal the cores of the next, which doubled eager's latency at 2 threads."""
    order = [*runtimes, "torch eager"]
    seconds, predictions = {}, {}
    for position, name in enumerate(order):
        label = name if position < len(runtimes) else "torch eager (again)"
        runtime = runtimes[name]
        seconds[label], predictions[label] = [], []
        runtime.reset()
        for t in range(len(frames)):
            previous = float(steering[t - 1]) if t else None
            synchronize(device)
            start = time.perf_counter()
            angle = runtime.step(frames[t], previous_steering_rad=previous)
            synchronize(device)
            if t >= warmup:
                seconds[label].append(time.perf_counter() - start)
                predictions[label].append(angle)
    reference = np.asarray(predictions["torch eager"])
    return {name: {"p50_ms": percentile_ms(s, 50), "p90_ms": percentile_ms(s, 90), "frames": len(s),
                   "max_abs_difference_vs_eager_rad": float(np.abs(np.asarray(predictions[name]) - reference).max())}
            for name, s in seconds.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="fewer frames, no torch.compile; 2 threads, demo,paper unless --threads/--configs say")
    p.add_argument("--configs", default=None, help=f"comma-separated, of {list(CONFIGS)} (default: all)")
    p.add_argument("--threads", default=None, help="comma-separated thread counts (default 1,2; --quick 2)")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile (it takes a minute per model)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    configs = (args.configs or ("demo,paper" if args.quick else ",".join(CONFIGS))).split(",")
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        raise SystemExit(f"--configs: unknown {unknown[0]!r}; valid: {list(CONFIGS)}")
    threads_list = [int(t) for t in (args.threads or ("2" if args.quick else "1,2")).split(",")]
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available; run with --device cpu")
    device = torch.device(args.device)
    warmup, timed_frames = (5, 40) if args.quick else (20, 200)
    warnings.filterwarnings("ignore")
    info = {"torch": torch.__version__, "cpu_count": os.cpu_count(), "device": str(device),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "frames_timed": timed_frames, "warmup": warmup}
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    print("deploy latency: one streaming step, batch 1, history_len 5")
    print("  " + ", ".join(f"{k}={v}" for k, v in info.items()))
    torch.set_num_threads(threads_list[0])
    load = {"at_start": machine_load(max(threads_list))}
    print_load(load["at_start"])
    info["load"], peaks_by_threads = load, {}
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        for key in configs:
            title, model_config = CONFIGS[key]
            height, width = model_config.backbone.image_height, model_config.backbone.image_width
            frames, steering = random_frames(warmup + timed_frames, height, width, args.seed)
            folder = Path(scratch) / key
            folder.mkdir()
            for threads in threads_list:
                torch.set_num_threads(threads)
                if threads not in peaks_by_threads:
                    peaks_by_threads[threads] = measure_peaks(device, quick=args.quick)
                    print_peaks(peaks_by_threads[threads])
                peaks = peaks_by_threads[threads]
                runtimes, notes = build_runtimes(model_config, args, threads, device, folder, frames, steering)
                flops = step_flops(runtimes["torch eager"], frames, steering)
                measured = time_runtimes(runtimes, frames, steering, warmup, device)
                eager = measured["torch eager"]
                for name, m in measured.items():
                    m["at_p50"] = peak_fraction(flops, m["p50_ms"] / 1e3, peaks, "bf16" if "bf16" in name else "fp32")
                print(f"\n{title}, {threads} thread(s), {flops / 1e9:.4f} GFLOP per step"
                      + "".join(f"; {k}: {v}" for k, v in notes.items()))
                rows = [[name, m["p50_ms"], m["p90_ms"], eager["p50_ms"] / m["p50_ms"],
                         f"{m['max_abs_difference_vs_eager_rad']:.1e}",
                         f"{100 * m['at_p50']['fraction_of_peak']:.1f} % ({m['at_p50']['peak_dtype']})"]
                        for name, m in measured.items()]
                print_table(["runtime", "p50 ms", "p90 ms", "speed-up vs eager (p50)", "max |angle - eager| rad",
                             "of matmul peak @p50"], rows)
                print(f"torch eager at p50: {fraction_text(eager['at_p50'])}")
                results.append({"config": key, "title": title, "threads": threads, "notes": notes,
                                "flops_per_step": flops, "runtimes": measured})
    load["at_end"] = machine_load(max(threads_list))
    print_load(load["at_end"], "at end")
    write_json(args.json, {"benchmark": "deploy_latency", "machine": info, "peaks": peaks_by_threads,
                           "results": results})


if __name__ == "__main__":
    main()
