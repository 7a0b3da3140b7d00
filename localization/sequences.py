"""Reading recorded sequences (the recorder's folder format) for evaluation and for training the CNN.

A sequence folder ``DIR`` holds:

- ``frames/000000.png ...``: RGB frames, one a file, named by their integer frame index;
- ``labels.csv``: header ``frame,node`` (extra columns are ignored), the true model node of every frame,
  by tree name or alias (aliases are resolved to tree names here);
- ``lumens.json`` (optional): ``{"frames": [{"frame": i, "lumens": [{"box": [x0, y0, x1, y1], ...}]}]}``,
  the ground-truth lumen boxes in pixels of the frames it lists (it may list only some frames);
- ``meta.json`` (optional): a JSON object describing how the sequence was made;
- ``depth/``, ``segmentation/``, ``normals/``, ``flow/`` (optional, :data:`EXTRAS_FOLDERS`; ``envs.record
  --extras``): per-frame ground truth, ``NNNNNN.png`` files named as the frames (``flow/`` for every frame but
  the last), their encodings and units in ``meta.json``'s ``extras`` and in :mod:`envs.extras`; not read here.

Sequences from elsewhere (real data) may lack the two optional files; callers skip what needs them.
Every frame file must be labelled and every label must have a frame file, each frame once: a mismatch
is a broken recording, and silently scoring a subset would make accuracies incomparable.

Unlike :func:`localization.train_siamese.load_sequence` (grayscale frames decoded up front, lumens
required, names not resolved), frames are decoded lazily, one at a time, in RGB: a 1000-frame sequence
is 200 MB decoded, and evaluation streams it once. Every problem is a :class:`SequenceError` whose
message is one line naming the offending file. :func:`write_recording` writes the format (for tests
and for converting other data).
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bronchosim.outputs import atomic_folder
from bronchosim.splits import is_test_sequence
from localization.frames import read_frame
from localization.tree import AirwayTree, UnknownNodeError
from localization.types import Box

EXTRAS_FOLDERS = ("depth", "segmentation", "normals", "flow")  # envs.record --extras: NNNNNN.png files, as frames/
RECORDING_ENTRIES = frozenset({"frames", "labels.csv", "lumens.json", "meta.json", *EXTRAS_FOLDERS})
_FRAME_FILE = re.compile(r"^[0-9]{6,}\.png$")
_FRAMES_TEMP = re.compile(r"^\.frames\.[0-9]+\.[A-Za-z0-9_]+\.tmp$")


class SequenceError(ValueError):
    """A missing or malformed sequence folder or file; the message is one line naming it."""


@dataclass(frozen=True)
class Recording:
    """One sequence folder: frame files in index order with their labels, optional lumens and metadata.

    ``lumens`` maps a frame index to its ground-truth lumen boxes, for the frames ``lumens.json`` lists
    (None without the file); ``meta`` is the parsed ``meta.json`` (None without it).
    """

    name: str
    path: Path
    frame_indices: tuple[int, ...]
    frame_files: tuple[Path, ...]
    labels: tuple[str, ...]
    lumens: dict[int, tuple[Box, ...]] | None
    meta: dict[str, Any] | None

    def __len__(self) -> int:
        return len(self.frame_indices)

    @property
    def is_test(self) -> bool:
        """Whether it is a test sequence: its ``meta.json`` anatomy lies in the test split of
        ``assets/datasets/splits.yaml``, or its ``meta.json`` says ``"split": "test"`` (training commands
        refuse those, :func:`bronchosim.splits.check_training_sequence`)."""
        return is_test_sequence(self.meta)

    def frames(self) -> Iterator[np.ndarray]:
        """The RGB uint8 frames in index order, decoded one at a time."""
        for path in self.frame_files:
            try:
                yield read_frame(path)
            except ValueError as exc:
                raise SequenceError(str(exc)) from None


def is_sequence_folder(path: Path) -> bool:
    return (path / "frames").is_dir()


def find_sequences(paths: Iterable[str | Path]) -> list[Path]:
    """Sequence folders given directly, or found anywhere below parent folders, sorted per argument.

    Hidden folders (the writers' ``.NAME.<pid>.<random>.tmp`` temporaries of a recording in progress) are skipped.
    """
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if not p.is_dir():
            raise SequenceError(f"{p}: no such folder")
        if is_sequence_folder(p):
            found.append(p)
            continue
        below = sorted(
            d
            for d in p.rglob("*")
            if d.is_dir() and is_sequence_folder(d) and not any(part.startswith(".") for part in d.relative_to(p).parts)
        )
        if not below:
            raise SequenceError(f"{p}: not a sequence folder (no frames/) and none below it")
        found.extend(below)
    return found


def load_recording(directory: str | Path, tree: AirwayTree) -> Recording:
    """Read and check a sequence folder (frames are only listed, not decoded)."""
    d = Path(directory)
    if not d.is_dir():
        raise SequenceError(f"{d}: no such folder")
    frames_dir = d / "frames"
    if not frames_dir.is_dir():
        raise SequenceError(f"{d}: missing frames/")
    files = _frame_files(frames_dir)
    labels = _read_labels(d / "labels.csv", tree)
    missing = sorted(set(labels) - set(files))
    if missing:
        raise SequenceError(f"{frames_dir}: no file for labelled frame {missing[0]} ({len(missing)} missing in all)")
    unlabelled = sorted(set(files) - set(labels))
    if unlabelled:
        raise SequenceError(f"{d / 'labels.csv'}: no label for frame {unlabelled[0]} ({len(unlabelled)} in all)")
    indices = tuple(sorted(files))
    lumens = _read_lumens(d / "lumens.json", set(indices)) if (d / "lumens.json").exists() else None
    meta = _read_meta(d / "meta.json") if (d / "meta.json").exists() else None
    return Recording(
        d.name, d, indices, tuple(files[i] for i in indices), tuple(labels[i] for i in indices), lumens, meta
    )


def _frame_files(frames_dir: Path) -> dict[int, Path]:
    files: dict[int, Path] = {}
    for p in frames_dir.glob("*.png"):
        if not p.stem.isdigit():
            raise SequenceError(f"{p}: frame files must be named by their index, e.g. 000000.png")
        index = int(p.stem)
        if index in files:
            raise SequenceError(f"{p}: frame {index} also in {files[index].name}")
        files[index] = p
    if not files:
        raise SequenceError(f"{frames_dir}: no frames (expected 000000.png ...)")
    return files


def _read_labels(path: Path, tree: AirwayTree) -> dict[int, str]:
    if not path.is_file():
        raise SequenceError(f"{path.parent}: missing labels.csv")
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    header = [h.strip() for h in rows[0]] if rows else []
    if "frame" not in header or "node" not in header:
        raise SequenceError(f"{path}: expected header frame,node, got {','.join(header) or 'an empty file'}")
    col_frame, col_node = header.index("frame"), header.index("node")
    labels: dict[int, str] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) <= max(col_frame, col_node):
            raise SequenceError(f"{path} line {line}: expected frame,node, got {','.join(row)}")
        raw_frame, raw_node = row[col_frame].strip(), row[col_node].strip()
        try:
            frame = int(raw_frame)
        except ValueError:
            raise SequenceError(f"{path} line {line}: frame {raw_frame!r} is not an integer") from None
        if frame in labels:
            raise SequenceError(f"{path} line {line}: frame {frame} labelled twice")
        try:
            labels[frame] = tree.resolve(raw_node)
        except UnknownNodeError as exc:
            raise SequenceError(f"{path} line {line}: {exc}") from None
    if not labels:
        raise SequenceError(f"{path}: no labelled frames")
    return labels


_LUMENS_FORMAT = '{"frames": [{"frame": 0, "lumens": [{"box": [x0, y0, x1, y1]}, ...]}, ...]}'


def _read_lumens(path: Path, indices: set[int]) -> dict[int, tuple[Box, ...]]:
    raw = _read_json(path)
    entries = raw.get("frames") if isinstance(raw, dict) else None
    if not isinstance(entries, list):
        raise SequenceError(f"{path}: expected {_LUMENS_FORMAT}")
    out: dict[int, tuple[Box, ...]] = {}
    for k, entry in enumerate(entries):
        try:
            frame = entry["frame"]
            boxes = tuple(Box(*(float(v) for v in lumen["box"])) for lumen in entry["lumens"])
            if not isinstance(frame, int) or isinstance(frame, bool):
                raise TypeError
        except (KeyError, TypeError, ValueError):
            raise SequenceError(
                f'{path}: frames[{k}] is not {{"frame": int, "lumens": [{{"box": [x0, y0, x1, y1]}}]}}'
            ) from None
        if frame not in indices:
            raise SequenceError(f"{path}: frames[{k}] is frame {frame}, which has no frame file")
        if frame in out:
            raise SequenceError(f"{path}: frame {frame} listed twice")
        if any(not (b.x1 > b.x0 and b.y1 > b.y0) for b in boxes):
            raise SequenceError(f"{path}: frame {frame} has an empty box (need x1 > x0 and y1 > y0)")
        out[frame] = boxes
    return out


def read_meta(directory: str | Path) -> dict[str, Any] | None:
    """The parsed ``meta.json`` of a sequence folder (None without one); :class:`SequenceError` when malformed."""
    path = Path(directory) / "meta.json"
    return _read_meta(path) if path.exists() else None


def _read_meta(path: Path) -> dict[str, Any]:
    raw = _read_json(path)
    if not isinstance(raw, dict):
        raise SequenceError(f"{path}: expected a JSON object")
    return raw


def _read_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise SequenceError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot read ({exc})") from None


def foreign_entries(path: Path) -> list[str]:
    """What the folder ``path`` holds that a recording does not write, as names relative to it, sorted.

    A recording writes only :data:`RECORDING_ENTRIES`: ``frames/`` and the extras folders of
    :data:`EXTRAS_FOLDERS` (folders of ``NNNNNN.png`` files), ``labels.csv``, ``lumens.json`` and ``meta.json``
    (regular files). Anything else is foreign: other entries, one of those names of the wrong kind (a folder
    ``labels.csv``, a symbolic link), and in ``frames/`` or an extras folder anything but ``NNNNNN.png`` files
    (listed as ``frames/NAME``, ``depth/NAME``, ...). A writer's own temporary for
    ``frames`` (``.frames.<pid>.<random>.tmp``, see :mod:`bronchosim.outputs`) is not listed.
    """
    foreign: list[str] = []
    for entry in path.iterdir():
        name = entry.name
        if _FRAMES_TEMP.match(name):
            continue
        if name not in RECORDING_ENTRIES or entry.is_symlink():
            foreign.append(name)
        elif name == "frames" or name in EXTRAS_FOLDERS:
            if not entry.is_dir():
                foreign.append(name)
                continue
            for f in entry.iterdir():
                if not (_FRAME_FILE.match(f.name) and f.is_file() and not f.is_symlink()):
                    foreign.append(f"{name}/{f.name}")
        elif not entry.is_file():
            foreign.append(name)
    return sorted(foreign)


def write_recording(
    directory: str | Path,
    frames: Iterable[np.ndarray],
    labels: Sequence[str],
    lumens: Sequence[Sequence[Box]] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write RGB ``frames`` (indices 0, 1, ...) with their labels, and optionally lumens and metadata.

    The inverse of :func:`load_recording`, for converting other data to this format and for tests. The
    folder is filled under a temporary name and renamed into place (:func:`bronchosim.outputs.atomic_folder`),
    so a failed write leaves nothing behind. An existing ``directory`` is replaced only if it holds nothing
    but a recording's files (:func:`foreign_entries`); otherwise ValueError, checked before anything is written.
    """
    out = Path(directory)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"{out}: exists and is not a folder; not replacing it")
    if out.is_dir():
        foreign = foreign_entries(out)
        if foreign:
            raise ValueError(f"{out}: holds files that are not a recording's ({_some(foreign)}); not replacing it")
    with atomic_folder(out) as tmp:
        (tmp / "frames").mkdir()
        n = 0
        for n, frame in enumerate(frames, start=1):
            cv2.imwrite(str(tmp / "frames" / f"{n - 1:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if n != len(labels) or (lumens is not None and len(lumens) != n):
            raise ValueError(
                f"{n} frames but {len(labels)} labels" + ("" if lumens is None else f", {len(lumens)} lumen lists")
            )
        with open(tmp / "labels.csv", "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(["frame", "node"])
            writer.writerows(enumerate(labels))
        if lumens is not None:
            entries = [
                {"frame": i, "lumens": [{"box": [float(v) for v in box]} for box in boxes]}
                for i, boxes in enumerate(lumens)
            ]
            (tmp / "lumens.json").write_text(json.dumps({"frames": entries}), encoding="utf-8")
        if meta is not None:
            (tmp / "meta.json").write_text(json.dumps(dict(meta), indent=2), encoding="utf-8")
    return out


def _some(names: list[str], limit: int = 3) -> str:
    """The first few of ``names`` for a one-line message."""
    more = len(names) - limit
    return ", ".join(names[:limit]) + (f" and {more} more" if more > 0 else "")
