"""Module C's likelihood under the view model: ``P(Z_t | k)`` for every node ``k`` the scope can reach in one
transition, as the probability of the frame's tracked lumens under ``k``'s view (:mod:`localization.view_model`).

For a hypothesis ``k`` the lumens are assigned, as module B assigns them at the current location
(:mod:`localization.view_association`, the same costs), to the orifices of ``k``'s view, to its *far end*
(the branch's own lumen seen as one dark blob down its axis, the only lumen of its layout), or to clutter.
The tracks' labels, given relative to the current location ``S``, carry over as identities, read in
``k``'s view through the tree:

* a label that is an orifice of the layout keeps it at no cost;
* a label deeper than an orifice of the layout (a grandchild of ``S`` seen from ``S``'s parent) is that
  orifice's lumen, merged, at ``REFINE_COST``; the label of ``k`` itself is ``k``'s far end at no cost;
* a label above orifices of the layout (a child of ``S`` whose own orifices the layout resolves) moves to one
  of them at ``REFINE_COST``;
* any other label (a sibling's lumen, which cannot show from inside ``k``) is clutter or a new orifice at
  ``SWITCH_COST``; a lost track holding one loses it at ``REFINE_COST`` (it may have left the view);
* under a child of ``S``, an unlabelled lumen costs ``REFINE_COST`` more: the scope enters a child through
  ``S``'s branching point, where module B labels the child's lumen, and that track follows it in; a lumen no
  labelled track led to is more likely ``S``'s own far end. (Retracting, the parent's lumens come into view
  new, so the parent hypothesis pays nothing for them.)

The cost of the best assignment under ``k`` is ``-log P(Z_t | k)`` up to a constant shared by all
hypotheses. Consecutive frames show the same lumens, so they are far from independent observations: the
likelihood is tempered, ``P(Z_t | k) = exp(-cost_k / EVIDENCE_FRAMES)``, one independent observation every
``EVIDENCE_FRAMES`` frames of steady insertion (the filter weights each frame by its expansion as before).
Nodes out of one transition's reach get the least likely of the reachable ones' values.

It is :class:`~localization.bayes.TopologicalFilter`'s ``likelihood="view"``, which the ``view`` preset runs
(:mod:`localization.presets`). A view that does not change is counted again every frame however it is
tempered, where the events likelihood counts a change once, so it can move ahead of the scope where one
view lasts; on validation, under the ``view`` preset's other modules, the closed loop reaches more targets
with it than with the events likelihood (``docs/design-notes.md``, "Module C: the view likelihood in the
view preset") and the localizer's validation sequences score within 0.2 points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from localization.tree import AirwayTree
from localization.types import Track
from localization.view_association import (
    CLUTTER_COST,
    REFINE_COST,
    SWITCH_COST,
    best_assignment,
    members_and_points,
)
from localization.view_model import Orifice, ViewModel

EVIDENCE_FRAMES = 6.0
"""How many frames of steady insertion make one independent observation (a fifth of a second at 30 frames a
second; set, not tuned)."""

LABEL_ERROR_COST = SWITCH_COST
"""``-log`` of the probability that a label module B gave is wrong, for a hypothesis it contradicts: module
B's own switch cost, which scored above ``-log 0.1`` on the validation sequences."""

FAR_SIGMA = 0.3
"""The spread of a branch's far end around the centre of the view, in half-frames, beyond the shift prior."""


class ViewLikelihood:
    """``P(Z_t | k)`` under the view model (module docstring); stateless."""

    def __init__(self, tree: AirwayTree, view_model: ViewModel | None = None) -> None:
        self.tree = tree
        self.view_model = view_model if view_model is not None else ViewModel(tree)
        self._far: dict[str, Orifice] = {}

    def far_end(self, node: str) -> Orifice:
        """The far end of ``node`` as one orifice at the centre of its view."""
        if node not in self._far:
            var = FAR_SIGMA**2
            self._far[node] = Orifice(node, node, "far", (0.0, 0.0), ((var, 0.0), (0.0, var)), 0.2, 1.0)
        return self._far[node]

    def reachable(self, node: str) -> list[str]:
        """``node``, its parent and its model children: the nodes one transition reaches."""
        parent = self.tree.parent(node)
        return [node, *([parent] if parent is not None else []), *self.tree.children(node)]

    def costs(self, tracks: Sequence[Track], here: str, frame_size: tuple[int, int], roll: float) -> dict[str, float]:
        """``-log P(Z | k)`` (untempered) for each node one transition from ``here``."""
        members, points = members_and_points(tracks, frame_size)
        allow_new = sum(t.active for t in members) >= 2
        out = {}
        for k in self.reachable(here):
            layouts = [*self.view_model.view(k).layouts, (self.far_end(k),)]

            unfollowed = REFINE_COST if k in self.tree.children(here) else 0.0

            def options(
                t: Track, layout: tuple[Orifice, ...], names: dict[str, Orifice], extra: float = unfollowed
            ) -> list[tuple[str | None, float]]:
                opts = self._options(t, layout, names, allow_new)
                return [(n, c + extra) for n, c in opts] if t.active and t.label is None else opts

            out[k] = best_assignment(members, points, layouts, options, roll)[0]
        return out

    def likelihood(self, tracks: Sequence[Track], here: str, frame_size: tuple[int, int], roll: float) -> np.ndarray:
        """``P(Z | k)`` for every node of the tree, up to a constant (module docstring)."""
        costs = self.costs(tracks, here, frame_size, roll)
        low = min(costs.values())
        lik = {k: math.exp(-(c - low) / EVIDENCE_FRAMES) for k, c in costs.items()}
        floor = min(lik.values())
        return np.array([lik.get(n, floor) for n in self.tree.nodes])

    def _options(
        self, t: Track, layout: tuple[Orifice, ...], names: dict[str, Orifice], allow_new: bool
    ) -> list[tuple[str | None, float]]:
        tree = self.tree
        label = t.label
        if label is None:
            if not t.active:
                return [(None, 0.0)]
            return [(None, CLUTTER_COST)] + ([(o.name, 0.0) for o in layout] if allow_new or _far_alone(layout) else [])
        if label in names:
            return [(label, 0.0)] + ([(None, LABEL_ERROR_COST)] if not t.active else [])
        above = [o.name for o in layout if o.kind != "far" and tree.is_ancestor(o.name, label)]
        below = [o.name for o in layout if o.kind != "far" and tree.is_ancestor(label, o.name)]
        if above:  # the label's lumen is part of a coarser orifice here
            return [(above[0], REFINE_COST)]
        if below:
            return [(b, REFINE_COST) for b in below] + ([(None, REFINE_COST)] if not t.active else [])
        if not t.active:
            return [(None, REFINE_COST)]
        opts: list[tuple[str | None, float]] = [(None, LABEL_ERROR_COST + CLUTTER_COST)]
        if allow_new:
            opts.extend((o.name, LABEL_ERROR_COST) for o in layout)
        return opts


def _far_alone(layout: tuple[Orifice, ...]) -> bool:
    """Whether ``layout`` is a far end alone (a lone unlabelled lumen may be it)."""
    return len(layout) == 1 and layout[0].kind == "far"
