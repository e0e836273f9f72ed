"""`dronet:PATH`: DroNet-style experiment folders (Loquercio et al., 2018).

    <root>/<experiment>/images/*.jpg|*.png
    <root>/<experiment>/sync_steering.txt

As DroNet's loader reads it: `sync_steering.txt` has one header/comment line (skipped when it is
not numeric, e.g. `# angle,torque,speed,lat,long,alt`), then one comma- (or space-) separated row
per image whose first column is the steering angle in radians; images are matched to rows in the
order of the first number in their file name (`frame_00012.jpg` -> 12). The counts must agree.
Experiments with only `labels.txt` are DroNet's collision experiments: skipped, with a note.
PATH may also be a single experiment folder. Each experiment is one sequence (cut at frame-number
gaps above gap_factor x the median step), its condition the experiment's name.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ltfed.data.readers.base import (IMAGE_SUFFIXES, EpisodeSpec, Listing, ReaderConfig, cut, gap_breaks, parse_float,
                                     read_text, require_dir)
from ltfed.errors import DataError

_FIRST_NUMBER = re.compile(r"\d+")


def read_steering(path: Path, root: Path) -> np.ndarray:
    """(n,) float64: the first column of every data row of a sync_steering.txt under the data root."""
    values: list[float] = []
    seen_row = False
    for number, line in enumerate(read_text(path, root).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        first = re.split(r"[,\s;]+", line)[0]
        if not seen_row:
            seen_row = True
            try:
                float(first)
            except ValueError:
                continue  # a header line without '#'
        values.append(parse_float(first, f"{path} line {number}"))
    return np.asarray(values, dtype=np.float64)


def _image_key(name: str) -> tuple[int, str]:
    m = _FIRST_NUMBER.search(Path(name).stem)
    return (int(m.group()) if m else -1), name


def read_experiment(folder: Path, root: Path, config: ReaderConfig) -> list[EpisodeSpec]:
    images = sorted((p.name for p in (folder / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                    key=_image_key)
    steering = read_steering(folder / "sync_steering.txt", root)
    if len(images) != len(steering):
        raise DataError(f"{folder}: {len(images)} images but {len(steering)} steering values in sync_steering.txt; "
                        f"every image needs exactly one row")
    if not images:
        raise DataError(f"{folder}: no images in images/")
    name = str(folder.relative_to(root)) if folder != root else folder.name
    spec = EpisodeSpec(files=[str(folder / "images" / i) for i in images], steering=steering,
                       info={"condition": name.replace("\\", "/"), "source": str(folder / "sync_steering.txt")})
    numbers = [_image_key(i)[0] for i in images]
    breaks = gap_breaks(np.asarray(numbers, np.float64), config.gap_factor) if min(numbers) >= 0 else None
    pieces = cut(spec, breaks) if breaks is not None else [spec]
    for piece in pieces:
        piece.info["group"] = str(folder)
    return pieces


def read(path: Path, config: ReaderConfig, option: str) -> Listing:
    require_dir(path, "dronet", "a folder of experiment folders (each with images/ and sync_steering.txt) or at one "
                                "experiment folder")
    if (path / "images").is_dir():
        experiments, root = [path], path.parent
    else:
        experiments, root = sorted(p for p in path.iterdir() if (p / "images").is_dir()), path
    notes, episodes = [], []
    for folder in experiments:
        if (folder / "sync_steering.txt").exists():
            episodes += read_experiment(folder, root, config)
        elif (folder / "labels.txt").is_file():
            notes.append(f"{folder}: a collision experiment (labels.txt, no sync_steering.txt): skipped")
        else:
            raise DataError(f"{folder}: has images/ but no sync_steering.txt; add the steering file")
    if not episodes:
        raise DataError(f"dronet:{path}: no experiment folder with images/ and sync_steering.txt")
    return Listing(root=root, episodes=episodes, notes=notes)
