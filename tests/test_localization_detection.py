"""Module A detection: known lumens are found, image masks and featureless frames give nothing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from localization.detection import LumenDetector, kmeans_1d, to_gray
from localization.synthetic import image_mask, synthetic_frame
from localization.tracking import iou_matrix

DETECT = LumenDetector()


def assert_matches(found, truth, min_iou=0.5):
    assert len(found) == len(truth), (found, truth)
    iou = iou_matrix(truth, found)
    assert (iou.max(axis=1) > min_iou).all(), iou


@pytest.mark.parametrize("size", [(256, 256), (640, 480), (300, 700), (1280, 1024)])
@pytest.mark.parametrize("mask", [None, "round", "octagon"])
def test_finds_known_lumens_at_any_size_and_mask(size, mask):
    frame, truth = synthetic_frame(*size, mask=mask)
    assert_matches(DETECT(frame), truth)


def test_three_lumens_of_different_sizes_largest_first():
    lumens = ((0.2, 0.3, 0.05, 0.06), (0.55, 0.6, 0.12, 0.1), (0.8, 0.25, 0.03, 0.04))
    frame, truth = synthetic_frame(lumens=lumens, seed=3)
    found = DETECT(frame)
    assert_matches(found, truth)
    areas = [(b.x1 - b.x0) * (b.y1 - b.y0) for b in found]
    assert areas == sorted(areas, reverse=True)


@pytest.mark.parametrize("mask", ["round", "octagon"])
def test_black_mask_corners_are_never_lumens(mask):
    frame, _ = synthetic_frame(lumens=(), mask=mask)
    assert DETECT(frame) == []
    # The same wall without the mask and with one lumen: only the lumen, nowhere near a corner.
    frame, truth = synthetic_frame(lumens=((0.5, 0.5, 0.08, 0.08),), mask=mask)
    found = DETECT(frame)
    assert_matches(found, truth)
    for b in found:
        assert 40 < b.x0 and b.x1 < 216 and 40 < b.y0 and b.y1 < 216


def test_mask_with_noisy_black_and_overlay_text_is_still_a_mask():
    frame, truth = synthetic_frame(mask="octagon", seed=5)
    rng = np.random.default_rng(0)
    outside = image_mask(256, 256, "octagon") == 0
    frame[outside] = rng.integers(0, 9, (int(outside.sum()), 3), dtype=np.uint8)  # JPEG-like black
    cv2.putText(frame, "12:04", (2, 250), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
    assert_matches(DETECT(frame), truth)


def test_dark_lumen_touching_the_round_rim_is_kept():
    # A pure-black lumen merging into the mask is flooded with it; the convex hull restores it.
    frame, truth = synthetic_frame(lumens=((0.12, 0.5, 0.1, 0.1),), mask="round", seed=2)
    lumen = np.zeros((256, 256), np.uint8)
    cv2.ellipse(lumen, (31, 128), (26, 26), 0, 0, 360, 1, -1)
    frame[(lumen > 0) & (image_mask(256, 256, "round") > 0)] = 0
    found = DETECT(frame)
    assert len(found) == 1
    assert found[0].x0 < 15 and 100 < found[0].center[1] < 156


def test_lumen_at_the_edge_of_a_maskless_frame_is_kept():
    frame, truth = synthetic_frame(lumens=((0.03, 0.03, 0.1, 0.1),), seed=4)
    assert_matches(DETECT(frame), truth)


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((256, 256, 3), np.uint8),
        np.full((256, 256, 3), 255, np.uint8),
        np.full((256, 256, 3), 128, np.uint8),
        np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8),
        np.zeros((1, 1, 3), np.uint8),
        np.full((3, 500, 3), 90, np.uint8),
    ],
    ids=["black", "white", "uniform", "noise", "1x1", "strip"],
)
def test_featureless_frames_have_no_lumens(frame):
    assert DETECT(frame) == []


def test_smooth_shading_without_a_hole_has_no_lumen():
    xx = np.tile(np.linspace(100, 200, 256), (256, 1))
    frame = np.dstack([xx, xx * 0.6, xx * 0.7]).astype(np.uint8)
    assert DETECT(frame) == []


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((64, 64, 3), np.float32), "dtype float32"),
        (np.zeros((64, 64), np.uint8), "shape (64, 64)"),
        (np.zeros((64, 64, 4), np.uint8), "shape (64, 64, 4)"),
        (np.zeros((0, 64, 3), np.uint8), "non-empty"),
        ([[0, 0, 0]], "numpy array"),
    ],
)
def test_garbage_input_raises_a_clear_value_error(bad, message):
    with pytest.raises(ValueError, match="expected") as info:
        DETECT(bad)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def _sse(levels, weights, upper):
    edges = np.concatenate([[-1], upper])
    total = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (levels > lo) & (levels <= hi)
        if weights[sel].sum():
            mean = (levels[sel] * weights[sel]).sum() / weights[sel].sum()
            total += (weights[sel] * (levels[sel] - mean) ** 2).sum()
    return total


def test_histogram_kmeans_is_as_good_as_pixel_kmeans():
    rng = np.random.default_rng(1)
    pixels = np.concatenate([rng.normal(25, 4, 600), rng.normal(140, 20, 15000), rng.normal(215, 10, 4000)])
    pixels = np.clip(pixels, 0, 255).astype(np.uint8)
    hist = np.bincount(pixels, minlength=256).astype(float)
    centers, upper = kmeans_1d(hist, 5)
    assert np.all(np.diff(centers) > 0) and upper[-1] == 255
    # The 3% dark mode is a cluster of its own, as the lumen must be.
    assert abs(centers[0] - 25) < 3 and abs(hist[: upper[0] + 1].sum() - 600) < 30
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    _, labels, ref = cv2.kmeans(pixels.reshape(-1, 1).astype(np.float32), 5, None, criteria, 8, cv2.KMEANS_PP_CENTERS)
    ref_sse = sum(((pixels[labels.ravel() == i] - ref[i, 0]) ** 2).sum() for i in range(5))
    assert _sse(np.arange(256), hist, upper) <= ref_sse * 1.001


def test_kmeans_with_fewer_levels_than_clusters():
    hist = np.zeros(256)
    hist[[20, 200]] = [10, 90]
    centers, upper = kmeans_1d(hist, 5)
    assert list(centers) == [20, 200] and upper[0] < 200 <= upper[1]


def test_to_gray_matches_the_rgb_weights():
    frame = np.zeros((4, 4, 3), np.uint8)
    frame[..., 0] = 200  # red only
    assert int(to_gray(frame)[0, 0]) == round(0.299 * 200)


def test_a_crescent_is_a_weak_box_and_a_streak_is_nothing():
    """``detect_tiered``: a compact dark blob is a lumen; a dark crescent (not compact: under ``min_fill`` of
    its box) is a weak box the tracker may continue a lumen with; a long thin streak is neither."""
    frame, truth = synthetic_frame(lumens=((0.25, 0.3, 0.08, 0.08),), seed=2)
    dark = tuple(int(v) for v in frame[round(0.3 * 256), round(0.25 * 256)])
    cv2.ellipse(frame, (170, 170), (45, 45), 0, 180, 360, dark, 9)  # an upper half-ring
    cv2.line(frame, (20, 235), (200, 235), dark, 5)
    detector = LumenDetector()
    gray = detector.image(frame)
    boxes, weak = detector.detect_tiered(gray)
    assert_matches(boxes, truth)
    assert boxes == detector.detect_gray(gray)
    assert len(weak) == 1 and weak[0].x0 < 130 < 210 < weak[0].x1 and weak[0].y1 < 200


def test_bodies_keep_a_lumen_a_dark_crease_runs_into():
    """``bodies``: a thin dark line joined to a lumen makes one component that fails the shape tests (the
    lumen lost, the whole a weak box); the component's body is the lumen. A crescent stays a weak box."""
    frame, truth = synthetic_frame(lumens=((0.4, 0.45, 0.09, 0.09),), seed=3)
    cx, cy = round(0.4 * 256), round(0.45 * 256)
    dark = tuple(int(v) for v in frame[cy, cx])
    cv2.line(frame, (cx + 15, cy - 15), (250, 10), dark, 3)  # a crease from the lumen's rim to a corner
    cv2.ellipse(frame, (190, 200), (40, 40), 0, 180, 360, dark, 7)  # an upper half-ring
    plain, with_bodies = LumenDetector(), LumenDetector(bodies=True)
    boxes, weak = plain.detect_tiered(plain.image(frame))
    assert boxes == [] and len(weak) == 2
    boxes, weak = with_bodies.detect_tiered(with_bodies.image(frame))
    assert_matches(boxes, truth)
    assert len(weak) == 1 and weak[0].x0 > 140 and weak[0].y0 > 150
