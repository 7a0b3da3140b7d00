"""Module A's detectors by name, for the command lines: ``kmeans`` (the paper's), ``levelset`` (learned) and
``refit`` (the paper's lumens, learned boxes)."""

from __future__ import annotations

from pathlib import Path

from localization.detection import LumenDetector
from localization.types import Detector

DETECTORS = ("kmeans", "levelset", "refit")
"""``kmeans``: :class:`~localization.detection.LumenDetector`, BronchoTop's default; ``levelset``:
:class:`~localization.level_sets.LevelSetDetector`; ``refit``: :class:`~localization.level_sets.RefitDetector`."""


def check_detector(name: str) -> str:
    """``name`` if it is one of :data:`DETECTORS`, else a one-line ValueError listing them (no weights are read)."""
    if name not in DETECTORS:
        raise ValueError(f"unknown detector {name!r}; valid: {', '.join(DETECTORS)}")
    return name


def make_detector(name: str, weights: str | Path | None = None) -> Detector:
    """The detector called ``name``; ``weights`` (a lumen scorer ``.npz``) only for ``levelset`` and ``refit``.

    Raises ValueError, one line, for an unknown name, weights given to ``kmeans``, or a missing or
    unreadable weights file.
    """
    if check_detector(name) == "kmeans":
        if weights is not None:
            raise ValueError("--detector-weights is for --detector levelset or refit")
        return LumenDetector()
    from localization.level_sets import DEFAULT_WEIGHTS, LevelSetDetector, RefitDetector

    try:
        return (LevelSetDetector if name == "levelset" else RefitDetector)(weights if weights is not None else DEFAULT_WEIGHTS)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
