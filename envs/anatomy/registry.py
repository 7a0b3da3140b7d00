"""One way to name an anatomy everywhere: a seed (procedural) or the name of an imported patient airway.

``load_anatomy(3)`` / ``load_anatomy("3")`` is procedural seed 3; ``load_anatomy("patient1")`` is the airway
imported with ``python -m envs.import_airway PATH --name patient1``, read from the cache. Command lines take
``--anatomy`` through :func:`parse_anatomy` so that a bad name fails at argument parsing with the list of
names that exist.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from envs.anatomy.model import GEOMETRY_VERSION, Anatomy, cache_root, procedural_anatomy, read_anatomy
from localization.tree import AirwayTree

IMPORT_PREFIX = "import-"


class UnknownAnatomyError(ValueError):
    """An anatomy name that is neither a seed nor an imported anatomy; the message lists what exists."""


def imported_names() -> list[str]:
    """Names of the imported anatomies in the cache, sorted."""
    root = cache_root()
    if not root.is_dir():
        return []
    return sorted(p.name[len(IMPORT_PREFIX) :] for p in root.glob(f"{IMPORT_PREFIX}*") if (p / "meta.json").is_file())


def imported_folder(name: str) -> Path:
    return cache_root() / f"{IMPORT_PREFIX}{name}"


def _unknown(name: str) -> UnknownAnatomyError:
    names = imported_names()
    have = f"imported anatomies: {', '.join(names)}" if names else f"no anatomy has been imported (cache: {cache_root()})"
    return UnknownAnatomyError(
        f"unknown anatomy {name!r}: an anatomy is a procedural seed (0, 1, 2, ...) or the name of an imported airway; "
        f"{have}. Import one with: python -m envs.import_airway PATH --name NAME"
    )


def parse_anatomy(spec: int | str) -> int | str:
    """A seed (int) for digits, else an imported name that exists; raises :class:`UnknownAnatomyError`."""
    if isinstance(spec, bool):
        raise _unknown(str(spec))
    if isinstance(spec, int):
        if spec < 0:
            raise UnknownAnatomyError(f"anatomy seed must be a non-negative integer, got {spec}")
        return spec
    s = str(spec).strip()
    if s.isdigit():
        return int(s)
    if s.startswith("-") and s[1:].isdigit():
        raise UnknownAnatomyError(f"anatomy seed must be a non-negative integer, got {s}")
    if not (imported_folder(s) / "meta.json").is_file():
        raise _unknown(s)
    return s


def parse_anatomies(spec: str) -> list[int | str]:
    """Comma-separated anatomies, each as :func:`parse_anatomy`; ``A-B`` spans the seeds A to B. Duplicates
    are dropped, the order kept."""
    out: list[int | str] = []
    for part in (p.strip() for p in spec.split(",")):
        low, dash, high = part.partition("-")
        items = range(int(low), int(high) + 1) if dash and low.isdigit() and high.isdigit() else [part] if part else []
        for item in items:
            value = parse_anatomy(item)
            if value not in out:
                out.append(value)
    return out


def anatomy_arg(value: str) -> int | str:
    """``argparse`` type for ``--anatomy``: ``p.add_argument("--anatomy", type=anatomy_arg, default=0)``."""
    try:
        return parse_anatomy(value)
    except UnknownAnatomyError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def import_report(name: str) -> dict:
    """The report written when ``name`` was imported (labels found, widening, frame, timings)."""
    path = imported_folder(name) / "import.json"
    if not path.is_file():
        raise _unknown(name)
    return json.loads(path.read_text())


def load_anatomy(spec: int | str, tree: AirwayTree | None = None) -> Anatomy:
    """The anatomy a seed or an imported name denotes (imported ones always from the cache)."""
    parsed = parse_anatomy(spec)
    if isinstance(parsed, int):
        return procedural_anatomy(parsed, tree)
    folder = imported_folder(parsed)
    meta = json.loads((folder / "meta.json").read_text())
    if meta.get("version") != GEOMETRY_VERSION:
        raise UnknownAnatomyError(
            f"imported anatomy {parsed!r} was written by geometry version {meta.get('version')!r}, this code reads "
            f"{GEOMETRY_VERSION!r}: import it again (python -m envs.import_airway PATH --name {parsed} --force)"
        )
    return read_anatomy(folder)
