"""The decode cache: decode once, memory-mapped reads, invalidation by edits, resumable builds."""

from __future__ import annotations

import os

import numpy as np
import pytest
import realdata as rd

import ltfed.data.readers.decode as decode
from ltfed.data.readers import ReaderConfig, read_source
from ltfed.errors import DataError

TINY = ReaderConfig(image_height=16, image_width=32, workers=2)


@pytest.fixture
def count_decodes(monkeypatch):
    """Counts calls of decode.decode_frame (the only place an image is decoded)."""
    calls = []
    real = decode.decode_frame

    def counting(path, *args):
        calls.append(path)
        return real(path, *args)

    monkeypatch.setattr(decode, "decode_frame", counting)
    return calls


def test_decode_frame_crops_then_resizes_and_reports_the_source(tmp_path):
    path = rd.write_image(tmp_path / "a.png", 0, 0, size=(40, 30))
    frame, size, mode = decode.decode_frame(str(path), 16, 32, (0, 0, 0, 0))
    assert frame.shape == (16, 32, 3) and frame.dtype == np.uint8 and size == (40, 30) and mode == "RGB"
    # top half black, bottom half white: cropping the top 15 rows leaves only white
    from PIL import Image

    image = Image.new("RGB", (40, 30))
    image.paste((255, 255, 255), (0, 15, 40, 30))
    image.save(tmp_path / "b.png")
    frame, _, _ = decode.decode_frame(str(tmp_path / "b.png"), 8, 16, (15, 0, 0, 0))
    assert frame.min() == 255
    with pytest.raises(ValueError, match="crop"):
        decode.decode_frame(str(tmp_path / "b.png"), 8, 16, (20, 20, 0, 0))


def test_the_second_read_decodes_nothing_and_returns_a_memmap(tmp_path, count_decodes):
    root = rd.folder_dataset(tmp_path / "d", episodes=2, frames=10, suffix=".jpg")
    first, report = read_source(f"folder:{root}", TINY, tmp_path / "cache")
    assert len(count_decodes) == 20 and report.decoded == 20
    second, report = read_source(f"folder:{root}", TINY, tmp_path / "cache")
    assert len(count_decodes) == 20 and report.decoded == 0  # nothing decoded again
    assert isinstance(second.frames, np.memmap) and not second.frames.flags.writeable
    np.testing.assert_array_equal(first.frames, second.frames)
    cache = next((tmp_path / "cache").glob("frames-*"))
    assert sorted(p.name for p in cache.iterdir()) == ["frames.npy", "meta.json"]  # nothing half-written left


def test_an_edited_file_or_another_size_or_crop_is_a_new_cache(tmp_path, count_decodes):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=6)
    read_source(f"folder:{root}", TINY, tmp_path / "cache")
    assert len(count_decodes) == 6
    edited = root / "ep0" / "f_003.png"
    rd.write_image(edited, 0, 30)
    os.utime(edited, ns=(1, 1))  # a different mtime even on a coarse-clock file system
    recording, _ = read_source(f"folder:{root}", TINY, tmp_path / "cache")
    assert len(count_decodes) == 12 and abs(int(recording.frames[3, 8, 16, 0]) - rd.red(30)) <= 3
    read_source(f"folder:{root}", ReaderConfig(image_height=16, image_width=24), tmp_path / "cache")
    read_source(f"folder:{root}", ReaderConfig(image_height=16, image_width=32, crop=(2, 0, 0, 0)), tmp_path / "cache")
    assert len(count_decodes) == 24
    assert len(list((tmp_path / "cache").glob("frames-*"))) == 4


class Interrupted(BaseException):
    pass


def decode_dying_at(monkeypatch, call: int) -> list:
    """`decode.decode_frame` raising Interrupted at its `call`-th call; returns the paths it was called on."""
    real, calls = decode.decode_frame, []

    def dies(path, *args):
        calls.append(path)
        if len(calls) == call:
            raise Interrupted
        return real(path, *args)

    monkeypatch.setattr(decode, "decode_frame", dies)
    return calls


def test_an_interrupted_build_resumes_where_it_stopped(tmp_path, monkeypatch):
    monkeypatch.setattr(decode, "CHUNK_FRAMES", 4)
    root = rd.folder_dataset(tmp_path / "d", episodes=2, frames=7)
    real, calls = decode.decode_frame, decode_dying_at(monkeypatch, 9)  # like Ctrl-C in the middle of chunk 2
    config = ReaderConfig(image_height=16, image_width=32, workers=1)
    with pytest.raises(Interrupted):
        read_source(f"folder:{root}", config, tmp_path / "cache")
    cache = next((tmp_path / "cache").glob("frames-*"))
    assert not (cache / "meta.json").exists() and not (cache / "frames.npy").exists()  # not a complete cache
    assert sorted(p.name for p in (cache / "chunks").iterdir()) == ["0.json", "1.json"]

    calls.clear()
    monkeypatch.setattr(decode, "decode_frame", lambda path, *args: (calls.append(path), real(path, *args))[1])
    resumed, report = read_source(f"folder:{root}", config, tmp_path / "cache")
    assert len(calls) == 14 - 8 and report.decoded == 6  # chunks 0 and 1 were kept
    fresh, _ = read_source(f"folder:{root}", config, tmp_path / "fresh")
    np.testing.assert_array_equal(resumed.frames, fresh.frames)
    assert sorted(p.name for p in cache.iterdir()) == ["frames.npy", "meta.json"]


def test_bad_frames_are_remembered_by_the_cache(tmp_path, count_decodes):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=6)
    (root / "ep0" / "f_002.png").write_bytes(b"garbage")
    config = ReaderConfig(image_height=16, image_width=32, on_bad_frame="skip")
    _, first = read_source(f"folder:{root}", config, tmp_path / "cache")
    _, second = read_source(f"folder:{root}", config, tmp_path / "cache")
    assert first.skipped == second.skipped == 1 and second.decoded == 0 and len(count_decodes) == 6


@pytest.mark.parametrize("name", ["frames.npy", "meta.json"])
def test_a_truncated_cache_file_is_refused_naming_the_cache_folder(tmp_path, name):
    root = rd.folder_dataset(tmp_path / "d", episodes=1, frames=6)
    read_source(f"folder:{root}", TINY, tmp_path / "cache")
    cache = next((tmp_path / "cache").glob("frames-*"))
    data = (cache / name).read_bytes()
    (cache / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as excinfo:
        read_source(f"folder:{root}", TINY, tmp_path / "cache")
    rd.one_line_error(excinfo, f"{cache}: unreadable frame cache", "delete the folder to rebuild it")


def test_an_unreadable_chunk_record_of_an_interrupted_build_is_decoded_again(tmp_path, monkeypatch):
    monkeypatch.setattr(decode, "CHUNK_FRAMES", 4)
    root = rd.folder_dataset(tmp_path / "d", episodes=2, frames=5)
    real, calls = decode.decode_frame, decode_dying_at(monkeypatch, 5)
    with pytest.raises(Interrupted):
        read_source(f"folder:{root}", TINY, tmp_path / "cache")
    record = next((tmp_path / "cache").glob("frames-*/chunks/0.json"))
    record.write_text('{"sizes": [[40, 3')  # cut short by a full disk
    calls.clear()
    monkeypatch.setattr(decode, "decode_frame", lambda path, *args: (calls.append(path), real(path, *args))[1])
    resumed, report = read_source(f"folder:{root}", TINY, tmp_path / "cache")
    assert len(calls) == report.decoded == 10
    fresh, _ = read_source(f"folder:{root}", TINY, tmp_path / "fresh")
    np.testing.assert_array_equal(resumed.frames, fresh.frames)
