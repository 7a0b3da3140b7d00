"""Module C, scope location probability: a recursive Bayes filter over the nodes of the tree model.

    P_t(k) = eta * P(Z_t | k) * sum_j P(k | j, d_t) * P_{t-1}(j)

**Transition** ``P(k | j, d)``: forward, the scope moves from ``j`` into each of its children with
probability ``p_forward`` and stays with the rest; backward, it moves to the parent with ``p_backward``
and stays with the rest; still, it stays. A node without children (or the root, backward) keeps all its
mass. The probabilities are per edge, and equal among children, because motion alone does not say
which child (the labelled lumens do, through the likelihood), and so that evidence needs as many frames
to move the scope at every node whatever its number of children.

**Observation** ``Z_t`` = the active and lost tracked lumens, their labels, and how the active count has
changed (the paper: "the number of active and inactive tracked lumens"). Every frame the observation
names one *target* node, the node the lumens say the scope is at, and the likelihood ``miss`` of every
other node:

* forward, and every labelled active lumen lies in one model child ``c`` of S_{t-1} (its label is ``c``
  or one of ``c``'s orifices, model or segmental, given at the branching point, see
  :mod:`localization.association`; unlabelled lumens are ignored; a lumen labelled with a segmental
  orifice of S_{t-1} itself, such as LB3 at TriLUL, says the scope is still at the branching point): the
  scope has gone through the branching point into ``c``. Target = ``c``. The paper states this for "the
  number of active tracked lumens goes back to one" with the child's label; the same holds when what
  stays in view is two or more of ``c``'s own orifices (grandchild labels): on the simulator, deeper
  than the main bronchi, the entered branch always shows its next branching point (segmental orifices
  included), so the count never goes back to one. ``miss_strong`` while lost tracks remain (the other
  lumens were seen less than M_track frames ago), ``miss_weak`` once they have been dropped (the scope
  pushed on with that lumen alone in view). With ``grandchild_strong`` (the default), grandchild labels
  in view count as strong too: seeing the child's own orifices and not its sibling is only possible from
  inside the child. A *lone* lumen is an entry only while its centre lies within ``entry_offset`` of the
  view's centre (the larger of its horizontal and vertical offsets, in fractions of the frame's width
  and height): a scope going into a branch looks down it, whereas a lone labelled lumen at the edge
  of the view is the tip looking away from it, bent towards an orifice that is out of view. In closed
  loop (:mod:`agents.scripted`) that was the scope in RMB bent towards the right upper lobe's side-wall
  orifice, BI's lumen alone at the image edge (offset 0.38) read as the entry into BI; the estimate then
  ran one level ahead of the truth, and the policy stopped at "TriRUL" in RMB. ``entry_offset = 0.3``
  (the central 60 % of the frame): the scripted policy on the unseen anatomies 101-110 went from
  131 to 135 of 140 targets (TriRUL 7 -> 10 of 10), none lost, and on 21-26 from 59 to 63 of 84 (10
  gained, 6 lost, 5 of them the targets past BI on anatomy 26); BT+D on the closed-loop recordings 70.0
  -> 70.9 % (0.25: 70.9, 0.35: 70.3); the recorded training, switch and test sequences change by at
  most 0.1 point on one sequence (their entries are central). 0.3 was the only value run in closed
  loop, so the 101-110 figure is not a value fitted to those anatomies. ``entry_offset=None``, or an
  observation without the frame size, gates nothing.
* backward, two or more active lumens, and the active count rose from one to two or more within the
  last ``rise_window`` frames: the scope has retracted into the parent's branching point. Target =
  parent of S_{t-1}, ``miss_backward``. A rise moves the location once: a committed location change
  ends the run, so retracting from TriLUL into LMB's branching point does not carry on to TRA. Not
  when every active lumen is labelled with an orifice of S_{t-1}: that is S_{t-1}'s own branching
  point, and the parent's would bring in a lumen that is not one of them (the sibling). Bending
  towards a side-wall orifice pulls the tip back along its axis while it turns, so the flow reads
  backward as a second orifice comes into view: on a forward recording at RMB (BI and TriRUL in
  view; test04, a test sequence) that moved the estimate to TRA and back four times in 30 frames and
  left it at TRA; with the condition, the training sequences are unchanged (BT 86.3 % over
  ``data/sim/train`` and ``data/sim/switch``), the test sequences go 94.8 -> 95.4 % and the scripted
  policy 127 -> 128 of 140 targets. Of the 12 frames it blocks over all 17 recorded sequences, 11
  were right (the truth at or below the estimate). It relies on the sibling not being labelled as an
  orifice of S_{t-1}, which on the synthetic test frames it is (TriLUL -> LMB is then not seen).
  Since session 28 the labels may also be grandchildren (any label module B gives at S_{t-1},
  :func:`~localization.association.label_positions`), as long as they lie in two or more of S_{t-1}'s
  orifices: a child's lumen resolved into its own orifices beside another child's is still S_{t-1}'s
  branching point (until then only the children and segmental orifices counted). With the level-set
  detector, test04 (RMB, the tip bending towards TriRUL, BI's far end resolved into RLL7 and RB4+5 beside
  TriRUL, the count flickering between one and three) read a rise into TRA on 7 of 30 frames and the
  estimate went to TRA at the end, BT+D 88.6 %; with this 91.8 %. Lumens labelled all inside one child
  still read as the parent's branching point when retracting: from LMB, module B labels LMB's and RMB's
  lumens coming back into view as two of TriLUL's orifices (the synthetic frames of the tests), and
  grandchildren of one child alone had blocked that retraction. Replayed over the 17 test, training and
  switch sequences, the K-means and refitted boxes and the training and switch sequences with the
  level-set boxes do not change; closed loop as for module B's HAND_OVER_INSIDE of the same session
  (:mod:`localization.association`).
  And only while the scope has pulled back at least ``rise_retraction`` from the deepest point it
  reached since the location last changed (:attr:`Observation.retraction`, see the next rule): at a
  branching point the tip bends and bumps against the carina, single frames read backward (expansion
  down to -0.06) while the count flickers from one lumen to several, and in closed loop at TriLUL's
  carina, the estimate still at LMB and every lumen in view labelled with one of TriLUL's orifices or
  not at all, two such frames (each weighing up to ``max_weight`` frames) moved the estimate to TRA,
  module D confirmed it, and the episode was lost (the scripted policy to LB4+5 on anatomies 102 and
  104, seed 1). ``rise_retraction = 0.1``, the wall ahead 10 % further than at the deepest point (1.5 mm
  from 15 mm): those flickers summed to 0.02-0.06, and a real retraction at the policy's 9 mm/s passes
  0.1 within a few frames. The recorded training and switch sequences do not change (BT 93.0 and 84.6
  %, BT+D 93.7 and 84.4 % with and without it), nor do they at 0.05; at 0.2 and 0.3 BT on the training
  sequences loses 0.06 point. On the closed-loop recordings (``data/sim/closedloop``, replayed, before
  the lost-label check) BT reads 68.3 % at 0 and 0.1, 69.9 at 0.2, 68.5 at 0.3, BT+D 67.5-67.6 at 0 to
  0.2 and 66.8 at 0.3. In closed loop (``python -m agents.evaluate --policy scripted --seed S``,
  anatomies 101-110, seeds 0, 1, 2): 135, 126, 137 of 140 targets without it, 134, 130, 136 with it (400
  of 420 against 398; the two lost are LB9+10 episodes that reach the target without it by another
  path), and 137, 134, 133 (404) with the lost-label check of :mod:`localization.association` added;
  0.1 is the only value run in closed loop.
* backward, and the scope has pulled back ``retract_run`` from the deepest point it reached since the
  location last changed (:attr:`Observation.retraction`: minus the flow's expansion summed, floored at
  zero, i.e. the log of how much further the wall ahead is than it was from there): it has backed out
  of the branch. Target = parent of S_{t-1}, ``miss_backward``. The rule above needs the parent's
  branching point to come into view as a rise from one lumen, and a retraction that shows none (one
  lumen in view all the way: the branch's own far end receding, the policy backing out of a branch it
  believes is a wrong turn) never moved the estimate: on the closed-loop recordings
  (``data/sim/closedloop``, the scripted policy on the training anatomies 21-26) the tip backed out of
  LMB into the trachea with the estimate at TriLUL (net retraction 11.7 over 1077 frames, the truth
  leaving LMB at 4.6) and from BI into RMB with the estimate at TriRUL, and the episodes never
  recovered. Advancing cancels the sum, so the back-and-forth of steering and searching adds nothing;
  it restarts when the location changes, so each ``retract_run`` moves one level. On those recordings
  the longest backward stretches that did not leave the branch, with the estimate right, reached
  0.7. ``retract_run = 1.0``: BT+D on the closed-loop recordings 60.4 % without the rule, 70.0 at 1.0,
  68.0 at 1.5, 67.7 at 2.0, 64.7 at 3.0; the recorded training, switch and test sequences do not
  change (none retracts that far). In closed loop (``python -m agents.evaluate --policy scripted``,
  without the lone-lumen entry gate above) the scripted policy went from 128 to 131 of 140 targets on the unseen
  anatomies 101-110 at 1.0 (130 at 1.5) and from 55 to 59 of 84 on 21-26 (58 at 1.5). A retreat
  the policy makes on purpose can now move the estimate too: its 12 mm back-off when stuck reads as
  more than 1.0 from a branching point near ahead (anatomy 106, LB4+5, lost with 1.0 and kept with
  1.5). ``retract_run=None`` turns the rule off.
* otherwise, including frames with no lumen at all and frames with lumens of two children in view (the
  scope is at the branching point): no transition was seen; target = S_{t-1}, ``miss_strong``.
  Treating "no event" as evidence of staying is what keeps the mass that forward motion moves into the
  children every frame from adding up over a tunnel or a red-out (tip against the wall).

``P(Z | target) = 1`` and ``P(Z | k) = miss`` for every other node. The events are gated by direction
because the same counts mean different things when advancing and when retracting (2 -> 1 lumens while
retracting is a lumen leaving the view, not an entry).

**Time constants** (hysteresis), chosen on the simulator's training sequences with
``python -m localization.tuning --data data/sim/train --stage localizer`` (mean accuracy of BT over the
two sequences, 0.83 here against 0.64 with the values first written for synthetic frames,
``p_forward=0.1, miss_strong=0.2, miss_weak=0.5``, which switched on two frames of evidence). On those
frames a lumen is routinely missed for a dozen frames while the scope is still well before the
branching point (a lumen at the image border whose dark core breaks up, see
:mod:`localization.detection`), and the true label changes 15 to 26 frames after the sibling lumen has
left the view (the tip crosses the branching point after it has turned into the child). So an entry
has to be seen for some 15 to 26 frames before it moves the estimate: from a long stay at a branching
point, ``p_forward = 0.005`` with ``miss_strong = 0.8`` and ``miss_weak = 0.9`` enter the child after 14
frames of strong evidence, and after 23 frames for the paper's entry (the sibling's track lost for
M_track = 5 frames, then gone), which is within the 15 to 26 frames the training labels lag; a
dropout that ends within 22 frames leaves the location where it was (the "stay" evidence of the
frames after it pulls the mass back). The tuning module picks the time constants among those whose
delay matches the labels' (:func:`localization.tuning.entry_lag`), by accuracy. Retraction needs about four frames of a
rise while retracting (``miss_backward = 0.5``, ``p_backward = 0.02``), and a rise counts for
``rise_window = 15`` frames. The first values (0.2 and 5 frames, two frames of evidence) came from the
recorded sequences, whose retractions are short and steady; in closed loop (:mod:`agents.scripted`)
the tip pauses, bends and creeps at branching points, and the flow reads "backward" on single frames
while the lumen count flickers, which moved the estimate up the tree by mistake in 6 of 14 episodes
of the nominal anatomy. The slower values fixed that and, on the recorded sets, raised BT from 84.0
to 84.5 % (train) and 87.2 to 88.8 % (test; BT+D 90.3 to 91.6 %), with
``python -m localization.evaluate --data data/sim/{train,test}``.

**Evidence per expansion, not per frame.** The time constants above are frame counts at the training
recordings' 6 mm/s. What has to elapse before an entry is believed is geometry (the tip crossing the
branching point after the sibling left the view), so counted in frames the same hysteresis is 1.5 mm of
insertion at 2 mm/s and 7.7 mm at 10 mm/s, and BT fell from 97.1 to 88.0 % between the two
(``python -m localization.sweep --param speed=2,6,10 --methods BT``, anatomies 11 and 12, LB4+5). Each
update therefore counts as ``w = |e| / expansion_unit`` frames (at most ``max_weight``), ``e`` the
flow's relative scale change over the frame (:mod:`localization.flow`): transition ``I + w (T - I)``,
likelihood ``P(Z|k)^w``. The integral of ``e`` is the log of how much closer the wall ahead came,
independent of speed and, to first order, of airway calibre. ``expansion_unit = 0.014`` is the median
expansion of one frame of the training recordings' steady insertion, so that their frames keep about
the weight the time constants were tuned with; over 0.010-0.018 the training accuracy was 76.5, 92.4,
93.0, 92.7, 92.2 % (0.010 let a transient sibling label enter LLB6 at LMB). With it, the same sweep
cells give 96.0 % at 2 mm/s, 97.8 at 6 and 97.6 at 10, and ``expansion_unit=None`` counts frames as
before. A frame without motion (red-out, pause) now moves nothing, where it used to pull the mass back
to S_{t-1}: "no event" is evidence only while the scope moves.

**Tried and not kept: the way-on entry gated by advance** (session 31, a ``way_on_advance`` parameter of
the filter). A lone lumen read as the entry into :func:`~localization.association.way_on`'s child (BI from RMB)
counted only once the scope had advanced a given amount since the location last changed (the running
maximum of the flow's expansion summed, the deepest point :attr:`Observation.retraction` is measured
from). The case: RMB is 15-25 mm long, but module B names its lone lumen BI as soon as the estimate
reaches RMB, so BI's entry follows after the usual 14-23 frames of evidence; on every recorded sequence
through RMB the estimate entered BI with the tip still in RMB (advance 0.34-0.87 since the estimate
reached RMB on the training and switch sequences, the tip reaching BI only at 0.99-1.54), and in closed
loop with the refitted boxes (anatomy 51) RMB was read 22 frames early and BI as the tip entered RMB,
losing every target beyond BI. Replayed with K-means, BT / BT+D over the ten training and switch
sequences: 88.2 / 88.3 % without it, 89.1 / 89.1 at 0.5, 89.7 / 89.6 at 0.65, **90.0 / 89.9 at 0.8**,
88.9 / 88.6 at 1.0 (train02 loses 8 points from 1.0 on); at 0.8 the test sequences' BT 93.5 -> 95.3 %
(test04 84.5 -> 97.1), BT+D unchanged. In closed loop (scripted policy, seed 0) at 0.8: K-means 51-60
137 -> 137 of 140, episode for episode, but 101-110 139 -> **134** (102 to RB4+5, TriRLL and RB9+10, 106
and 110 to RB4+5; 0.5 loses 4 of those 5); ``--detector refit`` 51-60 125 -> 129 (anatomy 51's five
targets beyond BI won, 57 to RB4+5 lost; anatomy 58 is a module B mislabelling at RMB's entry, its
three lumens all named TriRUL's orifices, and stays lost). Traced (102 to RB4+5, K-means): the gate
holds BI's entry until the advance reaches 0.8, by when TriRUL's orifice has come into view beside BI's
lumen; two children in view read as the branching point, the tip passes into BI and RLL7 with the
estimate at RMB, and BI is read 120 frames late. Without the gate BI was read 33 frames early, before
TriRUL appeared, and the scripted policy, steering on BI's lumen, went the right way. So reading BI
early is what lets the closed loop through RMB when TriRUL's orifice shows late; a gate would have to
come with an entry that TriRUL's orifice in view does not block once the tip is past it.

Invariants: the belief sums to one, is finite, and moves at most one edge of the tree per frame (the
likelihood is positive everywhere and only reweights the predicted mass, so no floor that would put
mass on unreachable nodes is needed: the normaliser is at least ``min(miss_strong, miss_weak)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from localization.association import entered_child, label_positions, orifices
from localization.tree import AirwayTree
from localization.types import Direction, Track


@dataclass(frozen=True)
class Observation:
    """What module C reads from the tracked lumens of one frame.

    ``active_labels``: the labels of the active tracks (None for unlabelled ones). ``rise_age``: frames
    since the active count last rose from one to two or more (0 = this frame), None when the count is
    below two or did not come from one. ``retraction``: how far the scope has pulled back from the
    deepest point it reached since the location last changed, as the log of how much further the wall
    ahead now is (the flow's expansion summed, floored at zero; see :class:`LumenCountMemory`).
    ``active_offsets``: how far each active track's box centre lies from the frame's centre, the larger
    of the horizontal and vertical offsets in fractions of the frame's width and height (0 at the
    centre, 0.5 at an edge); None when the frame size was not given.
    """

    n_active: int
    n_lost: int
    active_labels: tuple[str | None, ...]
    rise_age: int | None
    retraction: float = 0.0
    active_offsets: tuple[float, ...] | None = None


class LumenCountMemory:
    """Turns each frame's tracks into an :class:`Observation`, remembering how the active count changed
    and how far the scope has retracted.

    Frames with no active lumen do not break a run (a blurred frame between one and two lumens still
    counts as a rise from one). A run ends when the count drops below two or :meth:`end_events` is
    called. The retraction is the running sum of minus the expansion, floored at zero, so that advancing
    again cancels it and the pauses and single backward frames of steering add up to nothing; it
    restarts at :meth:`end_events`.
    """

    def __init__(self) -> None:
        self._last_nonzero = 0
        self._rise_age: int | None = None
        self._retraction = 0.0

    def reset(self) -> None:
        self._last_nonzero = 0
        self._rise_age = None
        self._retraction = 0.0

    def end_events(self) -> None:
        """Forget the current rise and retraction: the location changed (because of them or not)."""
        self._rise_age = None
        self._retraction = 0.0

    def observe(self, tracks: Sequence[Track], expansion: float | None = None,
                frame_size: tuple[int, int] | None = None) -> Observation:
        """This frame's observation; ``expansion`` from the flow (None: none), ``frame_size`` the
        frame's (width, height) in pixels (None: offsets unknown)."""
        if expansion is not None and np.isfinite(expansion):
            self._retraction = max(0.0, self._retraction - expansion)
        active = [t for t in tracks if t.active]
        n = len(active)
        if n >= 2:
            if self._last_nonzero == 1:
                self._rise_age = 0
            elif self._rise_age is not None:
                self._rise_age += 1
            self._last_nonzero = n
        elif n == 1:
            self._rise_age = None
            self._last_nonzero = 1
        return Observation(
            n_active=n,
            n_lost=len(tracks) - n,
            active_labels=tuple(t.label for t in active),
            rise_age=self._rise_age if n >= 2 else None,
            retraction=self._retraction,
            active_offsets=None if frame_size is None else tuple(
                max(abs(t.box.center[0] / frame_size[0] - 0.5), abs(t.box.center[1] / frame_size[1] - 0.5))
                for t in active),
        )


class TopologicalFilter:
    """The belief over ``tree.nodes``; see the module docstring for the model and its parameters."""

    def __init__(
        self,
        tree: AirwayTree,
        *,
        p_forward: float = 0.005,
        p_backward: float = 0.02,
        miss_strong: float = 0.8,
        miss_weak: float = 0.9,
        miss_backward: float = 0.5,
        rise_window: int = 15,
        grandchild_strong: bool = True,
        expansion_unit: float | None = 0.014,
        max_weight: float = 3.0,
        retract_run: float | None = 1.0,
        rise_retraction: float = 0.1,
        entry_offset: float | None = 0.3,
    ) -> None:
        widest = max(len(tree.children(n)) for n in tree.nodes)
        if not 0.0 <= p_forward <= 1.0 / widest:
            raise ValueError(f"p_forward is per child and must be in [0, 1/{widest}], got {p_forward}")
        if not 0.0 <= p_backward <= 1.0:
            raise ValueError(f"p_backward must be in [0, 1], got {p_backward}")
        for name, value in (("miss_strong", miss_strong), ("miss_weak", miss_weak), ("miss_backward", miss_backward)):
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {value}")
        if rise_window < 1:
            raise ValueError(f"rise_window must be at least 1, got {rise_window}")
        if entry_offset is not None and not 0.0 <= entry_offset <= 0.5:
            raise ValueError(f"entry_offset must be in [0, 0.5] or None, got {entry_offset}")
        if retract_run is not None and not retract_run > 0.0:
            raise ValueError(f"retract_run must be positive or None, got {retract_run}")
        if not rise_retraction >= 0.0:
            raise ValueError(f"rise_retraction must be at least 0, got {rise_retraction}")
        if expansion_unit is not None and not expansion_unit > 0.0:
            raise ValueError(f"expansion_unit must be positive or None, got {expansion_unit}")
        if not max_weight > 0.0 or max_weight * max(p_forward * widest, p_backward) > 1.0:
            raise ValueError(f"max_weight must be positive and keep max_weight * p_forward * {widest} and "
                             f"max_weight * p_backward at most 1, got {max_weight}")
        self.tree = tree
        self.miss_strong = miss_strong
        self.miss_weak = miss_weak
        self.miss_backward = miss_backward
        self.rise_window = rise_window
        self.grandchild_strong = grandchild_strong
        self.expansion_unit = expansion_unit
        self.max_weight = max_weight
        self.retract_run = retract_run
        self.rise_retraction = rise_retraction
        self.entry_offset = entry_offset
        self._transition = {
            Direction.FORWARD: self._matrix(p_forward, forward=True),
            Direction.BACKWARD: self._matrix(p_backward, forward=False),
            Direction.STILL: np.eye(len(tree.nodes)),
        }
        self._counts = LumenCountMemory()
        self._belief = np.zeros(len(tree.nodes))
        self.reset()

    def _matrix(self, p_move: float, *, forward: bool) -> np.ndarray:
        """Row-stochastic transition matrix ``T[j, k] = P(k | j, d)``, ``p_move`` per edge."""
        tree = self.tree
        t = np.zeros((len(tree.nodes), len(tree.nodes)))
        for j, node in enumerate(tree.nodes):
            parent = tree.parent(node)
            targets = list(tree.children(node)) if forward else ([parent] if parent is not None else [])
            t[j, j] = 1.0 - p_move * len(targets)
            for k in targets:
                t[j, tree.index(k)] = p_move
        return t

    def reset(self, node: str | None = None) -> None:
        """All mass at ``node`` (the root, TRA, by default: the scope enters through the trachea)."""
        self._counts.reset()
        self._belief = np.zeros(len(self.tree.nodes))
        self._belief[self.tree.index(node if node is not None else self.tree.root)] = 1.0

    @property
    def belief(self) -> np.ndarray:
        return self._belief.copy()

    @property
    def node(self) -> str:
        """S_t: the most likely node (the first in tree order on a tie)."""
        return self.tree.nodes[int(np.argmax(self._belief))]

    def observe(self, tracks: Sequence[Track], expansion: float | None = None,
                frame_size: tuple[int, int] | None = None) -> Observation:
        """This frame's observation (call once a frame, also while a switch is on hold); ``expansion``
        is the frame's flow expansion (:mod:`localization.flow`), None when there is none, and
        ``frame_size`` the frame's (width, height) in pixels."""
        return self._counts.observe(tracks, expansion, frame_size)

    def target(self, obs: Observation, direction: Direction) -> tuple[str, float]:
        """The node this observation points to, and ``P(Z | k)`` for every other node (the miss)."""
        here = self.node
        looking_away = (
            self.entry_offset is not None and obs.n_active == 1 and obs.active_offsets is not None
            and obs.active_offsets[0] > self.entry_offset
        )
        if direction is Direction.FORWARD and not looking_away:
            entered = entered_child(self.tree, here, obs.active_labels)
            if entered is not None:
                deeper = self.grandchild_strong and any(
                    label in orifices(self.tree, entered) for label in obs.active_labels)
                return entered, self.miss_strong if obs.n_lost > 0 or deeper else self.miss_weak
        parent = self.tree.parent(here)
        if direction is Direction.BACKWARD and parent is not None:
            parent_in_view = (
                obs.rise_age is not None
                and obs.rise_age < self.rise_window
                and obs.retraction >= self.rise_retraction
                and not self._own_branching_point(here, obs.active_labels)
            )
            backed_out = self.retract_run is not None and obs.retraction >= self.retract_run
            if parent_in_view or backed_out:
                return parent, self.miss_backward
        return here, self.miss_strong

    def _own_branching_point(self, node: str, labels: Sequence[str | None]) -> bool:
        """Whether lumens labelled ``labels`` are ``node``'s own branching point: every one carries a label
        module B gives at ``node`` and they lie in two or more of ``node``'s orifices (see the module
        docstring)."""
        return set(labels) <= set(label_positions(self.tree, node)) and len(
            {self.tree.child_toward(node, label) for label in labels}) >= 2

    def likelihood(self, obs: Observation, direction: Direction) -> np.ndarray:
        """P(Z_t | k) for every node, up to a constant."""
        target, miss = self.target(obs, direction)
        lik = np.full(len(self.tree.nodes), miss)
        lik[self.tree.index(target)] = 1.0
        return lik

    def weight(self, expansion: float | None) -> float:
        """How many frames' worth of evidence this frame is: ``|expansion| / expansion_unit``, at most
        ``max_weight``; 1 without an expansion or with ``expansion_unit=None`` (frames counted)."""
        if expansion is None or self.expansion_unit is None or not np.isfinite(expansion):
            return 1.0
        return min(abs(expansion) / self.expansion_unit, self.max_weight)

    def propose(self, obs: Observation, direction: Direction, expansion: float | None = None,
                prior: np.ndarray | None = None) -> np.ndarray:
        """The posterior this frame would give, without committing it (module D may hold it).

        ``expansion``: the flow's relative scale change over the frame (:mod:`localization.flow`); the
        step then counts as :meth:`weight` frames: transition ``I + w (T - I)``, likelihood ``P(Z|k)^w``.
        ``prior``: the belief to update instead of the committed one (module D folds the frames of a
        held switch into its proposal); the observation is still read relative to the committed
        location, where the labels were given.
        """
        w = self.weight(expansion)
        belief = self._belief if prior is None else np.asarray(prior, dtype=np.float64)
        predicted = belief + w * (belief @ self._transition[direction] - belief)
        posterior = predicted * self.likelihood(obs, direction) ** w
        return posterior / posterior.sum()

    def commit(self, belief: np.ndarray) -> None:
        """Make ``belief`` the current one (normally a proposal, possibly released after a hold)."""
        b = np.asarray(belief, dtype=np.float64)
        if b.shape != self._belief.shape or not np.all(np.isfinite(b)) or b.min() < 0 or b.sum() <= 0:
            raise ValueError(f"belief must be {self._belief.shape[0]} finite non-negative values with a positive sum")
        before = self.node
        self._belief = b / b.sum()
        if self.node != before:
            self._counts.end_events()
