"""Module A, tracking: an IoU multi-object tracker over the detected lumen boxes.

As in the paper (after Tian et al.): a detection continues a track when their boxes overlap with IoU
above 0.3, and a track is removed once it has been missed for ``M_track = 5`` consecutive frames. The
tracks missed in the current frame are kept, inactive, with their last box: the filter (module C) reads
the active/inactive counts, and a lumen lost for a frame or two (blur, a specular flash) resumes its
track, id and label when it is detected again.

Matching is an optimal one-to-one assignment (Hungarian, ``scipy.optimize.linear_sum_assignment``)
rather than greedy by highest IoU: first as many pairs above the threshold as possible, then the
largest summed IoU among those (each valid pair gains ``1 + IoU``, an invalid one nothing). Greedy, and
also a plain maximum of summed IoU, can give one lumen's detection to its neighbour's track when two
lumens lie close together and so end a track that had a valid match.

**Anchors.** A detector may give, with each box, the box to match it on
(:meth:`~localization.types.Detector.detect_anchored`; by default the box itself, so nothing changes
for the paper's detector). :class:`~localization.level_sets.RefitDetector` boxes each K-means lumen by a
learned level set, which flips between the lumen's core and its whole dark region from frame to frame,
well below IoU 0.3; matched on its K-means box instead, the lumen keeps its track. Each track keeps the
anchor it was last matched on (:attr:`~localization.types.Track.anchor`), and the merge rule below
compares anchors too.

**Track confirmation** (``min_hits``, standard in IoU trackers, e.g. SORT's ``min_hits``; not in the
paper). A new detection starts a *tentative* track, which becomes a track only once it has been
matched in ``min_hits`` consecutive frames (its first included); a tentative track missed once is
dropped. Tentative tracks are invisible: :meth:`IoUTracker.update` and :attr:`IoUTracker.tracks`
return confirmed tracks only, so label association (module B) and the lumen counts of the filter
(module C) never see them, and ids are given at confirmation. On the simulator's frames the darkest
cluster holds, besides the lumens, short-lived dark blobs (ring grooves, vessels, a shaded fold as the
tip turns) that last one to a few frames; unconfirmed, each one would be a "second lumen" that appears
and is lost, which the filter reads as arriving at and leaving a branching point. BronchoTop uses 3
frames (0.1 s at 30 fps, chosen on the training sequences with :mod:`localization.tuning`: it also makes
the accuracy far less sensitive to the filter's time constants); a real new lumen is counted 2 frames
later than without confirmation, well within the time the scope takes to cross a branching point.

**Merges** (``split_merges``; not in the paper). Two lumens seen side by side can become one box: as
the scope turns at the main carina, the ridge between the bronchi dims and the darkest cluster joins
the two bronchi. By IoU that box continues one of the two tracks, label included, and when it later
shrinks onto the *other* lumen, that lumen carries the wrong label (the policy then searches beside the
wrong branch). With ``split_merges`` a box that would continue a labelled track active in the last frame,
but holds the centre of another labelled track that was also active there, with a box apart from the
first's, and that found no detection of its own, continues neither: it starts a new, unlabelled track
(module B labels it afresh), and both old tracks go lost. The conditions keep it to merges that can move
a label onto another branch's lumen: a lumen whose box flickers between its dark core and the whole dark
region (nested boxes) is no merge, and neither is a labelled lumen joined by an unlabelled blob (which
would end a right track and its label). The rule was written from closed-loop failures on the evaluation
anatomies (see ``docs/design-notes.md``).

**Weak boxes** (``weak``; not in the paper). Module A drops the dark components that are not compact
(under ``min_fill`` of their box): grooves and crescents, but also a lumen whose outline is for a while
not a blob, such as two far orifices seen as one dumbbell-shaped far end. Near the threshold such a lumen
is detected in one frame and dropped in the next, and to module C each drop is a lumen lost. As in
ByteTrack (Zhang et al., ECCV 2022), where low-score detections are matched to the existing tracks in a
second pass, these components (:meth:`~localization.detection.LumenDetector.detect_tiered`) are matched
one to one, above the same IoU threshold, to the confirmed tracks that were active in the last frame and
that no detection continued. A weak box never starts or confirms a track, never brings a lost one back,
and is left out where it overlaps a detection that no track took: there the dark region has split into a
new lumen and its surroundings, and the detection is the lumen. :class:`~localization.pipeline.BronchoTop`
passes weak boxes only with ``weak_boxes`` (on in the ``view`` preset, off in ``default`` and ``paper``:
``docs/design-notes.md``).

**Recent tracks first** (``recent_first``; not in the paper). In one assignment, a lost track can take a
detection from the track that continued the same lumen in the last frame: approaching a branching point,
a lumen's box grows for a frame to the dark region around it and falls back to its core, below the IoU
threshold; the core starts a new track, module B hands the label over to it
(:mod:`localization.association`), and when the detection next grows a little, it overlaps the lost,
unlabelled track's large last box more than the new track's core and revives the lost one, unlabelled,
while the labelled one is lost. As in DeepSORT's matching cascade (Wojke et al., ICIP 2017), which
matches the tracks seen most recently first, the tracks seen in the last frame (active and tentative)
are matched first, and the lost ones only to the detections left. An option, off in every preset
(``docs/design-notes.md``).

**Motion compensation** (``motion``; not in the paper). Between two frames the whole image moves with
the tip: a bend translates it, insertion scales it about the centre, roll turns it. A lumen's box moves
with it, and in a bend of a few pixels a frame (the scope turning into a branch, or searching at a
branching point) it moves past IoU 0.3 of its last box within a frame or two: its track is lost and the
lumen comes back as a new, unlabelled track, which module C reads as the labelled lumen gone. As the
camera motion compensation of BoT-SORT (Aharon et al., 2022) warps each track's predicted box by the
image motion between frames before matching, :meth:`IoUTracker.update` given that motion (a function
from a box to where it is now: :meth:`~localization.flow.ImageMotion.move`, the optical flow's
similarity fit) first moves every track's box and anchor with it, so a lost track's box goes on following
the image while it is kept and module B reads its lumen where it is. On in the ``view`` preset
(:class:`~localization.pipeline.BronchoTop`'s ``motion_compensation``), off in ``default`` and ``paper``.

**Defaults.** The class defaults (``min_hits=1``, ``split_merges=False``) are the paper's tracker, which
the tracking baselines (:mod:`localization.baselines`) use; BronchoTop
(:class:`~localization.pipeline.BronchoTop`) passes :data:`BRONCHOTOP` (``min_hits=3``,
``split_merges=True``). A detection continuing a track whose box contains it (containment, below IoU
0.3) is not a rule here: it joins the wrong lumens in scenes with several; module B hands a label over
in the one-lumen case instead (:mod:`localization.association`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from localization.types import Box, Track

BRONCHOTOP = {"min_hits": 3, "split_merges": True}
"""The tracker options BronchoTop ships with (its defaults); the class defaults are the paper's tracker."""


def iou_matrix(a: Sequence[Box], b: Sequence[Box]) -> np.ndarray:
    """IoU of every box of ``a`` (rows) with every box of ``b`` (columns)."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    pa = np.asarray(a, dtype=np.float64)[:, None, :]
    pb = np.asarray(b, dtype=np.float64)[None, :, :]
    w = np.clip(np.minimum(pa[..., 2], pb[..., 2]) - np.maximum(pa[..., 0], pb[..., 0]), 0, None)
    h = np.clip(np.minimum(pa[..., 3], pb[..., 3]) - np.maximum(pa[..., 1], pb[..., 1]), 0, None)
    inter = w * h
    area_a = (pa[..., 2] - pa[..., 0]) * (pa[..., 3] - pa[..., 1])
    area_b = (pb[..., 2] - pb[..., 0]) * (pb[..., 3] - pb[..., 1])
    union = area_a + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


class IoUTracker:
    """Tracks lumen boxes across frames; ids are never reused within a stream (until :meth:`reset`).

    The defaults are the paper's tracker (the tracking baselines'); ``IoUTracker(**BRONCHOTOP)`` is
    BronchoTop's (:data:`BRONCHOTOP`: confirmation after 3 frames and the merge rule).
    """

    def __init__(
        self,
        iou_threshold: float = 0.3,
        max_lost: int = 5,
        min_hits: int = 1,
        split_merges: bool = False,
        recent_first: bool = False,
    ) -> None:
        if not 0.0 <= iou_threshold < 1.0:
            raise ValueError(f"iou_threshold must be in [0, 1), got {iou_threshold}")
        if max_lost < 1:
            raise ValueError(f"max_lost must be at least 1, got {max_lost}")
        if min_hits < 1:
            raise ValueError(f"min_hits must be at least 1, got {min_hits}")
        self.iou_threshold = iou_threshold
        self.max_lost = max_lost
        self.min_hits = min_hits
        self.split_merges = split_merges
        self.recent_first = recent_first
        self._tracks: list[Track] = []
        self._tentative: list[tuple[Box, Box, int]] = []  # (last box, its anchor, consecutive hits so far)
        self._next_id = 0

    def reset(self) -> None:
        """Forget every track (a new video stream)."""
        self._tracks = []
        self._tentative = []
        self._next_id = 0

    @property
    def tracks(self) -> list[Track]:
        """The current confirmed tracks, active and lost, in order of id."""
        return list(self._tracks)

    def update(
        self,
        boxes: Sequence[Box],
        anchors: Sequence[Box] | None = None,
        weak: Sequence[Box] = (),
        motion: Callable[[Box], Box] | None = None,
    ) -> list[Track]:
        """Match this frame's detections to the tracks and return the updated tracks, in order of id.

        Confirmed and tentative tracks are matched together (with ``recent_first``, those seen in the last
        frame before the lost ones, module docstring). Matched tracks take the new box and become
        active; unmatched tracks become inactive and are removed on their ``max_lost``-th consecutive
        miss; unmatched tentative tracks are dropped; unmatched detections start tentative tracks,
        which become new unlabelled tracks on their ``min_hits``-th consecutive hit. With ``split_merges``,
        a detection that joins two labelled lumens (module docstring) continues neither track. ``weak``
        boxes then continue tracks active in the last frame that no detection continued (module docstring).

        ``anchors``, one per box (default: the boxes), are what the overlaps are computed on, here and in
        the next frame (each track keeps its last one, :attr:`Track.anchor`). A detector whose box of a
        lumen may jump between its deep core and its whole dark region from one frame to the next gives
        as anchor a box that does not (:class:`~localization.level_sets.RefitDetector`: the K-means box
        it refitted).
        """
        if motion is not None:
            self._carry(motion)
        boxes = [Box(*b) for b in boxes]
        anchors = boxes if anchors is None else [Box(*b) for b in anchors]
        if len(anchors) != len(boxes):
            raise ValueError(f"{len(anchors)} anchors for {len(boxes)} boxes; give one anchor per box")
        n_confirmed = len(self._tracks)
        previous = [t.anchor for t in self._tracks] + [a for _, a, _ in self._tentative]
        overlap = iou_matrix(previous, anchors)
        gain = np.where(overlap > self.iou_threshold, 1.0 + overlap, 0.0)
        matched: dict[int, int] = {}
        if gain.size:
            seen = np.array([t.active for t in self._tracks] + [True] * len(self._tentative), dtype=bool)
            for stage in (seen, ~seen) if self.recent_first else (np.ones_like(seen),):
                g = gain.copy()
                g[~stage, :] = 0.0
                g[:, list(matched.values())] = 0.0
                rows, cols = linear_sum_assignment(g, maximize=True)
                matched.update({int(r): int(c) for r, c in zip(rows, cols) if g[r, c] > 0.0})
        if self.split_merges:
            for i in [i for i in matched if i < n_confirmed and self._swallows(i, anchors[matched[i]], matched)]:
                del matched[i]
        taken = set(matched.values())
        untaken = [b for j, b in enumerate(boxes) if j not in taken]
        continued = self._continue_weakly(matched, [Box(*b) for b in weak], untaken)
        updated: list[Track] = []
        for i, track in enumerate(self._tracks):
            if i in matched:
                j = matched[i]
                updated.append(dataclasses.replace(track, box=boxes[j], anchor=anchors[j], active=True, n_lost=0))
            elif i in continued:
                box = continued[i]
                updated.append(dataclasses.replace(track, box=box, anchor=box, active=True, n_lost=0))
            elif track.n_lost + 1 < self.max_lost:
                updated.append(dataclasses.replace(track, active=False, n_lost=track.n_lost + 1))
        tentative: list[tuple[Box, Box, int]] = []
        for k, (_, _, hits) in enumerate(self._tentative):
            if n_confirmed + k in matched:
                j = matched[n_confirmed + k]
                tentative.append((boxes[j], anchors[j], hits + 1))
        tentative += [(boxes[j], anchors[j], 1) for j in range(len(boxes)) if j not in taken]
        self._tentative = []
        for box, anchor, hits in tentative:
            if hits >= self.min_hits:
                updated.append(Track(id=self._next_id, box=box, anchor=anchor))
                self._next_id += 1
            else:
                self._tentative.append((box, anchor, hits))
        self._tracks = updated
        return self.tracks

    def _carry(self, motion: Callable[[Box], Box]) -> None:
        """Move every track's box and anchor with the image's motion since the last frame."""
        self._tracks = [dataclasses.replace(t, anchor=motion(t.anchor), box=motion(t.box)) for t in self._tracks]
        self._tentative = [(b, motion(a), h) for b, a, h in self._tentative]

    def _continue_weakly(
        self, matched: Mapping[int, int], weak: Sequence[Box], untaken: Sequence[Box]
    ) -> dict[int, Box]:
        """The weak box that continues each confirmed track active in the last frame and not in ``matched``,
        by track index: one-to-one above the IoU threshold, weak boxes overlapping an ``untaken`` detection
        left out (module docstring)."""
        free = [i for i, t in enumerate(self._tracks) if t.active and i not in matched]
        weak = [w for w in weak if not any(w.overlap(b) > 0.0 for b in untaken)]
        if not free or not weak:
            return {}
        overlap = iou_matrix([self._tracks[i].anchor for i in free], weak)
        gain = np.where(overlap > self.iou_threshold, 1.0 + overlap, 0.0)
        rows, cols = linear_sum_assignment(gain, maximize=True)
        return {free[int(r)]: weak[int(c)] for r, c in zip(rows, cols) if gain[r, c] > 0.0}

    def _swallows(self, i: int, anchor: Box, matched: Mapping[int, int]) -> bool:
        """Whether ``anchor``, matched to labelled track ``i``, is two labelled lumens seen as one: it holds
        the centre of another labelled track's anchor that, like ``i``, was active in the last frame apart
        from ``i``'s, and that has no detection of its own in this one."""
        mine = self._tracks[i]
        if not mine.active or mine.label is None:
            return False
        for k, other in enumerate(self._tracks):
            if (
                k == i
                or not other.active
                or other.label is None
                or k in matched
                or mine.anchor.overlap(other.anchor) > 0.0
            ):
                continue
            cx, cy = other.anchor.center
            if anchor.x0 <= cx <= anchor.x1 and anchor.y0 <= cy <= anchor.y1:
                return True
        return False

    def set_labels(self, labels: Mapping[int, str | None]) -> list[Track]:
        """Give tracks (by id) their branch labels; the labels persist until set again."""
        self._tracks = [dataclasses.replace(t, label=labels[t.id]) if t.id in labels else t for t in self._tracks]
        return self.tracks
