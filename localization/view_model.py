"""The view model: what the tip camera sees from inside each node of the tree, from the tree file and the camera.

For every node ``k`` it lists the *orifices* seen looking down ``k`` with the scope upright: every branch
opening at ``k``'s branching point (model children, segmental branches, side openings), and, seen through
each child, that child's own orifices (the grandchildren of the view, resolved when the child's far end is
in sight). Each orifice has

* its image position (mean and 2x2 covariance over patients), in the one image convention of the localizer
  (:class:`Camera`): half-frame units from the centre of the view, x right, y down, so that the frame's
  edges are at +-1;
* its expected size (half the side of its box, in half-frames);
* the probability that it is in view as a dark lumen.

Nothing here comes from a simulated anatomy: the numbers are a Monte Carlo over the tree file's ranges of
per-patient variation (each branch's angle to its parent, azimuth with the tree file's jitter, length and
diameter) and over where the tip stands in ``k`` (on the axis, between half a diameter and two diameters
before the branching point, the distances from which a branching point shows its orifices), projected
through the camera (pinhole of the scope's field of view, radial distortion).

Geometry of one sample. The camera lies on ``k``'s axis at distance ``d`` before the branching point and
looks down it. A child ``c`` (radius ``r``, angle ``theta``, azimuth ``alpha``) leaves from a point of the
branching point's cross-section ``R_k - r`` off the axis towards ``alpha``. What reads as its lumen is the
deepest part of it the camera sees through its orifice: the line of sight to the point ``s`` deep on the
child's axis passes the orifice plane ``s d' sin(theta) / (s + d' cos(theta))`` off its centre (``d'`` the
camera's distance to the orifice), so the child is seen to its far end when ``d' sin(theta) <= r`` and
otherwise to ``s* = r d' cos(theta) / (d' sin(theta) - r)``. The lumen's image position is that deepest
visible point's projection; it is in view when the point projects inside the frame and lies at least
``r`` deep (a shallower cut of the wall reads lit, not dark). A child's own orifices are placed the same
way from the child's far end, in the child's frame carried from the camera's by the minimal rotation (the
tree file's azimuth convention), and are in view only where their parent child is seen to its far end.

Side openings (segmental branches leaving more steeply than the field of view reaches) come out of the
same model with a small in-view probability and a position far out: they are orifices like the others, not
a special case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from itertools import product

import numpy as np

from localization.tree import AirwayTree
from localization.types import Box

SCOPE_FOVY_DEG = 85.0
"""The simulated scope camera's vertical field of view (``envs/scope.xml``); real scopes have 80-120 deg."""


@dataclass(frozen=True)
class Camera:
    """The tip camera as the localizer models it: a pinhole of vertical field of view ``fovy_deg`` on a
    frame ``aspect`` = width / height, with radial distortion ``k`` (``r_distorted = r (1 + k r^2)`` in
    half-frame units; 0 = none).

    It also fixes the image convention of modules A-D and the policies: a point's *offset* is its position
    in half-frames from the centre of the view, x right, y down (the frame's edges at +-1); its *radius* is
    the length of that offset, its *angle* ``atan2(-y, x)`` in degrees (0 = right, 90 = up: the tree file's
    azimuth); roll turns offsets counter-clockwise on the image by the roll angle.
    """

    fovy_deg: float = SCOPE_FOVY_DEG
    aspect: float = 1.0
    k: float = 0.0

    @cached_property
    def _tan_half(self) -> tuple[float, float]:
        ty = math.tan(0.5 * math.radians(self.fovy_deg))
        return ty * self.aspect, ty

    def project(self, points: np.ndarray) -> np.ndarray:
        """Offsets of camera-frame points (..., 3: x right, y down, z forward); NaN behind the camera."""
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        tx, ty = self._tan_half
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack([p[..., 0] / z / tx, p[..., 1] / z / ty], axis=-1)
        xy[z <= 1e-9] = np.nan
        if self.k:
            r2 = np.sum(xy**2, axis=-1, keepdims=True)
            xy = xy * (1.0 + self.k * r2)
        return xy


def offset(point: tuple[float, float], frame_size: tuple[int, int]) -> tuple[float, float]:
    """The offset (half-frames from the centre, x right, y down) of a pixel position in a frame of
    ``frame_size`` = (width, height)."""
    w, h = frame_size
    return ((2.0 * point[0] - w) / w, (2.0 * point[1] - h) / h)


def box_offset(box: Box, frame_size: tuple[int, int]) -> tuple[float, float]:
    """The offset of a box's centre (see :func:`offset`)."""
    return offset(box.center, frame_size)


def box_size(box: Box, frame_size: tuple[int, int]) -> float:
    """Half the geometric mean of a box's sides, in half-frames (0.5: a box a quarter of the frame wide)."""
    w, h = frame_size
    return math.sqrt(max(0.0, (box.x1 - box.x0) / w) * max(0.0, (box.y1 - box.y0) / h))


@dataclass(frozen=True)
class Orifice:
    """One orifice in a node's view (see the module docstring).

    ``name``: the branch; ``via``: the orifice of the node it is seen through (``name`` itself for one
    opening at the node's branching point, the child for a child's own orifice); ``kind``: ``child`` (a
    model child), ``segmental``, ``side`` (a segmental branch seen in fewer than ``SIDE_VISIBILITY`` of the
    samples) or ``deeper`` (a child's own orifice). ``mean`` / ``cov``: image offset over patients;
    ``size``: the box's expected half side in half-frames; ``p_visible``: in view as a lumen.
    """

    name: str
    via: str
    kind: str
    mean: tuple[float, float]
    cov: tuple[tuple[float, float], tuple[float, float]]
    size: float
    p_visible: float

    @property
    def direction(self) -> tuple[float, float]:
        """The unit image direction of the mean offset (the tree file's nominal azimuth when at the centre)."""
        n = math.hypot(*self.mean)
        return (self.mean[0] / n, self.mean[1] / n) if n > 1e-9 else (1.0, 0.0)


SIDE_VISIBILITY = 0.25
"""A segmental branch in view in fewer than this share of the samples is a side opening: it opens on the side
wall and shows, if at all, obliquely at the edge (RB6 from BI, LB6 from LLB6 with the tree file's angles)."""


@dataclass(frozen=True)
class NodeView:
    """The orifices seen looking down one node: ``direct`` (opening at its branching point, left to right by
    mean x) and ``deeper`` (for each child with two or more orifices of its own, those, seen through it)."""

    node: str
    direct: tuple[Orifice, ...]
    deeper: dict[str, tuple[Orifice, ...]] = field(default_factory=dict)

    def orifice(self, name: str) -> Orifice:
        """The orifice called ``name`` (direct or deeper); KeyError if the view has none."""
        for o in self.all:
            if o.name == name:
                return o
        raise KeyError(name)

    @property
    def all(self) -> tuple[Orifice, ...]:
        return self.direct + tuple(o for group in self.deeper.values() for o in group)

    @cached_property
    def layouts(self) -> tuple[tuple[Orifice, ...], ...]:
        """Every *layout* of the view: the direct orifices with each choice of children resolved into their
        own (a child seen as one lumen hides its orifices; resolved, it is no longer one lumen)."""
        expandable = [o.name for o in self.direct if o.name in self.deeper]
        out = []
        for mask in product((False, True), repeat=len(expandable)):
            expanded = {name for name, e in zip(expandable, mask) if e}
            out.append(tuple(g for o in self.direct for g in (self.deeper[o.name] if o.name in expanded else (o,))))
        return tuple(out)


def _frame_along(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera's x and y axes carried onto direction ``u`` (n, 3) by the minimal rotation from +z."""
    z = np.array([0.0, 0.0, 1.0])
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    v = np.cross(z, u)  # rotation axis * sin
    c = u @ z
    out = []
    for e in (ex, ey):
        # Rodrigues for a rotation taking z to u: e' = e c + (v x e) + v (v . e) / (1 + c)
        ve = np.einsum("ij,j->i", v, e)
        out.append(e * c[:, None] + np.cross(v, e) + v * (ve / (1.0 + c))[:, None])
    return out[0], out[1]


class ViewModel:
    """The orifices of every node's view, from ``tree`` and ``camera`` (module docstring).

    ``samples`` Monte Carlo draws per node with generator ``seed`` (the model is deterministic);
    ``distance`` the range of the tip's distance before the branching point, in the node's diameters.
    """

    def __init__(
        self,
        tree: AirwayTree | None = None,
        camera: Camera | None = None,
        *,
        samples: int = 512,
        seed: int = 0,
        distance: tuple[float, float] = (0.5, 2.0),
    ) -> None:
        self.tree = tree if tree is not None else AirwayTree.load()
        self.camera = camera if camera is not None else Camera()
        self.samples = samples
        self.seed = seed
        self.distance = distance
        self._views: dict[str, NodeView] = {}

    def view(self, node: str) -> NodeView:
        """The view looking down ``node`` (computed once, then cached)."""
        if node not in self._views:
            self._views[node] = self._compute(node)
        return self._views[node]

    # ----------------------------------------------------------------------------------- the geometry
    def _draw(self, rng: np.random.Generator, rng_range, n: int) -> np.ndarray:
        return (
            rng.uniform(rng_range.low, rng_range.high, n)
            if rng_range.high > rng_range.low
            else np.full(n, rng_range.nominal)
        )

    def _branch_sample(self, rng: np.random.Generator, name: str, n: int) -> dict[str, np.ndarray]:
        b = self.tree.branch(name)
        jitter = self._draw(rng, self.tree.azimuth_jitter_deg, n)
        if b.in_model:
            length, diameter = self._draw(rng, b.length_mm, n), self._draw(rng, b.diameter_mm, n)
        else:  # segmental: the tree file's variation fraction around the nominal, inside the segmental ranges
            v = self.tree.segmental_variation
            length = np.clip(
                b.length_mm.nominal * rng.uniform(1 - v, 1 + v, n),
                self.tree.segmental_length_mm.low,
                self.tree.segmental_length_mm.high,
            )
            diameter = np.clip(
                b.diameter_mm.nominal * rng.uniform(1 - v, 1 + v, n),
                self.tree.segmental_diameter_mm.low,
                self.tree.segmental_diameter_mm.high,
            )
        return {
            "theta": np.radians(self._draw(rng, b.angle_deg, n)),
            "alpha": np.radians(self._draw(rng, b.azimuth_deg, n) + jitter),
            "length": length,
            "radius": 0.5 * diameter,
        }

    @staticmethod
    def _deepest_visible(eye: np.ndarray, start: np.ndarray, u: np.ndarray, radius, length) -> np.ndarray:
        """How deep along a tube (start, unit axis u, radius, length) the eye sees through its orifice."""
        to = start - eye
        dist = np.linalg.norm(to, axis=-1)
        cos_t = np.clip(np.einsum("ij,ij->i", to, u) / np.maximum(dist, 1e-9), -1.0, 1.0)
        sin_t = np.sqrt(1.0 - cos_t**2)
        cut = dist * sin_t - radius
        with np.errstate(divide="ignore", invalid="ignore"):
            s_star = np.where(cut > 1e-9, radius * dist * cos_t / cut, np.inf)
        return np.clip(np.minimum(s_star, length), 0.0, None)

    def _compute(self, node: str) -> NodeView:
        tree, n = self.tree, self.samples
        rng = np.random.default_rng([self.seed, tree.nodes.index(node) if node in tree.nodes else 99])
        parent = self._branch_sample(rng, node, n)
        d = parent["radius"] * 2.0 * rng.uniform(*self.distance, n)
        eye = np.zeros((n, 3))
        hub = np.stack([np.zeros(n), np.zeros(n), d], axis=-1)  # the branching point's centre
        direct: list[Orifice] = []
        deeper: dict[str, tuple[Orifice, ...]] = {}
        for child in tree.all_children(node):
            c = self._branch_sample(rng, child, n)
            lateral = np.stack([np.cos(c["alpha"]), -np.sin(c["alpha"]), np.zeros(n)], axis=-1)
            u = np.cos(c["theta"])[:, None] * np.array([0.0, 0.0, 1.0]) + np.sin(c["theta"])[:, None] * lateral
            start = hub + np.maximum(parent["radius"] - c["radius"], 0.0)[:, None] * lateral
            s_vis = self._deepest_visible(eye, start, u, c["radius"], c["length"])
            point = start + s_vis[:, None] * u
            seen_through = s_vis >= c["length"] - 1e-9
            ori = self._summarise(child, child, point, c["radius"], s_vis >= c["radius"])
            b = tree.branch(child)
            kind = "child" if b.in_model else ("side" if ori.p_visible < SIDE_VISIBILITY else "segmental")
            direct.append(Orifice(ori.name, ori.via, kind, ori.mean, ori.cov, ori.size, ori.p_visible))
            grand = tree.all_children(child) if b.in_model else ()
            if len(grand) >= 2:
                far = start + c["length"][:, None] * u
                e1, e2 = _frame_along(u)
                group = []
                for g in grand:
                    gs = self._branch_sample(rng, g, n)
                    glat = np.cos(gs["alpha"])[:, None] * e1 - np.sin(gs["alpha"])[:, None] * e2
                    gu = np.cos(gs["theta"])[:, None] * u + np.sin(gs["theta"])[:, None] * glat
                    gstart = far + np.maximum(c["radius"] - gs["radius"], 0.0)[:, None] * glat
                    gvis = self._deepest_visible(eye, gstart, gu, gs["radius"], gs["length"])
                    gpoint = gstart + gvis[:, None] * gu
                    visible = seen_through & (gvis >= gs["radius"])
                    group.append(self._summarise(g, child, gpoint, gs["radius"], visible, kind="deeper"))
                deeper[child] = tuple(sorted(group, key=lambda o: o.mean[0]))
        return NodeView(node, tuple(sorted(direct, key=lambda o: o.mean[0])), deeper)

    def _summarise(
        self, name: str, via: str, point: np.ndarray, radius: np.ndarray, deep_enough: np.ndarray, kind: str = ""
    ) -> Orifice:
        """Mean, spread, size and in-view probability of one orifice's samples."""
        xy = self.camera.project(point)
        size = radius / np.maximum(point[:, 2], 1e-9) / self.camera._tan_half[1]
        inside = np.all(np.abs(xy) < 1.0, axis=-1) & deep_enough
        ok = np.all(np.isfinite(xy), axis=-1)
        xy_ok = xy[ok]
        mean = xy_ok.mean(axis=0)
        cov = np.cov(xy_ok.T) + 1e-6 * np.eye(2)
        return Orifice(
            name,
            via,
            kind,
            (float(mean[0]), float(mean[1])),
            ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
            float(np.median(size[ok])),
            float(inside.mean()),
        )
