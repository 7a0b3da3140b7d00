"""Module B, lumen-branch label association: each tracked lumen gets a branch of the tree model.

The paper: the possible labels are the children and grandchildren of the previous location S_{t-1};
tracked boxes are ordered left to right by centre x and labelled in the tree's left-to-right order
(the scope enters upright); a label, once given, stays with its track, which is how roll is absorbed.
Fig. 4 distinguishes two cases: at most as many tracked lumens as children (all are children), and
more (children and grandchildren). Only confirmed tracks reach this module (see
:mod:`localization.tracking`): a dark blob of a frame or two is never labelled. Choices made where the
paper is vague, and why:

* **Every orifice is a label, not only the model's.** A branching point shows all the bronchi that
  leave it, and the 15-node model names only some of them: TriLUL opens into LB1+2, LB3 and LB4+5, BI
  into RLL7, RB4+5 and RB6, RLL7 into TriRLL and RB7. Labelling three lumens with two model names puts
  a model name on a segmental orifice (LB3 labelled LB1+2, and the scripted policy then steers into the
  wrong bronchus). So the labels are the *orifices* of the tree file (:func:`orifices`): the model
  children and the segmental branches opening at the same point, but not those that leave at a steep
  angle (RB6, LB6: they open on the side wall and are not in view looking down the parent). A lumen
  labelled with a segmental branch is never entered in the model sense (module C reads it as "still at
  the branching point"; a tip inside a segmental bronchus is labelled with the node it opens from, as
  the ground truth is).
* **Layouts.** A *layout* is the orifices of S_{t-1}, where some model children are replaced by their
  own orifices: from TRA, [LMB, RMB], [TriLUL, LLB6, RMB], [LMB, BI, TriRUL] or [TriLUL, LLB6, BI,
  TriRUL]; from BI, [RLL7, RB6, RB4+5], [RB7, TriRLL, RB6, RB4+5], ... A child and its own orifices
  are never in one layout: a branch seen as one lumen hides its orifices, and a branch whose orifices
  are resolved is no longer one lumen.
* **Left to right, generalised to where the tree file puts each orifice.** The paper's left-to-right
  order is the horizontal coordinate of each orifice's direction; the tree file gives the whole
  direction (``azimuth_deg``), and at several branching points the orifices are one above the other
  (from LMB, TriLUL opens up-left and LLB6 down-left: their horizontal order flips with 15 degrees of
  patient variation, the commonest mislabelling by the horizontal order alone). Each label has a nominal
  image position: the orifice's direction, plus half its own direction for an orifice of an expanded
  child (it lies around its parent's, nearer the centre of the view). Labels are given so that the
  tracked boxes' centres match those positions up to a shift and a scale: the fit of an assignment is
  the correlation of the centred positions (1 for the same configuration, -1 for the mirrored one); with
  the orifices of a layout on one horizontal line this is exactly the paper's left-to-right order.
* **Which layout.** The one keeping the most existing labels (persistence); then the one labelling
  the most active tracks (Fig. 4: more tracked lumens than children call for grandchildren); then
  the smallest; then the best fit; then the one expanding the children with the shortest nominal
  length in the tree file, because a nearer branching point shows its orifices first (from TRA the
  short RMB resolves into BI and TriRUL before the long LMB does). Persistence comes first so that a
  count that changes does not move labels: a lumen missed for a few frames, or leaving the view, does
  not shrink the layout and take the labels of the lumens that remain (from TRA with LMB, BI and
  TriRUL labelled, losing LMB leaves BI and TriRUL, not a relabelling as LMB and RMB), and a spurious
  extra blob does not expand a child whose lumen is labelled (at BI, a dark patch beside the labelled
  RLL7 and RB4+5 would otherwise relabel RLL7's lumen as RB7 to make room for three labels).
* **Kept and new labels.** A track keeps its label while the label is in the chosen layout; other
  labels are cleared (after a location switch the labels of the old location no longer apply). The
  unlabelled active tracks take free labels: as many as can be given (every track, or every free
  label if tracks are more), by the best fit, among the assignments in which no pair of labelled
  tracks involving a new one is inverted (the vector between the two boxes points against the
  vector between their labels' positions). A track that can only take an inverted label stays
  unlabelled: such a track is typically a lumen of the branch being entered, and the inverted free
  label the sibling's that has just left the view, which would undo the entry. When two or more
  labelled tracks are kept, they also fix the scale and roll of the view (the least-squares similarity
  between their labels' positions and their boxes): new labels after a roll go where the kept ones say
  "up" now is, and a new label goes only to a track near where the kept ones put it
  (``MAX_NEW_LABEL_OFFSET``), so that a sibling's label that has left the view does not go to the next
  lumen to appear, anywhere. Lost tracks that keep a label take part in the inversion check at the place
  they were last seen (they still say where their lumen is; they neither fix the roll nor count in the
  fit): a lumen detected again a few pixels off, too far for the tracker's IoU, is a new track beside
  its own lost one, and checked against the active labels alone it could take a label that lies on the
  other side of the lost one.
* **Only what is in view counts.** The number of tracked lumens that selects the layout is the number
  of *active* tracks ("tracked lumens in the current frame", Fig. 4), and only active tracks get new
  labels. A lost track keeps a label that is still valid (it may come back), but it neither forces a
  larger layout nor takes a label.
* **A side opening in view takes no label.** The side openings (RB6 at BI, LB6 at LLB6) are left out
  of the layouts, but from BI, RB6's orifice does show in closed loop, far out below the centre of the
  view (seen obliquely, a flat lumen, often cut by the bottom edge). Labelled, it made the lower lobe's
  way on and the middle lobe's orifice, still one blob, take a wrong label, which followed the lower
  lobe's piece when the blob split. A lumen whose centre lies where a side opening shows
  (:func:`at_side_opening`: within SIDE_OPENING_MAX_ANGLE_DEG of its nominal direction and at least
  SIDE_OPENING_MIN_OFFSET out) is therefore taken for it: it keeps no new label and takes no part in
  labelling the others (the blob stays unlabelled until it splits into two lumens of its own).
* **A lone lumen is not labelled.** With a single active lumen the scope is in a branch looking down
  it; that lumen is the current branch's far end, not yet any one child. New labels are given only
  while two or more lumens are active; a label given then is kept by the lumen that remains, and that
  labelled lone lumen is what module C reads as "entered this child".
* **But a lone lumen that shrinks out of its track keeps its label.** Approaching RMB from the
  trachea, RMB's box can grow to the whole dark region for a few frames and fall back to its core,
  below the tracker's IoU of 0.3: the track is lost, the core starts a new track, and, a lone lumen
  being unlabelled, RMB's label would be gone (and BI's and TriRUL's lumens labelled with the trachea's
  children later). When the one lumen in view is a new track lying inside (HAND_OVER_INSIDE) the last
  box of the one lost labelled track, that track's label moves to it. Only with one lumen in view: the
  tracker's version of this (a detection continuing any track whose box contains it) joins the wrong
  lumens in scenes with several. Boxes are compared by their tracking anchors
  (:class:`~localization.types.Track`).
* **From RMB a lone lumen is BI** (:func:`way_on`). The right upper lobe leaves RMB at 60 degrees in the
  tree file (nearly at a right angle in patients; the view reaches about 42 degrees off its axis at the
  sides, 52 at the corners), so its orifice shows at the side of the view if at all, and often not as a
  lumen. Then the one lumen in view, unlabelled, is BI's far end; without a label BI's entry is never
  read, and when that lumen splits into BI's orifices they take RMB's children's labels and the estimate
  runs a level behind. So where a node's model children all leave at STEEP_CHILD_DEG or more but one, a
  lone unlabelled lumen with no label held by any track is that one. Only RMB has such children in this
  tree. It trusts the estimate's RMB: an estimate that reaches RMB early reads BI early too (see
  ``docs/design-notes.md`` for why this is kept).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from functools import cache
from itertools import combinations, permutations

from localization.tree import AirwayTree
from localization.types import Box, Track
from localization.view_model import box_offset

# Segmental branches leaving their parent more steeply than this open on the side wall and show as a
# lumen only when the tip turns to them: RB6 and LB6 (70 deg) are not in view looking down BI and LMB,
# where TriRUL (60 deg) is seen from RMB. They take no label; a lumen where one shows obliquely is left
# unlabelled (see SIDE_OPENING_MAX_ANGLE_DEG).
MAX_SEGMENTAL_ANGLE_DEG = 65.0

# A side opening shows, if at all, as a lumen far out in its direction, often near the frame's edge (RB6
# from BI: a flat lumen 0.55-0.85 of the half-frame out below the centre). A lumen whose centre lies
# within this angle of a side opening's nominal image direction, and at least this far from the centre
# of the view (fraction of the half-frame), is taken for that opening.
SIDE_OPENING_MAX_ANGLE_DEG = 35.0
SIDE_OPENING_MIN_OFFSET = 0.5
SIDE_OPENING_MIN_COS = math.cos(math.radians(SIDE_OPENING_MAX_ANGLE_DEG))

# A lone new lumen at least this much inside a lost labelled track's last box is that lumen's core
# (0.8 rather than 0.9: at the main carina the level-set detector's RMB core lies 86 % inside its lost box).
HAND_OVER_INSIDE = 0.8

# A model child leaving its parent at this angle or more (TriRUL at RMB, 60 deg; the next steepest, TriLUL,
# 50) opens on the side of the view or out of it, so a lone lumen there is its sibling (see way_on).
STEEP_CHILD_DEG = 55.0

# Two labelled lumens must lie the way the tree file puts their labels, within this angle: the
# recorded sequences' orifice pairs lie within 30 degrees of their nominal directions, and at 60
# degrees BI's own far end, above BI's lumen seen from RMB, took the label RB1 (right of BI).
MAX_PAIR_ANGLE_DEG = 45.0
MIN_PAIR_COS = math.cos(math.radians(MAX_PAIR_ANGLE_DEG))

# With two or more kept labels, a new label goes only to a track within this distance (in label
# units: an orifice's offset from the centre of the view is 1) of where the kept labels put it.
MAX_NEW_LABEL_OFFSET = 0.75

# How far an expanded child's own orifices sit from its orifice, relative to the child's distance
# from the centre of the view: they open deeper, so they appear closer together.
ORIFICE_OFFSET = 0.5

Point = tuple[float, float]
Layout = tuple[tuple[str, ...], tuple[str, ...]]


def entered_child(tree: AirwayTree, node: str, labels: Iterable[str | None]) -> str | None:
    """The one model child of ``node`` that all the given (non-None) labels lie in, else None.

    None when there is no label, when the labels lie in different children (the scope has not
    committed to one of them), when a label is a segmental orifice of ``node`` (the scope is still at
    its branching point) or when a label is not below ``node`` at all.
    """
    found = set()
    for label in labels:
        if label is None:
            continue
        child = tree.child_toward(node, label)
        if child is None or not tree.branch(child).in_model:
            return None
        found.add(child)
    return found.pop() if len(found) == 1 else None


@cache
def orifices(tree: AirwayTree, node: str) -> tuple[str, ...]:
    """The branches that open at ``node``'s branching point and show as lumens looking down ``node``:
    its model children and its segmental branches but the side openings (see MAX_SEGMENTAL_ANGLE_DEG)."""
    return tuple(
        c
        for c in tree.all_children(node)
        if tree.branch(c).in_model or tree.branch(c).angle_deg.nominal <= MAX_SEGMENTAL_ANGLE_DEG
    )


@cache
def _layouts_and_positions(tree: AirwayTree, node: str) -> tuple[tuple[Layout, ...], dict[str, Point]]:
    positions: dict[str, Point] = {}
    for c in orifices(tree, node):
        cx, cy = tree.image_direction(c)
        positions[c] = (cx, cy)
        for g in orifices(tree, c):
            gx, gy = tree.image_direction(g)
            positions[g] = (cx + ORIFICE_OFFSET * gx, cy + ORIFICE_OFFSET * gy)
    base = sorted(orifices(tree, node), key=lambda c: positions[c][0])
    expandable = [c for c in base if tree.branch(c).in_model and len(orifices(tree, c)) >= 2]
    options = []
    for r in range(len(expandable) + 1):
        for expanded in combinations(expandable, r):
            labels = [g for c in base for g in (orifices(tree, c) if c in expanded else (c,))]
            options.append((tuple(sorted(labels, key=lambda g: positions[g][0])), expanded))
    return tuple(options), positions


def all_layouts(tree: AirwayTree, node: str) -> list[Layout]:
    """Every label layout at ``node``, labels left to right: ``(layout, expanded_children)`` pairs."""
    return list(_layouts_and_positions(tree, node)[0])


def label_positions(tree: AirwayTree, node: str) -> dict[str, Point]:
    """The nominal image position (x right, y down, unit = one orifice's offset) of every label at ``node``."""
    return _layouts_and_positions(tree, node)[1]


@cache
def side_openings(tree: AirwayTree, node: str) -> tuple[str, ...]:
    """The segmental branches opening on the side wall at ``node``'s branching point (no label, see
    MAX_SEGMENTAL_ANGLE_DEG): RB6 at BI, LB6 at LLB6."""
    return tuple(c for c in tree.all_children(node) if c not in orifices(tree, node))


def at_side_opening(box: Box, node: str, tree: AirwayTree, frame_size: tuple[int, int]) -> bool:
    """Whether ``box`` (pixels of a ``frame_size`` = (width, height) frame) lies where one of ``node``'s
    side openings shows (see SIDE_OPENING_MAX_ANGLE_DEG; nominal directions, the scope upright)."""
    ox, oy = box_offset(box, frame_size)
    r = math.hypot(ox, oy)
    if r < SIDE_OPENING_MIN_OFFSET:
        return False
    return any(
        (ox * dx + oy * dy) / r >= SIDE_OPENING_MIN_COS
        for dx, dy in (tree.image_direction(c) for c in side_openings(tree, node))
    )


def associate(
    tracks: Sequence[Track], node: str, tree: AirwayTree, frame_size: tuple[int, int] | None = None
) -> dict[int, str | None]:
    """The label of every track (by id) when the scope was last at ``node``; None for unlabelled.

    With ``frame_size`` (width, height in pixels), an unlabelled lumen far out where a side opening of
    ``node`` shows (:func:`at_side_opening`) is taken for that opening: it stays unlabelled and takes no
    part in the labelling of the others.
    """
    if not tracks:
        return {}
    handed = hand_over(tracks)
    if handed is not None:
        return handed
    way_on = lone_way_on(tracks, node, tree)
    if way_on is not None:
        return way_on
    if frame_size is not None:
        aside = {
            t.id for t in tracks if t.label is None and t.active and at_side_opening(t.box, node, tree, frame_size)
        }
        if aside:
            labels = associate([t for t in tracks if t.id not in aside], node, tree)
            return {**labels, **dict.fromkeys(aside)}
    positions = label_positions(tree, node)
    candidates = []
    for layout, expanded in all_layouts(tree, node):
        labels, misfit = _label_layout(tracks, layout, positions)
        kept = sum(1 for t in tracks if t.label is not None and labels[t.id] == t.label)
        labelled = sum(1 for t in tracks if t.active and labels[t.id] is not None)
        expanded_length = sum(tree.branch(c).length_mm.nominal for c in expanded)
        candidates.append(((-kept, -labelled, len(layout), misfit, expanded_length), labels))
    return min(candidates, key=lambda c: c[0])[1]


def hand_over(tracks: Sequence[Track]) -> dict[int, str | None] | None:
    """The labels when the one lumen in view is unlabelled and lies inside the last box of the one lost
    labelled track that holds it (see HAND_OVER_INSIDE; tracking anchors, :class:`~localization.types.Track`):
    that track's label moves to it. Else None."""
    active = [t for t in tracks if t.active]
    if len(active) != 1 or active[0].label is not None:
        return None
    lone = active[0]
    inside = lone.anchor.area * HAND_OVER_INSIDE
    hosts = [t for t in tracks if not t.active and t.label is not None and lone.anchor.overlap(t.anchor) >= inside]
    if len(hosts) != 1:
        return None
    return {**{t.id: t.label for t in tracks}, hosts[0].id: None, lone.id: hosts[0].label}


@cache
def way_on(tree: AirwayTree, node: str) -> str | None:
    """The one model child of ``node`` that does not leave it steeply (STEEP_CHILD_DEG), where ``node`` has
    steep ones too: BI at RMB, TriRUL leaving at 60 degrees. None elsewhere."""
    children = tree.children(node)
    shallow = [c for c in children if tree.branch(c).angle_deg.nominal < STEEP_CHILD_DEG]
    return shallow[0] if len(children) >= 2 and len(shallow) == 1 else None


def lone_way_on(tracks: Sequence[Track], node: str, tree: AirwayTree) -> dict[int, str | None] | None:
    """The labels when the one lumen in view is unlabelled, no track holds a label, and ``node`` has a
    :func:`way_on`: that lumen is it. Else None."""
    active = [t for t in tracks if t.active]
    child = way_on(tree, node)
    if child is None or len(active) != 1 or any(t.label is not None for t in tracks):
        return None
    return {**dict.fromkeys(t.id for t in tracks), active[0].id: child}


def _label_layout(
    tracks: Sequence[Track], layout: Sequence[str], positions: dict[str, Point]
) -> tuple[dict[int, str | None], float]:
    """Labels for ``tracks`` within one layout, and the misfit (1 - correlation) of the labelled ones."""
    labels: dict[int, str | None] = {}
    for t in sorted(tracks, key=lambda t: t.id):  # the oldest track wins a duplicated label
        if t.label in layout and t.label not in labels.values():
            labels[t.id] = t.label
    for t in tracks:
        labels.setdefault(t.id, None)
    active = [t for t in tracks if t.active]
    kept = [(t.box.center, positions[labels[t.id]]) for t in active if labels[t.id] is not None]
    new = sorted((t for t in active if labels[t.id] is None), key=lambda t: (t.box.center[0], t.id))
    free = [label for label in layout if label not in labels.values()]
    if len(active) < 2 or not new or not free:
        return labels, _misfit(kept)
    lost = [(t.box.center, positions[labels[t.id]]) for t in tracks if not t.active and labels[t.id] is not None]
    fit = _similarity(kept)
    if fit is not None:  # two or more kept labels: turn the free labels' positions by the roll they show
        scale, centre_p, centre_q = fit
        turn = scale / abs(scale)
        kept = [(p, _turn(q, turn)) for p, q in kept]
        lost = [(p, _turn(q, turn)) for p, q in lost]
        free_at = {f: _turn(positions[f], turn) for f in free}
        off = {
            (t.id, f): abs(complex(*t.box.center) - centre_p - scale * (complex(*positions[f]) - centre_q)) / abs(scale)
            for t in new
            for f in free
        }
    else:
        free_at = {f: positions[f] for f in free}
        off = {}
    placed = kept + lost  # what a new label must not contradict; lost ones neither fix the roll nor count in the fit
    # Exhaustive: the tree has at most five labels in a layout, so a few hundred candidates at worst.
    for k in range(min(len(new), len(free)), 0, -1):
        best: tuple[float, tuple[Track, ...], tuple[str, ...]] | None = None
        for chosen in combinations(new, k):
            for names in permutations(free, k):
                if any(off.get((t.id, f), 0.0) > MAX_NEW_LABEL_OFFSET for t, f in zip(chosen, names)):
                    continue
                pairs = [(t.box.center, free_at[f]) for t, f in zip(chosen, names)]
                if not _consistent(pairs, placed):
                    continue
                misfit = _misfit(kept + pairs)
                if best is None or misfit < best[0] - 1e-12:
                    best = (misfit, chosen, names)
        if best is not None:
            for t, f in zip(best[1], best[2]):
                labels[t.id] = f
            return labels, best[0]
    return labels, _misfit(kept)


def _consistent(pairs: list[tuple[Point, Point]], placed: list[tuple[Point, Point]]) -> bool:
    """Every pair of (box centre, label position) involving a new one, among the new ``pairs`` and
    against the ``placed`` labels (kept and lost), points the way its labels do, within MAX_PAIR_ANGLE_DEG."""
    for i, (p, q) in enumerate(pairs):
        for p2, q2 in pairs[i + 1 :] + placed:
            dp, dq = (p[0] - p2[0], p[1] - p2[1]), (q[0] - q2[0], q[1] - q2[1])
            dot = dp[0] * dq[0] + dp[1] * dq[1]
            if dot <= MIN_PAIR_COS * math.hypot(*dp) * math.hypot(*dq):
                return False
    return True


def _centred(pairs: list[tuple[Point, Point]]) -> list[tuple[Point, Point]]:
    n = len(pairs)
    px, py = sum(p[0] for p, _ in pairs) / n, sum(p[1] for p, _ in pairs) / n
    qx, qy = sum(q[0] for _, q in pairs) / n, sum(q[1] for _, q in pairs) / n
    return [((p[0] - px, p[1] - py), (q[0] - qx, q[1] - qy)) for p, q in pairs]


def _misfit(pairs: list[tuple[Point, Point]]) -> float:
    """1 - the correlation of box centres and label positions (0: same layout up to shift and scale)."""
    if len(pairs) < 2:
        return 0.0
    c = _centred(pairs)
    dot = sum(p[0] * q[0] + p[1] * q[1] for p, q in c)
    norm = math.sqrt(sum(p[0] ** 2 + p[1] ** 2 for p, _ in c) * sum(q[0] ** 2 + q[1] ** 2 for _, q in c))
    return 1.0 - dot / norm if norm > 0.0 else 1.0


def _similarity(kept: list[tuple[Point, Point]]) -> tuple[complex, complex, complex] | None:
    """The least-squares scale-and-turn (a complex factor) taking the kept labels' positions onto their
    boxes, with both centroids; None with fewer than two kept labels or all at one position."""
    if len(kept) < 2:
        return None
    cp = sum(complex(*p) for p, _ in kept) / len(kept)
    cq = sum(complex(*q) for _, q in kept) / len(kept)
    dq = [complex(*q) - cq for _, q in kept]
    norm = sum(abs(d) ** 2 for d in dq)
    if norm < 1e-12:
        return None
    scale = sum((complex(*p) - cp) * d.conjugate() for (p, _), d in zip(kept, dq)) / norm
    return (scale, cp, cq) if abs(scale) > 1e-12 else None


def _turn(q: Point, turn: complex) -> Point:
    z = complex(*q) * turn
    return (z.real, z.imag)


# ------------------------------------------------------------------------------------ the paper's rule
ASSOCIATIONS = ("orifices", "paper", "view")
"""Module B's rules by name: ``orifices`` (:func:`associate`, BronchoTop's), ``paper``
(:func:`associate_paper`, the rule as the paper writes it) and ``view`` (inference under the view model,
:class:`~localization.view_association.ViewAssociation`)."""


@cache
def paper_layouts(tree: AirwayTree, node: str) -> tuple[tuple[tuple[str, ...], float], ...]:
    """The paper's label lists at ``node``, left to right in the tree model's order: the model children,
    then each choice of children replaced by their own model children (grandchildren), with the summed
    nominal length of the replaced children; smallest first, then shortest."""
    children = tree.children(node)
    expandable = [c for c in children if len(tree.children(c)) >= 2]
    options = []
    for r in range(len(expandable) + 1):
        for expanded in combinations(expandable, r):
            labels = tuple(g for c in children for g in (tree.children(c) if c in expanded else (c,)))
            options.append((labels, sum(tree.branch(c).length_mm.nominal for c in expanded)))
    return tuple(sorted(options, key=lambda o: (len(o[0]), o[1])))


def _paper_position(tree: AirwayTree, node: str, label: str) -> float:
    """A label's nominal horizontal image position at ``node`` (a child's orifice direction, a
    grandchild ORIFICE_OFFSET of its own direction further), in the units of an orifice's offset."""
    child = tree.child_toward(node, label)
    x = tree.image_direction(child)[0] if child is not None else 0.0
    return x + ORIFICE_OFFSET * tree.image_direction(label)[0] if child != label else x


def _paper_layout(
    tracks: Sequence[Track], active: Sequence[Track], labels: dict[int, str | None], node: str, tree: AirwayTree
) -> tuple[str, ...]:
    """The :func:`paper_layouts` entry for ``active`` lumens: the smallest holding them all (the largest
    if none does). With more lumens than children, among those the first that expands the children
    whose labelled lumens (active or lost, at their last box) lie nearest the unlabelled active ones:
    the paper's authors' implementation (``bronchotop_main.py`` of github.com/ropertunizar/bronchotop)
    groups each new lumen with the nearest labelled one and labels the group with that lumen's
    children, whereas the text (Fig. 4) does not say which child the grandchildren come from. Without
    such lumens, the first, i.e. the shortest expanded children."""
    layouts = paper_layouts(tree, node)
    fitting = [ls for ls, _ in layouts if len(ls) >= len(active)] or [layouts[-1][0]]
    children = tree.children(node)
    new = [t for t in active if labels[t.id] is None]
    held = [t for t in tracks if labels[t.id] in children]
    if len(active) <= len(children) or not new or not held:
        return fitting[0]

    def gap(a: Track, b: Track) -> float:
        return math.dist(a.box.center, b.box.center)

    near = {labels[min(held, key=lambda h: (gap(h, t), h.id)).id] for t in new}
    return next((ls for ls in fitting if not near & set(ls)), fitting[0])


def associate_paper(
    tracks: Sequence[Track], node: str, tree: AirwayTree, frame_size: tuple[int, int] | None = None
) -> dict[int, str | None]:
    """The paper's module B: the label of every track (by id) when the scope was last at ``node``.

    The possible labels are the model children and grandchildren of ``node``. A track keeps a label
    that is still possible (the paper's tracker carries labels through roll); other labels are cleared.
    While two or more lumens are active, the active tracks ordered left to right by box centre take the
    labels of a layout in the model's left-to-right order (Fig. 4: at most as many lumens as children,
    the children; more, children and grandchildren, the smallest :func:`paper_layouts` entry holding
    them, see :func:`_paper_layout` for which children it expands); an unlabelled track takes its
    place's label unless another track holds it. With fewer
    lumens than labels, the order-preserving choice of labels nearest the boxes' horizontal positions
    (``frame_size`` = (width, height); without it, the leftmost labels). A lone lumen takes no new label:
    a labelled one left alone is what module C reads as the entry.
    """
    possible = set(tree.children(node)) | set(tree.grandchildren(node))
    labels: dict[int, str | None] = {}
    for t in sorted(tracks, key=lambda t: t.id):  # the oldest track wins a duplicated label
        labels[t.id] = t.label if t.label in possible and t.label not in labels.values() else None
    active = sorted((t for t in tracks if t.active), key=lambda t: (t.box.center[0], t.id))
    if len(active) < 2 or not possible:
        return labels
    layout = _paper_layout(tracks, active, labels, node, tree)
    for t in tracks:  # a child this layout expands is its grandchildren now: its lumen is labelled afresh
        if labels[t.id] is not None and labels[t.id] not in layout and labels[t.id] in tree.children(node):
            labels[t.id] = None
    k = min(len(active), len(layout))
    xs = [2.0 * t.box.center[0] / frame_size[0] - 1.0 for t in active] if frame_size is not None else None
    positions = [_paper_position(tree, node, label) for label in layout]

    def cost(boxes: tuple[int, ...], names: tuple[int, ...]) -> float:
        return 0.0 if xs is None else sum((xs[b] - positions[n]) ** 2 for b, n in zip(boxes, names))

    pairs = min(
        ((b, n) for b in combinations(range(len(active)), k) for n in combinations(range(len(layout)), k)),
        key=lambda bn: cost(*bn),
    )
    for b, n in zip(*pairs):
        track, label = active[b], layout[n]
        if labels[track.id] is None and label not in labels.values():
            labels[track.id] = label
    return labels
