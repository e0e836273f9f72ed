"""benchmarks/gpu_suite.py: its plan, the commands, the merged JSON, the time limits and the refusal without a
GPU. The benchmarks themselves are not run: stand-in scripts (plain Python, no torch) take their place."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import gpu_suite  # noqa: E402

WRITES_JSON = """import json, sys
path = sys.argv[sys.argv.index("--json") + 1]
json.dump({"benchmark": "stand-in", "argv": sys.argv[1:]}, open(path, "w"))
print("measured")
"""


def script(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_plan_puts_every_device_benchmark_on_the_device_and_the_rest_on_the_cpu():
    cuda = gpu_suite.plan("cuda", quick=False)
    names = [job.name for job in cuda]
    assert names[:2] == ["streaming_latency_reference", "training_throughput_reference"]
    quick_names = {job.name for job in gpu_suite.plan("cuda", quick=True)}
    for compiled in ("deploy_latency_compile", "federated_rounds_compile"):  # minutes of compiling: not --quick
        assert compiled in names and compiled not in quick_names
    for job in cuda:
        argv = gpu_suite.command(job, "cuda", threads=None)
        assert argv[0] == f"benchmarks/{job.script}" and (ROOT / argv[0]).is_file()
        assert ("--device" in argv) == job.device_flag and (job.why_cpu is None) == job.device_flag
    reference = {job.name: job for job in cuda}["training_throughput_reference"]
    assert "a,b,c" in reference.args and "a,b" in {j.name: j for j in gpu_suite.plan("cpu", True)}[
        "training_throughput_reference"].args
    assert all("--quick" in job.args for job in gpu_suite.plan("cpu", quick=True))


def test_the_ratios_against_the_path_before_and_the_cpu_plan_of_the_reference_configuration():
    for device in ("cuda", "cpu"):
        jobs = {job.name: job for job in gpu_suite.plan(device, quick=False)}
        # the round engines measure the library's other options (glibc's heap, whole-tensor optimisers) in the
        # suite's own run; training throughput against an earlier release goes through benchmarks/compare.sh
        assert {n for n, j in jobs.items() if "--compare-before" in j.args} == {
            "federated_rounds", "federated_rounds_paper_head"}
        assert "--joint-dim" in jobs["federated_rounds_paper_head"].args
        reference = [j for n, j in jobs.items() if n.endswith("_reference")]
        # on the CPU the reference configuration's full runs would take ~15 minutes each: --quick there only
        assert all(("--quick" in j.args) == (device == "cpu") for j in reference)


def test_threads_are_passed_only_to_scripts_that_take_them_and_never_twice():
    jobs = {job.name: job for job in gpu_suite.plan("cuda", quick=False)}
    assert gpu_suite.command(jobs["decode_cache"], "cuda", threads=1)[-1] == "--quick"
    assert gpu_suite.command(jobs["federated_rounds"], "cuda", threads=1)[-2:] == ["--threads", "1"]
    assert gpu_suite.command(jobs["deploy_latency"], "cuda", threads=1).count("--threads") == 1


def test_run_job_records_the_result_a_failure_and_a_timeout(tmp_path):
    ok = gpu_suite.run_job([str(script(tmp_path, "ok.py", WRITES_JSON)), "--x"], tmp_path / "ok.json",
                           tmp_path / "ok.log", limit_s=30)
    assert ok["status"] == "ok" and ok["returncode"] == 0 and ok["result"]["argv"][0] == "--x"
    assert ok["output_tail"] == "measured" and ok["command"].startswith("python ")
    failed = gpu_suite.run_job([str(script(tmp_path, "bad.py", "raise SystemExit('no')"))], tmp_path / "bad.json",
                               tmp_path / "bad.log", limit_s=30)
    assert failed["status"] == "failed" and failed["returncode"] == 1 and "no" in failed["output_tail"]
    silent = gpu_suite.run_job([str(script(tmp_path, "silent.py", "pass"))], tmp_path / "s.json",
                               tmp_path / "s.log", limit_s=30)
    assert silent["status"] == "failed" and "no JSON" in silent["why"]
    slow = gpu_suite.run_job([str(script(tmp_path, "slow.py", "import time; time.sleep(60)"))],
                             tmp_path / "slow.json", tmp_path / "slow.log", limit_s=0.5)
    assert slow["status"] == "timed out" and slow["returncode"] is None and slow["wall_s"] < 30


def test_main_merges_every_record_into_one_json(tmp_path, monkeypatch):
    measured = script(tmp_path, "measured.py", WRITES_JSON)
    jobs = [gpu_suite.Job("fake_device", str(measured), ("--quick",), 30),
            gpu_suite.Job("fake_cpu", str(measured), (), 30, device_flag=False, why_cpu="takes no --device")]
    monkeypatch.setattr(gpu_suite, "plan", lambda device, quick: jobs)
    out = tmp_path / "suite.json"
    assert gpu_suite.main(["--device", "cpu", "--out", str(out), "--cpu-only", "skip"]) == 0
    merged = json.loads(out.read_text())
    assert merged["suite"] == "gpu_suite" and merged["torch"] == torch.__version__ and merged["gpu"] is None
    assert merged["started_at"] <= merged["finished_at"] and merged["statuses"] == {"ok": 1, "skipped": 1}
    device = merged["benchmarks"]["fake_device"]
    assert device["result"]["argv"] == ["--quick", "--device", "cpu", "--json", device["result"]["argv"][-1]]
    assert device["device"] == "cpu" and (tmp_path / "suite_logs" / "fake_device.log").is_file()
    assert "--cpu-only skip" in merged["benchmarks"]["fake_cpu"]["why"]
    assert merged["suite_command"] == f"benchmarks/gpu_suite.py --device cpu --out {out} --cpu-only skip"
    assert device["limit_s"] == 30 and merged["limit_scale"] == 1.0
    assert gpu_suite.main(["--device", "cpu", "--out", str(out), "--cpu-only", "skip", "--limit-scale", "2.5"]) == 0
    assert json.loads(out.read_text())["benchmarks"]["fake_device"]["limit_s"] == 75
    # a budget too short for any benchmark: every one is skipped, and says why
    assert gpu_suite.main(["--device", "cpu", "--out", str(out), "--budget-s", "1"]) == 0
    assert {r["status"] for r in json.loads(out.read_text())["benchmarks"].values()} == {"skipped"}


def test_a_failed_benchmark_makes_the_exit_status_2(tmp_path, monkeypatch):
    jobs = [gpu_suite.Job("bad", str(script(tmp_path, "bad.py", "raise SystemExit(3)")), (), 30)]
    monkeypatch.setattr(gpu_suite, "plan", lambda device, quick: jobs)
    assert gpu_suite.main(["--device", "cpu", "--out", str(tmp_path / "s.json")]) == 2
    assert json.loads((tmp_path / "s.json").read_text())["benchmarks"]["bad"]["returncode"] == 3


def test_unknown_job_names_and_a_limit_scale_not_above_0_are_refused(capsys):
    with pytest.raises(SystemExit):
        gpu_suite.arguments(["--only", "streaming_latency,nope"])
    assert "'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        gpu_suite.arguments(["--limit-scale", "0"])
    assert "--limit-scale must be > 0" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present: nothing to refuse")
@pytest.mark.parametrize("entry", ["gpu_suite.py", "gpu_suite.sh"])
def test_device_cuda_without_a_gpu_fails_in_one_line(tmp_path, entry):
    prefix = [sys.executable] if entry.endswith(".py") else ["bash"]
    run = subprocess.run([*prefix, str(ROOT / "benchmarks" / entry), "--out", str(tmp_path / "s.json")],
                         capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHON": sys.executable})
    assert run.returncode == 1 and run.stdout == ""
    assert len(run.stderr.strip().splitlines()) == 1 and "no CUDA device" in run.stderr
    assert not (tmp_path / "s.json").exists()
