"""Baseline B1, after Sanchez et al. 2016: step one level down when the number of tracked lumens drops.

The paper's rule: "the scope moves to a lower level in the tree when the number of tracked lumens in
the current frame is strictly lower than the number of tracked lumens in the previous frame"; it never
moves up. Choices where that is vague, and why:

* **Tracked lumens** are all the tracks the IoU tracker holds, active and lost. A lumen that leaves the
  view is dropped from the tracker ``M_track = 5`` frames later, so a detection missed for a frame or
  two (blur, a specular flash) does not count as a drop; that is what the shared module A's tracker is
  for. A drop while a new lumen appears in the same frame leaves the count unchanged: no step.
* **Which child.** The lumens still tracked after the drop are the way the scope went: the step goes
  to the child of S_{t-1} that all their labels lie in (a grandchild label counts for its parent, see
  :func:`~localization.association.entered_child`). With no labelled lumen left, or labels in
  different children (a spurious detection expiring at a branching point), there is no child to step
  into and the location stays.
"""

from __future__ import annotations

from collections.abc import Sequence

from localization.association import entered_child
from localization.baselines.common import LocationRule
from localization.tree import AirwayTree
from localization.types import Direction, Track


class SanchezRule(LocationRule):
    """B1's module C; see the module docstring."""

    def __init__(self, tree: AirwayTree) -> None:
        super().__init__(tree)
        self._previous_count: int | None = None

    def reset(self) -> None:
        super().reset()
        self._previous_count = None

    def step(self, tracks: Sequence[Track], direction: Direction) -> str:
        count = len(tracks)
        if self._previous_count is not None and count < self._previous_count:
            child = entered_child(self.tree, self.node, (t.label for t in tracks))
            if child is not None:
                self.node = child
        self._previous_count = count
        return self.node
