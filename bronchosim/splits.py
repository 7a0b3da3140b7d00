"""The anatomy splits of ``assets/datasets/splits.yaml``: which anatomies are for training, validation and test.

``train`` anatomies give weights, ``validation`` anatomies constants and the choice between variants, and
``test`` anatomies are reported, never used to choose. :func:`split_of` says which split an anatomy lies in
(None: in none); :func:`check_not_test` and :func:`check_training_sequence` raise a one-line
:class:`~bronchosim.cli.InputError` naming the anatomy (and the sequence) where a tuning or training command
is given a test anatomy. Both ``localization`` and ``agents`` use this module: it reads a YAML file and
imports neither the simulator nor the localizer.

An anatomy is a procedural seed (``int``; ``"12"`` is read as 12), an imported airway's name (``"patient1"``)
or a seeded variation of one (``"patient1:7"``), as ``meta.json`` and the set files write them.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bronchosim.cli import InputError

SPLITS_FILE = Path(__file__).resolve().parents[1] / "assets" / "datasets" / "splits.yaml"
SPLITS = ("train", "validation", "test")
_SHOWN = "assets/datasets/splits.yaml"


def anatomy_key(anatomy: object) -> int | str | None:
    """``anatomy`` as the splits file keys it: an int for a seed (``12`` or ``"12"``), the stripped name
    otherwise; None for what is no anatomy (a bool, a float, an empty name, None)."""
    if isinstance(anatomy, bool):
        return None
    if isinstance(anatomy, int):
        return anatomy
    if isinstance(anatomy, str) and anatomy.strip():
        text = anatomy.strip()
        return int(text) if text.isdigit() else text
    return None


def _entries(value: object, where: str) -> list[int | str]:
    """The anatomies of one split's list: seeds, ``A-B`` spans of seeds, names and ``NAME:SEED`` variations."""
    if not isinstance(value, list):
        raise InputError(f"{where}: expected a list of anatomies (seeds, A-B spans, names, NAME:SEED)")
    out: list[int | str] = []
    for item in value:
        low, dash, high = item.partition("-") if isinstance(item, str) else ("", "", "")
        if dash and low.strip().isdigit() and high.strip().isdigit():
            if int(low) > int(high):
                raise InputError(f"{where}: {item!r} is an empty span")
            out.extend(range(int(low), int(high) + 1))
            continue
        key = anatomy_key(item)
        if key is None or (isinstance(key, int) and key < 0):
            raise InputError(f"{where}: {item!r} is not an anatomy (a seed >= 0, A-B, a name or NAME:SEED)")
        out.append(key)
    return out


@functools.lru_cache(maxsize=8)
def load_splits(path: Path = SPLITS_FILE) -> dict[int | str, str]:
    """Every anatomy of the splits file with its split. A malformed file, an unknown split name or an anatomy
    in two splits raises :class:`InputError` naming the file."""
    import yaml

    try:
        raw = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except yaml.YAMLError:
        raise InputError(f"{path}: not valid YAML") from None
    if not isinstance(raw, dict) or not raw:
        raise InputError(f"{path}: expected a mapping of splits ({', '.join(SPLITS)}) to lists of anatomies")
    unknown = [str(k) for k in raw if k not in SPLITS]
    if unknown:
        raise InputError(f"{path}: unknown split {unknown[0]!r}; the splits are {', '.join(SPLITS)}")
    splits: dict[int | str, str] = {}
    for split, value in raw.items():
        for anatomy in _entries(value, f"{path}: {split}"):
            if splits.get(anatomy, split) != split:
                raise InputError(f"{path}: anatomy {anatomy} is in both {splits[anatomy]} and {split}")
            splits[anatomy] = split
    return splits


def split_of(anatomy: object, path: Path = SPLITS_FILE) -> str | None:
    """The split (``"train"``, ``"validation"`` or ``"test"``) that ``anatomy`` lies in, or None."""
    key = anatomy_key(anatomy)
    return None if key is None else load_splits(path).get(key)


def check_not_test(anatomy: object, where: str = "", *, flag: str = "--allow-test", path: Path = SPLITS_FILE) -> None:
    """Raise :class:`InputError` (one line naming ``where``, the anatomy and its split) if ``anatomy`` lies
    in the test split: tuning and training use train and validation anatomies only."""
    if split_of(anatomy, path) == "test":
        prefix = f"{where}: " if where else ""
        raise InputError(
            f"{prefix}anatomy {anatomy} is in the test split ({_SHOWN}): a test anatomy is reported, never tuned "
            f"or trained on; use train or validation anatomies, or give {flag} to use it anyway"
        )


def sequence_split(meta: Mapping[str, Any] | None, path: Path = SPLITS_FILE) -> str | None:
    """The split of a recorded sequence: its ``meta.json`` anatomy's split in the splits file, else the
    ``split`` its ``meta.json`` names (the set file's split folder, such as ``closedloop``), else None."""
    if not meta:
        return None
    split = split_of(meta.get("anatomy"), path)
    if split is not None:
        return split
    named = meta.get("split")
    return named if isinstance(named, str) and named else None


def is_test_sequence(meta: Mapping[str, Any] | None, path: Path = SPLITS_FILE) -> bool:
    """Whether a recorded sequence is a test sequence: its anatomy lies in the test split, or its
    ``meta.json`` says ``"split": "test"``."""
    return bool(meta) and (split_of(meta.get("anatomy"), path) == "test" or meta.get("split") == "test")


def check_training_sequence(
    where: object, meta: Mapping[str, Any] | None, *, flag: str = "--allow-test", path: Path = SPLITS_FILE
) -> None:
    """Raise :class:`InputError` (one line naming the sequence ``where`` and its anatomy) if the sequence is a
    test sequence (:func:`is_test_sequence`)."""
    if not is_test_sequence(meta, path):
        return
    assert meta is not None
    anatomy = meta.get("anatomy")
    check_not_test(anatomy, f"{where}", flag=flag, path=path)
    named = "" if anatomy is None else f", anatomy {anatomy}"
    raise InputError(
        f'{where}: a test sequence (meta.json "split": "test"{named}): test-split sequences are reported, never '
        f"tuned or trained on; use train or validation sequences, or give {flag} to use it anyway"
    )
