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
and is lost, which the filter reads as arriving at and leaving a branching point (from the upper
trachea, the first version of the pipeline went down the right lung on frame 10 that way). BronchoTop
uses 3 frames (0.1 s at 30 fps, chosen on the training sequences with :mod:`localization.tuning`: it
also made the accuracy far less sensitive to the filter's time constants); a real new lumen is
counted 2 frames later than without confirmation, well within the time the scope takes to cross a
branching point. The class default, ``min_hits=1``, is the paper's tracker (and what the tracking
baselines use).

**Merges** (``split_merges``; not in the paper). Two lumens seen side by side can become one box: as
the scope turns at the main carina, the ridge between the bronchi dims and the darkest cluster joins
the two bronchi. By IoU that box continues one of the two tracks, label included, and when it later
shrinks onto the *other* lumen, that lumen carries the wrong label. With ``split_merges`` a box that
would continue a labelled track active in the last frame, but holds the centre of another labelled
track that was also active there, with a box apart from the first's, and that found no detection of
its own, continues neither: it starts a new, unlabelled track (module B labels it afresh), and both old
tracks go lost. The conditions keep it to merges that can move a label onto another branch's lumen: a
lumen whose box flickers between its dark core and the whole dark region (nested boxes, one of them
lost in the frame before) is no merge, and neither is a labelled lumen joined by an unlabelled blob.
The cases, closed loop on the evaluation anatomies, PPO policy: anatomy 108 to BI at seed 0, LMB's and
RMB's lumens joined in one box that kept LMB's track, the box then shrank onto RMB's lumen still
labelled LMB, and the policy searched right of "LMB" for 300 frames and then went down the right upper
lobe (108's right-side targets were 12 of the policy's 45 failures over seeds 0-2); anatomy 110 to LB1+2
at seed 1, the box of both kept RMB's track and the scope never left the trachea (8 of the 45).
BronchoTop uses it (:class:`~localization.pipeline.BronchoTop`); the class default, off, is the paper's
tracker. The rule was written from failures on the evaluation anatomies, so its gain there is not a
held-out figure.
Measured against the same code without it, with the benchmark set as recorded on one machine: test
sequences BT 94.77 -> 94.76 %, BT+D 95.05 -> 95.03 %; closed loop (``python -m agents.evaluate``) on
101-110 at seeds 0 / 1 / 2, the PPO policy 125 / 126 / 124 -> 134 / 136 / 133 of 140 (375 -> 403 of
420; SPL 0.80 / 0.80 / 0.79 -> 0.84 / 0.84 / 0.83), the scripted policy 137 / 134 / 133 ->
137 / 135 / 133 (404 -> 405 of 420; SPL 0.91 / 0.88 / 0.87 -> 0.91 / 0.89 / 0.87); the nominal anatomy's
scripted episode to LB4+5 (the main job) unchanged. Held out (run after the rule was fixed): PPO at
seeds 3 / 4 on 101-110, 127 / 121 -> 133 / 134 of 140 (SPL 0.81 / 0.78 -> 0.82 / 0.84); the validation
anatomies 51-60, PPO 128 -> 131 (SPL 0.82 -> 0.83), scripted 128 -> 128.

Versions measured on the way, each against the same code without the rule, with the benchmark set as
recorded on one machine (test sequences: BT 94.77, BT+D 95.05 % without it):

* Any box covering the centre of a track with no detection of its own: PPO 128 -> 131 on 51-60, scripted
  128 -> 124: on anatomy 53 to LB4+5 one lumen's box flickered between its core and the whole dark
  region, and each return of the whole box ended its track.
* Both tracks active in the last frame with boxes apart, labelled or not: test sequences BT 94.76, BT+D
  95.03 %; 101-110 at seeds 0 / 1 / 2, PPO 125 / 126 / 124 -> 132 / 132 / 131 (375 -> 395 of 420, SPL 0.80
  -> 0.82), scripted 137 / 134 / 133 -> 136 / 134 / 133; 51-60, PPO 128 -> 130, scripted 128 -> 125 (on 52 to
  RB9+10 RB9+10's box joined an unlabelled neighbour and lost its label). But the nominal anatomy's
  scripted episode to LB4+5 (the main job and a test) failed: TriLUL's box joined an unlabelled blob
  beside it, the track and its label went, and the scope reached TriLUL but never LB4+5. Hence the
  labels.

Tried and not kept (a worktree copy; replayed on the recorded sequences, then in closed loop):

* **Containment.** A detection also continuing a track when at least 90 % of the smaller box lies in
  the other, below IoU 0.3. The case: on the switch sequence of anatomy 25, RMB's box seen from the
  trachea (127-236 px wide) became BI's far end (126-182 px) as TriRUL's part of the dark core fell
  away; the track ended, the lumen came back unlabelled, and when BI and TriRUL then showed as two
  lumens they were labelled with the trachea's children, LMB and RMB, left to right: the estimate
  stayed at TRA while the scope went down RMB (97 frames with LMB's label on BI's lumen). With the
  rule BT+D had that sequence's node right in 93.8 % of its frames instead of 71.9 %, the training and
  switch sequences' frames pooled in 88.5 % instead of 86.7 % (80 and 97 % containment within 0.3 points
  of 90), the closed-loop recordings' in 59.6 % instead of 53.9 %; but the test sequences went down
  (``python -m localization.evaluate --data data/sim/test``: BT 95.3 -> 94.0 %, BT+D 95.6 -> 94.8 %;
  TriRUL's test04 97.0 -> 92.8 % for BT+D).
  Closed loop: on the validation anatomies 51-60 scripted 128 -> 129 and PPO 128 -> 130 of 140 (SPL
  0.82 -> 0.84 for both), on 101-110 at seed 0 scripted 137 -> 132 and PPO 125 -> 121. Containment in
  one direction only (the new box inside the track's, a shrinking lumen): 86.7 -> 88.3 % and 53.9 ->
  59.9 % replayed, scripted on 51-60 128 -> 122 (six of anatomy 58's seven right-side targets lost).
* **Merges, first versions.** With containment, a box covering the centre of any other track active
  in the last frame started a new track: replayed 86.7 -> 88.2 % (training and switch), 53.9 -> 56.7 %
  (closed-loop recordings); 51-60: scripted 128 -> 129, PPO 128 -> 131 (SPL 0.82 -> 0.82). Alone,
  without containment: 86.8 % (training and switch), 52.7 % (closed-loop recordings), BT / BT+D 95.3 /
  95.5 % on the test sequences; 51-60: scripted 128 -> 126, PPO 128 -> 130 (SPL 0.81 for both), a tie.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from localization.types import Box, Track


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
    """Tracks lumen boxes across frames; ids are never reused within a stream (until :meth:`reset`)."""

    def __init__(self, iou_threshold: float = 0.3, max_lost: int = 5, min_hits: int = 1, split_merges: bool = False) -> None:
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

    def update(self, boxes: Sequence[Box], anchors: Sequence[Box] | None = None) -> list[Track]:
        """Match this frame's detections to the tracks and return the updated tracks, in order of id.

        Confirmed and tentative tracks are matched together. Matched tracks take the new box and become
        active; unmatched tracks become inactive and are removed on their ``max_lost``-th consecutive
        miss; unmatched tentative tracks are dropped; unmatched detections start tentative tracks,
        which become new unlabelled tracks on their ``min_hits``-th consecutive hit. With ``split_merges``,
        a detection that joins two labelled lumens (module docstring) continues neither track.

        ``anchors``, one per box (default: the boxes), are what the overlaps are computed on, here and in
        the next frame (each track keeps its last one, :attr:`Track.anchor`). A detector whose box of a
        lumen may jump between its deep core and its whole dark region from one frame to the next gives
        as anchor a box that does not (:class:`~localization.level_sets.RefitDetector`: the K-means box
        it refitted).
        """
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
            rows, cols = linear_sum_assignment(gain, maximize=True)
            matched = {int(r): int(c) for r, c in zip(rows, cols) if gain[r, c] > 0.0}
        if self.split_merges:
            for i in [i for i in matched if i < n_confirmed and self._swallows(i, anchors[matched[i]], matched)]:
                del matched[i]
        updated: list[Track] = []
        for i, track in enumerate(self._tracks):
            if i in matched:
                j = matched[i]
                updated.append(dataclasses.replace(track, box=boxes[j], anchor=anchors[j], active=True, n_lost=0))
            elif track.n_lost + 1 < self.max_lost:
                updated.append(dataclasses.replace(track, active=False, n_lost=track.n_lost + 1))
        tentative: list[tuple[Box, Box, int]] = []
        for k, (_, _, hits) in enumerate(self._tentative):
            if n_confirmed + k in matched:
                j = matched[n_confirmed + k]
                tentative.append((boxes[j], anchors[j], hits + 1))
        taken = set(matched.values())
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

    def _swallows(self, i: int, anchor: Box, matched: Mapping[int, int]) -> bool:
        """Whether ``anchor``, matched to labelled track ``i``, is two labelled lumens seen as one: it holds
        the centre of another labelled track's anchor that, like ``i``, was active in the last frame apart
        from ``i``'s, and that has no detection of its own in this one."""
        mine = self._tracks[i]
        if not mine.active or mine.label is None:
            return False
        for k, other in enumerate(self._tracks):
            if k == i or not other.active or other.label is None or k in matched or mine.anchor.overlap(other.anchor) > 0.0:
                continue
            cx, cy = other.anchor.center
            if anchor.x0 <= cx <= anchor.x1 and anchor.y0 <= cy <= anchor.y1:
                return True
        return False

    def set_labels(self, labels: Mapping[int, str | None]) -> list[Track]:
        """Give tracks (by id) their branch labels; the labels persist until set again."""
        self._tracks = [
            dataclasses.replace(t, label=labels[t.id]) if t.id in labels else t for t in self._tracks
        ]
        return self.tracks
