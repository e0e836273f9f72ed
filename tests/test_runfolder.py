"""The run folder: one writer at a time (named to whoever is refused), no silent overwrite, and a status
that says how the run ended, even after `kill -9`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from ltfed.errors import RunFolderError
from ltfed.run.folder import LOCK_FILE, RunFolder, describe, read_status


def test_a_second_writer_is_refused_naming_the_holder_until_the_first_lets_go(tmp_path):
    folder = tmp_path / "run"
    with RunFolder.open(folder, command="ltfed train --name run"):
        with pytest.raises(RunFolderError, match=rf"in use by pid {os.getpid()} on .*'ltfed train --name run'"):
            RunFolder.open(folder, command="ltfed train --name run")
    RunFolder.open(folder, command="again").close()  # released on exit


def test_new_refuses_a_folder_holding_a_run_and_leaves_it_byte_for_byte(tmp_path):
    folder = tmp_path / "run"
    with RunFolder.open(folder, command="first") as first:
        first.start({"name": "run"})
        (folder / "metrics.jsonl").write_text('{"epoch": 1}\n')
        first.finish()
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE}
    with pytest.raises(RunFolderError, match="already holds a run .*finished.*--overwrite.*--resume"):
        RunFolder.open(folder, command="second")
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE} == before


def test_overwrite_clears_the_old_run_only_when_the_new_one_starts(tmp_path):
    folder = tmp_path / "run"
    with RunFolder.open(folder, command="first") as first:
        first.start({"v": 1})
        (folder / "old.safetensors").write_bytes(b"x")
        (folder / "tensorboard").mkdir()
    with RunFolder.open(folder, command="second", mode="overwrite") as second:
        assert (folder / "old.safetensors").exists()  # nothing goes before start
        second.start({"v": 2})
        assert not (folder / "old.safetensors").exists() and not (folder / "tensorboard").exists()
        kept = second.replaced
        assert (kept / "old.safetensors").exists()  # moved aside, whole, until the new run commits
        second.finish()
    assert json.loads((folder / "config.json").read_text()) == {"v": 2}
    assert not kept.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_an_overwrite_that_fails_before_it_commits_gives_the_old_run_back_byte_for_byte(tmp_path):
    folder = tmp_path / "run"
    with RunFolder.open(folder, command="first") as first:
        first.start({"v": 1})
        (folder / "lttd.safetensors").write_bytes(b"weights")
        (folder / "export").mkdir()
        (folder / "export" / "lttd.onnx").write_bytes(b"graph")
        first.finish()
    before = {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()
              and p.name != LOCK_FILE}
    with pytest.raises(ValueError):
        with RunFolder.open(folder, command="second", mode="overwrite") as second:
            second.start({"v": 2})
            (folder / "half.safetensors").write_bytes(b"?")
            raise ValueError("federation.availability.trace: nope.csv is not a file")
    after = {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()
             and p.name != LOCK_FILE}
    assert after == before and sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    RunFolder.open(folder, command="third", mode="resume").close()  # and nobody holds its lock


def test_overwrite_never_deletes_a_folder_that_holds_no_run(tmp_path):
    victim = tmp_path / "mydata"
    victim.mkdir()
    (victim / "file.txt").write_text("x")
    with pytest.raises(RunFolderError, match="holds no ltfed run"):
        RunFolder.open(victim, command="ltfed train --overwrite", mode="overwrite")
    assert (victim / "file.txt").read_text() == "x"


def test_overwrite_refuses_a_run_folder_holding_files_ltfed_did_not_write_naming_them(tmp_path):
    folder = tmp_path / "run"
    with RunFolder.open(folder, command="first") as first:
        first.start({"v": 1})
        (folder / "lttd.safetensors").write_bytes(b"w")
        (folder / "lttd.json").write_text("{}")
        first.finish()
    (folder / "my_notes.txt").write_text("do not lose me")
    with pytest.raises(RunFolderError, match="my_notes.txt"):
        RunFolder.open(folder, command="second", mode="overwrite")
    assert (folder / "my_notes.txt").read_text() == "do not lose me"


def test_a_folder_opened_and_never_started_is_removed_again_but_an_existing_one_stays(tmp_path):
    with pytest.raises(ValueError):
        with RunFolder.open(tmp_path / "fresh", command="c"):
            raise ValueError("the data path does not exist")
    assert not (tmp_path / "fresh").exists()
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "cell.json").write_text("{}")
    with pytest.raises(ValueError):
        with RunFolder.open(tmp_path / "kept", command="c"):
            raise ValueError
    assert (tmp_path / "kept" / "cell.json").exists() and read_status(tmp_path / "kept") is None


@pytest.mark.parametrize("error, status", [(ValueError("loss is nan"), "failed"), (KeyboardInterrupt(), "interrupted")])
def test_a_run_that_ends_in_an_error_records_how(tmp_path, error, status):
    with pytest.raises(type(error)):
        with RunFolder.open(tmp_path / "run", command="c") as folder:
            folder.start({})
            raise error
    recorded = read_status(tmp_path / "run")
    assert recorded["status"] == status and recorded["pid"] == os.getpid()
    assert recorded.get("error") == (str(error) if status == "failed" else None)


def test_a_file_in_place_of_the_folder_is_one_clear_error(tmp_path):
    (tmp_path / "run").write_text("not a folder")
    with pytest.raises(RunFolderError, match="is a file"):
        RunFolder.open(tmp_path / "run", command="c")


def test_kill_9_frees_the_lock_and_the_next_run_learns_the_last_one_was_killed(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from ltfed.run.folder import RunFolder
        folder = RunFolder.open({str(folder)!r}, command="ltfed train --name run")
        folder.start({{"name": "run"}})
        print("ready", flush=True)
        time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(RunFolderError, match=f"in use by pid {holder.pid}"):
            RunFolder.open(folder, command="second", mode="resume")
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with RunFolder.open(folder, command="second", mode="resume") as resumed:
        assert resumed.previous["status"] == "running"
        assert "killed" in describe(resumed.previous) and str(holder.pid) in describe(resumed.previous)
