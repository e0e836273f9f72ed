"""The benchmarks' hygiene helpers (benchmarks/_common.py) and the latency a run's results.json records.

No timing is asserted: only that the numbers are there, have the right kinds and are plausible."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from ltfed.models import ModelConfig, build
from ltfed.models.backbones import BackboneConfig
from ltfed.models.lttd import LTTDConfig
from ltfed.run.pipeline import measure_latency_ms

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _common  # noqa: E402


def tiny_lttd():
    torch.manual_seed(0)
    return build(ModelConfig(name="lttd", history_len=3,
                             backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=16,
                                                     cnn_channels=[8, 8, 16, 16]),
                             fusion=LTTDConfig(hidden_dim=32, slices=4, joint_dim=32), head_hidden_dim=16))


def test_measure_latency_ms_reports_percentiles_threads_and_load():
    model = tiny_lttd().train()
    latency = measure_latency_ms(model, (16, 32), frames=12, warmup=2)
    assert {"p50_ms", "p90_ms", "mean_ms", "torch_threads", "cpu_count", "loadavg_before", "loadavg_after",
            "oversubscribed"} <= set(latency)
    assert 0 < latency["p50_ms"] <= latency["p90_ms"] and math.isfinite(latency["p90_ms"])
    assert latency["frames"] == 12 and latency["torch_threads"] == torch.get_num_threads()
    assert len(latency["loadavg_before"]) == 3 and isinstance(latency["oversubscribed"], bool)
    assert model.training  # the caller's mode is restored


def test_measure_latency_ms_times_one_thread_too_when_oversubscribed():
    before = torch.get_num_threads()
    cpus = measure_latency_ms(tiny_lttd(), (16, 32), frames=4, warmup=1)["cpu_count"]
    torch.set_num_threads(cpus + 1)  # more threads than CPUs: oversubscribed whatever the load
    try:
        latency = measure_latency_ms(tiny_lttd(), (16, 32), frames=4, warmup=1)
        assert torch.get_num_threads() == cpus + 1  # the caller's thread count is restored
    finally:
        torch.set_num_threads(before)
    assert latency["oversubscribed"] and latency["torch_threads"] == cpus + 1
    assert 0 < latency["single_thread"]["p50_ms"] <= latency["single_thread"]["p90_ms"]


def test_machine_load_warns_when_threads_exceed_the_cores():
    quiet = _common.machine_load(threads=1)
    assert quiet["cores"] >= 1 and quiet["torch_threads"] == torch.get_num_threads()
    crowded = _common.machine_load(threads=quiet["cores"] + 1)
    assert crowded["oversubscribed"] and "compute threads" in crowded["warning"]


def test_count_flops_and_the_fraction_of_the_peak():
    a, b = torch.randn(8, 16), torch.randn(16, 4)
    assert _common.count_flops(lambda: a @ b) == 2 * 8 * 16 * 4
    peaks = {"fp32_matmul_gflops": 100.0}
    fraction = _common.peak_fraction(50e9, 1.0, peaks)
    assert fraction["gflops"] == pytest.approx(50.0) and fraction["fraction_of_peak"] == pytest.approx(0.5)
    assert _common.fraction_text(fraction) == ("50.0 GFLOP/s = 50.0 % of the measured fp32 matmul peak "
                                               "(100.0 GFLOP/s)")


def test_matmul_peak_is_a_positive_rate():
    assert _common.matmul_peak_gflops(torch.device("cpu"), size=64, best_of=2) > 0


# --------------------------------------------------------------------------- the arguments (--reference-config)


def test_the_default_arguments_keep_the_default_model():
    args = _common.parse_args(_common.parser("t"), [])
    assert (args.backbone, args.height, args.width) == ("compact_cnn", 48, 96)
    assert args.history_lens == [_common.HISTORY_LEN] and args.reference is None and not args.frozen_backbone
    config = _common.model_config(args, 5)
    assert config.fusion == LTTDConfig() and not config.backbone.frozen
    assert _common.parse_args(_common.parser("t"), ["--history-len", "2,10"]).history_lens == [2, 10]


def test_the_reference_config_sets_the_authors_model_and_names_it():
    args = _common.parse_args(_common.parser("t"), ["--reference-config"])
    assert (args.backbone, args.height, args.width) == ("mobilenet_v2", 224, 224) and args.history_lens == [2, 10]
    config = _common.model_config(args, 10)
    fusion = config.fusion
    assert (fusion.hidden_dim, fusion.slices, fusion.joint_dim, fusion.glimpses) == (512, 32, 1024, 2)
    assert config.backbone.name == "mobilenet_v2" and config.backbone.frozen and config.history_len == 10
    assert config.backbone.mobilenet_width_mult == 1.0
    label = _common.config_label(args, 10)
    assert "reference config" in label and "h 512, R 32, d_z 1024, 2 glimpses" in label and label.endswith("10")
    assert _common.parse_args(_common.parser("t"), ["--reference-config", "--history-len", "2"]).history_lens == [2]


@pytest.mark.parametrize("argv", [["--reference-config", "--backbone", "vit"], ["--reference-config", "--height", "96"],
                                  ["--history-len", "two"], ["--history-len", "0"]])
def test_contradicting_or_malformed_arguments_are_refused(argv, capsys):
    with pytest.raises(SystemExit):
        _common.parse_args(_common.parser("t"), argv)
    assert "error:" in capsys.readouterr().err


def test_training_set_ups_and_the_ratios_of_those_run():
    import training_throughput as tt

    assert tt.parse_setups("b,a") == ["a", "b"] and tt.parse_setups(tt.REFERENCE_SETUPS) == ["a", "b"]
    with pytest.raises(SystemExit, match="--setups"):
        tt.parse_setups("a,d")
    results = {tt.SETUPS["a"]: {"samples_per_s": 40.0, "samples_per_s_at_p50_step": 50.0},
               tt.SETUPS["b"]: {"samples_per_s": 10.0, "samples_per_s_at_p50_step": 25.0}}
    assert tt.ratios_of(results) == {"(a)/(b) samples/s": 4.0, "(a)/(b) samples/s @p50 step": 2.0}


def test_compare_pairs_the_rates_and_durations_both_results_hold_and_says_faster_above_one():
    import compare

    before = {"runs": [{"samples_per_s": 100.0, "step_p50_ms": 20.0, "steps": 20, "config": "x"}],
              "round_s": 2.0, "only_before_ms": 1.0, "flag": True}
    now = {"runs": [{"samples_per_s": 150.0, "step_p50_ms": 10.0, "steps": 40, "config": "y"}],
           "round_s": 4.0, "only_now_per_s": 3.0, "flag": False}
    rows = {path: ratio for path, _, _, ratio in compare.speedups(before, now)}
    # a rate: now / before; a duration: before / now; counts, labels, booleans and one-sided keys: not compared
    assert rows == {"round_s": 0.5, "runs[0].samples_per_s": 1.5, "runs[0].step_p50_ms": 2.0}


@pytest.mark.parametrize("lag_embedding", ["before_activation", "after_activation"])
def test_the_flops_of_an_lttd_forward_are_counted_under_inference_mode(lag_embedding):
    """What streaming_latency.py counts: a forward over a full history in inference mode. torch's module tracker
    used to fail on a module called with a parameter as its input there (the lag terms of after_activation)."""
    torch.manual_seed(0)
    model = build(ModelConfig(backbone=BackboneConfig(image_height=16, image_width=32, embed_dim=16),
                              fusion=LTTDConfig(hidden_dim=32, slices=4, joint_dim=32,
                                                lag_embedding=lag_embedding))).eval()
    history = model.history_len
    images, steering = torch.rand(1, history + 1, 3, 16, 32), torch.zeros(1, history + 1)
    valid = torch.ones(1, history + 1, dtype=torch.bool)
    with torch.inference_mode():
        flops = _common.count_flops(lambda: model.forward_runs(images, steering, valid))
    assert flops > 0


def test_op_times_times_every_op_with_its_flops_and_bytes_and_views_move_nothing():
    timer = _common.OpTimes(torch.device("cpu"))
    a, b = torch.randn(64, 32), torch.randn(32, 16)
    with timer:
        c = a @ b
        c.t()
        torch.relu(c).add_(1.0)
    rows = {op: row for (op, _), row in timer.rows.items()}
    assert set(rows) == {"aten.mm", "aten.t", "aten.relu", "aten.add_"}
    assert rows["aten.mm"]["flops"] == 2 * 64 * 32 * 16
    assert rows["aten.mm"]["bytes"] == 4 * (64 * 32 + 32 * 16 + 64 * 16)
    assert rows["aten.t"]["bytes"] == 0 and rows["aten.relu"]["flops"] == 0
    assert rows["aten.add_"]["bytes"] == 2 * 4 * 64 * 16  # read and written in place
    assert all(row["calls"] == 1 and row["seconds"] > 0 for row in rows.values())
    # the floor: the FLOPs at the peak or the bytes at the bandwidth, whichever is longer
    row = {"flops": 2e9, "bytes": 1e9}
    assert _common.op_roofline_seconds(row, peak_gflops=100.0, bandwidth_gbs=10.0) == pytest.approx(0.1)
    assert _common.op_roofline_seconds(row, peak_gflops=10.0, bandwidth_gbs=100.0) == pytest.approx(0.2)
