"""`ltfed-split:PATH[#network]`: the official LTTD split layout.

    <root>/<network>_iros2025/train/0.npz ... train/<K-1>.npz   one file per silo
    <root>/<network>_iros2025/train/train.npz                  all silos (used only without silo files)
    <root>/<network>_iros2025/test/test.npz

Each .npz holds `file_names` (n,) image paths relative to `<root>` (the data root) and
`ground_truths` (n,) steering angles. File names are str arrays or bytes (dtype S, as Python 2
tools saved them) decoded as UTF-8; bytes that are not UTF-8 are refused, naming the entry.
PATH is either `<root>` (then `#network` or `data.reader.network` picks the folder when it
holds several) or the `<network>_iros2025` folder itself (then `<root>` is its parent). Within a
file, frames are sorted by file name (numbers compared as numbers) and a sequence ends where the
folder part of the name changes or the numeric frame id jumps by more than gap_factor x its
median step. Silo files define the silos: train episodes get `"silo": k` and `"split": "train"`,
test episodes `"split": "test"`.
"""

from __future__ import annotations

import re
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ltfed.data.readers.base import (EpisodeSpec, Listing, ReaderConfig, check_links, cut, frame_number, gap_breaks,
                                     inside, natural_key, require_dir, require_file)
from ltfed.errors import DataError

SUFFIX = "_iros2025"
KEYS = ("file_names", "ground_truths")


def find_network(path: Path, network: str) -> tuple[Path, Path]:
    """(data root, network folder) for PATH (a root of `*_iros2025` folders, or one of them)."""
    require_dir(path, "ltfed-split", f"the data root holding <network>{SUFFIX}/ folders or at one of them")
    if path.name.endswith(SUFFIX) and (path / "train").is_dir():
        if network and path.name != network + SUFFIX:
            raise DataError(f"ltfed-split:{path}: the folder is network {path.name[:-len(SUFFIX)]!r}, "
                            f"not the requested {network!r}; drop the #network part or point at the root")
        return path.parent, path
    found = sorted(p.name[:-len(SUFFIX)] for p in path.glob(f"*{SUFFIX}") if p.is_dir())
    if network:
        if network not in found:
            raise DataError(f"ltfed-split:{path}: no {network}{SUFFIX}/ folder; found: {found or 'none'}")
        return path, path / f"{network}{SUFFIX}"
    if len(found) == 1:
        return path, path / f"{found[0]}{SUFFIX}"
    if not found:
        raise DataError(f"ltfed-split:{path}: holds no <network>{SUFFIX}/ folder; point at the folder holding "
                        f"them or at one of them")
    raise DataError(f"ltfed-split:{path}: holds several networks {found}; pick one with "
                    f"ltfed-split:{path}#<network> or data.reader.network")


def load_npz(path: Path, allow_pickle: bool, root: Path) -> tuple[list[str], np.ndarray]:
    """(file names, (n,) float64 steering) of one split file under the data root; DataError for a
    truncated or corrupt file, missing keys, names that are not text, or mismatched lengths."""
    check_links(root, [path])
    require_file(path)
    try:
        with open(path, "rb") as handle:
            if handle.read(2) != b"PK":
                raise DataError(f"{path}: not an .npz file (it does not start as a zip archive); write it with "
                                f"numpy.savez")
        with np.load(path, allow_pickle=allow_pickle) as data:
            missing = [k for k in KEYS if k not in data.files]
            if missing:
                raise DataError(f"{path}: missing array(s) {missing} (found {sorted(data.files)}); an LTTD split "
                                f"file needs 'file_names' and 'ground_truths'")
            names, truths = data["file_names"], data["ground_truths"]
    except DataError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise DataError(f"{path}: holds pickled object arrays; re-save it with string arrays or set "
                            f"data.reader.allow_pickle=true if you trust the file") from None
        raise DataError(f"{path}: not a readable .npz file ({exc}); it is corrupt or truncated, "
                        f"copy or write it again") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise DataError(f"{path}: not a readable .npz file ({exc}); it is corrupt or truncated, "
                        f"copy or write it again") from None
    names = np.asarray(names).reshape(-1)
    truths = np.asarray(truths)
    if truths.ndim > 1 and truths.size == names.size:
        truths = truths.reshape(-1)  # (n, 1) columns are common
    if truths.ndim != 1 or truths.shape[0] != names.shape[0]:
        raise DataError(f"{path}: 'file_names' has {names.shape[0]} entries but 'ground_truths' has shape "
                        f"{truths.shape}; they must have one steering value per file")
    try:
        steering = truths.astype(np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: 'ground_truths' is not numeric (dtype {truths.dtype})") from None
    return _file_names(path, names), steering


def _file_names(path: Path, names: np.ndarray) -> list[str]:
    """`file_names` as text: str arrays as they are, bytes (dtype S, or bytes objects) decoded as UTF-8."""
    if names.dtype.kind == "U" or names.size == 0:
        return names.tolist()
    if names.dtype.kind not in "SO":
        raise DataError(f"{path}: 'file_names' must hold text (dtype U or S), got dtype {names.dtype}; "
                        f"save the image paths as strings")
    out = []
    for i, name in enumerate(names.tolist()):
        if isinstance(name, bytes):
            try:
                name = name.decode("utf-8")
            except UnicodeDecodeError:
                raise DataError(f"{path}: file_names[{i}] {name!r} is not UTF-8 text; save the image paths as "
                                f"UTF-8 strings") from None
        if not isinstance(name, str):
            raise DataError(f"{path}: file_names[{i}] is {type(name).__name__} {name!r}, not an image path; "
                            f"save the image paths as strings")
        out.append(name)
    return out


def sequences(names: list[str], steering: np.ndarray, root: Path, source: Path, info: dict,
              gap_factor: float) -> list[EpisodeSpec]:
    """The sequences of one split file: name-sorted, cut at folder changes and frame-id gaps."""
    order = sorted(range(len(names)), key=lambda i: natural_key(names[i]))
    names = [names[i] for i in order]
    steering = steering[order]
    where = str(source)
    folders = [str(Path(n).parent) for n in names]
    breaks = np.zeros(len(names), dtype=bool)
    start = 0
    for i in range(1, len(names) + 1):
        if i == len(names) or folders[i] != folders[start]:
            breaks[start] = True
            ids = [frame_number(n) for n in names[start:i]]
            if all(x is not None for x in ids):
                breaks[start:i] |= gap_breaks(np.asarray(ids, dtype=np.float64), gap_factor)
            start = i
    files = [inside(root, n, where) for n in names]
    whole = EpisodeSpec(files=files, steering=steering, info=dict(info))
    out = []
    for piece in cut(whole, breaks):
        rel = Path(piece.files[0]).parent.relative_to(root)
        piece.info["condition"] = str(rel).replace("\\", "/")
        out.append(piece)
    return out


def read(path: Path, config: ReaderConfig, option: str) -> Listing:
    root, net = find_network(path, option or config.network)
    train_dir = net / "train"
    silo_files = {}
    for p in train_dir.glob("*.npz"):
        if re.fullmatch(r"\d+", p.stem):
            silo_files[int(p.stem)] = p
    notes = []
    episodes: list[EpisodeSpec] = []
    if silo_files:
        expected = list(range(len(silo_files)))
        if sorted(silo_files) != expected:
            raise DataError(f"{train_dir}: silo files must be 0.npz .. {len(silo_files) - 1}.npz without gaps, "
                            f"found {sorted(silo_files)}")
        total = 0
        for k in expected:
            names, steering = load_npz(silo_files[k], config.allow_pickle, root)
            if not names:
                raise DataError(f"{silo_files[k]}: silo {k} is empty; every silo needs frames (remove the file "
                                f"and renumber, or add its frames)")
            total += len(names)
            episodes += sequences(names, steering, root, silo_files[k],
                                  {"source": str(silo_files[k]), "split": "train", "silo": k}, config.gap_factor)
        whole = train_dir / "train.npz"
        if whole.exists():
            names, _ = load_npz(whole, config.allow_pickle, root)
            if len(names) != total:
                notes.append(f"{whole} lists {len(names)} frames but the silo files {total}; the silo files are used")
    elif (train_dir / "train.npz").exists():
        names, steering = load_npz(train_dir / "train.npz", config.allow_pickle, root)
        notes.append(f"{train_dir}: no silo files (0.npz, 1.npz, ...): train.npz is read without silo labels")
        episodes += sequences(names, steering, root, train_dir / "train.npz",
                              {"source": str(train_dir / "train.npz"), "split": "train"}, config.gap_factor)
    else:
        raise DataError(f"{train_dir}: no silo files (0.npz, 1.npz, ...) and no train.npz")
    test = net / "test" / "test.npz"
    if not test.exists():
        raise DataError(f"{test}: missing; the LTTD layout needs test/test.npz")
    names, steering = load_npz(test, config.allow_pickle, root)
    if not names:
        raise DataError(f"{test}: the test split is empty")
    episodes += sequences(names, steering, root, test, {"source": str(test), "split": "test"}, config.gap_factor)
    return Listing(root=root, episodes=episodes, notes=notes)
