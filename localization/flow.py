"""Module C, camera direction: dense optical flow between consecutive frames, and forward/backward from it.

The paper uses RAFT (12 GRU iterations). RAFT needs torchvision or its own weights, neither of which
this project has, so flow sits behind the :class:`FlowEstimator` protocol and the default is OpenCV's
DIS (ultrafast preset) on the small grayscale image the pipeline already makes (64x64 by default), which
costs about 0.1 ms. A RAFT estimator can be passed to :class:`localization.pipeline.BronchoTop` without
touching anything else.

Direction from flow: moving the tip along the airway axis scales the image about the focus of
expansion; bending translates it and roll rotates it. The flow is fitted with ``f(p) = t + e (p - c)``
(c the image centre, ``t`` a translation) by least squares weighted by the image gradient (see
:func:`motion_direction`); ``e``, the divergence about the centre over two, is the relative scale change
per frame, insensitive to translation and to rotation about the centre (a rotation's flow is orthogonal
to ``p - c``). ``e > 0`` is expansion, i.e. forward. The dead band (``DEAD_BAND`` = 0.002, a 0.2% scale
change per frame) gives ``still`` for the flow noise of a static scene, which on DIS at 64x64 stays near
0.001 on a static frame with sensor noise and on rotations of a few degrees. The expansion itself also
goes to module C, which weighs each frame's evidence by it (:mod:`localization.bayes`).

Checked against the simulator's training sequences, whose insertion is known from the labels (the node
deepens only while advancing): over the first 700 frames of ``train01`` (trachea and left main
bronchus, steady insertion at 6 mm/s) the expansion has median +0.014 and 99.4% of the frames come out
``forward``, 0.4% ``backward``; the detour's retraction in ``train02`` gives -0.03 to -0.1 on each of its
frames. The sign is right. With evidence weighted by expansion the dead band sets how slow an insertion
still moves the location (at 2 mm/s, ``e`` is about 0.005): 0.002 reads as well as 0.004 on the training
sequences and better at 2 mm/s on the speed sweep's cells (``python -m localization.sweep --param
speed=2,6,10``). Inside a round or octagonal scope mask the weights are zero outside the field of view
and within ``MASK_RIM_PX`` of its rim (:func:`gradient_weights`): the static rim would otherwise hold
much of a steady insertion's frames at ``still`` under ``appearance="strong"`` (mask on), and the
localizer with it (``python -m localization.sweep --param appearance=none,strong --param breathing=0,20``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from localization.detection import field_of_view
from localization.types import Box, Direction

# Pixels of the small flow image left out inside a field-of-view mask's rim: the rim's blur after
# downsampling plus the Sobel kernel's reach.
MASK_RIM_PX = 3
# |expansion| at or below which a frame is ``still`` (see the module docstring).
DEAD_BAND = 0.002


@runtime_checkable
class FlowEstimator(Protocol):
    """Dense optical flow from ``prev`` to ``cur`` (uint8 grayscale, same shape): an HxWx2 float array
    of (dx, dy) pixel displacements."""

    def __call__(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray: ...


class DISFlow:
    """OpenCV DIS optical flow, ultrafast preset.

    ``finest_scale`` 1 (flow computed at half resolution and upsampled) instead of the preset's
    automatic choice: on 64x64 images the automatic choice is full resolution and costs four times
    as much for the same expansion estimate.
    """

    def __init__(self, finest_scale: int = 1) -> None:
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._dis.setFinestScale(finest_scale)

    def __call__(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        if prev.shape != cur.shape or prev.ndim != 2:
            raise ValueError(f"flow needs two grayscale images of one shape, got {prev.shape} and {cur.shape}")
        return self._dis.calc(prev, cur, None)


def gradient_weights(gray: np.ndarray) -> np.ndarray:
    """Squared gradient magnitude (3x3 Sobel) of a grayscale image, the confidence of its flow, and zero
    outside the field of view and on its rim when the frame has a round/octagonal mask (the rim is
    the strongest edge in the frame and never moves: weighted in, it held the expansion near zero and
    read two frames in three of a steady insertion as ``still`` under ``appearance="strong"``)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    weights = gx * gx + gy * gy
    fov = field_of_view(gray, rim_px=MASK_RIM_PX)
    if fov is not None:
        weights[fov == 0] = 0.0
    return weights


def _similarity_system(flow: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations of the weighted least squares ``f(p) = t + e r + w J r`` (``r = p - c``, ``J r =
    (-r_y, r_x)``) over the pixels, unknowns ``(t_x, t_y, e, w)``. All sums are separable in x and y, so no
    coordinate grid is built."""
    h, w = flow.shape[:2]
    rx = np.arange(w, dtype=np.float64) - (w - 1) / 2.0
    ry = np.arange(h, dtype=np.float64) - (h - 1) / 2.0
    wt = np.ones((h, w), np.float32) if weights is None else weights.astype(np.float32, copy=False)
    fx, fy = flow[..., 0], flow[..., 1]
    wx, wy = (wt * fx), (wt * fy)
    col, row = wt.sum(axis=0, dtype=np.float64), wt.sum(axis=1, dtype=np.float64)
    total, sx, sy = float(col.sum()), float(col @ rx), float(row @ ry)
    srr = float(col @ (rx * rx) + row @ (ry * ry))
    normal = np.array([[total, 0.0, sx, -sy], [0.0, total, sy, sx], [sx, sy, srr, 0.0], [-sy, sx, 0.0, srr]])
    rhs = np.array(
        [
            float(wx.sum(dtype=np.float64)),
            float(wy.sum(dtype=np.float64)),
            float(wx.sum(axis=0, dtype=np.float64) @ rx + wy.sum(axis=1, dtype=np.float64) @ ry),
            float(wy.sum(axis=0, dtype=np.float64) @ rx - wx.sum(axis=1, dtype=np.float64) @ ry),
        ]
    )
    return normal, rhs


def _solve(normal: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """The normal equations' solution, or None when the weights leave them degenerate (no weight, or a
    determinant negligible against the product of the diagonal)."""
    if normal[0, 0] <= 0 or np.linalg.det(normal) <= 1e-12 * max(float(np.prod(np.diag(normal))), 1e-300):
        return None
    return np.linalg.solve(normal, rhs)


def _expansion(normal: np.ndarray, rhs: np.ndarray) -> float:
    solution = _solve(normal[:3, :3], rhs[:3])  # translation and expansion only
    return 0.0 if solution is None else float(solution[2])


def _rotation(solution: np.ndarray | None) -> float:
    """The rotation ``w`` of a four-parameter solution ``(t_x, t_y, e, w)``; 0 where there is none."""
    return 0.0 if solution is None or not np.isfinite(solution[3]) else float(solution[3])


def expansion(flow: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Relative scale change per frame of a flow field about the image centre (positive = expanding): the
    weighted least squares of ``f(p) = t + e (p - c)`` over the pixels, solved for ``(t_x, t_y, e)``."""
    return _expansion(*_similarity_system(flow, weights))


def similarity_motion(flow: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, float]:
    """Relative scale change ``e`` (:func:`expansion`'s) and rotation ``w`` (radians, clockwise on the
    image, x right and y down) per frame of a flow field about the image centre.

    ``w`` from the four-parameter fit ``f(p) = t + e r + w J r``; ``e`` stays the three-parameter fit's,
    which module C's time constants were set with. ``w`` is 0 when the weights are degenerate.
    """
    normal, rhs = _similarity_system(flow, weights)
    return _expansion(normal, rhs), _rotation(_solve(normal, rhs))


def motion_direction(
    flow: np.ndarray, dead_band: float = DEAD_BAND, image: np.ndarray | None = None
) -> tuple[Direction, float]:
    """Forward/backward/still from a flow field, with the expansion score it was decided on.

    ``image``: the first frame of the pair; when given, each pixel's flow is weighted by the image's
    squared gradient magnitude. Flow is only observable where the image has structure (the aperture
    problem); DIS fills the smooth wall and the dark lumen with interpolated values, and on a smooth
    frame their noise alone reaches an expansion of 0.014, three times the dead band, against 0.001
    weighted. The weighting also keeps a dark, textureless lumen from diluting a real zoom.
    """
    return _direction(expansion(flow, None if image is None else gradient_weights(image)), dead_band)


def _direction(e: float, dead_band: float) -> tuple[Direction, float]:
    if not np.isfinite(e):
        return Direction.STILL, 0.0
    if abs(e) <= dead_band:
        return Direction.STILL, e
    return (Direction.FORWARD if e > 0 else Direction.BACKWARD), e


@dataclass(frozen=True)
class ImageMotion:
    """One frame's image motion from the flow's four-parameter fit ``f(p) = t + e r + w J r`` (``r = p - c``
    from the frame's centre ``c``, ``J r = (-r_y, r_x)``), in a frame's pixels: translation ``(tx, ty)``,
    relative scale change ``e``, rotation ``w`` (radians, clockwise)."""

    tx: float
    ty: float
    e: float
    w: float
    frame_size: tuple[int, int]

    def move(self, box: Box) -> Box:
        """``box`` carried by the motion: its centre displaced by the flow there, its sides scaled by ``1 + e``."""
        cx, cy = box.center
        rx, ry = cx - self.frame_size[0] / 2.0, cy - self.frame_size[1] / 2.0
        nx = cx + self.tx + self.e * rx - self.w * ry
        ny = cy + self.ty + self.e * ry + self.w * rx
        s = max(1.0 + self.e, 0.0) / 2.0
        hw, hh = (box.x1 - box.x0) * s, (box.y1 - box.y0) * s
        return Box(nx - hw, ny - hh, nx + hw, ny + hh)


class MotionSensor:
    """Camera direction between consecutive frames, the way every localizer here computes it.

    Flow on a ``small_size`` grayscale copy (64x64 by default), direction from its expansion with the
    gradient weighting and ``dead_band`` of :func:`motion_direction`; the first frame of a stream is
    ``still``. :meth:`shrink` and :meth:`direction` are separate so that a caller needing the small copy
    for something else (module D's siamese input) makes it once.
    """

    def __init__(self, flow: FlowEstimator | None = None, small_size: int = 64, dead_band: float = DEAD_BAND) -> None:
        if small_size < 16:
            raise ValueError(f"small_size must be at least 16 pixels, got {small_size}")
        self.flow: FlowEstimator = flow if flow is not None else DISFlow()
        self.small_size = small_size
        self.dead_band = dead_band
        self._previous: np.ndarray | None = None
        self._system: tuple[np.ndarray, np.ndarray] | None = None  # the last frame's flow fit
        self._solution: np.ndarray | None = None  # its four-parameter solution, once asked for
        self._solved = False

    def reset(self) -> None:
        self._previous = None
        self._system = None
        self._solved = False

    def shrink(self, gray: np.ndarray) -> np.ndarray:
        """The ``small_size`` square copy the flow runs on."""
        return cv2.resize(gray, (self.small_size, self.small_size), interpolation=cv2.INTER_AREA)

    def direction(self, small: np.ndarray) -> tuple[Direction, float]:
        """Direction from the previous small frame to ``small``, which becomes the previous one, and the
        expansion it was decided on (0 for the first frame)."""
        previous, self._previous = self._previous, small
        self._system = None
        self._solved = False
        if previous is None:
            return Direction.STILL, 0.0
        self._system = _similarity_system(self.flow(previous, small), gradient_weights(previous))
        return _direction(_expansion(*self._system), self.dead_band)

    def image_motion(self, frame_size: tuple[int, int]) -> ImageMotion | None:
        """The last :meth:`direction` frame's similarity motion in the pixels of a frame of ``frame_size``
        (width, height): :class:`ImageMotion`; None for the first frame or degenerate weights."""
        solution = self._similarity()
        if solution is None or not np.all(np.isfinite(solution)):
            return None
        w, h = frame_size
        sx, sy = w / self.small_size, h / self.small_size
        return ImageMotion(
            float(solution[0]) * sx, float(solution[1]) * sy, float(solution[2]), float(solution[3]), (w, h)
        )

    @property
    def rotation(self) -> float:
        """The image's rotation over the last :meth:`direction` frame (radians, clockwise;
        :func:`similarity_motion`), 0 for the first frame; solved only when asked for."""
        return _rotation(self._similarity())

    def _similarity(self) -> np.ndarray | None:
        """The last frame's four-parameter fit ``(t_x, t_y, e, w)``, solved once for :meth:`image_motion` and
        :attr:`rotation` alike; None for the first frame or degenerate weights."""
        if not self._solved:
            self._solution = None if self._system is None else _solve(*self._system)
            self._solved = True
        return self._solution

    def __call__(self, gray: np.ndarray) -> Direction:
        return self.direction(self.shrink(gray))[0]
