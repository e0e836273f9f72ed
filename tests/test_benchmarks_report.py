"""benchmarks/report.py: a suite's JSON becomes the README's table: each baseline beside ltfed's number, the
ratio of the two as measured, the fractions of the peak, and a row for every benchmark that did not run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import report  # noqa: E402


def fraction(value: float, dtype: str = "fp32") -> dict:
    return {"gflops": 100 * value, "peak_gflops": 100.0, "fraction_of_peak": value, "peak_dtype": dtype}


STREAMING = {"runs": [{"config": "LTTD, history_len 5", "modes": {
    "recompute": {"p50_ms": 3.0, "p90_ms": 3.5, "at_p50": fraction(0.04)},
    "streaming": {"p50_ms": 2.0, "p90_ms": 2.4, "at_p50": fraction(0.02)}}}]}


def setup_result(samples: float, peak: float) -> dict:
    return {"samples_per_s_at_p50_step": samples, "samples_per_s": samples, "at_p50_step": fraction(peak)}


TRAINING = {"runs": [{"config": "LTTD", "results": {
    "(a) head, cached features": setup_result(1500.0, 0.10),
    "(b) end to end, runs 16x16": setup_result(750.0, 0.05),
    "(c) naive, runs 256x1": setup_result(250.0, 0.05),
    "(a) head, cached features [the path before]": setup_result(500.0, 0.03)}}]}
FEDERATED = {"config": {"hidden_dim": 256, "joint_dim": 1024},
             "engines": [{"silos": 79, "loop_s": 2.0, "batched_s": 0.5, "loop_at_peak": fraction(0.1),
                          "batched_at_peak": fraction(0.4)}],
             "before": [{"silos": 79, "batched_before_s": 1.0, "loop_before_s": 2.5, "batched_speedup": 2.0,
                         "loop_before_over_batched_now": 5.0}],
             "scaling": [{"silos": 10, "batched_s": 0.2, "peak_rss_mb": 1024}, {"silos": 100, "batched_s": 1.0,
                                                                                 "peak_rss_mb": 4096}],
             "mixing": [{"silos": 79, "loop_s": 0.2, "matmul_s": 0.05},  # a result before `mix_s` existed
                        {"silos": 79, "method": "neighbours", "loop_s": 0.2, "matmul_s": 0.05, "mix_s": 0.0125}]}
DEPLOY = {"results": [{"title": "demo model", "threads": 2, "runtimes": {
    "torch eager": {"p50_ms": 2.0, "at_p50": fraction(0.01)},
    "torch eager bf16": {"p50_ms": 8.0, "at_p50": fraction(0.05, "bf16")},
    "onnxruntime fp32": {"p50_ms": 0.25, "at_p50": fraction(0.08)},
    "torch eager (again)": {"p50_ms": 2.1, "at_p50": fraction(0.01)}}}]}
DECODE = {"first_fps": 1000.0, "cached_fps": 25000.0, "ratio": 25.0}


def suite(**benchmarks: dict) -> dict:
    return {"device": "cpu", "cpu": "a test CPU", "cpu_count": 2, "torch": "2.13.0", "load_at_start": [0.1],
            "load_at_end": [0.2], "wall_s": 10.0, "suite_command": "benchmarks/gpu_suite.py --device cpu",
            "benchmarks": benchmarks}


def ok(script: str, result: dict) -> dict:
    return {"command": f"python benchmarks/{script} --json x.json", "status": "ok", "result": result}


def test_every_benchmark_gives_rows_whose_ratio_is_the_baseline_over_ltfed():
    rows = report.rows_of(suite(s=ok("streaming_latency.py", STREAMING), t=ok("training_throughput.py", TRAINING),
                                f=ok("federated_rounds.py", FEDERATED), d=ok("deploy_latency.py", DEPLOY),
                                c=ok("decode_cache.py", DECODE)))
    by_name = {}
    for row in rows:
        by_name.setdefault(row[0], []).append(row)
    assert by_name["s"][0][4] == "1.50×" and by_name["s"][0][5] == "4.0 % / 2.0 %"
    # training: (c) -> (b), (b) -> (a), the path before -> now; (b)'s path before was not run: no row
    assert [r[4] for r in by_name["t"]] == ["3.00×", "2.00×", "3.00×"]
    assert "now against the path before" in by_name["t"][2][1]
    federated = by_name["f"]
    assert federated[0][4] == "4.00×" and federated[0][5] == "10.0 % / 40.0 %"
    assert federated[1][4].startswith("2.00×") and "5.00×" in federated[1][4]
    assert federated[2][4] == "2.00×"  # per silo-round: 20 ms at 10 silos, 10 ms at 100
    assert federated[3][4] == "4.00×" and federated[3][5] == report.NOT_FLOP_BOUND
    # now: `mix` against the matmul (the path before), and against the loop
    assert federated[4][4] == "4.00× (loop / mix 16.00×)" and "`mix` (neighbours): 12.5" in federated[4][3]
    assert "compiled" not in federated[0][1]  # a result without runtime.compile ran eagerly
    compiled = report.rows_of(suite(c=ok("federated_rounds.py", {**FEDERATED, "config": {
        **FEDERATED["config"], "compile": "on"}})))
    assert all("both engines compiled (runtime.compile = on)" in row[1] for row in compiled[:4])
    # deploy: the fastest runtime other than eager sets the ratio; a bf16 fraction says so; eager (again) is
    # the machine's drift, not a runtime
    (deploy,) = by_name["d"]
    assert deploy[4] == "8.00× (onnxruntime fp32)" and "(again)" not in deploy[3] and "bf16" in deploy[3]
    assert by_name["c"][0][4] == "25.00×"


def test_a_benchmark_that_did_not_run_is_a_row_that_says_why():
    rows = report.rows_of(suite(x={"command": "python benchmarks/decode_cache.py", "status": "timed out",
                                   "why": "killed after its limit of 90 s"},
                                y={"script": "decode_cache.py", "status": "skipped", "why": "out of budget"}))
    assert [r[1] for r in rows] == ["timed out: killed after its limit of 90 s", "skipped: out of budget"]


def test_markdown_names_the_machine_the_command_and_each_benchmarks_peak():
    text = report.markdown(suite(c=ok("decode_cache.py", DECODE)))
    lines = text.splitlines()
    assert "a test CPU" in lines[0] and "`benchmarks/gpu_suite.py --device cpu`" in lines[0]
    assert lines[2].startswith("| benchmark | measure |") and len(lines) == 5  # decode_cache measures no peak
    with_peaks = report.markdown(suite(s=ok("streaming_latency.py", {**STREAMING, "peaks": {
        "fp32_matmul_gflops": 180.4}}), d=ok("deploy_latency.py", {**DEPLOY, "peaks": {"2": {
            "fp32_matmul_gflops": 170.0}}}))).splitlines()
    assert with_peaks[1] == "The fp32 matmul peak each benchmark measured (GFLOP/s): s 180; d 170 (2 threads)."
    assert with_peaks[3].startswith("| benchmark |")
    assert all(line.count(" | ") == len(report.HEADER) - 1 for line in lines[2:] if not line.startswith("|---"))


def test_a_result_missing_a_field_or_an_unknown_script_is_refused_by_name(tmp_path):
    with pytest.raises(SystemExit, match="'d'.*decode_cache.py.*'cached_fps'"):
        report.rows_of(suite(d=ok("decode_cache.py", {"first_fps": 1.0, "ratio": 1.0})))
    with pytest.raises(SystemExit, match="'z'.*'nothing.py'"):
        report.rows_of(suite(z=ok("nothing.py", {})))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"not": "a suite"}))
    with pytest.raises(SystemExit, match="not a suite JSON"):
        report.main([str(bad)])
    with pytest.raises(SystemExit, match="no such file"):
        report.main([str(tmp_path / "missing.json")])


def test_main_writes_the_table_atomically(tmp_path):
    source = tmp_path / "suite.json"
    source.write_text(json.dumps(suite(c=ok("decode_cache.py", DECODE))))
    out = tmp_path / "table.md"
    assert report.main([str(source), "--out", str(out)]) == 0
    assert out.read_text() == report.markdown(json.loads(source.read_text()))


@pytest.mark.parametrize("value, text", [(0.2791, "0.279"), (2.171, "2.17"), (75.04, "75.0"), (1471.2, "1,471")])
def test_numbers_keep_three_significant_figures(value, text):
    assert report.number(value) == text
