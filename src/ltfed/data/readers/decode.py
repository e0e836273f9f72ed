"""Decode, crop and resize image files once, into a memory-mapped uint8 cache.

`decode_cached(files, height, width, crop, cache_dir)` returns (n, height, width, 3) uint8 frames
(a read-only memmap) and per-frame facts: the source size, the source mode, and the decode error
(None when the frame decoded). The cache folder `cache_dir/frames-<key>/` is keyed by the file
list, each file's size and mtime, the target size, the crop and `DECODE_VERSION`: an edited file
gives a new key, so a second run with unchanged files decodes nothing.

Building is chunked (`CHUNK_FRAMES` frames): each chunk is decoded by a thread pool (PIL
releases the GIL while decoding and resizing), written into `frames.npy.partial`, flushed, and
then recorded by an atomically written `chunks/<i>.json`. An interrupted build resumes at the
first unrecorded chunk. When every chunk is done the partial file is renamed to `frames.npy` and
`meta.json` is written last (atomically): only a folder with `meta.json` is a complete cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from PIL import Image

from ltfed.errors import DataError
from ltfed.io import write_json

DECODE_VERSION = 1  # bump when decoding changes its output (invalidates caches)
CHUNK_FRAMES = 256


@dataclass
class DecodeInfo:
    """Per-frame facts of a decode. sizes: (n, 2) int32 source (width, height), 0 where unreadable;
    modes: source PIL modes ("RGB", "L", "RGBA", ...); errors: index -> message of frames that failed."""

    sizes: np.ndarray
    modes: list[str]
    errors: dict[int, str]
    decoded: int  # frames decoded by this call (0: everything came from the cache)
    path: Path


def decode_frame(path: str, height: int, width: int,
                 crop: tuple[int, int, int, int]) -> tuple[np.ndarray, tuple[int, int], str]:
    """One image file -> ((height, width, 3) uint8 RGB, source (width, height), source mode).

    crop (top, bottom, left, right) is cut in source pixels before the bilinear resize. JPEGs are
    decoded at the smallest power-of-two reduction still at least the target size (`draft`).
    Raises OSError/ValueError for an unreadable, truncated or too-small image.
    """
    with Image.open(path) as image:
        return fit_image(image, height, width, crop)


def fit_image(image: Image.Image, height: int, width: int,
              crop: tuple[int, int, int, int]) -> tuple[np.ndarray, tuple[int, int], str]:
    """An opened image (a file's, or one decoded from a recording's message) cropped and resized as
    `decode_frame` does: ((height, width, 3) uint8 RGB, source (width, height), source mode)."""
    top, bottom, left, right = crop
    src_w, src_h = image.size
    mode = image.mode
    box_w, box_h = src_w - left - right, src_h - top - bottom
    if box_w < 1 or box_h < 1:
        raise ValueError(f"crop {crop} leaves nothing of the {src_w}x{src_h} image")
    if image.format == "JPEG":
        image.draft("RGB", (-(-width * src_w // box_w), -(-height * src_h // box_h)))
    scale_x, scale_y = image.size[0] / src_w, image.size[1] / src_h
    if image.mode != "RGB":
        image = image.convert("RGB")
    box = (round(left * scale_x), round(top * scale_y), round((src_w - right) * scale_x),
           round((src_h - bottom) * scale_y))
    if box != (0, 0, *image.size):
        image = image.crop(box)  # before resizing: the filter must not reach into the cut-off part
    resized = image.resize((width, height), Image.BILINEAR)
    return np.asarray(resized, dtype=np.uint8), (src_w, src_h), mode


def file_stats(files: list[str]) -> list[tuple[int, int] | None]:
    """(size in bytes, mtime in ns) of each file, None where it does not exist."""
    stats = []
    for name in files:
        try:
            st = os.stat(name)
            stats.append((int(st.st_size), int(st.st_mtime_ns)))
        except OSError:
            stats.append(None)
    return stats


def cache_key(files: list[str], stats: list, height: int, width: int, crop: tuple[int, ...]) -> str:
    """16 hex digits of sha256 over the decode version, size, crop, and every file name and stat."""
    digest = hashlib.sha256(json.dumps([DECODE_VERSION, height, width, list(crop)]).encode())
    for name, stat in zip(files, stats):
        digest.update(f"{name}\0{stat}\n".encode())
    return digest.hexdigest()[:16]


def _decode_one(args: tuple[str, int, int, tuple]) -> tuple[np.ndarray | None, tuple[int, int], str, str | None]:
    path, height, width, crop = args
    try:
        frame, size, mode = decode_frame(path, height, width, crop)  # looked up at call time (tests patch it)
        return frame, size, mode, None
    except Exception as exc:  # noqa: BLE001 - any decoder failure is a bad frame, reported by name
        return None, (0, 0), "", f"{type(exc).__name__}: {exc}"


def decode_cached(files: list[str], height: int, width: int, crop: tuple[int, int, int, int],
                  cache_dir: str | Path, *, workers: int = 1, stop_at_error: bool = False,
                  progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, DecodeInfo]:
    """Frames (n, height, width, 3) uint8 (read-only memmap) for `files`, decoded at most once.

    stop_at_error: return as soon as a chunk holds a failed frame (what is done is kept for the
    next run); the frames array is then None. progress(done, total) is called after each chunk.
    """
    key = cache_key(files, file_stats(files), height, width, crop)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        return build_cache(Path(cache_dir) / f"frames-{key}", key, len(files), height, width, crop,
                           lambda a, b: list(pool.map(_decode_one, [(files[i], height, width, crop)
                                                                    for i in range(a, b)])),
                           stop_at_error=stop_at_error, progress=progress)


ChunkResults = list[tuple[np.ndarray | None, tuple[int, int], str, str | None]]  # (frame, size, mode, error)


def build_cache(folder: Path, key: str, n: int, height: int, width: int, crop: tuple[int, ...],
                decode_chunk: Callable[[int, int], ChunkResults], *,
                skip_chunk: Callable[[int, int], None] | None = None, stop_at_error: bool = False,
                progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray | None, DecodeInfo]:
    """The frame cache `folder` of n frames (module docstring), built chunk by chunk where it is not complete:
    decode_chunk(a, b) gives frames a..b-1 as (frame, source size, mode, error) each; skip_chunk(a, b) is called
    instead for a chunk an interrupted build already recorded (a stream reader consumes its frames there)."""
    if (folder / "meta.json").is_file():
        return _open_complete(folder, n, height, width)
    folder.mkdir(parents=True, exist_ok=True)
    chunks_dir = folder / "chunks"
    chunks_dir.mkdir(exist_ok=True)
    partial = folder / "frames.npy.partial"
    frames = PartialFrames(partial, (n, height, width, 3), chunks_dir)
    n_chunks = -(-n // CHUNK_FRAMES)
    decoded = 0
    errors: dict[int, str] = {}
    for c in range(n_chunks):
        a, b = c * CHUNK_FRAMES, min(n, (c + 1) * CHUNK_FRAMES)
        record = chunks_dir / f"{c}.json"
        done = _chunk_record(record)
        if done is not None:
            errors.update({int(k): v for k, v in done["errors"].items()})
            if skip_chunk is not None:
                skip_chunk(a, b)
            continue
        results = decode_chunk(a, b)
        chunk = np.zeros((b - a, height, width, 3), dtype=np.uint8)
        chunk_errors = {}
        for offset, (frame, _, _, error) in enumerate(results):
            if error is None:
                chunk[offset] = frame
            else:
                chunk_errors[a + offset] = error
        frames.write(a, chunk)
        frames.flush()  # the frames are on disk before the record says the chunk is done
        decoded += b - a
        write_json(record, {"sizes": [list(r[1]) for r in results], "modes": [r[2] for r in results],
                            "errors": {str(k): v for k, v in chunk_errors.items()}})
        errors.update(chunk_errors)
        if progress:
            progress(b, n)
        if stop_at_error and chunk_errors:
            frames.close()
            return None, DecodeInfo(np.zeros((n, 2), np.int32), [""] * n, errors, decoded, folder)
    sizes, modes = [], []
    for c in range(n_chunks):
        done = json.loads((chunks_dir / f"{c}.json").read_text())
        sizes += done["sizes"]
        modes += done["modes"]
    frames.close()
    os.replace(partial, folder / "frames.npy")
    write_json(folder / "meta.json", {"key": key, "decode_version": DECODE_VERSION, "n_frames": n,
                                      "height": height, "width": width, "crop": list(crop), "sizes": sizes,
                                      "modes": modes, "errors": {str(k): v for k, v in sorted(errors.items())}})
    shutil.rmtree(chunks_dir, ignore_errors=True)
    out, info = _open_complete(folder, n, height, width)
    info.decoded = decoded
    return out, info


def _chunk_record(record: Path) -> dict | None:
    """A finished chunk's record; None when it is absent or unreadable (the chunk is decoded again)."""
    try:
        done = json.loads(record.read_text())
    except (OSError, ValueError):
        return None
    return done if isinstance(done, dict) and {"sizes", "modes", "errors"} <= done.keys() else None


class PartialFrames:
    """The frames file of a build in progress (`frames.npy.partial`), written chunk by chunk with plain file writes:
    a memory map would keep every page written in this process's resident memory until the build ends, so a
    recording larger than memory would look as if it needed its size in RAM."""

    def __init__(self, partial: Path, shape: tuple[int, ...], chunks_dir: Path) -> None:
        frames = _open_partial(partial, shape, chunks_dir)  # a valid partial file (or a new one), its header
        self.offset, self.frame_bytes = int(frames.offset), int(np.prod(shape[1:]))
        del frames
        self.handle = open(partial, "r+b")

    def write(self, start: int, frames: np.ndarray) -> None:
        """Frames (k, H, W, 3) uint8 at rows start..start+k."""
        self.handle.seek(self.offset + start * self.frame_bytes)
        self.handle.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())

    def flush(self) -> None:
        """On disk before a chunk's record says it is done."""
        self.handle.flush()
        os.fsync(self.handle.fileno())

    def close(self) -> None:
        self.handle.close()


def _open_partial(partial: Path, shape: tuple[int, ...], chunks_dir: Path) -> np.ndarray:
    """The partial frames file of a build in progress, or a new one (then no chunk counts as done)."""
    if partial.is_file():
        try:
            frames = np.lib.format.open_memmap(partial, mode="r+")
            if frames.shape == shape and frames.dtype == np.uint8:
                return frames
        except (OSError, ValueError):
            pass
    for record in chunks_dir.glob("*.json"):
        record.unlink()
    return np.lib.format.open_memmap(partial, mode="w+", dtype=np.uint8, shape=shape)


def _open_complete(folder: Path, n: int, height: int, width: int) -> tuple[np.ndarray, DecodeInfo]:
    try:
        meta = json.loads((folder / "meta.json").read_text())
        frames = np.load(folder / "frames.npy", mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise DataError(f"{folder}: unreadable frame cache ({exc}); delete the folder to rebuild it") from exc
    try:
        info = DecodeInfo(sizes=np.asarray(meta["sizes"], dtype=np.int32).reshape(n, 2), modes=list(meta["modes"]),
                          errors={int(k): v for k, v in meta["errors"].items()}, decoded=0, path=folder)
    except (KeyError, TypeError, ValueError, AttributeError):
        info = None
    if info is None or frames.shape != (n, height, width, 3) or len(info.modes) != n:
        raise DataError(f"{folder}: frame cache does not match its file list; delete the folder to rebuild it")
    return frames, info
