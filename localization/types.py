"""Values passed between the localizer's stages: boxes, tracks, motion direction and the estimate.

Kept in one module so that every stage (detection, tracking, association, filtering, verification)
speaks the same small vocabulary and none has to import another just for a type.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple, Protocol

import numpy as np


class Box(NamedTuple):
    """An axis-aligned box in image pixels, half-open: ``x0 <= x < x1``, ``y0 <= y < y1``.

    A NamedTuple so that a box is a plain 4-tuple wherever one is expected (JSON, OpenCV, numpy).
    Coordinates may be ints (detections at full resolution) or floats (detections scaled back from a
    downsampled image).
    """

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)

    @property
    def area(self) -> float:
        return max(0.0, float(self.x1 - self.x0)) * max(0.0, float(self.y1 - self.y0))

    def overlap(self, other: Box) -> float:
        """The area this box shares with ``other`` (0 when they are apart)."""
        w = min(self.x1, other.x1) - max(self.x0, other.x0)
        h = min(self.y1, other.y1) - max(self.y0, other.y0)
        return max(0.0, float(w)) * max(0.0, float(h))


@dataclass(frozen=True)
class Track:
    """One tracked lumen.

    ``active`` is true when the lumen was detected in the current frame; ``n_lost`` counts the
    consecutive frames it has been missed (0 when active). ``label`` is the tree branch the lumen is
    associated with, or None while unlabelled. ``anchor`` is the box the tracker matched it on (the
    detector's, see :meth:`Detector.detect_anchored`; ``box`` when not given): the rules that ask
    whether a box is the same lumen as before (tracking, the label hand-over of module B) compare
    anchors, the rules that ask where a lumen lies use ``box``. Frozen: the tracker hands out
    snapshots, so an :class:`Estimate` never changes after it is returned.
    """

    id: int
    box: Box
    label: str | None = None
    active: bool = True
    n_lost: int = 0
    anchor: Box = None  # type: ignore[assignment]  # set to ``box`` when not given

    def __post_init__(self) -> None:
        if self.anchor is None:
            object.__setattr__(self, "anchor", self.box)


class Direction(str, Enum):
    """Camera motion along the airway between two frames, from optical flow."""

    FORWARD = "forward"  # towards deeper levels: the image expands
    BACKWARD = "backward"  # towards the trachea: the image contracts
    STILL = "still"  # within the flow dead band


@dataclass(frozen=True)
class Estimate:
    """The localizer's output for one frame.

    ``probabilities[i]`` is P(scope at ``tree.nodes[i]``); ``node`` is its argmax after switch
    verification; ``switch_pending`` is true while a proposed location change is on hold (module D).
    """

    probabilities: np.ndarray
    node: str
    tracks: list[Track]
    direction: Direction
    switch_pending: bool


class Detector(Protocol):
    """Module A's detection stage: the paper's K-means detector or the learned level-set one."""

    def __call__(self, frame: np.ndarray) -> list[Box]: ...

    def detect_gray(self, gray: np.ndarray) -> list[Box]: ...

    def detect_anchored(self, gray: np.ndarray) -> tuple[list[Box], list[Box]]:
        """The boxes of :meth:`detect_gray` and, one per box, the box the tracker matches it on."""
        ...
