"""Module B as inference under the view model: the tracked lumens are assigned to the orifices of the current
node's view (:mod:`localization.view_model`), or to clutter, jointly with the view's roll, scale and shift.

At the current location ``S`` a *layout* is the node's orifices with any of its model children replaced by
their own orifices seen through them (a child seen as one lumen hides its orifices; resolved, it is no
longer one lumen). A child counts as resolved only when two or more of its orifices take lumens: one lumen
seen through a child is that child's, since module C reads a labelled lumen as the branch the scope enters
next, and an orifice's label on it skips the child (from the trachea, RMB's far end lies where BI's orifice
does, and a tip pointing towards it puts it nearer BI's nominal position than RMB's). An assignment maps
each active track to one orifice of a layout, each orifice to at most one track, or leaves a track as
clutter. Its cost is minus the log of its probability:

* **Geometry.** The assigned lumens' offsets ``p`` (half-frames, :class:`~localization.view_model.Camera`)
  are the orifices' mean offsets ``q`` under a similarity ``p = a q + b`` (complex ``a``: scale and roll,
  ``b``: where the tip points), with Gaussian residuals of the orifice's patient spread (scaled by ``|a|``)
  plus the detector's. ``a`` and ``b`` are fitted (least squares with their priors), and their priors are
  part of the cost (a profile likelihood: the scale's own prior, not the Gaussian's normaliser, prices
  it): the roll near the one the optical flow carries from frame to frame (its rotation about
  the view axis summed since the stream started upright, :func:`~localization.flow.similarity_motion`;
  ``ROLL_SIGMA_DEG``), the scale log-normal around the view model's
  (``SCALE_SIGMA``), the shift around the centre (``SHIFT_SIGMA``: the tip turns towards its way on).
* **Visibility.** An orifice in view is detected with module A's recall (``DETECTION_RECALL``); each
  assigned orifice costs ``-log(p_visible recall)``, an orifice left out that the fit puts inside the frame
  ``-log(1 - p_visible recall)``, so an orifice that should be in view and is not counts
  against the layout, and a side opening's low probability keeps it from taking a lumen that fits another
  orifice, without a rule of its own.
* **Clutter.** A track left unassigned costs ``CLUTTER_COST``, the log odds of a spurious dark blob.
* **Persistence.** A labelled track keeps its label free of cost; moving to one of the label's own orifices
  (its lumen resolved) costs ``REFINE_COST``; any other label, or losing it, ``SWITCH_COST``. Labels are
  the prior of the previous frame, so one frame's geometry moves a label only against strong evidence.

Labels go to tracks, not to boxes: a lost track holding a label takes part where it was last seen (a new
lumen does not take its label unless it is that lumen detected again beside it, its box touching the
lost one's, which costs ``REFINE_COST``; anywhere else taking it is a switch, ``SWITCH_COST``: from LMB
a lumen appearing at the right edge took the lost label of LLB6's lumen, last seen in the bottom
corner, and the lumens beside it were labelled as LMB's orifices while the tip was inside TriLUL).

The assignment of least cost is exhaustive over the few lumens and orifices (at most five orifices in a
layout and the lumens in view; labelled tracks only keep, refine or lose their labels).

As module C reads it (:mod:`localization.bayes`), a lone lumen in view is the current branch's far end,
not yet any one orifice: new labels are given only while two or more lumens are active, as in the paper's
module B, and a lumen labelled then and left alone is what reads as an entry. That holds at RMB too:
the default module B's way on (:func:`~localization.association.way_on`, a lone lumen at RMB is BI) is
not a rule here, since in a long RMB it read BI's entry tens of millimetres early; BI's entry is read when
its own orifices are labelled. The tracker-level hand-over of a label to a lone new lumen inside its lost
box is :mod:`localization.association`'s and runs first.

Constants, each set from what it stands for: ``SHIFT_SIGMA`` = 0.5 (the tip points within half a
half-frame of the axis of its branch), ``SCALE_SIGMA`` = 0.7 (a factor of two either way from the view
model's distances), ``ROLL_SIGMA_DEG`` = 25 (the tree file's azimuth jitter of 15 degrees and the tip's
pointing), ``CLUTTER_COST`` = 3 (one spurious lumen in twenty), ``REFINE_COST`` = 1, ``SWITCH_COST`` = 6 (a
tracked label wrong once in four hundred), ``DETECTION_RECALL`` = 0.85 (module A's recall on the
simulator's frames). One was chosen on validation sequences: ``DETECTION_SIGMA`` = 0.15 (a box centre's
error, in half-frames), and the profile likelihood over the marginal one, the best of four combinations
(0.08 / 0.15, with / without the normaliser) over ten validation sequences (six procedural on anatomies
51-56, four in the CT variants patient1:7 and patient2:7, plain and strong appearance).
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable, Sequence
from itertools import product

from localization.association import hand_over
from localization.tree import AirwayTree
from localization.types import Track
from localization.view_model import Orifice, ViewModel, box_offset

SHIFT_SIGMA = 0.5
SCALE_SIGMA = 0.7
ROLL_SIGMA_DEG = 25.0
DETECTION_SIGMA = 0.15
CLUTTER_COST = 3.0
REFINE_COST = 1.0
SWITCH_COST = 6.0
DETECTION_RECALL = 0.85
_MIN_P = 1e-3


class ViewAssociation:
    """Module B under the view model (module docstring); one per stream (it carries the roll).

    Called as ``association(tracks, node, tree, frame_size)`` like :func:`~localization.association.associate`.
    """

    def __init__(self, view_model: ViewModel) -> None:
        self.view_model = view_model
        self.roll = 0.0  # radians, clockwise on the image: the optical flow's rotation summed since reset

    def reset(self) -> None:
        self.roll = 0.0

    def turn(self, rotation: float) -> None:
        """Add one frame's image rotation (radians, clockwise: :attr:`~localization.flow.MotionSensor.rotation`)."""
        self.roll = math.remainder(self.roll + rotation, 2.0 * math.pi)

    def layouts(self, node: str) -> tuple[tuple[Orifice, ...], ...]:
        """The layouts of ``node``'s view (:attr:`~localization.view_model.NodeView.layouts`)."""
        return self.view_model.view(node).layouts

    def __call__(
        self, tracks: Sequence[Track], node: str, tree: AirwayTree, frame_size: tuple[int, int] | None = None
    ) -> dict[int, str | None]:
        if self.view_model.tree is not tree:  # labels for another tree file: its own view model
            self.view_model = ViewModel(tree, self.view_model.camera)
        if not tracks:
            return {}
        labels = hand_over(tracks)
        if labels is not None:
            return labels
        members, points = members_and_points(tracks, frame_size)
        allow_new = sum(t.active for t in members) >= 2
        _, labels = best_assignment(
            members,
            points,
            self.layouts(node),
            lambda t, layout, names: self._options(t, layout, names, allow_new),
            self.roll,
        )
        for t in tracks:
            labels.setdefault(t.id, None)
        return labels

    @staticmethod
    def _options(
        t: Track, layout: Sequence[Orifice], names: dict[str, Orifice], allow_new: bool
    ) -> list[tuple[str | None, float]]:
        """The labels a track may take in a layout, with their persistence cost (module docstring)."""
        if not t.active:  # a lost track keeps its label or loses it; it takes no other
            if t.label in names:
                return [(t.label, 0.0), (None, SWITCH_COST)]
            resolved = any(o.via == t.label for o in layout)
            return [(None, REFINE_COST if resolved else SWITCH_COST)]
        if t.label is None:
            return [(None, CLUTTER_COST)] + ([(o.name, 0.0) for o in layout] if allow_new else [])
        opts: list[tuple[str | None, float]] = []
        if t.label in names:
            opts.append((t.label, 0.0))
        opts.extend((o.name, REFINE_COST) for o in layout if o.via == t.label and o.name != t.label)
        opts.append((None, SWITCH_COST + CLUTTER_COST))
        if allow_new:
            opts.extend((o.name, SWITCH_COST) for o in layout if o.name != t.label and o.via != t.label)
        return opts


def members_and_points(
    tracks: Sequence[Track], frame_size: tuple[int, int] | None
) -> tuple[list[Track], list[complex]]:
    """The tracks that take part in an assignment and their offsets (complex, half-frames; ``frame_size``
    None: the boxes are in half-frames already, 0 to 2): the active ones, and the lost ones holding a
    label, where they were last seen (they still say where their lumen is, so a new lumen does not take
    their label, but they neither take nor lose labels cheaply)."""
    size = frame_size if frame_size is not None else (2, 2)
    members = [t for t in tracks if t.active] + [t for t in tracks if not t.active and t.label is not None]
    return members, [complex(*box_offset(t.box, size)) for t in members]


def inherited(members: Sequence[Track], combo: Sequence[tuple[str | None, float]]) -> float:
    """The persistence cost given back where a lost track's label goes to an active track whose box
    touches the lost one's last box: a lumen detected again beside its lost track (too far for the
    tracker's IoU) is the same lumen, so the label moving costs ``REFINE_COST``, not a switch. A lumen
    apart from the lost box is another lumen, and taking the label is a switch."""
    taken = {c[0]: t for t, c in zip(members, combo) if t.active and c[0] is not None}
    return sum(
        c[1] - REFINE_COST
        for t, c in zip(members, combo)
        if not t.active
        and c[0] is None
        and t.label in taken
        and c[1] > REFINE_COST
        and taken[t.label].anchor.overlap(t.anchor) > 0.0
    )


Options = Callable[[Track, tuple[Orifice, ...], dict[str, Orifice]], list[tuple[str | None, float]]]
"""The labels a track may take in a layout, with their costs: ``options(track, layout, names)``."""


def best_assignment(
    members: Sequence[Track],
    points: Sequence[complex],
    layouts: Sequence[tuple[Orifice, ...]],
    options: Options,
    roll: float,
) -> tuple[float, dict[int, str | None]]:
    """The least-cost assignment of ``members`` (offsets ``points``) to the orifices of one of ``layouts``: its cost
    and the label of each member (None: clutter). Exhaustive over each member's ``options``; no orifice takes
    two members, and a layout that resolves a child into its own orifices counts only when two of them take
    members (module docstring: one lumen seen through a child is that child's)."""
    best: tuple[float, dict[int, str | None]] | None = None
    for layout in layouts:
        names = {o.name: o for o in layout}
        expanded = {o.via for o in layout if o.kind == "deeper"}
        choices = [options(t, layout, names) for t in members]
        for combo in product(*choices):
            chosen = [c[0] for c in combo if c[0] is not None]
            if len(chosen) != len(set(chosen)):
                continue
            vias = [names[c].via for c in chosen if names[c].kind == "deeper"]
            if any(vias.count(v) < 2 for v in expanded):  # a resolved child shows two of its orifices at least
                continue
            cost = sum(c[1] for c in combo) - inherited(members, combo)
            if best is not None and cost >= best[0]:
                continue
            pairs = [(p, names[c[0]]) for p, c in zip(points, combo) if c[0] is not None]
            cost += geometry_cost(pairs, layout, roll)
            if best is None or cost < best[0]:
                best = (cost, {t.id: c[0] for t, c in zip(members, combo)})
    if best is None:
        return 0.0, {t.id: None for t in members}
    return best


def geometry_cost(pairs: list[tuple[complex, Orifice]], layout: Sequence[Orifice], roll: float) -> float:
    """The cost of the pairs' (offset, orifice) positions, with the scale-and-roll ``a`` and shift ``b``
    fitted under their priors (the roll prior ``roll``, radians clockwise), and of the layout's visibility
    (module docstring)."""
    a_prior = cmath.rect(1.0, roll)
    wa = 1.0 / SCALE_SIGMA**2
    wb = 1.0 / SHIFT_SIGMA**2
    # weighted least squares in (a, b) with priors a ~ a_prior, b ~ 0: normal equations (complex 2x2)
    s_wq = 0j
    s_wqq = wa + 0j
    rhs_a = wa * a_prior
    rhs_b = 0j
    s_w = wb
    weights = []
    for p, o in pairs:
        var = (o.cov[0][0] + o.cov[1][1]) / 2.0 + DETECTION_SIGMA**2
        w = 1.0 / var
        q = complex(*o.mean)
        weights.append(w)
        s_wqq += w * abs(q) ** 2
        s_wq += w * q
        s_w += w
        rhs_a += w * p * q.conjugate()
        rhs_b += w * p
    # [[sum w|q|^2 + wa, sum w conj(q)], [sum w q, sum w + wb]] [a, b] = [rhs_a, rhs_b]
    m11, m12, m21, m22 = s_wqq, s_wq.conjugate(), s_wq, s_w
    det = m11 * m22 - m12 * m21
    a = (rhs_a * m22 - m12 * rhs_b) / det
    b = (m11 * rhs_b - m21 * rhs_a) / det
    scale = max(abs(a), 1e-3)
    cost = 0.0
    for (p, o), w in zip(pairs, weights):
        r = p - a * complex(*o.mean) - b
        cost += 0.5 * w * abs(r) ** 2 / scale**2 - math.log(max(o.p_visible * DETECTION_RECALL, _MIN_P))
    cost += 0.5 * (math.log(scale) / SCALE_SIGMA) ** 2
    turn = cmath.phase(a / a_prior) if abs(a) > 1e-9 else 0.0
    cost += 0.5 * (turn / math.radians(ROLL_SIGMA_DEG)) ** 2
    cost += 0.5 * abs(b) ** 2 / SHIFT_SIGMA**2
    used = {o.name for _, o in pairs}
    for o in layout:
        if o.name in used:
            continue
        z = a * complex(*o.mean) + b
        if abs(z.real) < 1.0 and abs(z.imag) < 1.0:
            cost -= math.log(max(1.0 - o.p_visible * DETECTION_RECALL, _MIN_P))
    return cost
