"""Module A, detection: an RGB frame in, the boxes of the visible lumens out.

The paper's detector: grayscale, K-means with K=5 on intensity, the darkest cluster is the lumen
(the furthest, least lit part of the airway), its connected components are the lumens. Choices the
paper leaves open, and why:

* **Which grey.** A lumen is dark because little of the tip's light comes back from far away, so it
  is dark in every channel; the wall is lit, and BT.601 luma measures that light well while the wall
  returns some of every channel (pink mucosa, phantom silicone, the simulator's textures: luma about
  0.65-0.8 of max(R, G, B)). Bloody or red-lit mucosa returns red only, and luma, which weighs green most
  (0.587), makes that wall nearly as dark as the lumen (about 76 against 50 on the strade frames of
  ``../shared/data/real_frames``, where the wall's luma is about 0.3 of its max(R, G, B)). The value
  max(R, G, B), the reflectance of the channel the wall reflects most, keeps such a wall bright (about
  250) and the lumen dark (about 100). ``luminance="auto"`` (the default) clusters luma, and the value
  where the frame's wall is saturated: the median luma / value of its lit pixels (value above
  ``_LIT_LEVEL``, on a 64x64 copy) below ``SATURATED_RATIO``. ``"luma"`` (the paper's grayscale) and
  ``"value"`` fix one image. Only module A's detector reads this image; the motion modules keep luma
  (:func:`to_gray`), and the pipeline hands the detector its own image (:func:`detector_image`).
* **K-means on the histogram.** Clustering pixel intensities only depends on the 256-bin histogram,
  so the clusters are computed there with the bin counts as weights: the same objective as pixel
  K-means in microseconds instead of milliseconds. In one dimension the optimal clusters are intervals,
  so the global optimum is found exactly by dynamic programming on a 64-bin histogram (4 grey levels a
  bin) and then refined on all 256 levels by the same programme in a band around the coarse
  boundaries (see :func:`kmeans_1d`). This is deterministic and, unlike Lloyd from quantiles or random seeds, does not
  merge a small dark lumen cluster into the wall when the lumen covers a few percent of the image.
* **Is there a lumen at all?** K-means always has a darkest cluster. It is taken as lumen only when its
  mean is at most ``max_dark_ratio`` of the mean intensity of the field of view: a lumen is a hole that
  returns little of the tip light, whereas the darkest band of a smoothly shaded wall, of an
  underexposed frame or of a uniform frame is close to the mean. Uniform, all-black and all-white
  frames therefore give no boxes.
* **Speckle.** The binary lumen mask is opened with a 3x3 square (at the working resolution) so that
  noise and one-pixel bridges are removed before connected components (8-connectivity); components
  smaller than ``min_area_fraction`` of the image are dropped.
* **Connected components** are traced with ``cv2.findContours`` (outer boundaries, 8-connected): the
  components of ``cv2.connectedComponentsWithStats`` with holes filled, at a twentieth of its cost in
  this OpenCV build (15 us instead of 300 us at 256x256, where the whole pipeline has 3 ms). A
  component's pixel count comes from Pick's theorem on its boundary.
* **Image mask.** Real bronchoscopy frames show their field of view (round, octagonal, a rectangle
  with cut corners, letterboxed) inside a dark mask, black or dark grey, with overlays on it.
  :mod:`localization.field_of_view` finds it from the frame (dark, flat corners at one level; the convex
  hull of the large solid content pieces, so overlay text and frame lines are ignored and a dark lumen
  flooded with the mask at the rim is restored; a step edge at the rim, so vignetting and a dark lumen in
  a corner of a maskless frame are not masks), and the detector keeps it over a stream while the frame
  still shows it (:class:`~localization.field_of_view.FieldOfViewTracker`). Mask pixels are left out of
  the histogram and can never be lumen; ``mask_level`` is the darkest level a mask is taken at (a
  dark-grey mask is taken at its own level plus a margin).
* **Resolution.** Frames larger than ``work_size`` on their longer side are downscaled (area
  interpolation) before detection and the boxes scaled back, so that pixel-sized choices (opening,
  erosion) mean the same at every resolution and the cost stays constant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from localization.field_of_view import FieldOfViewTracker, estimate
from localization.types import Box

_COARSE_BINS = 64  # exact K-means first on 64 bins of 4 grey levels
_BAND = np.arange(-8, 9)  # then on all levels, each boundary within +-8 levels of its coarse position
_BAND_RECENTRES = 4
_GRID_END = np.arange(_COARSE_BINS)[:, None]
_GRID_START = np.arange(_COARSE_BINS)[None, :]
_GRID_ROWS = np.arange(_COARSE_BINS)
_RIM_EROSION_PX = 2
_GLINT_CLOSE = np.ones((5, 5), np.uint8)  # glints up to 4 px wide (at the working size) bridge a lumen
_INSTRUMENT_FRACTION = 0.01  # a bright region this large (of the field of view) may be an instrument


def validate_frame(frame: object) -> np.ndarray:
    """Return ``frame`` if it is an RGB uint8 image (H x W x 3, H, W >= 1); raise ValueError otherwise."""
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"expected an RGB uint8 image as a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image, got dtype {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an RGB image of shape (H, W, 3), got shape {frame.shape}")
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise ValueError(f"expected a non-empty RGB image, got shape {frame.shape}")
    return frame


def to_gray(frame: np.ndarray) -> np.ndarray:
    """Validate an RGB uint8 frame and convert it to a uint8 grayscale image."""
    return cv2.cvtColor(validate_frame(frame), cv2.COLOR_RGB2GRAY)


LUMINANCES = ("auto", "luma", "value")
"""The grey images :class:`LumenDetector` can cluster: ``luma`` (BT.601, :func:`to_gray`), ``value``
(max(R, G, B)) and ``auto``, the value on frames whose wall is saturated and luma otherwise (module docstring)."""

SATURATED_RATIO = 0.5
"""``auto`` takes the value when the median luma / value of a frame's lit pixels is below this: set by hand
between pure red (0.30) and the simulator's frames (medians 0.65-0.69 on data/sim/train and test and on a
recording at appearance strong, 0.76-0.79 at realistic; none of their frames is saturated); the nine real
frames were only checked (strade 0.31-0.35, BronchoGAN 0.65-0.83)."""
_LIT_LEVEL = 32  # value above which a pixel is lit wall, not mask or lumen, for the saturation test
_SATURATION_SIZE = 64  # the saturation test's copy of the frame, pixels a side


def to_luminance(frame: np.ndarray, luminance: str = "auto") -> np.ndarray:
    """Validate an RGB uint8 frame and convert it to the uint8 grey image ``luminance`` names
    (:data:`LUMINANCES`)."""
    if luminance not in LUMINANCES:
        raise ValueError(f"luminance must be one of {', '.join(LUMINANCES)}, got {luminance!r}")
    frame = validate_frame(frame)
    if luminance == "luma" or (luminance == "auto" and not saturated(frame)):
        return to_gray(frame)
    r, g, b = cv2.split(frame)
    return cv2.max(cv2.max(r, g), b)


def saturated(frame: np.ndarray) -> bool:
    """Whether an RGB uint8 frame's lit wall is saturated in colour, so that luma no longer measures the light
    it returns: more than half of its lit pixels (the median) have a luma below :data:`SATURATED_RATIO` of
    their max(R, G, B)."""
    h, w = frame.shape[:2]
    small = frame
    if max(h, w) > _SATURATION_SIZE:
        size = (max(1, round(w * _SATURATION_SIZE / max(h, w))), max(1, round(h * _SATURATION_SIZE / max(h, w))))
        small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    r, g, b = cv2.split(small)
    value = cv2.max(cv2.max(r, g), b).astype(np.float32)
    lit = value > _LIT_LEVEL
    n_lit = int(np.count_nonzero(lit))
    if n_lit == 0:
        return False
    luma = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return 2 * int(np.count_nonzero(lit & (luma < SATURATED_RATIO * value))) > n_lit


def detector_image(detector: object, frame: np.ndarray, gray: np.ndarray) -> np.ndarray:
    """The grey image ``detector`` detects on: its own ``image(frame)`` where it has that method
    (:meth:`LumenDetector.image`), else ``gray``, the frame's luma that the rest of the pipeline uses
    (the learned detectors were trained on luma)."""
    image = getattr(detector, "image", None)
    return gray if image is None else image(frame)


def kmeans_1d(hist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted 1-D K-means on a 256-bin intensity histogram (bin counts are the weights).

    Returns ``(centers, upper)``: the means of the non-empty clusters in increasing order and, for each,
    the highest grey level assigned to it (cluster ``i`` holds levels ``upper[i-1]+1 .. upper[i]``).
    Fewer than ``k`` clusters come back when fewer grey levels are occupied.

    Optimal 1-D clusters are intervals, so K-means is a choice of ``k - 1`` boundaries. They are found
    exactly on 64 coarse bins (:func:`_optimal_interval_starts`), then by the same dynamic programme on
    all 256 levels with each boundary restricted to a band of +-8 levels around its coarse position
    (re-centred while a boundary lands on the band's edge). The band held the exact 256-level optimum
    in 400 of 400 random mixtures (half with a small dark mode), at the cost of a few 17x17 steps;
    exact coordinate descent from the same start ended up to 0.8% of squared error above it.
    """
    hist = np.asarray(hist, dtype=np.float64)
    if hist.shape != (256,) or not hist.sum() > 0:
        raise ValueError("kmeans_1d expects a non-empty 256-bin histogram")
    levels = np.arange(256, dtype=np.float64)
    cw = np.concatenate([[0.0], np.cumsum(hist)])
    c1 = np.concatenate([[0.0], np.cumsum(hist * levels)])
    c2 = np.concatenate([[0.0], np.cumsum(hist * levels * levels)])

    def sse(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Squared error of the clusters of levels ``lo .. hi-1`` (inf where ``hi < lo``)."""
        w, s = cw[hi] - cw[lo], c1[hi] - c1[lo]
        err = c2[hi] - c2[lo] - np.divide(s * s, w, out=np.zeros(w.shape), where=w > 0)
        return np.where(hi >= lo, err, np.inf)

    coarse = hist.reshape(_COARSE_BINS, -1)
    weights = coarse.sum(axis=1)
    width = 256 // _COARSE_BINS
    values = np.divide(
        coarse @ np.arange(width), weights, out=np.full(_COARSE_BINS, (width - 1) / 2.0), where=weights > 0
    )
    bounds = _optimal_interval_starts(values + levels[::width], weights, k)[1:] * width
    cols = np.arange(_BAND.size)
    for _ in range(_BAND_RECENTRES):
        if bounds.size == 0:
            break
        cands = np.clip(bounds[:, None] + _BAND[None, :], 0, 256)
        best = sse(np.zeros_like(cands[0]), cands[0])
        back = []
        for j in range(1, len(bounds)):
            total = best[:, None] + sse(cands[j - 1][:, None], cands[j][None, :])
            arg = total.argmin(axis=0)
            back.append(arg)
            best = total[arg, cols]
        pick = [int(np.argmin(best + sse(cands[-1], np.full_like(cands[-1], 256))))]
        for arg in reversed(back):
            pick.append(int(arg[pick[-1]]))
        picked = np.array(pick[::-1])
        new = cands[np.arange(len(bounds)), picked]
        settled = np.array_equal(new, bounds) or not np.any((picked == 0) | (picked == _BAND.size - 1))
        bounds = new
        if settled:
            break
    edges = np.concatenate([[0], bounds, [256]])
    w = cw[edges[1:]] - cw[edges[:-1]]
    edges = np.concatenate([edges[:-1][w > 0], [256]])
    return (c1[edges[1:]] - c1[edges[:-1]]) / w[w > 0], edges[1:] - 1


def _optimal_interval_starts(values: np.ndarray, weights: np.ndarray, k: int) -> np.ndarray:
    """Exact weighted 1-D K-means by dynamic programming over the coarse bins.

    ``cost[i, j]`` is the weighted squared error of one cluster spanning bins ``j..i``; ``best[i]`` the
    least error of splitting bins ``0..i`` into the clusters so far. Returns the first bin of each of the
    ``k`` clusters (clusters spanning only empty bins may occur and are dropped by the caller).
    """
    cw = np.concatenate([[0.0], np.cumsum(weights)])
    c1 = np.concatenate([[0.0], np.cumsum(weights * values)])
    c2 = np.concatenate([[0.0], np.cumsum(weights * values * values)])
    w = cw[1:, None] - cw[None, :-1]
    s1 = c1[1:, None] - c1[None, :-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = c2[1:, None] - c2[None, :-1] - np.where(w > 0, s1 * s1 / w, 0.0)
    cost[_GRID_START > _GRID_END] = np.inf
    best = cost[:, 0]
    back = []
    shifted = np.full(_COARSE_BINS, np.inf)
    for _ in range(1, k):
        shifted[1:] = best[:-1]
        total = cost + shifted
        arg = total.argmin(axis=1)
        back.append(arg)
        best = total[_GRID_ROWS, arg]
    starts = [0]
    last = _COARSE_BINS - 1
    for arg in reversed(back):
        last = int(arg[last])
        starts.append(last)
        last -= 1
    return np.array(sorted(starts), dtype=np.int64)


def otsu_level(hist: np.ndarray) -> int:
    """The exact 2-means (Otsu) split of a 256-bin histogram: the highest level of the darker class.

    In one dimension 2-means is Otsu's threshold: the split maximising the between-class variance,
    found over all 255 candidate splits with cumulative sums. Returns the highest occupied level for a
    histogram with a single occupied level (nothing to split).
    """
    hist = np.asarray(hist, dtype=np.float64)
    w = np.cumsum(hist)
    s = np.cumsum(hist * np.arange(256))
    total_w, total_s = w[-1], s[-1]
    w2 = total_w - w
    with np.errstate(divide="ignore", invalid="ignore"):
        between = np.where((w > 0) & (w2 > 0), (s * total_w - total_s * w) ** 2 / (w * w2), -1.0)
    best = int(np.argmax(between))
    return best if between[best] >= 0 else int(np.flatnonzero(hist)[-1])


@dataclass(frozen=True)
class LumenDetector:
    """The module-A detector; the paper's K-means darkest cluster, with the choices below.

    The parameters were chosen on the simulator's training sequences against their ground-truth lumen
    boxes (``python -m localization.tuning --data data/sim/train --stage detection``; see
    :mod:`localization.tuning`), where the plain darkest cluster has a precision of about 0.54 at a
    recall of 0.88 (IoU > 0.3) and these defaults about 0.85 and 0.90. Merging more
    (``merge_fraction=0.5``) scores better on detection alone but merges the two lumens of a branching
    point in the right lung and costs the localizer several points (``--stage localizer`` prints both),
    so the default is 0.25. Three kinds of error limit the plain darkest cluster's precision, and each
    parameter answers one:

    * **Spurious dark blobs** (ring grooves between cartilage rings, texture vessels, the shaded crease
      of a fold): dark enough to fall in the darkest cluster, but thin or crescent-shaped, whereas an
      orifice seen from inside the airway is a compact blob. A component is kept when it covers at
      least ``min_area_fraction`` of the field of view (0.4%, about a 16x16 px hole at 256x256: the
      simulator's ground truth keeps deep regions from 0.2%, and such a hole is a few pixels wide in
      its core box), at least ``min_fill`` of its bounding box (a disc fills 79%, a crescent or a
      diagonal streak much less) and is at most ``max_aspect`` times longer than wide (in units of the
      frame's width and height). A lumen cut by the image border, or seen obliquely while the tip
      turns into a branch, is elongated too, hence the loose 4: at 3 the left main bronchus is lost in
      closed loop each time the scope turns into it. The components that fail only the fill test are
      given apart, as weak boxes (:meth:`detect_tiered`): a lumen's outline can be for a while no blob
      (two far orifices seen as one dumbbell-shaped far end), and the tracker can continue a lumen it
      tracked in the last frame with one (:mod:`localization.tracking`, "Weak boxes").
    * **A lumen with a dark crease attached** (``bodies``, an option, off in every preset of
      :mod:`localization.presets`): a thin dark line (a fold's shaded crease, the shadow along a
      curving wall) that touches a lumen joins it in one component, which then fails the fill or the
      elongation test and the lumen is lost for as long as the line touches it. With ``bodies`` such a
      component is replaced by the pieces of its *body*: the component opened by a disc of half its
      largest inscribed radius (:func:`lumen_bodies`), so that what is thinner than half the widest
      part falls away; each piece then takes the tests as a component does. A crescent or a groove is
      thin throughout, keeps its shape and is dropped as before. Half is set from what it stands for,
      not tuned.
    * **Boxes too large**: the darkest cluster of the whole frame holds the deep hole and the shaded
      wall around it. The box of a component is the box of its *core*, the darker class of a 2-means
      (Otsu, :func:`otsu_level`) split of the component's own pixels: the deep part, which is what a
      lumen box is (about 4 points more recall at equal precision than whole-component boxes).
    * **One lumen in pieces**: a far branching point inside one lumen (the two bronchi seen from the
      upper trachea) has a lit ridge that splits the darkest cluster in two, while it is one opening
      into the dark. Components connected through pixels at most ``merge_fraction`` of the way from
      the darkest cluster's upper level to the next cluster's are one lumen, boxed together: a ridge
      far away is dim, one near enough to separate two lumens is lit like the wall. (Dropping the
      fragments instead would lose the second lumen when they do separate.)
    * **Glints and instruments across a lumen** cut it in pieces too, and are brighter than anything
      else (at least ``glint_level``; the simulator's frames without glints have no such pixels): the
      bright pixels a 5x5 closing of the loose dark region covers (specular streaks and bubble rims up
      to 4 px wide at the working size) join the pieces they separate, and two pieces on opposite sides
      of an instrument (a large bright region entering from the rim) that face each other across it are
      one lumen (:func:`instrument_splits`). ``glint_level=255`` turns both off; 224 is set by hand between
      the brightest wall of the simulator's test frames (below 224) and the glints and instruments of
      the real frames (240-255).

    ``k``, ``max_dark_ratio``, ``mask_level`` and ``luminance`` are as in the module docstring;
    ``open_speckle=False``
    leaves out the 3x3 opening (the paper's authors' detector has none). ``merge_fraction=0``
    merges nothing and ``core_boxes=False`` boxes whole components: with both, and ``min_fill=0``,
    ``max_aspect`` large, the detector is close to the paper's plain darkest cluster, for comparison.

    **What the remaining errors are** (the test sequences at IoU > 0.3): about a third of the missed
    ground-truth boxes overlap a detection at IoU 0.1-0.3 that contains them at several times their area
    (the detector boxes the dark orifice, the ground truth the part of it deeper than 2.5 times the
    frame's median depth); another third share one detection with another ground-truth box (two deep
    holes of one orifice boxed as one); most are boxes under 2 % of the frame. Other definitions of the
    core (a fixed fraction of the median, Otsu again within the core, one box per core piece, only the
    large core pieces) move the figures by at most half a point and do not reach the detection target.
    Frame by frame the ground truth is very nearly one level set of the image, but no rule picks that
    level from the image (one level for all frames, a multiple of a histogram statistic, the darkest
    cluster for other K, MSER); keeping the components of many levels and letting a trained scorer choose
    among them is :class:`~localization.level_sets.LevelSetDetector`, which says why it is not the
    pipeline's detector.
    """

    k: int = 5
    min_area_fraction: float = 0.004
    max_dark_ratio: float = 0.5
    mask_level: int = 12
    work_size: int = 256
    min_fill: float = 0.4
    max_aspect: float = 4.0
    merge_fraction: float = 0.25
    core_boxes: bool = True
    glint_level: int = 224
    open_speckle: bool = True
    luminance: str = "auto"
    bodies: bool = False
    fov_tracker: FieldOfViewTracker = field(default_factory=FieldOfViewTracker, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not 2 <= self.k <= _COARSE_BINS:
            raise ValueError(f"k must be in [2, {_COARSE_BINS}], got {self.k}")
        if not 0.0 <= self.min_area_fraction < 1.0:
            raise ValueError(f"min_area_fraction must be in [0, 1), got {self.min_area_fraction}")
        if not 0.0 < self.max_dark_ratio <= 1.0:
            raise ValueError(f"max_dark_ratio must be in (0, 1], got {self.max_dark_ratio}")
        if not 0 <= self.mask_level < 255:
            raise ValueError(f"mask_level must be in [0, 255), got {self.mask_level}")
        if self.work_size < 16:
            raise ValueError(f"work_size must be at least 16 pixels, got {self.work_size}")
        if not 0.0 <= self.min_fill <= 1.0:
            raise ValueError(f"min_fill must be in [0, 1], got {self.min_fill}")
        if not self.max_aspect >= 1.0:
            raise ValueError(f"max_aspect must be at least 1, got {self.max_aspect}")
        if not 0.0 <= self.merge_fraction <= 1.0:
            raise ValueError(f"merge_fraction must be in [0, 1], got {self.merge_fraction}")
        if not 0 <= self.glint_level <= 255:
            raise ValueError(f"glint_level must be in [0, 255], got {self.glint_level}")
        if self.luminance not in LUMINANCES:
            raise ValueError(f"luminance must be one of {', '.join(LUMINANCES)}, got {self.luminance!r}")
        self.fov_tracker.options.setdefault("min_level", self.mask_level)

    def reset(self) -> None:
        """Forget the stream's field of view (:class:`~localization.field_of_view.FieldOfViewTracker`)."""
        self.fov_tracker.reset()

    def __call__(self, frame: np.ndarray) -> list[Box]:
        """Lumen boxes of an RGB uint8 frame, in its pixels, in order of decreasing area."""
        return self.detect_gray(self.image(frame))

    def image(self, frame: np.ndarray) -> np.ndarray:
        """The grey image of an RGB uint8 frame that :meth:`detect_gray` takes (``luminance``)."""
        return to_luminance(frame, self.luminance)

    def detect_anchored(self, gray: np.ndarray) -> tuple[list[Box], list[Box]]:
        """The boxes of :meth:`detect_gray`, each its own tracking anchor."""
        boxes = self.detect_gray(gray)
        return boxes, boxes

    def detect_gray(self, gray: np.ndarray) -> list[Box]:
        """Lumen boxes of a uint8 grey image, :meth:`image` of the frame (for ``luminance="luma"`` the
        grayscale image the pipeline computes once for all modules)."""
        return self._detect(gray, weak_boxes=False)[0]

    def detect_tiered(self, gray: np.ndarray) -> tuple[list[Box], list[Box]]:
        """The boxes of :meth:`detect_gray` and the *weak* boxes: the core boxes of the components as large
        as a lumen that fail only the fill test (not compact: a crescent, or two far orifices seen as one
        dumbbell-shaped blob). The tracker may continue a lumen it tracked in the last frame with one,
        never start one (:mod:`localization.tracking`). A component too elongated is no weak box: a lumen
        leaving the view through the frame's border is elongated, and its loss is real."""
        return self._detect(gray, weak_boxes=True)

    def _detect(self, gray: np.ndarray, weak_boxes: bool) -> tuple[list[Box], list[Box]]:
        """:meth:`detect_tiered`; the weak boxes (their core boxes cost an Otsu split each) only when asked."""
        h, w = gray.shape
        scale = min(1.0, self.work_size / max(h, w))
        small = (
            gray
            if scale == 1.0
            else cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        )
        lumen, fov, levels = self._masks(small, self.fov_tracker(small))
        if levels is None:
            return [], []
        contours, _ = cv2.findContours(lumen, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        fov_area = float(np.count_nonzero(fov)) if fov is not None else float(small.size)
        min_area = self.min_area_fraction * fov_area
        groups = None
        if self.merge_fraction > 0.0 and contours:
            upper, second = levels
            loose = cv2.compare(small, int(upper + self.merge_fraction * (second - upper)), cv2.CMP_LE)
            if fov is not None:
                loose = cv2.bitwise_and(loose, fov)
            if self.glint_level < 255:
                # Thin glints (specular streaks, bubble rims) across a lumen join its pieces: the bright
                # pixels that a 5x5 closing of the dark region covers.
                closed = cv2.morphologyEx(loose, cv2.MORPH_CLOSE, _GLINT_CLOSE)
                glints = cv2.bitwise_and(closed, cv2.compare(small, self.glint_level, cv2.CMP_GE))
                loose = cv2.bitwise_or(loose, glints)
            _, groups = cv2.connectedComponents(loose, connectivity=8, ltype=cv2.CV_32S)
        fh, fw = small.shape
        kept: list[tuple[float, tuple[int, int, int, int], int, np.ndarray]] = []  # area, box, group, contour
        weak: list[tuple[int, int, int, int]] = []
        if self.bodies:
            limits = (fw, fh), min_area, self.min_fill, self.max_aspect
            contours = [p for c in contours for p in lumen_bodies(c, *limits)]
        for i, c in enumerate(contours):
            area, (x, y, bw, bh), compact, elongated = component_shape(c, (fw, fh), self.min_fill, self.max_aspect)
            if area < min_area or elongated or not (compact or weak_boxes):
                continue
            box = self._core_box(small, c, x, y, bw, bh) if self.core_boxes else (x, y, x + bw, y + bh)
            if not compact:
                weak.append(box)
                continue
            key = int(groups[c[0, 0, 1], c[0, 0, 0]]) if groups is not None else -1 - i
            kept.append((area, box, key, c))
        parent = {k[2]: k[2] for k in kept}
        if self.glint_level < 255 and len(kept) > 1:
            for a, b in instrument_splits(small, fov, [k[3] for k in kept], self.glint_level, fov_area):
                ra, rb = _root(parent, kept[a][2]), _root(parent, kept[b][2])
                parent[max(ra, rb)] = min(ra, rb)
        merged: dict[int, list[float]] = {}
        for area, box, key, _ in kept:
            key = _root(parent, key)
            if key in merged:
                m = merged[key]
                merged[key] = [m[0] + area, min(m[1], box[0]), min(m[2], box[1]), max(m[3], box[2]), max(m[4], box[3])]
            else:
                merged[key] = [area, *box]
        sx, sy = w / small.shape[1], h / small.shape[0]
        found = sorted(merged.values(), key=lambda m: -m[0])
        return (
            [Box(m[1] * sx, m[2] * sy, m[3] * sx, m[4] * sy) for m in found],
            [Box(b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy) for b in weak],
        )

    @staticmethod
    def _core_box(gray: np.ndarray, contour: np.ndarray, x: int, y: int, bw: int, bh: int) -> tuple[int, int, int, int]:
        """The box of the darker 2-means class of a component's pixels (see the class docstring)."""
        roi = gray[y : y + bh, x : x + bw]
        inside = np.zeros((bh, bw), np.uint8)
        cv2.drawContours(inside, [contour], 0, 1, thickness=-1, offset=(-x, -y))
        pixels = roi[inside > 0]
        level = otsu_level(np.bincount(pixels, minlength=256))
        core = cv2.compare(roi, level, cv2.CMP_LE)
        core = cv2.bitwise_and(core, core, mask=inside)
        cx, cy, cw, ch = cv2.boundingRect(core)
        if cw == 0 or ch == 0:
            return (x, y, x + bw, y + bh)
        return (x + cx, y + cy, x + cx + cw, y + cy + ch)

    def field_of_view(self, gray: np.ndarray) -> np.ndarray | None:
        """The uint8 mask (255 inside) of this frame's field of view alone, or None when it has no mask."""
        return field_of_view(gray, self.mask_level)

    def lumen_mask(self, gray: np.ndarray) -> np.ndarray:
        """The uint8 mask (1 = lumen) of the darkest intensity cluster inside the field of view."""
        return self._masks(gray, self.field_of_view(gray))[0]

    def _masks(
        self, gray: np.ndarray, fov: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray | None, tuple[float, float] | None]:
        """Lumen mask, the field-of-view mask given (None without one) and (darkest cluster's upper level,
        next cluster's upper level), the levels None when the frame has no lumen."""
        hist = cv2.calcHist([gray], [0], fov, [256], [0, 256]).ravel()
        total = hist.sum()
        if total <= 0:
            return np.zeros_like(gray), fov, None
        centers, upper = kmeans_1d(hist, self.k)
        mean = float(hist @ np.arange(256)) / total
        if len(centers) < 2 or centers[0] > self.max_dark_ratio * mean:
            return np.zeros_like(gray), fov, None
        lumen = cv2.compare(gray, int(upper[0]), cv2.CMP_LE) // 255
        if fov is not None:
            lumen = cv2.bitwise_and(lumen, lumen, mask=fov)
        if self.open_speckle:
            lumen = cv2.morphologyEx(lumen, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        return lumen, fov, (float(upper[0]), float(upper[1]))


def component_shape(
    contour: np.ndarray, frame_size: tuple[int, int], min_fill: float, max_aspect: float
) -> tuple[float, tuple[int, int, int, int], bool, bool]:
    """A component's pixel count, bounding rectangle (x, y, width, height), whether it is compact (fills at
    least ``min_fill`` of that rectangle) and whether it is elongated (more than ``max_aspect`` times longer
    than wide, in units of ``frame_size`` = (width, height), so that a lumen of an anisotropically resampled
    frame keeps the shape it had): module A's shape tests (:class:`LumenDetector`)."""
    # Pixels of the filled component by Pick's theorem: polygon area + boundary pixels / 2 + 1.
    area = cv2.contourArea(contour) + len(contour) / 2.0 + 1.0
    x, y, bw, bh = cv2.boundingRect(contour)
    rw, rh = bw / frame_size[0], bh / frame_size[1]
    return area, (x, y, bw, bh), area >= min_fill * bw * bh, max(rw, rh) > max_aspect * min(rw, rh)


def lumen_bodies(
    contour: np.ndarray, frame_size: tuple[int, int], min_area: float, min_fill: float, max_aspect: float
) -> list[np.ndarray]:
    """A component's contour, or, where the component is as large as a lumen and fails the fill or the
    elongation test (:func:`component_shape`), the contours of its body: the component opened by a disc of
    half its largest inscribed radius, so that thin dark lines attached to a lumen fall away
    (:class:`LumenDetector`, ``bodies``). The contour itself where the opening leaves nothing."""
    area, (x, y, bw, bh), compact, elongated = component_shape(contour, frame_size, min_fill, max_aspect)
    if area < min_area or (compact and not elongated):
        return [contour]
    inside = np.zeros((bh + 2, bw + 2), np.uint8)
    cv2.drawContours(inside, [contour], 0, 1, thickness=-1, offset=(1 - x, 1 - y))
    radius = float(cv2.distanceTransform(inside, cv2.DIST_L2, 3).max())
    size = 2 * max(1, round(radius / 2.0)) + 1
    body = cv2.morphologyEx(inside, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    pieces, _ = cv2.findContours(body, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [p + np.array([x - 1, y - 1], dtype=p.dtype) for p in pieces] or [contour]


def _root(parent: dict[int, int], key: int) -> int:
    """The representative of ``key``'s set (union-find without path compression: a handful of lumens)."""
    while parent[key] != key:
        key = parent[key]
    return key


def instrument_splits(
    gray: np.ndarray, fov: np.ndarray | None, contours: list[np.ndarray], glint_level: int, fov_area: float
) -> list[tuple[int, int]]:
    """Pairs of lumen pieces (indices into ``contours``) that an instrument lying across one lumen cuts
    apart: an instrument is a bright region (at least ``glint_level``, a 5x5 opening of it) of at least
    ``_INSTRUMENT_FRACTION`` of the field of view that touches its rim or the image border; two pieces
    that both touch it, lie on opposite sides of its axis (principal direction of its pixels) and
    overlap along that axis by at least half the shorter one are one lumen seen on both sides of it.
    Lumens that merely touch an instrument on one side, or at different places along it, stay apart."""
    bright = cv2.compare(gray, glint_level, cv2.CMP_GE)
    if fov is not None:
        bright = cv2.bitwise_and(bright, fov)
    if cv2.countNonZero(bright) < _INSTRUMENT_FRACTION * fov_area:
        return []
    bright = cv2.morphologyEx(bright, cv2.MORPH_OPEN, _GLINT_CLOSE)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8, ltype=cv2.CV_32S)
    h, w = gray.shape
    inner = np.zeros((h, w), np.uint8) if fov is None else cv2.erode(fov, np.ones((7, 7), np.uint8))
    if fov is None:
        inner[3:-3, 3:-3] = 255
    pairs = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < _INSTRUMENT_FRACTION * fov_area:
            continue
        tool = (labels == i).astype(np.uint8)
        if not np.any(tool & (inner == 0)):  # an instrument enters from the rim
            continue
        ys, xs = np.nonzero(tool)
        centre = np.array([xs.mean(), ys.mean()])
        cov = np.cov(np.vstack([xs, ys]))
        axis = np.linalg.eigh(cov)[1][:, -1]
        normal = np.array([-axis[1], axis[0]])
        near = cv2.dilate(tool, np.ones((7, 7), np.uint8))
        touching = []
        for j, c in enumerate(contours):
            pts = c[:, 0, :]
            if np.any(near[pts[:, 1], pts[:, 0]]):
                rel = pts - centre
                along = rel @ axis
                touching.append((j, float(np.mean(rel @ normal)), float(along.min()), float(along.max())))
        for a in range(len(touching)):
            for b in range(a + 1, len(touching)):
                ja, sa, lo_a, hi_a = touching[a]
                jb, sb, lo_b, hi_b = touching[b]
                overlap = min(hi_a, hi_b) - max(lo_a, lo_b)
                if sa * sb < 0 and overlap >= 0.5 * min(hi_a - lo_a, hi_b - lo_b):
                    pairs.append((ja, jb))
    return pairs


def field_of_view(gray: np.ndarray, mask_level: int = 12, rim_px: int = _RIM_EROSION_PX) -> np.ndarray | None:
    """The uint8 mask (255 inside, ``rim_px`` inside the rim) of one frame's field of view, or None when the
    frame has no mask (:func:`localization.field_of_view.estimate`, ``mask_level`` its darkest level)."""
    fov = estimate(gray, min_level=mask_level, rim_px=rim_px)
    return None if fov is None else fov.mask
