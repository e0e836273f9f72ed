"""Bad input data: each class stops with one `DataError` line naming the file or field at fault and the fix.

The classes of issue 13: a data path that is a file, a label file that is a folder, a truncated or
corrupt .npz, bytes file names in an .npz, a CSV row shorter than its header, names and CSV bytes
that are not UTF-8, a UTF-8 byte-order mark (accepted: it is legitimate), and a symbolic link out
of the data root. Bad frames (missing, corrupt, truncated or wrongly sized images, NaN/inf
steering) are in test_readers.py, damaged caches in test_decode.py and test_world.py.
"""

from __future__ import annotations

import codecs
import contextlib
import io
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import realdata as rd
from realdata import one_line_error

from ltfed.cli import main
from ltfed.data.readers import READERS, ReaderConfig, read_source
from ltfed.errors import DataError

TINY = ReaderConfig(image_height=16, image_width=32, workers=1)

# any bytes can be a name on Linux file systems; macOS and Windows refuse names that are not UTF-8
any_bytes_names = pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="names must be free bytes")


def read(source: str, tmp_path: Path, cache: str = "cache"):
    return read_source(source, TINY, tmp_path / cache)


def refused(source: str, tmp_path: Path, *needles: str) -> str:
    with pytest.raises(DataError) as excinfo:
        read(source, tmp_path)
    return one_line_error(excinfo, *needles)


def dataset(kind: str, root: Path) -> tuple[str, Path]:
    """(source, data root) of a small dataset of `kind` ("udacity log": the simulator's driving_log.csv)."""
    if kind == "folder":
        return f"folder:{rd.folder_dataset(root, episodes=2, frames=4, timestamps=True)}", root
    if kind == "udacity":
        return f"udacity:{rd.interpolated_dataset(root, drives=1, frames=4)}", root
    if kind == "udacity log":
        return f"udacity:{rd.driving_log_dataset(root, frames=4, header=True)}", root
    if kind == "dronet":
        return f"dronet:{rd.dronet_dataset(root, experiments=2, frames=4, collision=False)}", root
    net = rd.split_dataset(root, silos=2, seqs_per_silo=1, test_seqs=1, frames=4)
    return f"ltfed-split:{net}", root


def bytes_name(path: Path, name: bytes) -> Path:
    """`path`'s sibling called `name` (any bytes), as Python spells it."""
    return Path(os.fsdecode(os.fsencode(path.parent) + b"/" + name))


# ------------------------------------------------------------------------------ 1. a data path that is a file


@pytest.mark.parametrize("kind", sorted(READERS))
def test_a_data_path_that_is_a_file_is_refused_naming_it(tmp_path, kind):
    hostname = tmp_path / "hostname"
    hostname.write_text("my-machine\n")
    refused(f"{kind}:{hostname}", tmp_path, f"{kind}:{hostname}: is a file, not a folder; point at")


def test_the_cli_says_so_in_one_line_and_exits_2(tmp_path, capsys):
    hostname = tmp_path / "hostname"
    hostname.write_text("my-machine\n")
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(["data", "inspect", f"dronet:{hostname}", "--cache-dir", str(tmp_path / "cache"), "--no-progress"])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"ltfed: error: dronet:{hostname}: is a file, not a folder; point at a folder of")


def test_udacity_still_reads_one_csv_file_given_as_the_path(tmp_path):
    root = rd.interpolated_dataset(tmp_path / "u", drives=2, frames=4)
    recording, _ = read(f"udacity:{root / 'HMB_1' / 'interpolated.csv'}", tmp_path)
    assert recording.n_frames == 4


# ------------------------------------------------------------------------------ 2. a label file that is a folder


@pytest.mark.parametrize("kind, label", [
    ("folder", "ep1/steering.csv"),
    ("folder", "ep1/meta.json"),
    ("dronet", "exp_1/sync_steering.txt"),
    ("udacity", "HMB_0/interpolated.csv"),
    ("ltfed-split", "carla_iros2025/train/1.npz"),
    ("ltfed-split", "carla_iros2025/test/test.npz"),
])
def test_a_label_file_that_is_a_folder_is_refused_naming_it(tmp_path, kind, label):
    source, root = dataset(kind, tmp_path / "data")
    target = root / label
    target.unlink(missing_ok=True)
    target.mkdir()
    refused(source, tmp_path, f"{target}: is a folder, but ltfed reads a file by this name; replace the folder")


# ------------------------------------------------------------------------------ 3. a truncated or corrupt .npz


def _flip_middle(data: bytes) -> bytes:
    middle = len(data) // 2
    return data[:middle] + bytes(b ^ 0xFF for b in data[middle:middle + 16]) + data[middle + 16:]


@pytest.mark.parametrize("damage, needle", [
    ("truncated", "corrupt or truncated"),
    ("bytes flipped", "corrupt or truncated"),
    ("compressed, bytes flipped", "corrupt or truncated"),
    ("empty", "not an .npz file"),
    ("text", "not an .npz file"),
])
def test_a_truncated_or_corrupt_npz_is_refused_naming_it(tmp_path, damage, needle):
    net = rd.split_dataset(tmp_path / "root", silos=2, seqs_per_silo=1, test_seqs=1, frames=4)
    target = net / "train" / "1.npz"
    if damage.startswith("compressed"):
        with np.load(target) as data:
            np.savez_compressed(target, **data)
    data = target.read_bytes()
    damaged = {"truncated": data[: len(data) // 2], "empty": b"", "text": b"file_names,ground_truths\n"}
    target.write_bytes(damaged[damage] if damage in damaged else _flip_middle(data))
    refused(f"ltfed-split:{net}", tmp_path, f"{target}: not", needle)


# ------------------------------------------------------------------------------ 4. bytes file names in an .npz


def test_bytes_file_names_in_an_npz_are_decoded_as_utf8(tmp_path):
    net = rd.split_dataset(tmp_path / "root", silos=2, seqs_per_silo=1, test_seqs=1, frames=4)
    as_text, _ = read(f"ltfed-split:{net}", tmp_path)
    (net.parent / "images" / "seq1").rename(net.parent / "images" / "séq1")  # a non-ASCII name: UTF-8 bytes
    for npz in net.rglob("*.npz"):
        with np.load(npz) as data:
            names = np.char.replace(data["file_names"], "seq1/", "séq1/")
            np.savez(npz, file_names=np.char.encode(names, "utf-8"), ground_truths=data["ground_truths"])
        assert np.load(npz)["file_names"].dtype.kind == "S"
    as_bytes, _ = read(f"ltfed-split:{net}", tmp_path, "cache2")
    np.testing.assert_array_equal(as_bytes.steering_rad, as_text.steering_rad)
    np.testing.assert_array_equal(as_bytes.frames, as_text.frames)
    assert [c["condition"] for c in as_bytes.conditions] == ["images/seq0", "images/séq1", "images/seq2"]


@pytest.mark.parametrize("names, needles", [
    (np.array([b"images/seq1/\xff.jpg"] * 4), ("file_names[0] b'images/seq1/\\xff.jpg' is not UTF-8 text",)),
    (np.arange(4.0), ("'file_names' must hold text", "got dtype float64")),
])
def test_file_names_that_are_not_utf8_or_not_text_are_refused_naming_the_entry(tmp_path, names, needles):
    net = rd.split_dataset(tmp_path / "root", silos=2, seqs_per_silo=1, test_seqs=1, frames=4)
    np.savez(net / "train" / "1.npz", file_names=names, ground_truths=np.zeros(4))
    refused(f"ltfed-split:{net}", tmp_path, str(net / "train" / "1.npz"), *needles, "save the image paths as")


# ------------------------------------------------------------------------------ 5. a short CSV row


@pytest.mark.parametrize("kind, label, needle", [
    ("udacity", "HMB_0/interpolated.csv", "has 5 of the header's 12 columns (index,timestamp,width,height,"),
    ("folder", "ep1/steering.csv", "has 2 of the header's 3 columns (frame,steering,timestamp)"),
])
def test_a_row_shorter_than_its_header_is_refused_naming_its_line(tmp_path, kind, label, needle):
    source, root = dataset(kind, tmp_path / "data")
    target = root / label
    lines = target.read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:5 if kind == "udacity" else 2])  # cut off like an interrupted copy
    target.write_text("\n".join(lines) + "\n")
    refused(source, tmp_path, f"{target} line 4: {needle}", "complete the row or remove it")


# ------------------------------------------------------------------------------ 6. names and bytes that are not UTF-8


@any_bytes_names
@pytest.mark.parametrize("where", ["episode folder", "image file", "data root"])
def test_a_file_or_folder_name_that_is_not_utf8_is_refused_naming_it(tmp_path, where):
    if where == "episode folder":
        source, root = dataset("folder", tmp_path / "data")
        (root / "ep1").rename(bytes_name(root / "ep1", b"ep\xff"))
        needle = "/data/ep\\xff/f_000.png: the name 'ep\\xff' is not valid UTF-8; rename it"
    elif where == "image file":
        source, root = dataset("dronet", tmp_path / "data")
        image = root / "exp_1" / "images" / "frame_00002.jpg"
        image.rename(bytes_name(image, b"frame_\xe900002.jpg"))  # Latin-1, as an old camera tool wrote it
        needle = "/exp_1/images/frame_\\xe900002.jpg: the name 'frame_\\xe900002.jpg' is not valid UTF-8"
    else:
        source, _ = dataset("ltfed-split", bytes_name(tmp_path / "data", b"r\xffoot"))
        needle = "the name 'r\\xffoot' is not valid UTF-8"
    refused(source, tmp_path, needle)


@pytest.mark.parametrize("kind, label", [
    ("folder", "ep1/steering.csv"),
    ("udacity", "HMB_0/interpolated.csv"),
    ("udacity log", "sim/driving_log.csv"),
    ("dronet", "exp_1/sync_steering.txt"),
])
def test_bytes_that_are_not_utf8_in_a_label_file_are_refused_naming_the_line(tmp_path, kind, label):
    source, root = dataset(kind, tmp_path / "data")
    target = root / label
    lines = target.read_bytes().splitlines(keepends=True)
    lines[2] = lines[2].replace(b"0", b"\xe9", 1)  # Latin-1 e-acute
    target.write_bytes(b"".join(lines))
    refused(source, tmp_path, f"{target} line 3: byte 0xe9 is not UTF-8; save the file as UTF-8")


# ------------------------------------------------------------------------------ 7. a UTF-8 byte-order mark


@pytest.mark.parametrize("kind, label", [
    ("folder", "ep0/steering.csv"),
    ("udacity", "HMB_0/interpolated.csv"),
    ("udacity log", "sim/driving_log.csv"),
    ("dronet", "exp_0/sync_steering.txt"),
])
def test_a_utf8_byte_order_mark_is_accepted(tmp_path, kind, label):
    source, root = dataset(kind, tmp_path / "data")
    plain, _ = read(source, tmp_path)
    target = root / label
    target.write_bytes(codecs.BOM_UTF8 + target.read_bytes())  # as Excel and Notepad save "UTF-8"
    with_bom, _ = read(source, tmp_path, "cache2")
    np.testing.assert_array_equal(with_bom.steering_rad, plain.steering_rad)
    np.testing.assert_array_equal(with_bom.frames, plain.frames)


# ------------------------------------------------------------------------------ 8. symbolic links


@pytest.mark.parametrize("link", ["image", "episode folder", "label file", "split file", "images folder"])
def test_a_symlink_out_of_the_data_root_is_refused_naming_link_and_target(tmp_path, link):
    kind, relative = {"image": ("folder", "ep1/f_002.png"), "episode folder": ("folder", "ep1"),
                      "label file": ("folder", "ep1/steering.csv"),
                      "split file": ("ltfed-split", "carla_iros2025/train/1.npz"),
                      "images folder": ("dronet", "exp_1/images")}[link]
    source, root = dataset(kind, tmp_path / "data")
    dataset(kind, tmp_path / "elsewhere")
    path, target = root / relative, tmp_path / "elsewhere" / relative
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    path.symlink_to(target)
    refused(source, tmp_path, f"{path}: is a symbolic link to {target}, outside the data root {root}",
            "copy the target into the root or remove the link")


def test_links_that_stay_inside_the_data_root_are_followed(tmp_path):
    source, root = dataset("folder", tmp_path / "data")
    plain, _ = read(source, tmp_path)
    image = root / "ep1" / "f_002.png"
    image.unlink()
    image.symlink_to(Path("..") / "ep0" / "f_002.png")  # a relative link to the other episode's frame
    (tmp_path / "link").symlink_to(root)  # the data root itself may be a link
    recording, _ = read(f"folder:{tmp_path / 'link'}", tmp_path, "cache2")
    assert recording.n_frames == plain.n_frames == 8
    np.testing.assert_array_equal(recording.frames[6], plain.frames[2])
