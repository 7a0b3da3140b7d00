"""Baseline B2, after Wang et al. 2022: lumens vanishing or appearing, with the camera direction, move the scope.

The paper's rule: "If all tracks are matched or there are unmatched tracks in both previous and
current frames, the location is the same. Otherwise, unmatched lumens in previous or current frame
determine whether the scope has moved forward or backward along the tree." Read as follows:

* **Unmatched in the previous frame**: a track that was active in the previous frame and is not in
  this one (its lumen *vanished*). **Unmatched in the current frame**: a detection that continues no
  track, i.e. a new track (a lumen *appeared*). A lost track that is detected again was matched by the
  tracker, so a lumen bridging a short miss is not an appearance. New tracks are recognised by their
  id: :class:`~localization.tracking.IoUTracker` issues increasing ids and never reuses one.
* **Forward**: lumens vanished, none appeared, and optical flow says forward: advancing into one lumen
  pushes the others out of view. The scope enters the child of S_{t-1} that the labelled lumens still
  in view lie in (:func:`~localization.association.entered_child`); with none, or several
  children, it stays.
* **Backward**: lumens appeared, none vanished, and optical flow says backward: retracting out of a
  branch brings the parent's other orifices into view. The scope moves to the parent of S_{t-1} (the
  root stays).
* Anything else (both, neither, or a direction that does not fit the event, including ``still``) keeps
  the location. Requiring the direction to agree with the event is what Wang et al. use the motion for;
  without it a lumen blinking out while the scope retracts would count as entering a child.

The decision is made from one frame's events, with no memory beyond the previous frame's tracks: this
is the deterministic tracking the BronchoTop paper contrasts its filter with.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

from localization.association import entered_child
from localization.baselines.common import LocationRule
from localization.tree import AirwayTree
from localization.types import Direction, Track


class WangRule(LocationRule):
    """B2's module C; see the module docstring."""

    uses_direction: ClassVar[bool] = True

    def __init__(self, tree: AirwayTree) -> None:
        super().__init__(tree)
        self._previous_active: set[int] = set()
        self._next_new_id = 0

    def reset(self) -> None:
        super().reset()
        self._previous_active = set()
        self._next_new_id = 0

    def step(self, tracks: Sequence[Track], direction: Direction) -> str:
        active = {t.id for t in tracks if t.active}
        vanished = bool(self._previous_active - active)
        appeared = any(i >= self._next_new_id for i in active)
        if vanished and not appeared and direction is Direction.FORWARD:
            child = entered_child(self.tree, self.node, (t.label for t in tracks if t.active))
            if child is not None:
                self.node = child
        elif appeared and not vanished and direction is Direction.BACKWARD:
            parent = self.tree.parent(self.node)
            if parent is not None:
                self.node = parent
        self._previous_active = active
        self._next_new_id = max([self._next_new_id, *(t.id + 1 for t in tracks)])
        return self.node
