"""ltfed.io: logs survive a kill mid-append, and a damaged log is named, not a traceback."""

import pytest

from ltfed.errors import DataError
from ltfed.io import append_jsonl, read_jsonl


def test_a_torn_last_line_is_what_a_kill_mid_append_leaves_and_is_dropped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    append_jsonl(path, {"round": 1})
    append_jsonl(path, {"round": 2})
    with open(path, "a") as handle:
        handle.write('{"round": 3, "tra')  # the process died here
    assert read_jsonl(path) == [{"round": 1}, {"round": 2}]


def test_a_bad_line_before_the_last_is_a_data_error_naming_the_file_and_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"round": 1}\nnot json\n{"round": 3}\n')
    with pytest.raises(DataError, match=r"metrics\.jsonl, line 2"):
        read_jsonl(path)


def test_a_folder_to_write_into_is_checked_before_any_work(tmp_path):
    from ltfed.errors import ConfigError
    from ltfed.io import check_writable_folder

    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="--out .*file: is a file"):
        check_writable_folder(tmp_path / "file", "--out")
    with pytest.raises(ConfigError, match="--plot /proc/ltfed: cannot write there"):
        check_writable_folder("/proc/ltfed", "--plot")
    assert check_writable_folder(tmp_path / "new" / "dir", "--out").is_dir()
    assert list((tmp_path / "new" / "dir").iterdir()) == []  # the probe leaves nothing behind
