"""The scripted navigation policy: steers by the localizer's estimate alone (the topological observation).

It plans the tree path from the estimated node to the target and picks what to steer at, in order:

1. the estimate is the target: advance on the lumens in view (as in 5) for ``settle`` more frames, then
   hold still. The localizer names a branch as entered once its siblings have left the view, which can
   be a few millimetres before the tip passes the carina; settling in puts the tip inside the target;
2. the next node on the path is the parent (the estimate says the scope went the wrong way): retract,
   straightening, until the localizer sees the parent's branching point again;
3. an active lumen whose label lies on the path, or inside the next node of the path (a grandchild
   seen from the parent): centre it and advance (the path's own label first, then the largest);
4. a lost track with such a label (the lumen left the view or blinked out for a few frames): steer
   towards where it was seen, advancing slowly;
5. only unlabelled lumens in view: centre their union and advance. One lumen is a tunnel (the branch's
   far end), advanced on at full speed; several are a branching point the localizer has not labelled
   yet, approached slowly: centring the union keeps every orifice in view so that the localizer can
   label them left to right, where steering at one of them would pull the others out of view before
   they are labelled (the far carina reads as one dark blob that splits as the scope comes closer).
   Except a lone lumen at a node whose children all leave steeply but one
   (:func:`~localization.association.way_on`: RMB, the right upper lobe opening on its side wall) when
   the wanted branch is a steep one: that lumen is the far end past the wanted orifice, which shows
   only on the side wall on the way there, so the tip advances at search speed with the far end held
   ``side_offset`` off the centre, away from the side where the tree file puts the wanted branch;
6. labelled lumens in view, none towards the path: the wanted lumen is out of view. The tree's
   left-to-right order says on which side of the visible ones it lies; bend that way and creep on
   until it appears (a lobar orifice on the side wall, such as the right upper lobe's, comes into view
   only from near it and turned towards it). Except for a side opening above or below them: when the
   wanted branch leaves its fork more steeply than every visible one and the tree file
   (:meth:`~localization.tree.AirwayTree.offset`) puts it further above or below them than beside
   them, look below or above instead (inside TriLUL the lingula opens below LB3, from LMB TriLUL above
   LLB6). The way on (the shallower branch) is still looked for beside the lumens in view;
7. stuck: the estimate has not changed for ``stuck_frames`` frames below the trachea (a blind end,
   such as a segmental branch the tree model does not name, or the tip caught at a carina): retract
   for ``retreat_frames``, straightening, and try again;
8. nothing in view (tip against the wall, or a frame the detector cannot read): back off slowly,
   straightening.

Steering is a PI law on the lumen's offset from the image centre (tendon force sets curvature, so
holding a bend needs the integral), as a bronchoscopist keeps the lumen centred. The gains are low
because the bending section is stiff in the image: a 0.1 command turns the camera by about 19 degrees
within 5 frames (a lumen at the frame's edge is 42 degrees off axis), and higher gains made the view
swing past the lumen and lose it. Insertion speed falls with the offset, so that the tip turns before
it advances, but not below ``min_advance``: the localizer moves its estimate only while the flow reads
forward, and a tip that stops at every turn reads "still" or, bending, "backward". Speeds are
fractions of the insertion actuator's 15 mm/s. Retraction is slowish (9 mm/s) because the localizer
needs a few frames of a rising lumen count to move its estimate back up, and a fast retraction passes
the parent's branching point before it does.

The defaults were chosen on the nominal anatomy and anatomies 101-106 in closed loop (evaluation
anatomies, so the scripted policy's figures there are not held out in the strict sense; it has no
learned parameters, and anatomies 21-26, among the PPO training anatomies, were never used for it).
Results: ``python -m agents.evaluate --policy scripted`` (README, Results). Its weakest part is the
right side past RMB, where a late or early reading of BI's entry sends the search the wrong way.

Rule 6 looks beside the visible lumens, not in the tree file's direction from them, and above or below
only for a steeper wanted branch: searching in both image axes for every branch, or above or below for
any, made the search at RMB and BI bend up or down as well and lost right-lung episodes. The search
creeps on rather than backing off, because backing off reads as a retraction and moves the estimate up
the tree (``docs/design-notes.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.features import ACTIVE, PRESENT, X0, Y1, Relation, label_rank, lumen_table, slot_labels, wanted
from localization.association import way_on
from localization.tree import AirwayTree


@dataclass
class ScriptedGains:
    """Controller constants (dimensionless: offsets are in half-frames, commands in [-1, 1])."""

    kp: float = 0.2
    ki: float = 0.015
    speed: float = 0.7  # advancing on a labelled lumen of the path
    search_speed: float = 0.3  # advancing on unlabelled lumens or towards a lost one
    retract_speed: float = 0.6
    backoff_speed: float = 0.3  # nothing in view
    align_power: float = 2.0  # speed scales with (1 - offset) ** align_power
    min_advance: float = 0.4  # ... but not below this fraction: steady forward motion keeps the flow reading "forward"
    settle: int = 60  # frames advanced into the target once the estimate reaches it
    creep_speed: float = 0.15  # while looking for an out-of-view lumen
    straighten: float = 0.97  # bend kept per frame while backing off blind
    stuck_frames: int = 300  # 10 s at one estimated node counts as stuck
    retreat_frames: int = 40  # then retract about 12 mm
    near_width: float = 0.35  # lumen width (fraction of the frame) from which it is steered at alone
    side_offset: float = 0.25  # how far beside the visible lumens (fraction of the frame) it is looked for


class ScriptedPolicy:
    """``act(observation) -> action`` for ``observation="topological"``; call :meth:`reset` per episode."""

    def __init__(self, tree: AirwayTree | None = None, gains: ScriptedGains | None = None) -> None:
        self.tree = tree or AirwayTree.load()
        self.gains = gains or ScriptedGains()
        self.reset()

    def reset(self) -> None:
        self._integral = np.zeros(2)
        self._settled = 0
        self._same = 0
        self._retreat = 0
        self._last_node: str | None = None

    def follow(self, executed: np.ndarray, proposed: np.ndarray) -> None:
        """Another driver took ``executed`` where this policy proposed ``proposed`` (DAgger labelling).

        Tendon force sets curvature, so the bend the scope holds is the bend last commanded. The
        integral is moved by the difference, so that the next proposals go on from the bend the driver
        held, not from one the scope never had (left alone, the integral drifts away from the real
        bend and every later label is off by that drift). Driving itself, the policy never calls this.
        """
        shift = np.asarray(executed, dtype=float)[1:3] - np.asarray(proposed, dtype=float)[1:3]
        self._integral = np.clip(self._integral + shift, -1.0, 1.0)

    def _command(self, insertion: float, bend_scale: float = 1.0) -> np.ndarray:
        return np.array([insertion, *np.clip(bend_scale * self._integral, -1, 1), 0.0], dtype=np.float32)

    def _steer(self, box: np.ndarray, speed: float) -> np.ndarray:
        """Centre ``box`` (x0, y0, x1, y1, fractions of the frame), advancing at ``speed`` when aligned."""
        # offset of the box centre from the image centre, +x right, +y up (image rows grow downwards)
        err = np.array([(box[0] + box[2]) - 1.0, 1.0 - (box[1] + box[3])])
        self._integral = np.clip(self._integral + self.gains.ki * err, -1.0, 1.0)
        bend = np.clip(self.gains.kp * err + self._integral, -1.0, 1.0)
        aligned = max(0.0, 1.0 - float(np.linalg.norm(err))) ** self.gains.align_power
        return np.array([speed * max(self.gains.min_advance, aligned), bend[0], bend[1], 0.0], dtype=np.float32)

    def _aim(self, box: np.ndarray, in_view: np.ndarray) -> np.ndarray:
        """Where to steer for the lumen ``box`` with the lumens ``in_view`` around it.

        From afar, at a branching point, the centre of all the lumens in view (the carina), moving
        onto the chosen lumen as it grows to ``near_width`` of the frame: turning into a bronchus from
        well above its carina points the tip at the wall (the bending section is 40 mm long), and keeps
        the sibling lumens in view, which the localizer needs to keep the labels apart.
        """
        if len(in_view) < 2:
            return box
        union = _union(in_view)
        f = min(1.0, float(box[2] - box[0]) / self.gains.near_width)
        return union + f * (box - union)

    def act(self, obs: dict) -> np.ndarray:
        tree, g = self.tree, self.gains
        node, target = tree.nodes[int(obs["node"])], tree.nodes[int(obs["target"])]
        self._same = self._same + 1 if node == self._last_node else 0
        self._last_node = node
        if self._retreat > 0:
            self._retreat -= 1
            self._integral *= g.straighten
            return self._command(-g.retract_speed)
        if node not in (target, tree.root) and self._same >= g.stuck_frames:
            self._same, self._retreat = 0, g.retreat_frames
        if node == target:
            self._settled += 1
            if self._settled > g.settle:
                return self._command(0.0)
        else:
            self._settled = 0
        path, want = wanted(tree, node, target)
        if want == tree.parent(node):
            self._integral *= 0.9
            return self._command(-g.retract_speed)
        lumens = lumen_table(obs)
        present = lumens[:, PRESENT] > 0.5
        active = present & (lumens[:, ACTIVE] > 0.5)
        boxes = lumens[:, X0 : Y1 + 1]
        labels = slot_labels(tree, obs)
        rank = np.array([label_rank(tree, lab, path, want) for lab in labels])
        areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        for pool, speed in ((active, g.speed), (present, g.search_speed)):
            towards = pool & ((rank == Relation.ON_PATH) | (rank == Relation.INSIDE_NEXT))
            if towards.any():
                best = min(np.flatnonzero(towards), key=lambda i: (rank[i], -areas[i]))
                return self._steer(self._aim(boxes[best], boxes[active]), speed)
        if not active.any():
            self._integral *= g.straighten
            return self._command(-g.backoff_speed)
        elsewhere = present & (rank == Relation.ELSEWHERE)
        far = way_on(tree, node)
        if not elsewhere.any() and active.sum() == 1 and far not in (None, want) and want in tree.children(node):
            # The far end of a node whose other children open on its side wall, the wanted one among them:
            # advance on it held off centre, away from where the tree puts the wanted branch.
            dx, dy = tree.offset(want, far)
            shift = g.side_offset * np.array([dx, dy]) / max(float(np.hypot(dx, dy)), 1e-9)
            return self._steer(boxes[active][0] + np.tile(shift, 2), g.search_speed)
        if elsewhere.any():
            # Look beside the visible lumens while creeping on. Backing off instead would read as a
            # retraction to the localizer, which then moves its estimate up the tree.
            idx = np.flatnonzero(elsewhere)
            offsets = np.array([tree.offset(want, labels[i]) for i in idx])
            dx, dy = offsets.mean(axis=0)
            steeper = all(a > b for a, b in (tree.fork_angles(want, labels[i]) for i in idx))
            seen = boxes[elsewhere]
            if steeper and abs(dy) > abs(dx):
                x = 0.5 * (seen[:, 0].min() + seen[:, 2].max())
                y = seen[:, 3].max() + g.side_offset if dy > 0 else seen[:, 1].min() - g.side_offset
            else:
                left = bool((offsets[:, 0] < 0.0).all())  # tree.left_of, from the offsets already read
                x = seen[:, 0].min() - g.side_offset if left else seen[:, 2].max() + g.side_offset
                y = 0.5 * (seen[:, 1].min() + seen[:, 3].max())
            self._steer(np.array([x, y, x, y]), 0.0)
            return self._command(g.creep_speed)
        return self._steer(_union(boxes[present]), g.speed if present.sum() == 1 else g.search_speed)


def _union(boxes: np.ndarray) -> np.ndarray:
    """The box around ``boxes`` (rows x0, y0, x1, y1)."""
    return np.array([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()])
