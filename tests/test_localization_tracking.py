"""Module A tracking: IoU matching, stable ids, removal after exactly M_track misses, persistent labels,
confirmation of new tracks. The paper-rule tests use ``min_hits=1`` (no confirmation), the paper's tracker."""

from __future__ import annotations

import numpy as np
import pytest

from localization.tracking import IoUTracker, iou_matrix
from localization.types import Box


def shifted(box: Box, dx: float, dy: float = 0.0) -> Box:
    return Box(box.x0 + dx, box.y0 + dy, box.x1 + dx, box.y1 + dy)


LEFT, RIGHT = Box(50, 100, 100, 160), Box(160, 100, 200, 150)


def test_iou_matrix_values():
    m = iou_matrix([Box(0, 0, 10, 10)], [Box(0, 0, 10, 10), Box(5, 0, 15, 10), Box(20, 20, 30, 30), Box(3, 3, 3, 9)])
    assert np.allclose(m, [[1.0, 50 / 150, 0.0, 0.0]])
    assert iou_matrix([], [LEFT]).shape == (0, 1)


def test_moving_lumens_keep_their_ids():
    tracker = IoUTracker(min_hits=1)
    first = tracker.update([LEFT, RIGHT])
    ids = {t.box: t.id for t in first}
    for k in range(1, 30):
        tracks = tracker.update([shifted(RIGHT, 3 * k), shifted(LEFT, 3 * k)])  # detection order swapped
        assert len(tracks) == 2 and all(t.active and t.n_lost == 0 for t in tracks)
        by_x = sorted(tracks, key=lambda t: t.box.x0)
        assert [t.id for t in by_x] == [ids[LEFT], ids[RIGHT]]


def test_match_needs_iou_above_threshold():
    tracker = IoUTracker(min_hits=1)
    (track,) = tracker.update([Box(0, 0, 10, 10)])
    # IoU exactly 0.25 (< 0.3): a new lumen, the old one lost.
    tracks = tracker.update([Box(6, 0, 16, 10)])
    assert {(t.id, t.active) for t in tracks} == {(track.id, False), (track.id + 1, True)}
    tracker = IoUTracker(min_hits=1)
    tracker.update([Box(0, 0, 10, 10)])
    (same,) = tracker.update([Box(4, 0, 14, 10)])  # IoU 6/14 = 0.43
    assert same.id == track.id and same.active


def test_track_removed_on_exactly_the_fifth_consecutive_miss():
    tracker = IoUTracker(max_lost=5, min_hits=1)
    (track,) = tracker.update([LEFT])
    for miss in range(1, 5):
        (lost,) = tracker.update([])
        assert lost.id == track.id and not lost.active and lost.n_lost == miss and lost.box == LEFT
    assert tracker.update([]) == []


def test_lost_track_resumes_with_its_id_and_label():
    tracker = IoUTracker(min_hits=1)
    (track,) = tracker.update([LEFT])
    tracker.set_labels({track.id: "LMB"})
    for _ in range(4):
        tracker.update([])
    (back,) = tracker.update([shifted(LEFT, 2)])
    assert (back.id, back.label, back.active, back.n_lost) == (track.id, "LMB", True, 0)


def test_ids_are_never_reused():
    tracker = IoUTracker(max_lost=1, min_hits=1)
    (a,) = tracker.update([LEFT])
    assert tracker.update([RIGHT])[0].id == a.id + 1  # LEFT dropped at its first miss
    (b,) = tracker.update([LEFT])
    assert b.id == a.id + 2


def test_optimal_assignment_where_greedy_would_break_a_track():
    # Greedy (and a plain maximum of summed IoU) takes the best pair (A, d2: IoU 0.95) and leaves B with
    # d1 (0.13): B would be lost and d1 start a new track. Both tracks have a valid match: (A, d1: 0.5)
    # and (B, d2: 0.33).
    a, b = Box(9, 0, 27, 10), Box(19, 0, 36, 10)
    d1, d2 = Box(13, 0, 22, 10), Box(9, 0, 28, 10)
    tracker = IoUTracker(min_hits=1)
    ta, tb = tracker.update([a, b])
    tracks = tracker.update([d1, d2])
    assert {t.id: t.box for t in tracks} == {ta.id: d1, tb.id: d2}


def test_labels_persist_across_frames_until_set_again():
    tracker = IoUTracker(min_hits=1)
    left, right = tracker.update([LEFT, RIGHT])
    tracker.set_labels({left.id: "LMB", right.id: "RMB"})
    for k in range(10):
        tracks = tracker.update([shifted(LEFT, k), shifted(RIGHT, k)])
    assert {t.id: t.label for t in tracks} == {left.id: "LMB", right.id: "RMB"}
    tracks = tracker.set_labels({right.id: None})
    assert {t.id: t.label for t in tracks} == {left.id: "LMB", right.id: None}


def test_snapshots_do_not_change_afterwards():
    tracker = IoUTracker(min_hits=1)
    snapshot = tracker.update([LEFT])
    tracker.update([])
    assert snapshot[0].active and snapshot[0].n_lost == 0


def test_reset_forgets_everything():
    tracker = IoUTracker(min_hits=1)
    tracker.update([LEFT, RIGHT])
    tracker.reset()
    assert tracker.tracks == [] and tracker.update([LEFT])[0].id == 0


@pytest.mark.parametrize("kwargs", [{"iou_threshold": 1.0}, {"iou_threshold": -0.1}, {"max_lost": 0}, {"min_hits": 0}])
def test_invalid_parameters(kwargs):
    with pytest.raises(ValueError):
        IoUTracker(**kwargs)


def test_a_new_track_is_confirmed_after_min_hits_consecutive_frames():
    tracker = IoUTracker(min_hits=3)
    assert tracker.update([LEFT]) == [] and tracker.update([shifted(LEFT, 2)]) == []
    (track,) = tracker.update([shifted(LEFT, 4)])
    assert (track.id, track.active, track.n_lost, track.box) == (0, True, 0, shifted(LEFT, 4))
    assert tracker.tracks == [track]


def test_a_short_lived_blob_never_becomes_a_track():
    # A dark blob seen in two frames, missed once, seen twice again: each appearance starts afresh.
    tracker = IoUTracker(min_hits=3)
    for boxes in ([LEFT, RIGHT], [LEFT, RIGHT], [LEFT], [LEFT, RIGHT], [LEFT, RIGHT], [LEFT]):
        tracks = tracker.update(boxes)
    assert [(t.id, t.box) for t in tracks] == [(0, LEFT)]


def test_confirmed_tracks_keep_the_paper_rules():
    # Once confirmed, a track is lost and removed exactly as with min_hits=1, and resumes its id.
    tracker = IoUTracker(min_hits=3, max_lost=5)
    tracker.update([LEFT])
    tracker.update([LEFT])
    (track,) = tracker.update([LEFT])
    for miss in range(1, 5):
        (lost,) = tracker.update([])
        assert lost.id == track.id and lost.n_lost == miss
    (back,) = tracker.update([LEFT])
    assert back.id == track.id and back.active
    for _ in range(5):
        tracker.update([])
    assert tracker.tracks == []


def test_a_tentative_track_does_not_steal_a_confirmed_tracks_detection():
    tracker = IoUTracker(min_hits=2)
    tracker.update([LEFT])
    (confirmed,) = tracker.update([LEFT])
    tracks = tracker.update([shifted(LEFT, 3), RIGHT])  # RIGHT tentative, LEFT continues
    assert [(t.id, t.box) for t in tracks] == [(confirmed.id, shifted(LEFT, 3))]
    tracks = tracker.update([shifted(LEFT, 6), RIGHT])
    assert [t.id for t in tracks] == [confirmed.id, confirmed.id + 1]


@pytest.mark.parametrize("split_merges", [False, True])
def test_two_labelled_lumens_seen_as_one_box(split_merges):
    # One box over both lumens continues the left track by IoU (1/3 > 0.3); with split_merges it continues
    # neither, since it holds the centre of the right track, which has no detection of its own.
    tracker = IoUTracker(min_hits=1, split_merges=split_merges)
    left, right = tracker.update([LEFT, RIGHT])
    tracker.set_labels({left.id: "LMB", right.id: "RMB"})
    merged = Box(LEFT.x0, LEFT.y0, RIGHT.x1, LEFT.y1)
    tracks = {t.id: t for t in tracker.update([merged])}
    assert not tracks[right.id].active
    if split_merges:
        assert not tracks[left.id].active
        (new,) = [t for t in tracks.values() if t.id not in (left.id, right.id)]
        assert new.active and new.box == merged and new.label is None
    else:
        assert set(tracks) == {left.id, right.id}
        assert tracks[left.id].active and tracks[left.id].box == merged and tracks[left.id].label == "LMB"


def test_a_box_over_another_tracks_centre_is_no_merge_while_that_track_keeps_its_own_box():
    a, b = Box(9, 0, 27, 10), Box(19, 0, 36, 10)
    d1, d2 = Box(13, 0, 22, 10), Box(9, 0, 28, 10)  # d2 holds a's centre, but a continues with d1
    tracker = IoUTracker(min_hits=1, split_merges=True)
    ta, tb = tracker.update([a, b])
    tracker.set_labels({ta.id: "LMB", tb.id: "RMB"})
    tracks = tracker.update([d1, d2])
    assert {t.id: t.box for t in tracks} == {ta.id: d1, tb.id: d2}


def test_one_lumen_boxed_whole_then_by_its_core_is_no_merge():
    # The detector's box of one lumen flickers between its dark core and the whole dark region: the two
    # tracks are nested, not side by side, and the whole region's track was lost while the core's was seen.
    core, whole = Box(80, 90, 110, 150), Box(80, 55, 190, 150)
    tracker = IoUTracker(min_hits=1, split_merges=True)
    (t_core,) = tracker.update([core])
    tracker.update([core, whole])
    t_whole = next(t for t in tracker.tracks if t.id != t_core.id)
    tracker.set_labels({t_core.id: "TriLUL", t_whole.id: "LB4+5"})
    tracker.update([core])
    tracks = {t.id: t for t in tracker.update([shifted(whole, 2)])}
    assert set(tracks) == {t_core.id, t_whole.id} and tracks[t_whole.id].active


def test_a_labelled_lumen_joined_by_an_unlabelled_blob_keeps_its_track():
    tracker = IoUTracker(min_hits=1, split_merges=True)
    left, right = tracker.update([LEFT, RIGHT])
    tracker.set_labels({left.id: "TriLUL"})
    tracks = {t.id: t for t in tracker.update([Box(LEFT.x0, LEFT.y0, RIGHT.x1, LEFT.y1)])}
    assert tracks[left.id].active and tracks[left.id].label == "TriLUL"


def test_a_lumen_whose_box_jumps_between_its_core_and_its_dark_region_keeps_its_track_on_a_steady_anchor():
    # A refitted box (localization.level_sets.RefitDetector) that flips between a lumen's whole dark
    # region and its core, IoU 0.16 between the two: matched on the boxes, the one lumen becomes two
    # tracks, each lost every other frame; matched on the detector's steady anchor, it is one track.
    whole, core, anchor = Box(40, 40, 140, 140), Box(70, 70, 110, 110), Box(60, 60, 120, 120)
    on_anchors, on_boxes = IoUTracker(min_hits=1), IoUTracker(min_hits=1)
    for k in range(8):
        box = whole if k % 2 else core
        (kept,) = on_anchors.update([box], [anchor])
        assert kept.box == box and kept.anchor == anchor and kept.id == 0
        on_boxes.update([box])
    assert len(on_anchors.tracks) == 1
    assert len(on_boxes.tracks) == 2 and sum(t.active for t in on_boxes.tracks) == 1
    with pytest.raises(ValueError, match="one anchor per box"):
        on_anchors.update([whole, core], [anchor])


def test_bronchotop_runs_the_bronchotop_preset_and_the_baselines_the_papers_tracker():
    # The class defaults are the paper's tracker; BronchoTop's defaults are the BRONCHOTOP preset.
    from localization.baselines.common import TrackedLocalizer
    from localization.baselines.sanchez import SanchezRule
    from localization.pipeline import BronchoTop
    from localization.tracking import BRONCHOTOP
    from localization.tree import AirwayTree

    tree = AirwayTree.load()
    shipped = BronchoTop(tree, use_switch_verification=False).tracker
    assert (
        {"min_hits": shipped.min_hits, "split_merges": shipped.split_merges}
        == BRONCHOTOP
        == {"min_hits": 3, "split_merges": True}
    )
    paper = TrackedLocalizer(SanchezRule(tree)).tracker
    assert (paper.min_hits, paper.split_merges) == (IoUTracker().min_hits, IoUTracker().split_merges) == (1, False)


def test_weak_boxes_continue_active_tracks_only():
    """A weak box (a component failing only module A's fill test) keeps a lumen tracked in the last frame
    active, but never starts a track nor brings back a lost one."""
    tracker = IoUTracker(min_hits=1)
    (track,) = tracker.update([LEFT])
    (kept,) = tracker.update([], weak=[shifted(LEFT, 4)])
    assert kept.id == track.id and kept.active and kept.box == shifted(LEFT, 4)
    (lost,) = tracker.update([])
    assert not lost.active
    (still_lost,) = tracker.update([], weak=[shifted(LEFT, 4)])
    assert not still_lost.active and still_lost.n_lost == 2
    assert IoUTracker(min_hits=1).update([], weak=[LEFT]) == []
    confirming = IoUTracker(min_hits=2)
    assert confirming.update([LEFT]) == [] and confirming.update([], weak=[LEFT]) == []
    assert confirming.update([LEFT]) == []  # the weak frame did not count: confirmation starts again


def test_weak_box_goes_to_the_track_a_strong_box_left():
    """The strong detections are matched first; a weak box only takes a track none of them continued."""
    tracker = IoUTracker(min_hits=1)
    tracks = tracker.update([LEFT, RIGHT])
    by_box = {t.box: t.id for t in tracks}
    tracks = tracker.update([shifted(LEFT, 2)], weak=[shifted(LEFT, 3), shifted(RIGHT, 2)])
    assert {t.id: t.box for t in tracks} == {by_box[LEFT]: shifted(LEFT, 2), by_box[RIGHT]: shifted(RIGHT, 2)}
    assert all(t.active for t in tracks)


def test_weak_box_beside_a_new_detection_is_left_out():
    """Where the dark region a track followed splits into a new lumen and its surroundings, the new lumen
    (a detection no track took) wins: the weak box overlapping it continues nothing."""
    tracker = IoUTracker(min_hits=1)
    (track,) = tracker.update([Box(100, 50, 210, 170)])
    core, rim = Box(100, 95, 160, 155), Box(130, 50, 210, 170)  # IoU with the old box 0.27 and 0.73
    tracks = tracker.update([core], weak=[rim])
    old = next(t for t in tracks if t.id == track.id)
    assert not old.active and {t.box for t in tracks if t.active} == {core}


@pytest.mark.parametrize("recent_first", [False, True])
def test_recent_first_keeps_a_lumen_on_the_track_that_continued_it(recent_first):
    # A lumen boxed by its whole dark region, then by its core (IoU 0.28: a new track), then a little
    # larger: by IoU it is nearer the lost track's large box (0.56) than the new track's core (0.50).
    tracker = IoUTracker(min_hits=1, recent_first=recent_first)
    tracker.update([Box(79, 64, 185, 187)])
    tracker.update([Box(84, 109, 144, 170)])
    active = [t.id for t in tracker.update([Box(84, 90, 170, 175)]) if t.active]
    assert active == ([1] if recent_first else [0])
    # lost tracks still resume when nothing seen in the last frame claims the detection
    tracker = IoUTracker(min_hits=1, recent_first=recent_first)
    tracker.update([Box(10, 10, 60, 60)])
    tracker.update([])
    assert [(t.id, t.active) for t in tracker.update([Box(12, 12, 62, 62)])] == [(0, True)]


def test_motion_carries_the_tracks_so_a_lumen_that_jumps_with_the_image_keeps_its_track():
    """A bend moves the whole image 25 px between frames: the lumen's box moves past IoU 0.3 of its last
    one. Carried by the image's motion (:class:`~localization.flow.ImageMotion`), its track goes on; without
    the motion it is a new track. A lost track's box moves with the image too, so module B reads where
    its lumen is now."""
    from localization.flow import ImageMotion

    bend = ImageMotion(tx=25.0, ty=0.0, e=0.0, w=0.0, frame_size=(256, 256))
    start, jumped = Box(100, 100, 130, 130), Box(125, 100, 155, 130)
    for carried in (False, True):
        tracker = IoUTracker(min_hits=1)
        (first,) = tracker.update([start])
        tracks = tracker.update([jumped], motion=bend.move if carried else None)
        active = [t for t in tracks if t.active]
        assert (active[0].id == first.id) is carried
    tracker = IoUTracker(min_hits=1)
    tracker.update([start])
    (lost,) = tracker.update([], motion=bend.move)
    assert not lost.active and lost.box == jumped and lost.anchor == jumped
