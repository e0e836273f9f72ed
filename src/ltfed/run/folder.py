"""A run folder nothing corrupts: one writer at a time, no silent overwrite, and a status that says how
the run ended.

    RUN_DIR/.lock        held (an OS file lock) by the one process writing the folder; it names that
                         process (pid, host, command, start) for whoever is refused
    RUN_DIR/status.json  running | finished | failed | interrupted (and the error line of a failed run);
                         "running" in a folder whose lock nobody holds means the run was killed

`RunFolder.open` takes the lock and checks the folder against what the caller means to do (`mode`):
"new" refuses a folder that already holds a run, "overwrite" replaces it, "resume" continues it, "add"
writes beside a finished run (`ltfed export`, `ltfed drive`) and touches neither its config nor its status.
Nothing inside the folder is written until `start` (after the config is valid and the data loaded),
so a run that fails early leaves an existing run as it was and no new folder behind.

An overwrite is a transaction. It is refused for a folder that holds no ltfed run (no config.json) but
other files, and for a run folder holding files ltfed did not write (they are named; nothing is deleted).
At `start` the old run moves aside, whole, to `<name>.replaced-<time>` (the lock with it) and the new run
begins in a fresh `<name>`; the old one is deleted only at `commit` (the pipeline commits once the new run
has saved its first model). A run that fails before that is removed and the old one moved back, byte for
byte.

The lock is `fcntl.flock` (POSIX; `msvcrt.locking` on Windows): the OS releases it when the process
dies, so a `kill -9` never leaves a stale lock. On network file systems without lock support
(some NFS setups) two writers are not detected.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from ltfed.errors import CheckpointError, RunFolderError
from ltfed.io import write_json

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]
    import msvcrt

LOCK_FILE = ".lock"
STATUS_FILE = "status.json"
CONFIG_FILE = "config.json"
MODES = ("new", "overwrite", "resume", "add")
REPLACED = ".replaced-"  # <name> + this + a UTC time: an overwritten run, kept until the new one commits
# what ltfed itself writes into a run folder (the names, and the endings of its per-model files)
LTFED_NAMES = {LOCK_FILE, STATUS_FILE, CONFIG_FILE, "metrics.jsonl", "report.md", "results.json", "log.txt",
               "cell.json", "tensorboard", "export", "drive", "ranks", "diverged"}
LTFED_ENDINGS = (".safetensors", ".test_predictions.npy", ".png", ".federation_state.safetensors")


def foreign_entries(path: Path) -> list[str]:
    """The entries of run folder `path` that ltfed did not write: not one of `LTFED_NAMES`, not a per-model
    file (`LTFED_ENDINGS`, or `<label>.json` beside `<label>.safetensors`)."""
    names = {entry.name for entry in path.iterdir()}
    return sorted(name for name in names if name not in LTFED_NAMES and not name.endswith(LTFED_ENDINGS)
                  and not (name.endswith(".json") and f"{name[:-5]}.safetensors" in names))


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime())


def _try_lock(fd: int) -> bool:
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:  # pragma: no cover - Windows: a one-byte region far past the holder's JSON
            os.lseek(fd, 1 << 20, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except OSError:
        return False
    return True


def _unlock(fd: int) -> None:
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
    else:  # pragma: no cover - Windows
        os.lseek(fd, 1 << 20, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)


def read_status(folder: str | Path) -> dict[str, Any] | None:
    """The folder's status.json (None when there is none or it cannot be read)."""
    try:
        status = json.loads((Path(folder) / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return None
    return status if isinstance(status, dict) else None


def describe(status: dict[str, Any] | None) -> str:
    """How a folder's last run ended, in words (for the messages that refuse or resume it)."""
    if status is None:
        return "no status recorded"
    state = status.get("status")
    who = f"pid {status.get('pid')}, started {status.get('started')}"
    if state == "running":  # the caller holds the lock, so the process that wrote this is gone
        return f"its last run ({who}) ended without a status: it was killed or the machine stopped"
    if state == "failed":
        return f"its last run failed ({who}): {status.get('error')}"
    if state == "interrupted":
        return f"its last run was interrupted ({who})"
    return f"{state} at {status.get('ended')}"


class RunFolder:
    """The run folder `path`, locked by this process; `open` makes one, `start`/`finish`/`fail` write it."""

    def __init__(self, path: Path, command: str, mode: str, fd: int, created: bool) -> None:
        self.path, self.command, self.mode = path, command, mode
        self._fd, self._created, self.started, self.began = fd, created, False, _now()
        self.previous = read_status(path)  # the status of the run before this one (None for a new folder)
        self.replaced: Path | None = None  # an overwritten run moved aside until `commit`
        self._replaced_fd = -1  # the lock inside it, still held

    @property
    def holds_run(self) -> bool:
        """Whether the folder holds a run's config (before `start`: the run before this one)."""
        return (self.path / CONFIG_FILE).is_file()

    @classmethod
    def open(cls, path: str | Path, *, command: str, mode: str = "new") -> "RunFolder":
        """Lock `path` (created if missing) for this process and check it suits `mode`; RunFolderError if
        another process holds it, or mode "new" finds a run there."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise RunFolderError(f"{path} is a file, not a run folder: choose another --name or --out")
        if mode == "add" and not (path / CONFIG_FILE).is_file():
            raise CheckpointError(f"{path} is not a run directory (no config.json)")
        created = not path.exists()
        path.mkdir(parents=True, exist_ok=True)
        lock = path / LOCK_FILE
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            os.close(fd)
            try:
                holder = json.loads(lock.read_text())
                who = f"pid {holder['pid']} on {holder['host']} ({holder['command']!r}, since {holder['started']})"
            except (OSError, ValueError, KeyError, TypeError):
                who = "another process"
            raise RunFolderError(f"{path} is in use by {who}: wait for it to end, or choose another --name")
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                                  "started": _now()}).encode(), 0)
        folder = cls(path, command, mode, fd, created)
        if mode == "new" and folder.holds_run:
            folder.close()
            raise RunFolderError(f"{path} already holds a run ({describe(folder.previous)}): pass --overwrite to "
                                 f"replace it, --resume {path} to continue it, or choose another --name")
        if mode == "overwrite" and not created:
            foreign = foreign_entries(path)
            if not folder.holds_run and any(entry.name != LOCK_FILE for entry in path.iterdir()):
                folder.close()
                raise RunFolderError(f"{path} holds no ltfed run (no {CONFIG_FILE}) but other files: --overwrite "
                                     f"deletes only runs; choose another --name or --out")
            if foreign:
                folder.close()
                listed = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
                raise RunFolderError(f"{path} holds files ltfed did not write ({listed}): move them out first, "
                                     f"or choose another --name; --overwrite would delete them")
        return folder

    def start(self, config: dict[str, Any]) -> None:
        """The run begins writing config.json and status "running"; an overwritten run moves aside first, to
        `<name>.replaced-<time>`, until `commit`."""
        if self.mode == "overwrite" and self.holds_run:
            self._move_old_run_aside()
        elif self.mode == "overwrite":  # an empty folder (at most a lock): nothing to keep
            pass
        write_json(self.path / CONFIG_FILE, config)
        self.began = _now()
        self._write_status("running")
        self.started = True

    def _move_old_run_aside(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        replaced = self.path.with_name(f"{self.path.name}{REPLACED}{stamp}")
        fresh = self.path.with_name(f".{self.path.name}.starting-{os.getpid()}")
        fresh.mkdir()
        fd = os.open(fresh / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        _try_lock(fd)  # nobody else can know this folder yet
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                                  "started": _now()}).encode(), 0)
        self.path.rename(replaced)  # the old run, whole, with its lock (still held by this process)
        fresh.rename(self.path)
        self.replaced, self._replaced_fd, self._fd = replaced, self._fd, fd
        print(f"replacing {self.path}: the run before ({describe(self.previous)}) waits in {replaced} until this "
              f"one has saved its first model")

    def commit(self) -> None:
        """The new run has saved a model: an overwritten run moved aside is deleted now."""
        if self.replaced is None:
            return
        _unlock(self._replaced_fd)
        os.close(self._replaced_fd)
        self._replaced_fd = -1
        shutil.rmtree(self.replaced, ignore_errors=True)
        self.replaced = None

    def _restore_old_run(self) -> None:
        """The new run failed before `commit`: it goes, and the run before comes back as it was."""
        failed = self.path.with_name(f".{self.path.name}.failed-{os.getpid()}")
        self.path.rename(failed)
        self.replaced.rename(self.path)
        shutil.rmtree(failed, ignore_errors=True)
        _unlock(self._fd)
        os.close(self._fd)
        self._fd, self._replaced_fd, self.replaced = self._replaced_fd, -1, None
        print(f"the run before is back in {self.path}, as it was")

    def finish(self) -> None:
        self.commit()
        self._write_status("finished", ended=_now())

    def fail(self, error: BaseException) -> None:
        """Record how the run ended (nothing is recorded for a run that never started)."""
        if self.started:
            interrupted = isinstance(error, KeyboardInterrupt)
            self._write_status("interrupted" if interrupted else "failed", ended=_now(),
                               error=None if interrupted else (str(error) or type(error).__name__))

    def close(self) -> None:
        """Release the lock; a folder this process created and never started is removed again, and a run that
        replaced another and never committed gives the old one back."""
        if self._fd < 0:
            return
        if self.replaced is not None:
            self._restore_old_run()
        if self._created and not self.started:
            (self.path / LOCK_FILE).unlink(missing_ok=True)
            if not any(self.path.iterdir()):
                self.path.rmdir()
        _unlock(self._fd)
        os.close(self._fd)
        self._fd = -1

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if error is not None:
            self.fail(error)
        self.close()

    def _write_status(self, status: str, **extra: Any) -> None:
        write_json(self.path / STATUS_FILE, {"status": status, "command": self.command, "pid": os.getpid(),
                                             "host": socket.gethostname(), "started": self.began, **extra})
