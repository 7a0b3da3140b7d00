"""Module B: labelling by the orifices' layout (left to right and beyond), children vs grandchildren
layouts, segmental orifices, persistence under roll."""

from __future__ import annotations

import math

import numpy as np
import pytest

from localization.association import all_layouts, associate, label_positions, orifices
from localization.synthetic import warp_box
from localization.tracking import IoUTracker
from localization.types import Box, Track


def box_at(x: float, y: float = 128.0, r: float = 15.0) -> Box:
    return Box(x - r, y - r, x + r, y + r)


def tracks_at(*xs: float, labels=None) -> list[Track]:
    labels = labels or [None] * len(xs)
    # Ids deliberately not in left-to-right order.
    return [Track(id=10 - i, box=box_at(x), label=lab) for i, (x, lab) in enumerate(zip(xs, labels))]


def labels_by_x(tracks, result):
    return [result[t.id] for t in sorted(tracks, key=lambda t: t.box.center[0])]


def at_positions(tree, node, names, *, labels=None, roll_deg=0.0, scale=60.0, extra=()):
    """Tracks where the tree file puts the orifices ``names`` seen from ``node`` (turned by ``roll_deg``),
    then tracks at the pixel positions ``extra``; ids 100, 101, ..."""
    pos = label_positions(tree, node)
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    points = [
        (128 + scale * (c * pos[n][0] - s * pos[n][1]), 128 + scale * (s * pos[n][0] + c * pos[n][1])) for n in names
    ]
    points += list(extra)
    labels = labels or [None] * len(points)
    return [Track(id=100 + i, box=box_at(x, y, 8), label=lab) for i, ((x, y), lab) in enumerate(zip(points, labels))]


def test_two_lumens_at_the_carina_are_left_and_right_main_bronchi(tree):
    tracks = tracks_at(190, 60)
    assert labels_by_x(tracks, associate(tracks, "TRA", tree)) == ["LMB", "RMB"]


def test_a_lone_lumen_is_not_labelled(tree):
    tracks = tracks_at(128)
    assert associate(tracks, "TRA", tree) == {tracks[0].id: None}


def test_a_lone_lumen_at_rmb_is_the_way_on_past_the_upper_lobe(tree):
    """From RMB the right upper lobe leaves steeply (its orifice at the side of the view or out of it): one
    lumen in view, none labelled, is BI. Not so where no child leaves steeply, nor beside a held label."""
    tracks = tracks_at(128)
    assert associate(tracks, "RMB", tree) == {tracks[0].id: "BI"}
    for node in ("TRA", "LMB", "BI", "TriLUL"):
        assert associate(tracks, node, tree) == {tracks[0].id: None}, node
    lost = Track(id=1, box=box_at(230, 40), label="TriRUL", active=False, n_lost=2)
    assert associate([*tracks, lost], "RMB", tree)[tracks[0].id] is None


def test_a_lone_lumen_keeps_the_label_it_was_given(tree):
    tracks = tracks_at(128, labels=["RMB"])
    assert associate(tracks, "TRA", tree) == {tracks[0].id: "RMB"}


def test_layouts_replace_a_child_by_its_orifices_in_place(tree):
    at_tra = {layout for layout, _ in all_layouts(tree, "TRA")}
    assert at_tra == {
        ("LMB", "RMB"),
        ("TriLUL", "LLB6", "RMB"),
        ("LMB", "BI", "TriRUL"),
        ("TriLUL", "LLB6", "BI", "TriRUL"),
    }
    # From LMB, TriLUL resolves into its three orifices (LB3 is not a model node); LLB6 shows only
    # TriLLB (LB6 leaves on the side wall), so it is never expanded.
    at_lmb = {frozenset(layout) for layout, _ in all_layouts(tree, "LMB")}
    assert at_lmb == {frozenset({"TriLUL", "LLB6"}), frozenset({"LB1+2", "LB3", "LB4+5", "LLB6"})}


def test_segmental_orifices_are_labels_but_side_openings_are_not(tree):
    assert set(orifices(tree, "TriLUL")) == {"LB1+2", "LB3", "LB4+5"}
    assert set(orifices(tree, "BI")) == {"RLL7", "RB4+5"}  # RB6 leaves at 70 degrees
    assert set(orifices(tree, "RLL7")) == {"TriRLL", "RB7"}


@pytest.mark.parametrize(
    "node, names",
    [
        ("TRA", ["TriLUL", "LLB6", "BI", "TriRUL"]),  # four lumens from the trachea are all grandchildren
        ("TriLUL", ["LB1+2", "LB3", "LB4+5"]),  # a trifurcation: each orifice its own label, LB3 included
        ("TriRUL", ["RB1", "RB2", "RB3"]),  # at a model leaf, the lumens are its segmental orifices
    ],
)
def test_lumens_where_the_tree_file_puts_orifices_get_their_labels(tree, node, names):
    tracks = at_positions(tree, node, names)
    result = associate(tracks, node, tree)
    assert [result[t.id] for t in tracks] == names


def test_orifices_one_above_the_other_are_told_apart(tree):
    # From LMB, TriLUL opens up-left and LLB6 down-left: their left-to-right order is a coin toss, their
    # vertical order is not. Put LLB6's lumen slightly left of TriLUL's.
    tracks = [Track(id=1, box=box_at(90, 70)), Track(id=2, box=box_at(80, 190))]
    assert associate(tracks, "LMB", tree) == {1: "TriLUL", 2: "LLB6"}


def test_three_lumens_from_the_trachea_expand_the_nearer_branching_point(tree):
    # RMB (20 mm) divides long before LMB (47 mm): its children are the ones seen first.
    tracks = tracks_at(200, 60, 150)
    assert labels_by_x(tracks, associate(tracks, "TRA", tree)) == ["LMB", "BI", "TriRUL"]


def test_more_lumens_than_labels_leaves_the_one_off_the_layout_unlabelled(tree):
    # LB1+2 opens into LB1 (up) and LB2 (down); a third lumen on the right fits neither.
    tracks = [Track(id=1, box=box_at(120, 40)), Track(id=2, box=box_at(130, 210)), Track(id=3, box=box_at(220, 128))]
    assert associate(tracks, "LB1+2", tree) == {1: "LB1", 2: "LB2", 3: None}


def test_labels_follow_the_roll_that_kept_labels_show(tree):
    # LB1+2 and LB4+5 were labelled before the scope rolled a quarter turn; LB3 then appears where the
    # rolled layout puts it. Unrolled, that spot would be LB4+5's side of LB1+2, not LB3's.
    names = ["LB1+2", "LB4+5", "LB3"]
    tracks = at_positions(tree, "TriLUL", names, labels=["LB1+2", "LB4+5", None], roll_deg=90.0)
    assert associate(tracks, "TriLUL", tree)[tracks[2].id] == "LB3"


def test_a_new_label_goes_only_where_the_kept_ones_put_it(tree):
    # From LMB with TriLUL's three orifices labelled, LLB6's label is free. A blob just below LB1+2 (LLB6
    # is far below the trifurcation) stays unlabelled; one where LLB6 lies takes it.
    kept = ["LB1+2", "LB3", "LB4+5"]
    pos = label_positions(tree, "LMB")
    near = (128 + 60 * pos["LB1+2"][0] - 10, 128 + 60 * pos["LB1+2"][1] + 40)
    tracks = at_positions(tree, "LMB", kept, labels=kept + [None], extra=[near])
    assert associate(tracks, "LMB", tree)[tracks[3].id] is None
    tracks = at_positions(tree, "LMB", kept + ["LLB6"], labels=kept + [None])
    assert associate(tracks, "LMB", tree)[tracks[3].id] == "LLB6"


def test_kept_labels_choose_the_layout(tree):
    # LMB and RMB tracked; a third lumen appears right of RMB: the labelled lumens keep their labels
    # (a spare blob does not resolve RMB), the new one stays unlabelled.
    tracks = tracks_at(60, 180, 220, labels=["LMB", "RMB", None])
    assert labels_by_x(tracks, associate(tracks, "TRA", tree)) == ["LMB", "RMB", None]
    # Once RMB's lumen has split into two new tracks, RMB resolves into BI and TriRUL and LMB keeps its
    # label (the layout keeping LMB labels all three; the one expanding LMB would put LLB6 right of
    # RMB's orifices).
    tracks = tracks_at(60, 180, 220, labels=["LMB", None, None])
    assert labels_by_x(tracks, associate(tracks, "TRA", tree)) == ["LMB", "BI", "TriRUL"]


def test_which_extra_lumen_gets_the_free_label_follows_the_kept_ones(tree):
    # At BI (labels RLL7, RB4+5) with three lumens: RLL7 is kept in the middle. The free label RB4+5
    # lies right of RLL7, so it goes to the lumen right of RLL7, not the leftmost; the spare lumen does
    # not make RLL7's lumen resolve into RLL7's own orifices (that would drop its kept label).
    tracks = tracks_at(150, 40, 200, labels=["RLL7", None, None])
    assert labels_by_x(tracks, associate(tracks, "BI", tree)) == [None, "RLL7", "RB4+5"]


def test_labels_of_the_previous_location_are_replaced_after_a_switch(tree):
    tracks = [Track(id=1, box=box_at(90, 70), label="LMB"), Track(id=2, box=box_at(80, 190), label="RMB")]
    assert associate(tracks, "LMB", tree) == {1: "TriLUL", 2: "LLB6"}


def test_a_duplicated_label_goes_to_the_older_track(tree):
    a = Track(id=1, box=box_at(200), label="LMB")
    b = Track(id=2, box=box_at(60), label="LMB")
    # The younger track loses it; the free RMB would sit left of the kept LMB, against the tree's
    # left-to-right order, so it stays unlabelled rather than take it.
    assert associate([b, a], "TRA", tree) == {1: "LMB", 2: None}
    c = Track(id=3, box=box_at(220), label="LMB")
    assert associate([c, a], "TRA", tree) == {1: "LMB", 3: "RMB"}


def test_a_new_label_never_contradicts_the_order_of_the_kept_ones(tree):
    # LB1+2 kept on the right; new lumens appear on its left. Every free label at LMB (LB3, LB4+5,
    # LLB6) lies right of LB1+2 in the tree file: the new lumens stay unlabelled.
    tracks = tracks_at(200, 60, 120, labels=["LB1+2", None, None])
    result = labels_by_x(tracks, associate(tracks, "LMB", tree))
    assert result == [None, None, "LB1+2"]
    # The same lumens where the tree file puts them take LB3 and LB4+5.
    tracks = at_positions(tree, "LMB", ["LB1+2", "LB3", "LB4+5"], labels=["LB1+2", None, None])
    assert [associate(tracks, "LMB", tree)[t.id] for t in tracks] == ["LB1+2", "LB3", "LB4+5"]


def test_a_lumen_count_that_drops_does_not_clear_valid_labels(tree):
    # Three lumens from the trachea (LMB, BI, TriRUL); the left one is lost, then dropped: the other
    # two keep their grandchild labels (the count of two alone would call for LMB and RMB).
    tracks = tracks_at(30, 140, 220, labels=["LMB", "BI", "TriRUL"])
    lost = [
        Track(id=t.id, box=t.box, label=t.label, active=t.label != "LMB", n_lost=int(t.label == "LMB")) for t in tracks
    ]
    assert labels_by_x(lost, associate(lost, "TRA", tree)) == ["LMB", "BI", "TriRUL"]
    two = [t for t in tracks if t.label != "LMB"]
    assert labels_by_x(two, associate(two, "TRA", tree)) == ["BI", "TriRUL"]


def test_labels_persist_while_the_scope_rolls_half_a_turn(tree):
    tracker = IoUTracker(min_hits=1)
    boxes = [box_at(70, 128, 25), box_at(186, 128, 20)]
    tracker.set_labels(associate(tracker.update(boxes), "TRA", tree))
    assert [t.label for t in sorted(tracker.tracks, key=lambda t: t.box.x0)] == ["LMB", "RMB"]
    ids = {t.label: t.id for t in tracker.tracks}
    for step in range(1, 37):  # 5 degrees a frame about the image centre
        rolled = [warp_box(b, 256, 256, angle_deg=5.0 * step) for b in boxes]
        tracks = tracker.set_labels(associate(tracker.update(rolled), "TRA", tree))
        assert len(tracks) == 2 and {t.label: t.id for t in tracks} == ids
    by_label = {t.label: t.box.center[0] for t in tracker.tracks}
    assert by_label["LMB"] > by_label["RMB"]  # LMB is now on the right, and still LMB
    assert np.isclose(by_label["LMB"], 256 - 1 - 70, atol=2)


def test_a_free_label_is_not_given_to_a_lumen_off_its_direction(tree):
    # At RMB with BI labelled and TriRUL's lumen gone from view: TriRUL opens to the right of BI, so a
    # new lumen above BI (the far end of BI itself, as the scope goes down it) stays unlabelled, where
    # one to the right takes the label.
    above = [Track(id=1, box=box_at(110, 150), label="BI"), Track(id=2, box=box_at(125, 90))]
    assert associate(above, "RMB", tree)[2] is None
    right = [Track(id=1, box=box_at(110, 150), label="BI"), Track(id=2, box=box_at(200, 140))]
    assert associate(right, "RMB", tree)[2] == "TriRUL"


def test_a_free_label_is_not_given_against_a_lost_lumens_place(tree):
    # At TriLUL with LB3 in view and LB1+2's lumen lost for two frames (detected again, its box moved
    # too far for the tracker: a new track just below it). LB4+5's orifice LB5 lies right of LB1+2 in
    # the tree file, so the new lumen below LB1+2's last place does not take it (checked against LB3
    # alone, as before lost lumens counted, it took LB5).
    pos = label_positions(tree, "TriLUL")
    x12, y12 = 128 + 60 * pos["LB1+2"][0], 128 + 60 * pos["LB1+2"][1]
    lost = Track(id=1, box=box_at(x12, y12, 8), label="LB1+2", active=False, n_lost=2)
    lb3 = Track(id=2, box=box_at(128 + 60 * pos["LB3"][0], 128 + 60 * pos["LB3"][1], 8), label="LB3")
    new = Track(id=3, box=box_at(x12 + 5, y12 + 40, 8))
    assert associate([lost, lb3, new], "TriLUL", tree) == {1: "LB1+2", 2: "LB3", 3: None}


def test_a_lumen_far_out_where_a_side_opening_shows_takes_no_label(tree):
    # From BI (anatomy 38 in closed loop): the far end, lower lobe and middle lobe still one blob, and
    # RB6's orifice near the bottom edge. Labelled, the blob took RB5 and the edge lumen TriRLL, and
    # the scope went into RLL7 on "RB5"; taken for RB6, neither is labelled (a lone lumen is not).
    blob, edge = Track(id=1, box=Box(71, 64, 192, 189)), Track(id=2, box=Box(106, 223, 182, 249))
    assert all(associate([blob, edge], "BI", tree).values())
    assert associate([blob, edge], "BI", tree, (256, 256)) == {1: None, 2: None}
    # The same boxes seen from a node without a side opening there are labelled as before.
    assert all(associate([blob, edge], "RMB", tree, (256, 256)).values())
    # Seen from further back (anatomy 43: the localizer names BI entered at the end of RMB), further in.
    far_end, below_right = Track(id=1, box=Box(68, 61, 189, 183)), Track(id=2, box=Box(140, 171, 195, 214))
    assert all(associate([far_end, below_right], "BI", tree).values())
    assert associate([far_end, below_right], "BI", tree, (256, 256)) == {1: None, 2: None}
    # Nearer the centre, or out on another side, the lumen is no side opening.
    lifted = Track(id=2, box=Box(120, 150, 170, 180))
    assert all(associate([blob, lifted], "BI", tree, (256, 256)).values())
    right = Track(id=2, box=Box(200, 100, 256, 160))
    assert all(associate([blob, right], "BI", tree, (256, 256)).values())


def test_a_lone_lumen_shrinking_out_of_its_lost_track_takes_over_its_label(tree):
    # Anatomy 56 from the trachea: RMB's box grew to the dark region around it and fell back to its
    # core, too small for the tracker's IoU; the core, alone in view, is RMB's lumen still.
    grown = Track(id=0, box=Box(79, 64, 185, 187), label="RMB", active=False, n_lost=2)
    core = Track(id=2, box=Box(84, 109, 144, 170))
    assert associate([grown, core], "TRA", tree, (256, 256)) == {0: None, 2: "RMB"}
    # Not when the lumen is not inside that box, when two lost labelled boxes hold it, or when another
    # lumen is in view (then the labels are given by the layout as ever).
    beside = Track(id=2, box=Box(150, 109, 210, 170))
    assert associate([grown, beside], "TRA", tree, (256, 256)) == {0: "RMB", 2: None}
    other = Track(id=1, box=Box(70, 60, 190, 190), label="LMB", active=False, n_lost=1)
    assert associate([grown, other, core], "TRA", tree, (256, 256)) == {0: "RMB", 1: "LMB", 2: None}
    left = Track(id=3, box=box_at(40))
    assert associate([grown, core, left], "TRA", tree, (256, 256))[0] == "RMB"


def test_the_label_hand_over_compares_tracking_anchors_not_boxes(tree):
    # A refitted lumen box can be larger than the lost track's last one although its anchor (the
    # K-means box the tracker follows) lies inside that track's anchor: the same lumen, so the label moves.
    grown = Track(id=0, box=Box(90, 100, 150, 160), label="RMB", active=False, n_lost=2, anchor=Box(79, 64, 185, 187))
    core = Track(id=2, box=Box(84, 95, 156, 170), anchor=Box(84, 109, 144, 170))
    assert associate([grown, core], "TRA", tree, (256, 256)) == {0: None, 2: "RMB"}
    # The same boxes with anchors equal to them: the new box is not inside the old, no hand-over.
    assert associate(
        [Track(id=0, box=grown.box, label="RMB", active=False, n_lost=2), Track(id=2, box=core.box)],
        "TRA",
        tree,
        (256, 256),
    ) == {0: "RMB", 2: None}
