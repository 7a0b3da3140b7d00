"""Module C filter: invariants, forward entry into a child, retraction to the parent, no drift."""

from __future__ import annotations

import numpy as np
import pytest

from localization.bayes import LumenCountMemory, Observation, TopologicalFilter
from localization.tree import AirwayTree
from localization.types import Box, Direction, Track

FWD, BWD, STILL = Direction.FORWARD, Direction.BACKWARD, Direction.STILL
# Fast time constants (two frames of strong evidence switch): the values before tuning on the simulator,
# for the tests of the model's mechanics. The defaults, tuned to hold through the simulator's detection
# dropouts, are tested on their own below.
FAST = {"p_forward": 0.1, "p_backward": 0.1, "miss_strong": 0.2, "miss_weak": 0.5, "miss_backward": 0.2}


def step(f: TopologicalFilter, obs: Observation, d: Direction) -> str:
    f.commit(f.propose(obs, d))
    return f.node


def obs(active=(), lost=0, rise_age=None, retraction=0.0) -> Observation:
    return Observation(
        n_active=len(active), n_lost=lost, active_labels=tuple(active), rise_age=rise_age, retraction=retraction
    )


def neighbours(tree: AirwayTree, node: str) -> set[str]:
    out = set(tree.children(node)) | {node}
    if tree.parent(node) is not None:
        out.add(str(tree.parent(node)))
    return out


def test_starts_with_all_mass_at_the_trachea(tree):
    f = TopologicalFilter(tree)
    assert f.node == "TRA" and f.belief[tree.index("TRA")] == 1.0 and f.belief.sum() == 1.0


def test_invariants_over_random_observations(tree):
    rng = np.random.default_rng(0)
    f = TopologicalFilter(tree)
    names = list(tree.nodes) + [None]
    for _ in range(3000):
        n_active = int(rng.integers(0, 4))
        o = Observation(
            n_active=n_active,
            n_lost=int(rng.integers(0, 3)),
            active_labels=tuple(names[i] for i in rng.integers(0, len(names), n_active)),
            rise_age=None if rng.random() < 0.5 else int(rng.integers(0, 8)),
        )
        before = f.belief
        expansion = None if rng.random() < 0.3 else float(rng.normal(0.0, 0.05))
        f.commit(f.propose(o, [FWD, BWD, STILL][int(rng.integers(0, 3))], expansion))
        after = f.belief
        assert np.all(np.isfinite(after)) and after.min() >= 0.0 and abs(after.sum() - 1.0) < 1e-12
        support = {tree.nodes[i] for i in np.flatnonzero(before > 0)}
        reachable = set().union(*(neighbours(tree, n) for n in support))
        gained = {tree.nodes[i] for i in np.flatnonzero(after > 0)}
        assert gained <= reachable, gained - reachable


def test_still_and_no_evidence_never_moves(tree):
    f = TopologicalFilter(tree)
    for _ in range(100):
        assert step(f, obs(["LMB"], lost=1), STILL) == "TRA"
    assert f.belief[tree.index("TRA")] == 1.0


def test_forward_two_lumens_then_one_enters_that_child(tree):
    f = TopologicalFilter(tree, **FAST)
    for _ in range(10):
        assert step(f, obs(["LMB", "RMB"]), FWD) == "TRA"
    # The right lumen leaves the view (lost) while the left one stays: the scope goes into LMB...
    assert step(f, obs(["LMB"], lost=1), FWD) == "TRA"  # ...but one frame is not enough
    assert step(f, obs(["LMB"], lost=1), FWD) == "LMB"
    assert f.belief.argmax() == tree.index("LMB")


def test_a_one_frame_flicker_does_not_switch(tree):
    f = TopologicalFilter(tree)
    for _ in range(50):
        step(f, obs(["LMB", "RMB"]), FWD)
    step(f, obs(["RMB"], lost=1), FWD)
    for _ in range(20):
        assert step(f, obs(["LMB", "RMB"]), FWD) == "TRA"


def test_grandchild_label_is_reached_through_the_child(tree):
    f = TopologicalFilter(tree, **FAST)
    path = [step(f, obs(["BI"], lost=2), FWD) for _ in range(8)]
    visited = [n for i, n in enumerate(path) if i == 0 or n != path[i - 1]]
    assert visited == ["TRA", "RMB", "BI"]  # one edge at a time, never the other side


@pytest.mark.parametrize("params, most", [(FAST, 5), ({}, 60)], ids=["fast", "defaults"])
def test_weak_entry_takes_longer_than_strong(tree, params, most):
    strong, weak = TopologicalFilter(tree, **params), TopologicalFilter(tree, **params)
    n_strong = next(k for k in range(1, 99) if step(strong, obs(["RMB"], lost=1), FWD) == "RMB")
    n_weak = next(k for k in range(1, 99) if step(weak, obs(["RMB"], lost=0), FWD) == "RMB")
    assert n_strong < n_weak <= most


def test_defaults_hold_through_a_dropout_and_follow_a_real_entry(tree):
    # On the simulator a lumen is missed for up to a dozen frames while the scope is still far from
    # the branching point, and the label changes 15 to 25 frames after the sibling left the view.
    f = TopologicalFilter(tree)
    for _ in range(100):
        step(f, obs(["LMB", "RMB"]), FWD)
    for k in range(12):
        assert step(f, obs(["LMB"], lost=int(k < 4)), FWD) == "TRA"
    for _ in range(10):
        step(f, obs(["LMB", "RMB"]), FWD)
    f2 = TopologicalFilter(tree)
    for _ in range(100):
        step(f2, obs(["LMB", "RMB"]), FWD)
    entered = next(k for k in range(1, 60) if step(f2, obs(["LMB"], lost=int(k < 5)), FWD) == "LMB")
    assert 12 < entered <= 30
    assert f.node == "TRA"


def frames_to_enter(tree: AirwayTree, expansion: float | None, **params) -> int:
    """Frames of a strong entry into RMB, each with ``expansion``, until the estimate moves."""
    f = TopologicalFilter(tree, **params)
    for _ in range(100):
        f.commit(f.propose(obs(["LMB", "RMB"]), FWD, expansion))
    for k in range(1, 500):
        f.commit(f.propose(obs(["RMB"], lost=1), FWD, expansion))
        if f.node == "RMB":
            return k
    raise AssertionError("never entered")


def test_evidence_counts_per_expansion_not_per_frame(tree):
    # Five times the speed, five times the expansion per frame: the entry takes a fifth of the frames,
    # i.e. the same insertion. Counting frames (expansion_unit=None) it takes the same frames.
    slow, fast = frames_to_enter(tree, 0.004), frames_to_enter(tree, 0.020)
    assert fast < slow and abs(slow - 5 * fast) <= 5, (slow, fast)
    assert frames_to_enter(tree, 0.004, expansion_unit=None) == frames_to_enter(tree, 0.020, expansion_unit=None)
    assert frames_to_enter(tree, 0.014) == frames_to_enter(tree, None)  # one unit of expansion is one frame


def test_a_frame_without_motion_changes_nothing(tree):
    f = TopologicalFilter(tree)
    f.reset("LMB")
    before = f.belief
    for o, d in ((obs(["TriLUL"], lost=1), FWD), (obs(["LLB6", "TriLUL"], rise_age=0), BWD), (obs(), STILL)):
        np.testing.assert_array_equal(f.propose(o, d, 0.0), before)


def test_seeing_the_childs_own_branching_point_is_strong_evidence(tree):
    # At LMB, TriLUL's orifices (LB1+2, LB4+5) in view and LLB6 gone: faster than a lone TriLUL lumen.
    deep, lone = TopologicalFilter(tree), TopologicalFilter(tree)
    deep.reset("LMB")
    lone.reset("LMB")
    n_deep = next(k for k in range(1, 99) if step(deep, obs(["LB1+2", "LB4+5"]), FWD) == "TriLUL")
    n_lone = next(k for k in range(1, 99) if step(lone, obs(["TriLUL"]), FWD) == "TriLUL")
    assert n_deep < n_lone
    mixed = TopologicalFilter(tree)
    mixed.reset("LMB")
    for _ in range(99):  # lumens of two children in view: the scope is at the branching point
        assert step(mixed, obs(["LB1+2", "LLB6"]), FWD) == "LMB"


def test_two_to_one_while_retracting_is_not_an_entry(tree):
    f = TopologicalFilter(tree)
    for _ in range(30):
        assert step(f, obs(["LMB"], lost=1), BWD) == "TRA"


def test_backward_one_to_two_lumens_retracts_to_the_parent(tree):
    f = TopologicalFilter(tree)
    f.reset("LMB")
    for _ in range(10):
        assert step(f, obs([None]), BWD) == "LMB"
    # Retracting into TRA's branching point: LMB's far end (still labelled TriLUL) and RMB, unlabelled.
    nodes = [step(f, obs(["TriLUL", None], rise_age=k, retraction=0.2), BWD) for k in range(4)]
    assert nodes[0] == "LMB" and nodes[-1] == "TRA"


def test_a_rise_without_a_sustained_retraction_is_not_the_parent(tree):
    # At a branching point the tip bends and bumps; single frames read backward while the lumen count
    # flickers from one to several (closed loop at TriLUL's carina, estimate LMB): no retraction.
    f = TopologicalFilter(tree)
    f.reset("LMB")
    for k in range(10):
        assert step(f, obs(["LB3", "LB1+2", None], rise_age=k, retraction=0.05), BWD) == "LMB"
    f = TopologicalFilter(tree, rise_retraction=0.0)
    f.reset("LMB")
    assert "TRA" in [step(f, obs(["LB3", "LB1+2", None], rise_age=k, retraction=0.05), BWD) for k in range(10)]


@pytest.mark.parametrize(
    ("node", "labels"),
    [
        ("LMB", ["TriLUL", "LLB6"]),
        # BI's far end resolved into its own orifices while the tip bends towards TriRUL (test04, level-set boxes)
        ("RMB", ["TriRUL", "RLL7", "RB4+5"]),
    ],
)
def test_the_nodes_own_orifices_while_backward_are_not_a_retraction(tree, node, labels):
    # Bending towards a side-wall orifice pulls the tip back: another own orifice coming into view.
    f = TopologicalFilter(tree)
    f.reset(node)
    for k in range(10):
        assert step(f, obs(labels, rise_age=k, retraction=0.2), BWD) == node
    # With an unlabelled lumen among them (the parent's other child, say) it is a retraction.
    f.reset(node)
    assert str(tree.parent(node)) in [
        step(f, obs([*labels[:2], None], rise_age=k, retraction=0.2), BWD) for k in range(10)
    ]


def test_one_childs_orifices_alone_while_backward_are_a_retraction(tree):
    # From LMB module B labels the trachea's two lumens, coming back into view, as two of TriLUL's orifices.
    f = TopologicalFilter(tree)
    f.reset("LMB")
    assert "TRA" in [step(f, obs(["LB1+2", "LB4+5"], rise_age=k, retraction=0.2), BWD) for k in range(10)]


def test_one_to_two_lumens_while_advancing_is_a_branching_point_not_a_retraction(tree):
    f = TopologicalFilter(tree)
    f.reset("LMB")
    for k in range(10):
        assert step(f, obs(["TriLUL", "LLB6"], rise_age=k), FWD) == "LMB"


@pytest.mark.parametrize("start", ["TRA", "LLB6", "RLL7"])
def test_long_forward_motion_without_events_never_switches(tree, start):
    f = TopologicalFilter(tree)
    f.reset(start)
    for k in range(500):
        o = obs([None]) if k % 3 else obs([])  # tunnel view, with red-out frames
        assert step(f, o, FWD) == start


def test_leaf_and_root_keep_their_mass(tree):
    f = TopologicalFilter(tree)
    f.reset("RB9+10")
    for _ in range(20):
        step(f, obs([None]), FWD)
    assert f.node == "RB9+10" and f.belief[tree.index("RB9+10")] == 1.0
    f.reset("TRA")
    for k in range(20):
        step(f, obs(["LMB", "RMB"], rise_age=k % 3), BWD)
    assert f.belief[tree.index("TRA")] == 1.0


def test_a_proposal_from_another_prior_reads_the_labels_at_the_committed_location(tree):
    f = TopologicalFilter(tree, **FAST)
    committed = f.belief
    held = np.eye(len(tree.nodes))[tree.index("LMB")] * 0.6 + committed * 0.4
    # Both main bronchi in view: from TRA (where the labels were given) that is its branching point.
    updated = f.propose(obs(["LMB", "RMB"]), FWD, prior=held)
    assert np.array_equal(f.belief, committed)
    assert updated[tree.index("TRA")] > held[tree.index("TRA")] and updated.argmax() == tree.index("TRA")


def test_commit_rejects_invalid_beliefs(tree):
    f = TopologicalFilter(tree)
    for bad in (np.full(15, np.nan), np.zeros(15), -np.ones(15), np.ones(3)):
        with pytest.raises(ValueError):
            f.commit(bad)
    assert f.node == "TRA"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"p_forward": 0.6},
        {"p_forward": -0.1},
        {"p_backward": 1.5},
        {"miss_strong": 0.0},
        {"miss_weak": 1.2},
        {"miss_backward": 0.0},
        {"rise_window": 0},
        {"expansion_unit": 0.0},
        {"max_weight": 0.0},
        {"max_weight": 100.0},
        {"retract_run": 0.0},
        {"rise_retraction": -0.1},
        {"entry_offset": 0.6},
        {"entry_offset": -0.1},
    ],
)
def test_invalid_parameters(tree, kwargs):
    with pytest.raises(ValueError):
        TopologicalFilter(tree, **kwargs)


def track(i: int, active: bool = True, label: str | None = None) -> Track:
    return Track(id=i, box=Box(0, 0, 10, 10), label=label, active=active, n_lost=0 if active else 1)


def test_lumen_count_memory_reports_rises_from_one():
    m = LumenCountMemory()
    assert m.observe([track(0)]).rise_age is None
    o = m.observe([track(0, label="LMB"), track(1, active=False)])
    assert (o.n_active, o.n_lost, o.active_labels) == (1, 1, ("LMB",))
    m.observe([])  # a blurred frame does not break the run
    assert m.observe([track(0), track(2)]).rise_age == 0
    assert m.observe([track(0), track(2)]).rise_age == 1
    assert m.observe([track(0)]).rise_age is None
    m.reset()
    assert m.observe([track(0), track(2)]).rise_age is None  # two from the start: no rise


def test_a_rise_moves_the_location_only_once(tree):
    f = TopologicalFilter(tree)
    f.reset("TriLUL")
    f.observe([track(0)], -0.05)
    f.observe([track(0)], -0.05)
    nodes = []
    for _ in range(8):  # retracting: LMB's branching point comes into view and stays
        nodes.append(step(f, f.observe([track(0), track(1)], -0.01), BWD))
    assert nodes[0] == "TriLUL" and nodes[-1] == "LMB" and "TRA" not in nodes


def test_lumen_count_memory_measures_retraction_from_the_deepest_point():
    m = LumenCountMemory()
    assert m.observe([track(0)], 0.05).retraction == 0.0  # advancing: nothing to retract from
    assert m.observe([track(0)], -0.25).retraction == pytest.approx(0.25)
    assert m.observe([track(0)], None).retraction == pytest.approx(0.25)  # no flow: unchanged
    assert m.observe([track(0)], 0.1).retraction == pytest.approx(0.15)  # advancing again cancels it
    assert m.observe([track(0)], 0.5).retraction == 0.0  # floored: a new deepest point
    m.observe([track(0)], -0.4)
    m.end_events()
    assert m.observe([track(0)], 0.0).retraction == 0.0


def test_backing_off_a_wall_with_no_lumen_in_view_is_not_a_retraction(tree):
    # Tip against the wall: the expansion of its texture says how near the wall is, not how far the tip
    # travelled, so frames with no active lumen leave the retraction where it was.
    m = LumenCountMemory()
    m.observe([track(0)], -0.25)
    lost = [Track(id=0, box=Box(100, 100, 140, 140), label=None, active=False, n_lost=2)]
    for frames in ([], lost):
        assert m.observe(frames, -0.5).retraction == pytest.approx(0.25)
        assert m.observe(frames, 0.5).retraction == pytest.approx(0.25)
    f = TopologicalFilter(tree, retract_run=1.0)
    f.reset("RMB")
    for _ in range(60):  # backing off blind, four times the rule's retraction
        f.commit(f.propose(f.observe([], -0.07), BWD, -0.07))
    assert f.node == "RMB"
    assert "TRA" in retract(f, 40)  # the same retraction looking down the branch does move it


def retract(f: TopologicalFilter, frames: int, expansion: float = -0.05) -> list[str]:
    """Steady retraction looking down a tube (one unlabelled lumen): the node after each frame."""
    out = []
    for _ in range(frames):
        o = f.observe([track(0)], expansion)
        f.commit(f.propose(o, BWD, expansion))
        out.append(f.node)
    return out


def test_sustained_retraction_moves_up_one_level_per_retract_run(tree):
    f = TopologicalFilter(tree, retract_run=1.5)
    f.reset("LB1+2")
    nodes = retract(f, 100)  # 0.05 a frame: 1.5 after 30 frames
    assert nodes[:29] == ["LB1+2"] * 29
    first = [i for i, n in enumerate(nodes) if n == "TriLUL"]
    second = [i for i, n in enumerate(nodes) if n == "LMB"]
    assert first and second and nodes[-1] in ("LMB", "TRA")
    assert second[0] - first[0] >= 29  # the next level needs a whole retraction of its own


def test_short_retractions_and_their_cancellation_keep_the_location(tree):
    f = TopologicalFilter(tree, retract_run=1.5)
    f.reset("LB1+2")
    for _ in range(20):  # back off 1.0 and advance 1.0 again, over and over
        assert set(retract(f, 20)) == {"LB1+2"}
        for _ in range(20):
            o = f.observe([track(0)], 0.05)
            f.commit(f.propose(o, FWD, 0.05))
        assert f.node == "LB1+2"
    assert "TriLUL" in retract(f, 100)  # a sustained one does move it
    g = TopologicalFilter(tree, retract_run=None)  # without the rule, only a rise in the count does
    g.reset("LB1+2")
    assert set(retract(g, 200)) == {"LB1+2"}


def lone(label: str, cx: float, cy: float = 128.0) -> list[Track]:
    """One active lumen labelled ``label`` (its sibling's track just lost), centred at (cx, cy) px."""
    return [
        Track(id=0, box=Box(cx - 20, cy - 20, cx + 20, cy + 20), label=label, active=True, n_lost=0),
        Track(id=1, box=Box(200, 100, 240, 140), label="TriRUL", active=False, n_lost=1),
    ]


@pytest.mark.parametrize("cx, entered", [(128.0, True), (60.0, True), (31.0, False), (225.0, False)])
def test_a_lone_lumen_is_an_entry_only_near_the_centre_of_the_view(tree, cx, entered):
    # In RMB, bent towards the right upper lobe: BI's lumen alone at the image edge is not BI entered.
    f = TopologicalFilter(tree, entry_offset=0.3)
    f.reset("RMB")
    for _ in range(60):
        o = f.observe(lone("BI", cx), 0.02, (256, 256))
        f.commit(f.propose(o, FWD, 0.02))
    assert (f.node == "BI") is entered


def test_offsets_are_fractions_of_the_frame_and_optional(tree):
    m = LumenCountMemory()
    o = m.observe(lone("BI", 31.0, 200.0), None, (256, 400))
    assert o.active_offsets == (pytest.approx(0.5 - 31 / 256),)
    assert m.observe(lone("BI", 31.0), None).active_offsets is None
    f_any = TopologicalFilter(tree, entry_offset=None)
    f_any.reset("RMB")
    for _ in range(60):
        f_any.commit(f_any.propose(f_any.observe(lone("BI", 31.0), 0.02, (256, 256)), FWD, 0.02))
    assert f_any.node == "BI"  # without the gate the edge lumen is read as entered
