"""SFL on Flower lets no stranger in: `ltfed flower app` needs the vehicles' keys (or an explicit opt-out),
`ltfed flower connection` needs the CA (or an explicit opt-out), the server admits only SuperNodes holding
the run's keys, each as its own silo, and drops (with a warning) every reply that is not what its vehicle
should send: another silo's claim, a second or unasked reply, NaN or mis-shaped parameters, implausible counts."""

from __future__ import annotations

import json
import logging
import math
import shutil
import subprocess

import numpy as np
import pytest
import torch
from test_flower import (SILOS, InProcessGrid, flower_run, in_process_run, make_world, server_context,
                         set_task_identity, vehicle_keys)

from ltfed.errors import ConfigError, TransportError
from ltfed.federated.flower import (check_silo_record, check_state, check_train_metrics, node_keys_of,
                                    openssh_fingerprint, pem_fingerprint)

flwr = pytest.importorskip("flwr", reason="Flower is not installed: pip install 'ltfed[flower]'")
from flwr.app import ArrayRecord, Message, MetricRecord, RecordDict  # noqa: E402
from flwr.proto.node_pb2 import NodeInfo  # noqa: E402

LOG = "ltfed.federated.flower"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("flower_world"))


@pytest.fixture
def task_identity(monkeypatch):
    set_task_identity(monkeypatch)


# --------------------------------------------------------------------------- refusals with one line


def test_ltfed_flower_app_refuses_to_run_without_node_authentication_unless_asked(tmp_path, capsys):
    from ltfed.cli import main

    base = ["flower", "app", str(tmp_path / "app"), "--silos", "2", "--results", str(tmp_path / "out"),
            "--set", 'federation.scenario="sfl"', "--set", "federation.rounds=2"]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ltfed: error: ") and "--insecure-no-node-auth" in err
    assert "no SuperNode authentication" in err and not (tmp_path / "app").exists()  # nothing written
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "node0.pub").write_text("ssh-rsa AAAAB3NzaC1yc2E= x\n")
    assert main(base + ["--node-keys", str(tmp_path / "keys")]) == 2
    assert "node0.pub is not an OpenSSH ECDSA public key" in capsys.readouterr().err
    assert main(base + ["--node-keys", str(tmp_path / "keys"), "--insecure-no-node-auth"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(base + ["--insecure-no-node-auth"]) == 0
    assert "any SuperNode that reaches the SuperLink" in capsys.readouterr().err  # said, not silent
    assert 'insecure-no-node-auth = true' in (tmp_path / "app" / "pyproject.toml").read_text()


@pytest.mark.skipif(not shutil.which("ssh-keygen"), reason="needs ssh-keygen")
def test_the_app_carries_the_fingerprints_ssh_keygen_prints_for_the_vehicles_keys(tmp_path, capsys):
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    from ltfed.cli import main

    assert main(["flower", "keys", str(tmp_path / "keys"), "2"]) == 0
    assert main(["flower", "app", str(tmp_path / "app"), "--silos", "3", "--results", str(tmp_path / "out"),
                 "--set", 'federation.scenario="sfl"', "--set", "federation.rounds=2",
                 "--node-keys", str(tmp_path / "keys")]) == 2
    assert "node2.pub is missing" in capsys.readouterr().err  # one key per silo
    assert main(["flower", "app", str(tmp_path / "app"), "--silos", "2", "--results", str(tmp_path / "out"),
                 "--set", 'federation.scenario="sfl"', "--set", "federation.rounds=2",
                 "--node-keys", str(tmp_path / "keys")]) == 0
    config = tomllib.loads((tmp_path / "app" / "pyproject.toml").read_text())["tool"]["flwr"]["app"]["config"]
    printed = [subprocess.run(["ssh-keygen", "-lf", str(tmp_path / "keys" / f"node{i}.pub")], capture_output=True,
                              text=True, check=True).stdout.split()[1] for i in range(2)]
    assert config["node-keys"] == ",".join(printed) and config["insecure-no-node-auth"] is False
    assert node_keys_of(config) == printed


def test_ltfed_flower_connection_refuses_plain_text_without_a_ca(tmp_path, capsys):
    from ltfed.cli import main

    home = tmp_path / "home"
    assert main(["flower", "connection", str(home), "fleet", "10.0.0.1:9092"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no CA certificate" in err and "--insecure-plaintext" in err
    assert not (home / "config.toml").exists()
    assert main(["flower", "connection", str(home), "fleet", "10.0.0.1:9092", "--ca", str(tmp_path / "nope.crt")]) == 2
    assert "nope.crt is not a file" in capsys.readouterr().err
    (tmp_path / "key.pem").write_text("-----BEGIN PRIVATE KEY-----\nMIIB\n-----END PRIVATE KEY-----\n")
    assert main(["flower", "connection", str(home), "fleet", "10.0.0.1:9092", "--ca", str(tmp_path / "key.pem")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a PEM certificate" in err and not (home / "config.toml").exists()
    assert main(["flower", "connection", str(home), "loop", "127.0.0.1:9092", "--insecure-plaintext"]) == 0
    assert "insecure = true" in (home / "config.toml").read_text()


def test_the_server_refuses_a_run_config_without_node_keys_before_it_talks_to_anyone(tmp_path):
    from ltfed.federated.flower.app import server_main

    class Untouchable:
        def __getattr__(self, name):
            raise AssertionError(f"the server used the Grid ({name}) before checking node authentication")

    run = flower_run(tmp_path / "cache")
    _, run_config = in_process_run(run, ["folder:/x"] * SILOS, tmp_path / "out")
    run_config.pop("insecure-no-node-auth")  # neither node-keys nor the opt-out
    with pytest.raises(ConfigError, match="no SuperNode authentication.*insecure-no-node-auth = true"):
        server_main(Untouchable(), server_context(run_config))
    with pytest.raises(ConfigError, match="both node-keys and insecure-no-node-auth"):
        node_keys_of({"node-keys": "SHA256:a", "insecure-no-node-auth": True})
    with pytest.raises(ConfigError, match="distinct SHA256"):
        node_keys_of({"node-keys": "SHA256:a,SHA256:a"})
    with pytest.raises(ConfigError, match="set true or false"):
        node_keys_of({"insecure-no-node-auth": "yes"})
    assert node_keys_of({"insecure-no-node-auth": "true"}) is None  # as `flwr run -c` may leave it


# --------------------------------------------------------------------------- who is admitted


def test_only_nodes_holding_the_runs_keys_are_admitted_each_as_its_own_silo(caplog):
    from ltfed.federated.flower.app import _wait_for_vehicles

    (pem0, fp0), (pem1, fp1), (intruder, _) = vehicle_keys(3)
    assert pem_fingerprint(pem0) == fp0 and pem_fingerprint(b"not a key") is None

    class Nodes:
        def __init__(self, infos):
            self.infos = infos

        def get_nodes(self):
            return self.infos

    grid = Nodes([NodeInfo(node_id=5, public_key=intruder), NodeInfo(node_id=9, public_key=pem1),
                  NodeInfo(node_id=3, public_key=b""), NodeInfo(node_id=7, public_key=pem0)])
    with caplog.at_level(logging.WARNING, logger=LOG):
        assert _wait_for_vehicles(grid, [fp0, fp1], timeout=1, poll_s=0.01) == [7, 9]  # silo order, not id order
    ignored = [r.getMessage() for r in caplog.records]
    assert any("node 5" in m and "not one of this run's vehicles" in m for m in ignored)
    assert any("node 3 (key unreadable)" in m for m in ignored)
    with pytest.raises(TransportError, match=r"1 of 2 vehicles connected within 0.05 s; no SuperNode with the key "
                                             r"of silos \[1\]"):
        _wait_for_vehicles(Nodes([NodeInfo(node_id=7, public_key=pem0), NodeInfo(node_id=5, public_key=intruder)]),
                           [fp0, fp1], timeout=0.05, poll_s=0.01)


def test_a_vehicle_whose_node_config_claims_another_silo_than_its_key_is_refused(world, tmp_path, task_identity):
    from ltfed.federated.flower.app import server_main

    sources, cache = world
    keys = vehicle_keys(SILOS)
    grid, run_config = in_process_run(flower_run(cache), sources, tmp_path / "out", keys=keys)
    run_config["node-keys"] = ",".join(fingerprint for _, fingerprint in keys[::-1])  # silo 0's key listed for 1
    with pytest.raises(ConfigError, match=r"holds the key of silo 0 \(node0.pub\) but its node config says silo=1"):
        server_main(grid, server_context(run_config))


def test_implausible_silo_records_are_named():
    good = {"silo": 0, "count": 4.0, "sum": 1.0, "squares": 0.5, "frames": 4}
    assert check_silo_record(good) is None
    assert "not an integer" in check_silo_record({**good, "silo": 0.5})
    assert "frames = 0" in check_silo_record({**good, "frames": 0, "count": 0.0})
    assert "frames = 1e+12" in check_silo_record({**good, "frames": 10**12, "count": 1e12})
    assert "is not its frames" in check_silo_record({**good, "count": 5.0})
    assert "not finite" in check_silo_record({**good, "sum": math.nan})
    assert "cannot come from 4 values" in check_silo_record({**good, "sum": 4.0, "squares": 1.0})
    assert "malformed" in check_silo_record({"silo": 0})


def test_states_and_metrics_are_checked_against_the_global_model():
    like = {"w": torch.zeros(2, 3), "n": torch.zeros((), dtype=torch.int64)}
    assert check_state({"w": torch.ones(2, 3), "n": torch.tensor(4)}, like) is None
    assert "holds NaN or inf" in check_state({"w": torch.full((2, 3), math.inf), "n": torch.tensor(4)}, like)
    assert "float32 (3, 2)" in check_state({"w": torch.ones(3, 2), "n": torch.tensor(4)}, like)
    assert "float64 (2, 3)" in check_state({"w": torch.ones(2, 3, dtype=torch.float64), "n": torch.tensor(4)}, like)
    assert "missing ['n']" in check_state({"w": torch.ones(2, 3), "x": torch.tensor(4)}, like)
    good = {"silo": 1.0, "train-loss": 0.3, "sse": 2.0, "count": 10.0}
    assert check_train_metrics(good, 1, True, 10) is None
    assert "claims silo 0.0, but its node holds silo 1" in check_train_metrics({**good, "silo": 0.0}, 1, True, 10)
    assert "training loss nan" in check_train_metrics({**good, "train-loss": math.nan}, 1, True, 10)
    assert "count 11.0 is not an integer in [1, 10]" in check_train_metrics({**good, "count": 11.0}, 1, True, 10)
    assert "squared errors -1.0" in check_train_metrics({**good, "sse": -1.0}, 1, True, 10)
    assert check_train_metrics({"silo": 1.0, "train-loss": 0.3}, 1, False, 10) is None  # no evaluation this round
    assert openssh_fingerprint("ecdsa-sha2-nistp384 AAAA x").startswith("SHA256:")
    with pytest.raises(ConfigError, match="keys/a.pub: the key is not valid base64"):
        openssh_fingerprint("ecdsa-sha2-nistp384 A!A x", "keys/a.pub")


# --------------------------------------------------------------------------- replies dropped from a round


class TamperingGrid(InProcessGrid):
    """The in-process vehicles, with silo 1's training reply replaced by `tamper(reply)` (None: kept) and, with
    `forge`, a second reply of silo 1's node and one from a node never asked (both `forge(reply)`), pulled after
    the real ones. `honest[silo]` keeps every honest training reply's content."""

    def __init__(self, *args, tamper=None, forge=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.tamper, self.forge = tamper, forge
        self.honest: dict[int, list[RecordDict]] = {}
        self.extra: list[Message] = []

    def _answer(self, message):
        reply = super()._answer(message)
        if message.metadata.message_type != "train" or reply.has_error():
            return reply
        silo = int(reply.content["metrics"]["silo"])
        self.honest.setdefault(silo, []).append(reply.content)
        if silo != 1:
            return reply
        if self.forge:
            for node in (message.metadata.dst_node_id, 999):
                forged = Message(self.forge(reply.content), reply_to=message)
                forged.metadata.__dict__["_src_node_id"] = node
                self.extra.append(forged)
        return Message(self.tamper(reply.content), reply_to=message) if self.tamper else reply

    def pull_messages(self, message_ids):
        replies = list(super().pull_messages(message_ids)) + self.extra
        self.extra = []
        return replies


def _packed_with(content: RecordDict, change) -> RecordDict:
    packed = {k: v.clone() for k, v in content["packed"].to_torch_state_dict().items()}
    change(packed)
    return RecordDict({"packed": ArrayRecord(packed), "metrics": content["metrics"]})


def _per_tensor(content: RecordDict, change) -> RecordDict:
    """The reply as one array per tensor (as with run config pack = false), changed by `change(state)`."""
    from test_simulator import TINY

    from ltfed.federated.flower import unpack_state
    from ltfed.models import build

    state = {k: v.clone() for k, v in unpack_state(content["packed"].to_torch_state_dict(),
                                                   build(TINY).state_dict()).items()}
    change(state)
    return RecordDict({"arrays": ArrayRecord(state), "metrics": content["metrics"]})


def _transpose_a_matrix(state: dict) -> None:
    name = next(k for k, v in state.items() if v.dim() == 2 and v.shape[0] != v.shape[1])
    state[name] = state[name].T.contiguous()


def _metrics_with(content: RecordDict, **values) -> RecordDict:
    metrics = {**dict(content["metrics"]), **{k.replace("_", "-"): v for k, v in values.items()}}
    return RecordDict({"packed": content["packed"], "metrics": MetricRecord(metrics)})


TAMPERINGS = {
    "nan-parameter": (lambda c: _packed_with(c, lambda p: p["float32"].__setitem__(3, math.nan)), "holds NaN or inf"),
    "short-model": (lambda c: _packed_with(c, lambda p: p.__setitem__("float32", p["float32"][:-1])),
                    "packed float32 array is float32"),
    "float64-model": (lambda c: _packed_with(c, lambda p: p.__setitem__("float32", p["float32"].double())),
                      "packed float32 array is float64"),
    "renamed-dtype": (lambda c: _packed_with(c, lambda p: p.__setitem__("float16", p.pop("float32").half())),
                      "packed arrays ['float16', 'int64']"),
    "per-tensor-transposed": (lambda c: _per_tensor(c, _transpose_a_matrix), "the global model's float32"),
    "claims-silo-0": (lambda c: _metrics_with(c, silo=0.0), "claims silo 0.0, but its node holds silo 1"),
    "count-above-frames": (lambda c: _metrics_with(c, count=1e9), "evaluation count 1000000000.0"),
    "no-model": (lambda c: RecordDict({"metrics": c["metrics"]}), "the reply holds no model"),
    "no-metrics": (lambda c: RecordDict({"packed": c["packed"]}), "the reply holds no metrics"),
}


@pytest.mark.parametrize("tampering", list(TAMPERINGS))
def test_a_bad_reply_is_dropped_from_the_round_with_a_warning_and_the_run_goes_on(world, tmp_path, task_identity,
                                                                                 caplog, tampering):
    """One round, every silo chosen: silo 1's reply is bad, so the new global model is silo 0's trained
    model exactly, the round's log line names the dropped vehicle and why, and the run completes."""
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main

    tamper, reason = TAMPERINGS[tampering]
    sources, cache = world
    run = flower_run(cache, rounds=1, participation=1.0)
    keys = vehicle_keys(SILOS)
    _, run_config = in_process_run(run, sources, tmp_path / "out", keys=keys)
    grid = TamperingGrid([{"data": s, "silo": i} for i, s in enumerate(sources)][::-1], run_config,
                         [pem for pem, _ in keys][::-1], tamper=tamper)
    with caplog.at_level(logging.WARNING, logger=LOG):
        server_main(grid, server_context(run_config))
    node1 = next(node for node, c in grid.contexts.items() if c.node_config["silo"] == 1)
    warnings = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(warnings) == 1 and f"node {node1} (silo 1)" in warnings[0] and reason in warnings[0], warnings
    (entry,) = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert entry["participants"] == 1 and entry["dropped"][0]["node"] == node1
    assert reason in entry["dropped"][0]["reason"]
    assert math.isfinite(entry["silo_rmse"]) and math.isfinite(entry["train_loss"])
    model, _, _ = load_model(tmp_path / "out" / run.model.name)
    from ltfed.federated.flower import unpack_state

    silo0 = unpack_state(grid.honest[0][0]["packed"].to_torch_state_dict(), model.state_dict())
    for name, value in model.state_dict().items():
        assert torch.equal(value, silo0[name]), name


def test_a_second_or_unasked_reply_is_ignored_and_the_first_counts(world, tmp_path, task_identity, caplog):
    """A poisoned second reply of silo 1's node and a reply from a node never asked, both claiming silo 1:
    ignored with a warning; the run ends with the model of a run without them, bit for bit."""
    from ltfed.checkpoint import load_model
    from ltfed.federated.flower.app import server_main

    sources, cache = world
    run = flower_run(cache, rounds=1, participation=1.0)
    keys = vehicle_keys(SILOS)
    pems = [pem for pem, _ in keys][::-1]
    models = []
    for forge in (None, TAMPERINGS["nan-parameter"][0]):
        out = tmp_path / ("forged" if forge else "plain")
        _, run_config = in_process_run(run, sources, out, keys=keys)
        grid = TamperingGrid([{"data": s, "silo": i} for i, s in enumerate(sources)][::-1], run_config, pems,
                             forge=forge)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger=LOG):
            server_main(grid, server_context(run_config))
        models.append(load_model(out / run.model.name)[0].state_dict())
    messages = [r.getMessage() for r in caplog.records]
    node1 = next(node for node, c in grid.contexts.items() if c.node_config["silo"] == 1)
    assert any(f"round 1: ignored a second reply from node {node1}" in m for m in messages), messages
    assert any("round 1: ignored a reply nobody asked for from node 999" in m for m in messages), messages
    (entry,) = [json.loads(line) for line in (tmp_path / "forged" / "metrics.jsonl").read_text().splitlines()]
    assert entry["participants"] == SILOS and "dropped" not in entry and np.isfinite(entry["consensus_distance"])
    for name, value in models[0].items():
        assert torch.equal(models[1][name], value), name
