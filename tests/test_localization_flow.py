"""Module C direction: DIS flow on synthetic zooms, expansion fit, pluggable estimator."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from localization.flow import DISFlow, FlowEstimator, expansion, motion_direction
from localization.synthetic import synthetic_frame, warp
from localization.types import Box, Direction


def small(frame: np.ndarray, size: int = 64) -> np.ndarray:
    """What the pipeline gives the flow: grayscale, area-downscaled."""
    return cv2.resize(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), (size, size), interpolation=cv2.INTER_AREA)


FRAME, _ = synthetic_frame(seed=7)


@pytest.mark.parametrize(
    "scale, angle, expected",
    [
        (1.03, 0.0, Direction.FORWARD),
        (1.015, 0.0, Direction.FORWARD),
        (1 / 1.03, 0.0, Direction.BACKWARD),
        (1 / 1.015, 0.0, Direction.BACKWARD),
        (1.0, 0.0, Direction.STILL),
        (1.0, 4.0, Direction.STILL),  # roll is not motion along the airway
        (1.03, 4.0, Direction.FORWARD),
    ],
)
def test_zoom_in_is_forward_and_zoom_out_backward(scale, angle, expected):
    a = small(FRAME)
    b = small(warp(FRAME, scale, angle))
    direction, score = motion_direction(DISFlow()(a, b), image=a)
    assert direction is expected, score
    if expected is not Direction.STILL:
        assert score == pytest.approx(scale - 1.0, abs=0.4 * abs(scale - 1.0))


def test_bending_translation_is_still():
    a = small(FRAME)
    shifted = cv2.warpAffine(FRAME, np.float32([[1, 0, 12], [0, 1, -8]]), (256, 256), borderMode=cv2.BORDER_REFLECT)
    assert motion_direction(DISFlow()(a, small(shifted)), image=a)[0] is Direction.STILL


def test_sensor_noise_alone_is_still():
    flow = DISFlow()
    for k in range(10):
        a = small(synthetic_frame(seed=7, noise_seed=k)[0])
        b = small(synthetic_frame(seed=7, noise_seed=k + 100)[0])
        assert motion_direction(flow(a, b), image=a)[0] is Direction.STILL


@pytest.mark.parametrize("weighted", [False, True])
def test_expansion_recovers_an_affine_flow_exactly(weighted):
    h, w = 48, 64
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rx, ry = xx - (w - 1) / 2, yy - (h - 1) / 2
    e, tx, ty, rot = 0.02, 1.5, -0.7, 0.03
    flow = np.dstack([tx + e * rx - rot * ry, ty + e * ry + rot * rx]).astype(np.float32)
    weights = np.random.default_rng(0).random((h, w)).astype(np.float32) if weighted else None
    assert expansion(flow, weights) == pytest.approx(e, rel=1e-4)


def test_degenerate_flow_is_still():
    assert motion_direction(np.zeros((8, 8, 2), np.float32), image=np.zeros((8, 8), np.uint8)) == (Direction.STILL, 0.0)
    nan = np.full((8, 8, 2), np.nan, np.float32)
    assert motion_direction(nan)[0] is Direction.STILL


def test_dis_is_a_flow_estimator_and_checks_its_inputs():
    assert isinstance(DISFlow(), FlowEstimator)
    with pytest.raises(ValueError, match="one shape"):
        DISFlow()(np.zeros((64, 64), np.uint8), np.zeros((32, 32), np.uint8))


@pytest.mark.parametrize("kind", ["round", "octagon"])
def test_a_zoom_behind_a_scope_mask_is_still_forward(kind):
    # The mask's rim is the strongest edge in the frame and does not move with the scene: it must not
    # hold the expansion at zero.
    from localization.synthetic import image_mask

    inside = image_mask(256, 256, kind) > 0
    a_full, b_full = FRAME.copy(), warp(FRAME, 1.015)
    a_full[~inside], b_full[~inside] = 0, 0
    a, b = small(a_full), small(b_full)
    direction, score = motion_direction(DISFlow()(a, b), image=a)
    # Weighted in, the rim held this 1.5 % zoom at an expansion of 0.002 (``still``).
    assert direction is Direction.FORWARD and score > 0.005, score


def test_image_motion_of_a_bend_and_a_zoom_moves_a_box_with_the_image():
    """The sensor's :meth:`~localization.flow.MotionSensor.image_motion`, in the full frame's pixels: a
    translation of (12, -8) px is read within 3 px, a zoom of 3 % as an expansion of 3 % and no
    translation; :meth:`~localization.flow.ImageMotion.move` carries a box with it."""
    from localization.flow import MotionSensor

    shifted = cv2.warpAffine(FRAME, np.float32([[1, 0, 12], [0, 1, -8]]), (256, 256), borderMode=cv2.BORDER_REFLECT)
    sensor = MotionSensor()
    assert sensor.image_motion((256, 256)) is None  # no flow before the second frame
    sensor.direction(small(FRAME))
    sensor.direction(small(shifted))
    bend = sensor.image_motion((256, 256))
    assert bend is not None
    assert bend.tx == pytest.approx(12.0, abs=3.0) and bend.ty == pytest.approx(-8.0, abs=3.0)
    moved = bend.move(Box(100, 100, 140, 120))
    assert moved.center == pytest.approx((132.0, 102.0), abs=3.0)
    assert moved.x1 - moved.x0 == pytest.approx(40.0, abs=1.0)
    sensor.reset()
    sensor.direction(small(FRAME))
    sensor.direction(small(warp(FRAME, 1.03, 0.0)))
    zoom = sensor.image_motion((256, 256))
    assert zoom is not None
    assert zoom.e == pytest.approx(0.03, abs=0.012) and abs(zoom.tx) < 2.0 and abs(zoom.ty) < 2.0
    grown = zoom.move(Box(160, 128, 200, 168))  # right of the centre: it moves outwards as it grows
    assert grown.center[0] > 180.0 + 1.0 and grown.x1 - grown.x0 > 40.0
