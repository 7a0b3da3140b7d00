"""The BronchoTop pipeline end to end on synthetic sequences and garbage frames (the images-only wall is in
tests/test_layers.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from localization.flow import FlowEstimator
from localization.pipeline import BronchoTop
from localization.synthetic import CARINA, approach, synthetic_frame, warp
from localization.types import Direction

# The pipeline's mechanics on synthetic frames, where a lumen count changes exactly when the scope
# crosses a branching point: the localizer as first written (no track confirmation, two frames of
# evidence switch, every frame one unit of evidence). The defaults, tuned on the simulator's sequences,
# hold longer and weigh frames by motion (tested below).
FAST = {
    "min_hits": 1,
    "filter_params": {
        "p_forward": 0.1,
        "p_backward": 0.1,
        "miss_strong": 0.2,
        "miss_weak": 0.5,
        "miss_backward": 0.2,
        "expansion_unit": None,
    },
}


def changes(estimates) -> list[tuple[int, str]]:
    return [(i, e.node) for i, e in enumerate(estimates) if i == 0 or e.node != estimates[i - 1].node]


@pytest.fixture(scope="module")
def walk() -> list[np.ndarray]:
    # The second branching point is turned as LMB's is in the tree file: TriLUL (the lumen followed)
    # opens above LLB6, not beside it (two lumens side by side at LMB would be TriLUL's own orifices).
    return approach(3) + [warp(f, 1.0, -90.0) for f in approach(4)]


def test_walks_down_two_levels_and_back_up(walk):
    bt = BronchoTop(use_switch_verification=False, **FAST)
    down = [bt.update(f) for f in walk]
    assert changes(down) == [(0, "TRA"), (11, "LMB"), (31, "TriLUL")]
    assert down[0].direction is Direction.STILL
    assert all(e.direction is Direction.FORWARD for e in down[1:10])
    labels = sorted((t.box.x0, t.label) for t in down[5].tracks)
    assert [lab for _, lab in labels] == ["LMB", "RMB"]
    assert sorted(t.label for t in down[25].tracks if t.active) == ["LLB6", "TriLUL"]
    # Played backwards the second level's frames are not a retraction: the two lumens that come back
    # into view are labelled as two of TriLUL's own orifices, i.e. TriLUL's own branching point.
    up = [bt.update(f) for f in walk[:19:-1]]
    assert changes(up) == [(0, "TriLUL")]
    # The first level's, from LMB, are: LMB -> TRA, where RMB (no orifice of LMB) comes back beside LMB.
    bt.reset()
    for f in walk[:20]:
        bt.update(f)
    up = [bt.update(f) for f in walk[19::-1]]
    assert changes(up) == [(0, "LMB"), (11, "TRA")]
    for e in down + up:
        assert e.probabilities.shape == (15,) and abs(e.probabilities.sum() - 1.0) < 1e-9


def test_garbage_frames_hold_the_estimate(walk):
    bt = BronchoTop(use_switch_verification=False)
    for f in walk[:5]:
        bt.update(f)
    rng = np.random.default_rng(0)
    garbage = [
        np.zeros((256, 256, 3), np.uint8),
        np.full((256, 256, 3), 255, np.uint8),
        rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
    ] * 10
    for g in garbage:
        e = bt.update(g)
        assert e.node == "TRA" and np.isfinite(e.probabilities).all() and abs(e.probabilities.sum() - 1) < 1e-9
        assert not any(t.active for t in e.tracks)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((256, 256, 3), np.float32),
        np.zeros((256, 256), np.uint8),
        np.zeros((256, 256, 4), np.uint8),
        np.zeros((0, 0, 3), np.uint8),
        "frame.png",
    ],
    ids=["float", "gray", "rgba", "empty", "str"],
)
def test_a_bad_frame_raises_and_changes_nothing(walk, bad):
    reference = BronchoTop(use_switch_verification=False)
    expected = [reference.update(f) for f in walk[:14]]
    bt = BronchoTop(use_switch_verification=False)
    got = []
    for i, f in enumerate(walk[:14]):
        if i == 11:
            with pytest.raises(ValueError, match="expected"):
                bt.update(bad)
        got.append(bt.update(f))
    for a, b in zip(expected, got):
        assert a.node == b.node and np.allclose(a.probabilities, b.probabilities)
        assert [(t.id, t.label, t.active) for t in a.tracks] == [(t.id, t.label, t.active) for t in b.tracks]


def test_frame_size_is_fixed_within_a_stream_and_free_after_reset():
    bt = BronchoTop(use_switch_verification=False)
    bt.update(synthetic_frame(256, 256)[0])
    with pytest.raises(ValueError, match="call reset"):
        bt.update(synthetic_frame(320, 240)[0])
    bt.reset()
    for k in range(bt.tracker.min_hits):  # new lumens are tracks once confirmed
        e = bt.update(synthetic_frame(320, 240, noise_seed=k)[0])
    assert e.node == "TRA" and len(e.tracks) == 2 and all(t.id in (0, 1) for t in e.tracks)


# The carina frames zoom about the image centre, which carries the left lumen out towards the edge of
# the view as it is "entered", where a scope steers into it; module C's gate on a lone lumen far from
# the centre (``entry_offset``, tested in test_localization_bayes) is therefore off for the timing tests.
UNGATED = {"entry_offset": None}


def carina_frames(n: int, one: range, zoom: float = 1.014) -> list[np.ndarray]:
    """Advancing towards the carina (``zoom`` a frame: 1.4 %, the simulator's at 6 mm/s); only the left
    lumen in the frames of ``one``."""
    frames = []
    for k in range(n):
        frame, _ = synthetic_frame(lumens=CARINA[:1] if k in one else CARINA, seed=3, noise_seed=k)
        frames.append(warp(frame, zoom**k))
    return frames


def test_defaults_hold_through_a_short_dropout_and_follow_a_lasting_entry():
    # Ten frames with the right lumen missed (a detection dropout, as on the simulator's frames far
    # from a branching point): the tuned defaults stay in TRA, the fast filter follows the dropout.
    dropout = carina_frames(70, range(30, 40))
    bt = BronchoTop(use_switch_verification=False, filter_params=UNGATED)
    fast = BronchoTop(use_switch_verification=False, **FAST)
    assert {bt.update(f).node for f in dropout} == {"TRA"}
    assert "LMB" in {fast.update(f).node for f in dropout}
    # The right lumen gone for good: the defaults enter LMB too, some 15 to 30 frames later.
    bt.reset()
    nodes = [bt.update(f).node for f in carina_frames(70, range(30, 70))]
    assert nodes[-1] == "LMB" and 30 + 12 < nodes.index("LMB") <= 30 + 30


def test_a_slower_insertion_needs_more_frames_for_the_same_entry():
    # Half the zoom per frame (half the speed): the entry takes about twice the frames, the same distance.
    entered = {}
    for zoom in (1.014, 1.007):
        bt = BronchoTop(use_switch_verification=False, filter_params=UNGATED)
        nodes = [bt.update(f).node for f in carina_frames(110, range(30, 110), zoom)]
        entered[zoom] = nodes.index("LMB") - 30
    assert 1.6 < entered[1.007] / entered[1.014] < 2.4, entered


def test_reset_returns_to_the_trachea(walk):
    bt = BronchoTop(use_switch_verification=False, **FAST)
    for f in walk[:15]:
        bt.update(f)
    assert bt.node == "LMB"
    bt.reset()
    assert bt.node == "TRA" and bt.tracker.tracks == []


class ZeroFlow:
    """A flow estimator that never sees motion (a stand-in for another estimator, e.g. RAFT)."""

    def __call__(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        return np.zeros((*prev.shape, 2), np.float32)


def test_flow_estimator_is_pluggable(walk):
    assert isinstance(ZeroFlow(), FlowEstimator)
    bt = BronchoTop(use_switch_verification=False, flow=ZeroFlow(), **FAST)
    estimates = [bt.update(f) for f in walk]
    # No motion, no transition: the lumen counts alone never move the scope.
    assert all(e.direction is Direction.STILL and e.node == "TRA" for e in estimates)


def test_timings_cover_the_stages(walk):
    bt = BronchoTop(use_switch_verification=False)
    bt.update(walk[0])
    bt.update(walk[1])
    stages = {"preprocess", "detect", "track", "associate", "flow", "filter_verify"}
    assert stages < set(bt.timings) and bt.timings["total"] >= sum(bt.timings[s] for s in stages) * 0.99


def test_constructor_checks():
    from localization.switch import SwitchVerifier

    with pytest.raises(ValueError):
        BronchoTop(use_switch_verification=False, verifier=SwitchVerifier(untrained=True))
    with pytest.raises(ValueError):
        BronchoTop(use_switch_verification=False, small_size=8)


def test_tuning_replay_gives_the_live_estimates(walk):
    # localization.tuning replays each frame's boxes and flow to make grid searches fast; that is only
    # sound if a replayed run is the live run.
    from localization.tuning import LoadedSequence, Replay, replay_accuracies

    labels = tuple(["TRA"] * 11 + ["LMB"] * 20 + ["TriLUL"] * (len(walk) - 31))
    seq = LoadedSequence("walk", list(walk), labels, None, tuple(range(len(walk))))
    replay = Replay.record([seq])
    live = BronchoTop(use_switch_verification=False, **FAST)
    live_nodes = [live.update(f).node for f in walk]
    (acc,) = replay_accuracies(lambda **kw: BronchoTop(use_switch_verification=False, **FAST, **kw), replay, [seq])
    assert acc == sum(a == b for a, b in zip(live_nodes, labels)) / len(labels)
    assert acc > 0.9


def test_weak_boxes_keep_a_lumen_whose_outline_stops_being_a_blob():
    """With ``weak_boxes`` a tracked lumen that turns for a few frames into a crescent (a dark component that
    fails module A's fill test) stays active; without, as in both presets, it is lost on those frames."""
    disc_scene = ((0.25, 0.3, 0.07, 0.07), (0.66, 0.55, 0.12, 0.12))

    def frame(crescent: bool) -> np.ndarray:
        img, _ = synthetic_frame(lumens=disc_scene[:1] if crescent else disc_scene, seed=2, noise_seed=0)
        if crescent:
            dark = tuple(int(v) for v in img[round(0.3 * 256), round(0.25 * 256)])
            img = img.copy()
            cv2.ellipse(img, (169, 156), (38, 38), 0, 180, 360, dark, 9)  # the second lumen as an upper half-ring
        return img

    frames = [frame(False)] * 4 + [frame(True)] * 3 + [frame(False)] * 2
    states = {}
    for weak in (False, True):
        bt = BronchoTop(use_switch_verification=False, weak_boxes=weak)
        counts = []
        for f in frames:
            counts.append(sum(t.active for t in bt.update(f).tracks))
        states[weak] = counts
    assert states[False][3] == states[True][3] == 2  # both lumens tracked before
    assert states[True][4:7] == [2, 2, 2] and states[False][4:7] == [1, 1, 1]
    assert not BronchoTop().weak_boxes and not BronchoTop.paper(use_switch_verification=False).weak_boxes


def test_motion_compensation_keeps_a_lumen_on_its_track_through_a_fast_bend():
    """A bend that moves the image 12 px a frame (a lumen 20 px wide moves to IoU 0.25 of its last box,
    below the tracker's 0.3): with ``motion_compensation`` (the ``view`` preset's) the tracker moves its
    boxes by the flow's image motion and the lumen keeps one track all the way; without it, every frame
    starts a new one. The frames are windows sliding over one wider scene."""
    scene, _ = synthetic_frame(width=512, height=256, lumens=((0.45, 0.5, 0.02, 0.05),), seed=3)
    frames = [np.ascontiguousarray(scene[:, 12 * k : 12 * k + 256]) for k in range(14)]
    ids = {}
    for compensated in (False, True):
        loc = BronchoTop(use_switch_verification=False, min_hits=1, motion_compensation=compensated)
        seen = [t.id for f in frames for t in loc.update(f).tracks if t.active]
        assert len(seen) >= 12  # the lumen is detected in (nearly) every frame either way
        ids[compensated] = set(seen)
    assert len(ids[True]) == 1 and len(ids[False]) >= 10
