"""A Flower deployment on loopback (one SuperLink, N SuperNodes, `flwr run`) as a context manager:
what the end-to-end test (tests/federated/test_flower.py) and `distributed_rounds.py` start, and
stop every process of. Test and benchmark tooling, not library code (it scans /proc and SIGKILLs):
the benchmarks import it from this folder, the test puts this folder on sys.path.

    with LoopbackDeployment(base, tls=True, node_auth=True) as deployment:
        deployment.start_superlink()
        deployment.register(key_pub)                     # node_auth only
        deployment.start_supernode("node0", 'data="folder:/d" silo=0', key=key_pub)
        deployment.run_app(app_folder)

Every process it starts (and the ones those start in their own sessions: flower-superexec,
flwr-serverapp, flwr-clientapp) inherits an environment marker unique to the deployment; on exit
every live process carrying it is killed (a process group would miss them). Every process also
gets ltfed's QUIET_ENV and POLL_ENV (SuperExecs polling every 0.2 s); `env={"KEY": None}` removes
a key (e.g. FLWR_SUPEREXEC_TASK_POLL_INTERVAL, for Flower's default of 1 s). No flwr import here:
the Flower executables are taken from the directory of this Python interpreter. `CpuMonitor`
samples the CPU time of a deployment's processes (where a loopback round's time goes).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from ltfed.errors import TransportError
from ltfed.federated.flower import POLL_ENV, QUIET_ENV

MARK = "LTFED_FLOWER_DEPLOYMENT"  # the environment variable every process of a deployment inherits


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def marked_pids(marker: str) -> list[int]:
    """Every live process (other than this one) whose environment carries `MARK=marker`."""
    needle = f"{MARK}={marker}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


class LoopbackDeployment:
    """SuperLink + SuperNodes on 127.0.0.1 under folder `base` (logs, certificates, keys, database,
    FLWR_HOME). `tls`: a CA and a server certificate (openssl), SuperNodes check it (without it the
    connection is written with `insecure_plaintext=True`: loopback only); `node_auth` (needs tls):
    the SuperLink admits only registered SuperNode keys. `env`: extra environment (a value None
    removes the key)."""

    def __init__(self, base: Path, *, tls: bool = False, node_auth: bool = False, env: dict | None = None,
                 connection: str = "local") -> None:
        if node_auth and not tls:
            raise ValueError("LoopbackDeployment: node_auth needs tls (the SuperLink refuses it otherwise)")
        self.base, self.tls, self.node_auth, self.connection = Path(base), tls, node_auth, connection
        self.marker = uuid.uuid4().hex
        self.bin = Path(sys.executable).parent  # the SuperLink and SuperNodes start flower-superexec & co from PATH
        merged = {**os.environ, **QUIET_ENV, **POLL_ENV, "FLWR_HOME": str(self.base / "home"), MARK: self.marker,
                  "OMP_NUM_THREADS": "1", **(env or {})}
        self.env = {k: v for k, v in merged.items() if v is not None}
        self.env["PATH"] = os.pathsep.join([str(self.bin), self.env.get("PATH", "")])
        self.port = 0
        self.certs: dict[str, Path] | None = None
        self.procs: list[subprocess.Popen] = []
        self.logs: dict[str, Path] = {}

    # ------------------------------------------------------------------ lifetime

    def __enter__(self) -> LoopbackDeployment:
        from ltfed.federated.flower.files import make_certificates, write_connection

        self.base.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        if self.tls:
            self.certs = make_certificates(self.base / "certs")
        write_connection(self.base / "home", self.connection, f"127.0.0.1:{self.port}",
                         self.certs["ca"] if self.certs else None, insecure_plaintext=not self.certs)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Kill every process of the deployment (SIGKILL), sweeping until none is left."""
        for _ in range(3):  # a dying parent may still spawn
            pids = set(marked_pids(self.marker)) | {p.pid for p in self.procs if p.poll() is None}
            if not pids:
                break
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.5)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass

    def alive(self) -> list[int]:
        return marked_pids(self.marker)

    def log_tails(self, chars: int = 1500) -> dict[str, str]:
        return {name: path.read_text()[-chars:] for name, path in self.logs.items() if path.is_file()}

    # ------------------------------------------------------------------ processes

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        """A marked process in `base`, its output in `base/<name>.log`."""
        self.logs[name] = self.base / f"{name}.log"
        with open(self.logs[name], "w") as handle:
            self.procs.append(subprocess.Popen(args, env=self.env, stdout=handle, stderr=subprocess.STDOUT,
                                               cwd=self.base))
        return self.procs[-1]

    def start_superlink(self, timeout: float = 30.0) -> subprocess.Popen:
        """The SuperLink (Fleet, Control and Runtime on one port); returns once it listens."""
        args = [str(self.bin / "flower-superlink"), "--host", "127.0.0.1", "--port", str(self.port),
                "--database", str(self.base / "link.db")]
        if self.certs:
            args += ["--ssl-ca-certfile", str(self.certs["ca"]), "--ssl-certfile", str(self.certs["cert"]),
                     "--ssl-keyfile", str(self.certs["key"])]
        else:
            args.append("--insecure")
        if self.node_auth:
            args.append("--enable-supernode-auth")
        link = self.start("superlink", args)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if link.poll() is not None:
                raise TransportError(f"the SuperLink exited ({link.returncode}): "
                                     f"{self.logs['superlink'].read_text()[-2000:]}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return link
            time.sleep(0.3)
        raise TransportError(f"the SuperLink did not listen on {self.port} within {timeout} s: "
                             f"{self.logs['superlink'].read_text()[-2000:]}")

    def make_node_key(self, name: str) -> Path:
        """A SuperNode key pair under base/keys; returns the public key (register it with `register`)."""
        from ltfed.federated.flower.files import make_node_key

        return make_node_key(self.base / "keys" / name)

    def register(self, public_key: Path, timeout: float = 60.0) -> None:
        done = subprocess.run([str(self.bin / "flwr"), "supernode", "register", str(public_key), self.connection],
                              env=self.env, capture_output=True, text=True, timeout=timeout, check=False)
        if done.returncode != 0:
            raise TransportError(f"flwr supernode register failed: {(done.stdout + done.stderr)[-2000:]}")

    def start_supernode(self, name: str, node_config: str, *, key: Path | None = None,
                        max_retries: int | None = 2) -> subprocess.Popen:
        """A SuperNode with `--node-config node_config`; `key`: its public key (the private one beside it)."""
        args = [str(self.bin / "flower-supernode"), "--superlink", f"127.0.0.1:{self.port}",
                "--port", str(free_port()), "--node-config", node_config]
        args += ["--root-certificates", str(self.certs["ca"])] if self.certs else ["--insecure"]
        if key is not None:
            args += ["--auth-supernode-private-key", str(Path(key).with_suffix(""))]
        if max_retries is not None:
            args += ["--max-retries", str(max_retries)]
        return self.start(name, args)

    def _run_args(self, app: Path, run_config: str | None) -> list[str]:
        args = [str(self.bin / "flwr"), "run", str(app), self.connection, "--stream"]
        return args + ["--run-config", run_config] if run_config else args

    def run_app(self, app: Path, timeout: float = 300.0, run_config: str | None = None) -> subprocess.CompletedProcess:
        """`flwr run APP <connection> --stream [--run-config RUN_CONFIG]` (it exits 0 even when the run failed:
        check the app's output)."""
        return subprocess.run(self._run_args(app, run_config), env=self.env, capture_output=True, text=True,
                              timeout=timeout, check=False)

    def start_app(self, app: Path, name: str = "flwr-run", run_config: str | None = None) -> subprocess.Popen:
        """`flwr run` as `run_app`, in the background (its output in `base/<name>.log`)."""
        return self.start(name, self._run_args(app, run_config))

    def pids_of(self, name: str) -> list[int]:
        """The deployment's live processes running program `name` (e.g. `flwr-serverapp`)."""
        found = []
        for pid in self.alive():
            try:
                if program(pid) == name:
                    found.append(pid)
            except OSError:
                continue
        return found


def have_tls_tools() -> bool:
    return bool(shutil.which("openssl") and shutil.which("ssh-keygen"))


def program(pid: int) -> str:
    """The program a process runs: `flwr-clientapp` for `python .../flwr-clientapp ...`."""
    args = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")
    name = Path(args[0].decode()).name  # "" for a zombie
    return Path(args[1].decode()).name if name.startswith("python") and len(args) > 1 and args[1] else name


class CpuMonitor:
    """CPU seconds (user + system) of a deployment's processes by program, sampled from /proc every
    `interval_s` in a thread (a process that exits keeps its last sample: under interval_s of its
    time is missed). Whenever `mark()`'s value changes, the totals are kept in `marks[value]`."""

    def __init__(self, marker: str, *, mark: Callable[[], object] = lambda: None, interval_s: float = 0.1) -> None:
        self.marker, self.mark, self.interval_s = marker, mark, interval_s
        self.cpu: dict[int, tuple[str, float]] = {}
        self.marks: dict[object, dict[str, float]] = {}
        self._checked: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> CpuMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    def totals(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, seconds in self.cpu.values():
            out[name] = out.get(name, 0.0) + seconds
        return out

    def _sample(self) -> None:
        needle, tick = f"{MARK}={self.marker}".encode(), os.sysconf("SC_CLK_TCK")
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            pid = int(entry.name)
            try:
                if pid not in self.cpu:
                    if pid in self._checked:  # read each new process's environment once
                        continue
                    self._checked.add(pid)
                    if needle not in (entry / "environ").read_bytes().split(b"\0"):
                        continue
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                name = program(pid) or self.cpu.get(pid, ("?",))[0]  # an exited (zombie) process has no cmdline
                self.cpu[pid] = (name, (int(fields[11]) + int(fields[12])) / tick)  # utime + stime
            except (OSError, IndexError):
                continue
        key = self.mark()
        if key not in self.marks:
            self.marks[key] = self.totals()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._sample()
