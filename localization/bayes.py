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
other node (:meth:`TopologicalFilter.target`):

* **Entry**, forward: every labelled active lumen lies in one model child ``c`` of S_{t-1} (its label is
  ``c`` or one of ``c``'s orifices, see :mod:`localization.association`; unlabelled lumens are ignored; a
  lumen labelled with a segmental orifice of S_{t-1} itself, such as LB3 at TriLUL, says the scope is
  still at the branching point). Target = ``c``. The paper states this for "the number of active tracked
  lumens goes back to one"; the same holds when what stays in view is two or more of ``c``'s own
  orifices, because deeper than the main bronchi the entered branch always shows its next branching
  point and the count never goes back to one. ``miss_strong`` while lost tracks remain (the other lumens
  were seen less than M_track frames ago), ``miss_weak`` once they have been dropped. With
  ``grandchild_strong`` (the default) grandchild labels in view count as strong too: a child's own
  orifices without its sibling are seen only from inside the child (False, the weak reading, is the
  alternative :mod:`localization.tuning` searches). A *lone* lumen is an entry only while its centre lies
  within ``entry_offset`` of the view's centre (the larger of its horizontal and vertical offsets, in
  fractions of the frame's width and height; 0.3 is the central 60 %): a scope going into a branch looks
  down it, whereas a lone labelled lumen at the edge is the tip bent away from it, towards an orifice out
  of view (in RMB bent towards the right upper lobe, BI's lumen at the edge would otherwise be read as
  BI's entry). ``entry_offset=None``, or an observation without the frame size, gates nothing.
* **Rise**, backward: two or more active lumens, and the active count rose from one to two or more
  within the last ``rise_window`` frames: the scope has retracted into the parent's branching point.
  Target = parent of S_{t-1}, ``miss_backward``. A rise moves the location once: a committed location
  change ends the run, so retracting from TriLUL into LMB's branching point does not carry on to TRA.
  Two conditions keep the bending of the tip at a branching point from reading as a retraction. Not when
  every active lumen carries a label module B gives at S_{t-1} (children, their orifices,
  :func:`~localization.association.label_positions`) and they lie in two or more of its orifices: that is
  S_{t-1}'s own branching point (bending towards a side-wall orifice pulls the tip back while a second
  orifice comes into view), whereas the parent's would bring in the sibling. Lumens all inside one child
  still read as the parent's branching point, since from LMB module B labels LMB's and RMB's lumens
  coming back into view as two of TriLUL's orifices. And only once the scope has pulled back at least
  ``rise_retraction`` from the deepest point it reached since the location last changed
  (:attr:`Observation.retraction`): against the carina single frames read backward while the count
  flickers, and those sum to well under 0.1, whereas a real retraction passes 0.1 (the wall ahead 10 %
  further) within a few frames.
* **Backed out**, backward: the scope has pulled back ``retract_run`` from the deepest point it reached
  since the location last changed (:attr:`Observation.retraction`: minus the flow's expansion summed over
  the frames that show a lumen, floored at zero, i.e. the log of how much further the wall ahead is than
  it was from there; :class:`LumenCountMemory` says why frames without one are left out). Target =
  parent of S_{t-1}, ``miss_backward``. The rise rule needs the parent's branching point to come into view
  as a rise from one lumen; a retraction with one lumen in view all the way (the branch's far end
  receding, the policy backing out of a branch it believes is a wrong turn) would otherwise never move
  the estimate. Advancing cancels the sum, so the back-and-forth of steering adds nothing, and it
  restarts when the location changes, so each ``retract_run`` moves one level. 1.0 lies above the longest
  backward stretches of the closed-loop recordings that stayed in the branch (0.7) and below a real
  backing out; the policy's own 12 mm back-off when stuck can exceed it near a branching point.
  ``retract_run=None`` turns the rule off.
* **Stay**, otherwise, including frames with no lumen at all and frames with lumens of two children in
  view (the scope is at the branching point): target = S_{t-1}, ``miss_strong``. Treating "no event" as
  evidence of staying keeps the mass that forward motion moves into the children every frame from
  adding up over a tunnel or a red-out (tip against the wall).

``P(Z | target) = 1`` and ``P(Z | k) = miss`` for every other node. The events are gated by direction
because the same counts mean different things when advancing and when retracting (2 -> 1 lumens while
retracting is a lumen leaving the view, not an entry).

**Time constants** (hysteresis), chosen on the simulator's training sequences with
``python -m localization.tuning --data data/sim/train --stage localizer``. On those frames a lumen is
routinely missed for a dozen frames before the branching point (a lumen at the image border whose dark
core breaks up, see :mod:`localization.detection`), and the true label changes 15 to 26 frames after the
sibling lumen has left the view (the tip crosses the branching point after it has turned into the
child). So an entry has to be seen for about that long before it moves the estimate: from a long stay at
a branching point, ``p_forward = 0.005`` with ``miss_strong = 0.8`` and ``miss_weak = 0.9`` enter the child
after 14 frames of strong evidence, and after 23 frames for the paper's entry (the sibling's track lost
for M_track = 5 frames, then gone); a dropout that ends within 22 frames leaves the location where it was.
The tuning module picks the time constants among those whose delay matches the labels'
(:func:`localization.tuning.entry_lag`), by accuracy. Retraction needs about four frames of a rise while
retracting (``miss_backward = 0.5``, ``p_backward = 0.02``), and a rise counts for ``rise_window = 15``
frames: in closed loop (:mod:`agents.scripted`) the tip pauses, bends and creeps at branching points, the
flow reads "backward" on single frames while the lumen count flickers, and faster constants move the
estimate up the tree by mistake.

**Evidence per expansion, not per frame.** What has to elapse before an entry is believed is geometry
(the tip crossing the branching point after the sibling left the view), so a hysteresis counted in
frames would mean a different insertion at every speed. Each update therefore counts as
``w = |e| / expansion_unit`` frames (at most ``max_weight``), ``e`` the flow's relative scale change over
the frame (:mod:`localization.flow`): transition ``I + w (T - I)``, likelihood ``P(Z|k)^w``. The integral of
``e`` is the log of how much closer the wall ahead came, independent of speed and, to first order, of
airway calibre. ``expansion_unit = 0.014`` is the median expansion of one frame of the training
recordings' steady insertion, so that the time constants keep the meaning they were tuned with (lower
values let a transient sibling label through). ``expansion_unit=None`` counts frames. A frame without
motion (red-out, pause) moves nothing: "no event" is evidence only while the scope moves.

The lone lumen that the default module B names BI from RMB (:func:`~localization.association.way_on`)
enters BI after the usual evidence, often while the tip is still in RMB; that is deliberate (see
``docs/design-notes.md``). Module B under the view model names no lone lumen.

**The paper's likelihood** (``likelihood="count"``): the entry only when the active count is back to
one, its lumen labelled inside a child (strong while the sibling's lost track remains, weak after), the
rise from one lumen to several while retracting, and the stay otherwise; no retraction rules, no
centre gate, no own-branching-point exception. The time constants are the same parameters.

**The view likelihood** (``likelihood="view"``, :mod:`localization.view_likelihood`): no event and no target
node. For every node one transition from S_{t-1} (itself, its parent, its children), ``P(Z_t | k)`` is the
probability of the tracked lumens under ``k``'s view (:mod:`localization.view_model`), the best assignment
of the lumens to ``k``'s orifices, far end or clutter with the labels they carried into the frame as
identities; the direction-gated transition and the weighting by expansion are the same. None of the
constants above but the transition's and the expansion's take part. The ``view`` preset runs it
(:mod:`localization.presets`).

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

LIKELIHOODS = ("events", "count", "view")
"""``P(Z_t | k)`` by name: ``events``, BronchoTop's (the module docstring), ``count``, the paper's
lumen-count likelihood as written (:meth:`TopologicalFilter.target`), and ``view``, the probability of the
tracked lumens under each reachable node's view (:mod:`localization.view_likelihood`)."""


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
    centre, 0.5 at an edge); None when the frame size was not given. ``tracks`` (with the labels they carried into
    the frame, before module B: identities, not this frame's reading), ``frame_size`` and ``roll`` (module
    B's, radians clockwise) are what the ``view`` likelihood reads.
    """

    n_active: int
    n_lost: int
    active_labels: tuple[str | None, ...]
    rise_age: int | None
    retraction: float = 0.0
    active_offsets: tuple[float, ...] | None = None
    tracks: tuple[Track, ...] = ()
    frame_size: tuple[int, int] | None = None
    roll: float = 0.0


class LumenCountMemory:
    """Turns each frame's tracks into an :class:`Observation`, remembering how the active count changed
    and how far the scope has retracted.

    Frames with no active lumen do not break a run (a blurred frame between one and two lumens still
    counts as a rise from one). A run ends when the count drops below two or :meth:`end_events` is
    called. The retraction is the running sum of minus the expansion, floored at zero, so that advancing
    again cancels it and the pauses and single backward frames of steering add up to nothing; it
    restarts at :meth:`end_events`. Only frames with an active lumen add to it: without one the tip faces
    the wall, so near that its texture's expansion measures how near the wall is, not travel along the
    airway (backing a few millimetres off a wall doubles its distance and would read as backing out of
    the branch).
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

    def observe(
        self,
        tracks: Sequence[Track],
        expansion: float | None = None,
        frame_size: tuple[int, int] | None = None,
        roll: float = 0.0,
        carried: Sequence[Track] | None = None,
    ) -> Observation:
        """This frame's observation; ``expansion`` from the flow (None: none), ``frame_size`` the
        frame's (width, height) in pixels (None: offsets unknown), ``roll`` module B's, ``carried`` the
        tracks with the labels they carried into this frame, before module B (default ``tracks``)."""
        active = [t for t in tracks if t.active]
        if expansion is not None and np.isfinite(expansion) and active:
            self._retraction = max(0.0, self._retraction - expansion)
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
            active_offsets=None
            if frame_size is None
            else tuple(
                max(abs(t.box.center[0] / frame_size[0] - 0.5), abs(t.box.center[1] / frame_size[1] - 0.5))
                for t in active
            ),
            tracks=tuple(tracks if carried is None else carried),
            frame_size=frame_size,
            roll=roll,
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
        likelihood: str = "events",
    ) -> None:
        if likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {', '.join(LIKELIHOODS)}, got {likelihood!r}")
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
            raise ValueError(
                f"max_weight must be positive and keep max_weight * p_forward * {widest} and "
                f"max_weight * p_backward at most 1, got {max_weight}"
            )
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
        self.likelihood_rule = likelihood
        self._transition = {
            Direction.FORWARD: self._matrix(p_forward, forward=True),
            Direction.BACKWARD: self._matrix(p_backward, forward=False),
            Direction.STILL: np.eye(len(tree.nodes)),
        }
        self._counts = LumenCountMemory()
        self._belief = np.zeros(len(tree.nodes))
        self._view = None
        if likelihood == "view":
            from localization.view_likelihood import ViewLikelihood

            self._view = ViewLikelihood(tree)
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

    def observe(
        self,
        tracks: Sequence[Track],
        expansion: float | None = None,
        frame_size: tuple[int, int] | None = None,
        roll: float = 0.0,
        carried: Sequence[Track] | None = None,
    ) -> Observation:
        """This frame's observation (call once a frame, also while a switch is on hold); ``expansion``
        is the frame's flow expansion (:mod:`localization.flow`), None when there is none,
        ``frame_size`` the frame's (width, height) in pixels, ``roll`` module B's (radians, clockwise) and
        ``carried`` the tracks with the labels they carried into the frame (:class:`LumenCountMemory`)."""
        return self._counts.observe(tracks, expansion, frame_size, roll, carried)

    def target(self, obs: Observation, direction: Direction) -> tuple[str, float]:
        """The node this observation points to, and ``P(Z | k)`` for every other node (the miss)."""
        if self.likelihood_rule == "count":
            return self._count_target(obs, direction)
        here = self.node
        looking_away = (
            self.entry_offset is not None
            and obs.n_active == 1
            and obs.active_offsets is not None
            and obs.active_offsets[0] > self.entry_offset
        )
        if direction is Direction.FORWARD and not looking_away:
            entered = entered_child(self.tree, here, obs.active_labels)
            if entered is not None:
                deeper = self.grandchild_strong and any(
                    label in orifices(self.tree, entered) for label in obs.active_labels
                )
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

    def _count_target(self, obs: Observation, direction: Direction) -> tuple[str, float]:
        """:meth:`target` under the paper's lumen-count likelihood (``likelihood="count"``): forward, one
        active lumen labelled inside a model child (its label or one of its children) is the entry into
        it, ``miss_strong`` while lost tracks remain and ``miss_weak`` after; backward, a rise from one
        active lumen to two or more within ``rise_window`` frames is the parent; otherwise stay."""
        here = self.node
        if direction is Direction.FORWARD and obs.n_active == 1:
            entered = entered_child(self.tree, here, obs.active_labels)
            if entered is not None:
                return entered, self.miss_strong if obs.n_lost > 0 else self.miss_weak
        parent = self.tree.parent(here)
        if (
            direction is Direction.BACKWARD
            and parent is not None
            and obs.rise_age is not None
            and obs.rise_age < self.rise_window
        ):
            return parent, self.miss_backward
        return here, self.miss_strong

    def _own_branching_point(self, node: str, labels: Sequence[str | None]) -> bool:
        """Whether lumens labelled ``labels`` are ``node``'s own branching point: every one carries a label
        module B gives at ``node`` and they lie in two or more of ``node``'s orifices (see the module
        docstring)."""
        return (
            set(labels) <= set(label_positions(self.tree, node))
            and len({self.tree.child_toward(node, label) for label in labels}) >= 2
        )

    def likelihood(self, obs: Observation, direction: Direction) -> np.ndarray:
        """P(Z_t | k) for every node, up to a constant."""
        if self._view is not None:
            return self._view.likelihood(obs.tracks, self.node, obs.frame_size or (2, 2), obs.roll)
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

    def propose(
        self, obs: Observation, direction: Direction, expansion: float | None = None, prior: np.ndarray | None = None
    ) -> np.ndarray:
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
