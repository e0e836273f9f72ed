"""DFL on torch.distributed: the transport's plain functions, a 4-process run equal to the in-process
simulator (also with silos absent), a hung rank that makes the others fail within the timeout instead of
hanging, and with `drop_silent` a killed or lagging rank that the others drop and go on without."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from dist_worker import ROUNDS, inputs
from safetensors.torch import load_file

from ltfed.errors import ConfigError
from ltfed.federated.algorithms import mix, mix_one, stack_states
from ltfed.federated.distributed import (connect, gossip_bytes, is_loopback, load_buffer, neighbours, saved_rounds,
                                         silo_buffer)
from ltfed.federated.config import FederationConfig, TransportConfig
from ltfed.federated.rounds import Mixing
from ltfed.federated.simulator import run_federation
from ltfed.federated.state import read_federation_state

WORKER = Path(__file__).with_name("dist_worker.py")


# --------------------------------------------------------------------------- plain functions


def test_a_silo_buffer_round_trips_its_whole_state_dict(model_factory):
    state = model_factory("lttd").state_dict()
    flat, spec = silo_buffer(state)
    floating = [v for v in state.values() if v.is_floating_point()]
    assert flat.shape == (sum(v.numel() for v in floating),) and flat.dtype == torch.float32
    back = load_buffer(flat, spec)
    assert list(back) == list(state)
    for name, value in state.items():
        assert back[name].dtype == value.dtype and torch.equal(back[name], value), name
    assert any(not v.is_floating_point() for v in state.values())  # BatchNorm counters: carried, not sent


def test_neighbours_follow_the_sparsity_of_A():
    ring = inputs(4, transport="simulator")[4]  # the overlay code's ring on synthetic:4
    for silo in range(4):
        sources, targets = neighbours(ring, silo)
        assert len(sources) == len(targets) == 1 and silo not in sources + targets
        assert ring[silo, sources[0]] == 0.5 and ring[targets[0], silo] == 0.5
    A = torch.tensor([[0.5, 0.25, 0.25], [0.0, 1.0, 0.0], [0.5, 0.0, 0.5]])
    assert neighbours(A, 0) == ([1, 2], [2]) and neighbours(A, 1) == ([], [0]) and neighbours(A, 2) == ([0], [0])
    assert gossip_bytes(A, 1, numel=10) == 40 and gossip_bytes(A, 0, numel=10) == 40


def test_mixing_from_received_buffers_equals_mix_on_the_stacked_state(model_factory):
    states = [model_factory("lttd", seed=s).state_dict() for s in range(3)]
    A = torch.tensor([[0.5, 0.25, 0.25], [0.0, 1.0, 0.0], [1 / 3, 1 / 3, 1 / 3]], dtype=torch.float64)
    expected = mix(stack_states(states), A)
    for i in range(3):
        sources, _ = neighbours(A, i)
        buffers = {j: silo_buffer(states[j])[0] for j in [i, *sources]}
        spec = silo_buffer(states[i])[1]
        mixed = load_buffer(mix_one(buffers, A[i]), spec)
        for name, value in mixed.items():
            torch.testing.assert_close(value, expected[name][i], rtol=1e-6, atol=1e-7, msg=name)
    with pytest.raises(ValueError, match=r"\[1, 2\]"):
        mix_one({0: silo_buffer(states[0])[0]}, A[0])


def test_launching_without_torchrun_is_one_clear_error(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    fed = FederationConfig(scenario="dfl", transport=TransportConfig(kind="distributed"))
    with pytest.raises(ConfigError, match="torchrun"):
        connect(fed.transport, 4)


def test_a_process_count_unlike_the_topology_is_one_clear_error(monkeypatch):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "1")
    with pytest.raises(ConfigError, match="3 processes .* 4 silos"):
        connect(TransportConfig(kind="distributed"), 4)


@pytest.mark.parametrize("address, loopback", [("127.0.0.1", True), ("127.8.0.1", True), ("::1", True),
                                               ("[::1]", True), ("localhost", True), ("10.0.0.1", False),
                                               ("192.168.1.5", False), ("node0.example.org", False)])
def test_only_loopback_addresses_count_as_loopback(address, loopback):
    assert is_loopback(address) is loopback


def test_a_rendezvous_beyond_loopback_needs_the_private_network_flag(monkeypatch):
    for name, value in {"RANK": "0", "WORLD_SIZE": "3", "MASTER_ADDR": "10.0.0.1", "MASTER_PORT": "1"}.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ConfigError, match="MASTER_ADDR=10.0.0.1 is not a loopback .*private_network = true"):
        connect(TransportConfig(kind="distributed"), 3)
    with pytest.raises(ConfigError, match="3 processes .* 4 silos"):  # past the address check
        connect(TransportConfig(kind="distributed", private_network=True), 4)


def test_ltfed_train_with_the_distributed_transport_outside_torchrun_says_how_to_launch(monkeypatch, capsys, tmp_path):
    from ltfed.cli import main

    for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    assert main(["train", "--scenario", "dfl", "--transport", "distributed", "--topology", "synthetic:4",
                 "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "torchrun" in err and len(err.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())  # nothing written


def test_the_distributed_transport_runs_dfl_only():
    with pytest.raises(ConfigError, match="transport"):
        FederationConfig(scenario="sfl", transport=TransportConfig(kind="distributed"))


# --------------------------------------------------------------------------- real processes


def _kill_all(out: Path, *procs: subprocess.Popen) -> None:
    """SIGKILL every process this test started: the launchers and every rank that wrote its pid."""
    pids = [p.pid for p in procs if p.poll() is None]
    pids += [int(f.read_text()) for f in out.glob("pid*") if f.read_text().strip()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for p in procs:
        p.wait(timeout=10)


def _env() -> dict[str, str]:
    tests = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}


def test_four_torchrun_ranks_on_a_ring_end_with_the_simulators_silo_parameters(tmp_path):
    out = tmp_path / "ranks"
    out.mkdir()
    launcher = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                                 "4", str(WORKER), str(out)], env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = launcher.communicate(timeout=90)
    finally:
        _kill_all(out, launcher)
    assert launcher.returncode == 0, output[-3000:]

    template, silos, fed, train, A = inputs(4, transport="simulator")
    state_path = tmp_path / "simulator.safetensors"
    global_model = run_federation(template, silos, None, fed, train, mixing=Mixing(matrix=A), progress=False,
                                  state_path=state_path)
    stacked = {k.removeprefix("model/"): v for k, v in read_federation_state(state_path)[1].items()
               if k.startswith("model/")}
    for rank in range(4):
        mine = load_file(str(out / f"rank{rank}.safetensors"))
        assert mine.keys() == stacked.keys()
        for name, value in mine.items():
            torch.testing.assert_close(value, stacked[name][rank], rtol=1e-6, atol=1e-7, msg=f"silo {rank}: {name}")
    averaged = load_file(str(out / "global.safetensors"))
    for name, value in global_model.state_dict().items():
        torch.testing.assert_close(averaged[name], value, rtol=1e-5, atol=1e-6, msg=name)
    log = json.loads((out / "log.json").read_text())
    assert [e["round"] for e in log] == list(range(1, ROUNDS + 1))
    numel = silo_buffer(template.state_dict())[0].numel()
    assert all(e["bytes_sent"] == 4 * numel for e in log)  # a ring: one float32 buffer per silo per round


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(out: Path, n: int, *worker_args: str) -> tuple[int, str]:
    """`torchrun --standalone --nproc-per-node n dist_worker.py out ...` -> (exit code, its output)."""
    out.mkdir(parents=True, exist_ok=True)
    launcher = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                                 str(n), str(WORKER), str(out), *worker_args], env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = launcher.communicate(timeout=120)
    finally:
        _kill_all(out, launcher)
    return launcher.returncode, output


def test_best_validation_selection_on_torch_distributed_keeps_the_simulators_round_and_model(tmp_path):
    """3 ranks, 4 rounds, each evaluated: rank 0 scores the validation episodes as the simulator does, and both
    return the global model of the same round, which is not the last."""
    from dist_worker import validation_silo

    from ltfed.federated.rounds import BestRound

    code, output = _torchrun(tmp_path / "ranks", 3, "--rounds", "4", "--validate")
    assert code == 0, output[-3000:]
    template, silos, fed, train, A = inputs(3, transport="simulator", rounds=4)
    selection = BestRound()
    global_model = run_federation(template, silos, None, fed, train, mixing=Mixing(matrix=A), progress=False,
                                  validation=validation_silo(), selection=selection)
    selected = json.loads((tmp_path / "ranks" / "selected.json").read_text())
    assert selected["round"] == selection.round < 4  # a round before the last: the selection chose
    assert selected["score"] == pytest.approx(selection.val_rmse, rel=1e-5)
    averaged = load_file(str(tmp_path / "ranks" / "global.safetensors"))
    for name, value in global_model.state_dict().items():
        torch.testing.assert_close(averaged[name], value, rtol=1e-5, atol=1e-6, msg=name)
    log = json.loads((tmp_path / "ranks" / "log.json").read_text())
    assert all("val_score" in entry for entry in log)  # every round scored on rank 0


@pytest.mark.slow
def test_kill_9_of_a_rank_then_resume_ends_bit_identical_to_an_uninterrupted_run(tmp_path):
    """3 ranks, 4 rounds, states every 2: rank 1 SIGKILLs itself after logging round 3; the relaunch with
    --resume restores round 2 on every rank and ends with exactly the uninterrupted run's parameters."""
    run = ("--rounds", "4", "--checkpoint-every", "2", "--timeout", "10")
    code, output = _torchrun(tmp_path / "reference", 3, *run, "--state", str(tmp_path / "reference-state"))
    assert code == 0, output[-3000:]
    state = tmp_path / "state"
    code, output = _torchrun(tmp_path / "killed", 3, *run, "--state", str(state), "--kill-rank", "1",
                             "--kill-after-round", "3")
    assert code != 0
    assert {saved_rounds(state, "lttd", rank)[-1] for rank in range(3)} == {2}  # nobody got past round 3
    code, output = _torchrun(tmp_path / "resumed", 3, *run, "--state", str(state), "--resume")
    assert code == 0, output[-3000:]
    for rank in range(3):
        reference = load_file(str(tmp_path / "reference" / f"rank{rank}.safetensors"))
        resumed = load_file(str(tmp_path / "resumed" / f"rank{rank}.safetensors"))
        assert reference.keys() == resumed.keys()
        for name in reference:
            assert torch.equal(reference[name], resumed[name]), f"rank {rank}: {name}"
    assert [e["round"] for e in json.loads((tmp_path / "resumed" / "log.json").read_text())] == [3, 4]
    assert saved_rounds(state, "lttd", 0) == [2, 4]  # the newest two are kept


def test_ranks_reading_different_data_all_stop_with_one_line_before_training(tmp_path):
    out = tmp_path / "ranks"
    out.mkdir()
    launcher = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                                 "3", str(WORKER), str(out), "--other-data-rank", "2"], env=_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = launcher.communicate(timeout=90)
    finally:
        _kill_all(out, launcher)
    assert launcher.returncode != 0
    assert "the ranks read different data" in output, output[-3000:]
    assert not list(out.glob("rank*.safetensors"))  # nobody trained


def test_a_hung_rank_makes_the_others_fail_within_the_timeout(tmp_path):
    """Rank 1 of 3 hangs in round 2: ranks 0 and 2 exit non-zero with a TransportError naming the
    timeout, a few seconds after it, instead of waiting for ever."""
    out = tmp_path / "ranks"
    out.mkdir()
    world, timeout_s, port = 3, 4, _free_port()
    procs = []
    try:
        for rank in range(world):
            env = {**_env(), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                   "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
            procs.append(subprocess.Popen([sys.executable, str(WORKER), str(out), "--fail-rank", "1",
                                           "--timeout", str(timeout_s)], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        started = time.monotonic()
        errors = {}
        for rank in (0, 2):
            _, errors[rank] = procs[rank].communicate(timeout=60)
        elapsed = time.monotonic() - started
        assert procs[1].poll() is None  # still hanging: the others did not wait for it
    finally:
        _kill_all(out, *procs)
    for rank in (0, 2):
        assert procs[rank].returncode != 0, errors[rank][-2000:]
        assert "TransportError" in errors[rank], errors[rank][-2000:]
        assert "federation.transport.timeout_s = 4 s" in errors[rank], errors[rank][-2000:]
    assert elapsed < 45


def _simulated_silos(tmp_path: Path, world: int, **options) -> dict[str, torch.Tensor]:
    """The simulator's final stacked silo states `name -> (world, ...)` for `inputs(world, **options)`."""
    template, silos, fed, train, A = inputs(world, transport="simulator", **options)
    state_path = tmp_path / "simulator.safetensors"
    run_federation(template, silos, None, fed, train, mixing=Mixing(matrix=A), progress=False, state_path=state_path)
    return {k.removeprefix("model/"): v for k, v in read_federation_state(state_path)[1].items()
            if k.startswith("model/")}


def _launch_ranks(out: Path, world: int, *worker_args: str, timeout: float = 90) -> list[tuple[int, str]]:
    """`world` plain processes of dist_worker.py (no torchrun, which stops every rank when one fails) ->
    each rank's (exit code, stderr)."""
    out.mkdir(parents=True, exist_ok=True)
    port, procs = _free_port(), []
    try:
        for rank in range(world):
            env = {**_env(), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                   "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
            procs.append(subprocess.Popen([sys.executable, str(WORKER), str(out), *worker_args], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        errors = [p.communicate(timeout=timeout)[1] for p in procs]
    finally:
        _kill_all(out, *procs)
    return [(p.returncode, e) for p, e in zip(procs, errors)]


def test_torchrun_ranks_with_silos_absent_end_with_the_simulators_parameters(tmp_path):
    """availability 0.6: each rank skips the rounds the protocol draws it absent in, as the simulator does."""
    code, output = _torchrun(tmp_path / "ranks", 4, "--availability", "0.6", "--rounds", "3")
    assert code == 0, output[-3000:]
    stacked = _simulated_silos(tmp_path, 4, availability=0.6, rounds=3)
    for rank in range(4):
        for name, value in load_file(str(tmp_path / "ranks" / f"rank{rank}.safetensors")).items():
            torch.testing.assert_close(value, stacked[name][rank], rtol=1e-6, atol=1e-7, msg=f"silo {rank}: {name}")
    present = [e["present"] for e in json.loads((tmp_path / "ranks" / "log.json").read_text())]
    assert len(present) == 3 and min(present) < 4  # some silo was absent (seed 0 draws it)


def test_a_rank_killed_mid_run_is_dropped_and_the_others_end_as_the_simulator_without_it(tmp_path):
    """drop_silent, 4 ranks, 4 rounds: rank 2 SIGKILLs itself after round 2. The others drop it at round 3
    (within the 3 s timeout), finish, and end with the parameters of the simulator whose trace has silo 2
    down from round 3; the global model is the average of the three left; a second model then trains over
    the three from its start."""
    results = _launch_ranks(tmp_path / "ranks", 4, "--drop-silent", "--timeout", "3", "--rounds", "4",
                            "--kill-rank", "2", "--kill-after-round", "2", "--again")
    assert results[2][0] == -signal.SIGKILL
    for rank in (0, 1, 3):
        assert results[rank][0] == 0, results[rank][1][-3000:]
    assert "round 3: dropped rank(s) [2]" in results[0][1]
    trace = tmp_path / "trace.csv"
    trace.write_text("1 1 1 1\n1 1 1 1\n1 1 0 1\n1 1 0 1\n")
    stacked = _simulated_silos(tmp_path, 4, trace=str(trace), rounds=4)
    for rank in (0, 1, 3):
        for name, value in load_file(str(tmp_path / "ranks" / f"rank{rank}.safetensors")).items():
            torch.testing.assert_close(value, stacked[name][rank], rtol=1e-6, atol=1e-7, msg=f"silo {rank}: {name}")
    averaged = load_file(str(tmp_path / "ranks" / "global.safetensors"))
    for name, value in averaged.items():
        if value.is_floating_point():
            torch.testing.assert_close(value, stacked[name][[0, 1, 3]].mean(0), rtol=1e-5, atol=1e-6, msg=name)
    log = json.loads((tmp_path / "ranks" / "log.json").read_text())
    assert [e["round"] for e in log] == [1, 2, 3, 4]
    assert [e.get("present") for e in log] == [None, None, 3, 3]
    assert [e["present"] for e in json.loads((tmp_path / "ranks" / "log2.json").read_text())] == [3, 3, 3, 3]


def test_a_lagging_rank_is_dropped_and_told_so_while_the_others_finish(tmp_path):
    """drop_silent, timeout 2 s: rank 1 of 3 stalls 6 s in round 2. Ranks 0 and 2 finish without it; rank 1,
    once awake, learns it was dropped (from rank 0's store, which lingers 10 s) and exits non-zero saying so."""
    results = _launch_ranks(tmp_path / "ranks", 3, "--drop-silent", "--timeout", "2", "--fail-rank", "1",
                            "--hang-seconds", "6", "--linger", "10")
    for rank in (0, 2):
        assert results[rank][0] == 0, results[rank][1][-3000:]
    assert results[1][0] != 0
    assert "rank 1: dropped from the federation in round 2" in results[1][1], results[1][1][-3000:]
    assert [e.get("present") for e in json.loads((tmp_path / "ranks" / "log.json").read_text())] == [None, 2]


def _ltfed_ranks(cwd: Path, n: int, *args: str) -> tuple[int, str]:
    """`torchrun --standalone --nproc-per-node n -m ltfed.cli ARGS` in `cwd` -> (exit code, its output)."""
    launcher = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                                 str(n), "-m", "ltfed.cli", *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = launcher.communicate(timeout=240)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    return launcher.returncode, output


@pytest.mark.slow
def test_ltfed_train_resume_on_torchrun_continues_from_the_ranks_states_to_the_same_model(tmp_path):
    """A finished 3-rank run made into one killed after round 2 (its round-4 states, checkpoint and results
    removed, as a kill after the round-2 save leaves them): `ltfed train --resume` under torchrun ends
    with the uninterrupted run's parameters exactly, and its log holds each round once."""
    from tiny import TINY_MODEL, TINY_WORLD

    args = ["train", *TINY_WORLD, *TINY_MODEL, "--set", "data.world.n_episodes=10", "--set", "model.fusion.dropout=0",
            "--set", "train.runs_per_batch=2", "--set", "train.targets_per_run=8", "--set", "data.cache_dir=cache",
            "--scenario", "dfl", "--transport", "distributed", "--topology", "synthetic:3", "--rounds", "4",
            "--set", "federation.monitor.checkpoint_every=2", "--set", "federation.transport.timeout_s=30",
            "--models", "lttd", "--name", "fed", "--no-progress"]
    code, output = _ltfed_ranks(tmp_path, 3, *args)
    assert code == 0, output[-3000:]
    reference, run_dir = tmp_path / "runs" / "fed", tmp_path / "killed" / "fed"
    shutil.copytree(reference, run_dir)
    for path in [run_dir / "lttd.safetensors", run_dir / "results.json", *run_dir.glob("ranks/*.round4.*")]:
        path.unlink()
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    (run_dir / "metrics.jsonl").write_text("\n".join(lines[:3]) + "\n")  # rounds 1, 2 and 3 had been logged

    code, output = _ltfed_ranks(tmp_path, 3, "train", "--resume", str(run_dir), "--no-progress")
    assert code == 0, output[-3000:]
    expected, resumed = load_file(str(reference / "lttd.safetensors")), load_file(str(run_dir / "lttd.safetensors"))
    assert expected.keys() == resumed.keys()
    for name in expected:
        assert torch.equal(expected[name], resumed[name]), name
    after = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["round"] for line in after] == [1, 2, 3, 4]
    assert after[:2] == lines[:2]  # rounds 1 and 2 were not trained again (a restart would log them anew)
    assert sorted(p.name for p in (run_dir / "ranks").glob("config.rank*.json")) == ["config.rank1.json",
                                                                                    "config.rank2.json"]


def test_a_machine_that_never_starts_stops_torchruns_rendezvous_within_its_rdzv_timeout(tmp_path):
    """The README's launch line bounds torchrun's own rendezvous (before ltfed runs) with --rdzv-conf
    timeout=S: node 0 of 2, alone, stops after about S seconds instead of torchrun's default 600."""
    script = tmp_path / "never_reached.py"
    script.write_text("raise SystemExit('the rendezvous should not have completed')\n")
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node-rank", "0",
                           "--nproc-per-node", "1", "--master-addr", "127.0.0.1", "--master-port", str(_free_port()),
                           "--rdzv-conf", "timeout=3", str(script)], env=_env(), capture_output=True, text=True,
                          timeout=120)
    elapsed = time.monotonic() - started
    assert done.returncode != 0 and "1/2 clients joined" in done.stderr, done.stderr[-2000:]
    assert elapsed < 60


def test_backend_auto_picks_nccl_only_when_every_local_rank_has_a_gpu(monkeypatch):
    from ltfed.federated.distributed import resolve_backend

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_backend("auto", 0, 2) == resolve_backend("auto", 1, 2) == "nccl"
    assert resolve_backend("auto", 0, 3) == resolve_backend("auto", 2, 3) == "gloo"  # one rank short: all gloo
    assert resolve_backend("gloo", 0, 1) == "gloo"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_backend("auto", 0, 1) == "gloo"
