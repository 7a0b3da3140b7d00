"""BronchoTop: the streaming, images-only topological localizer (modules A-D in sequence).

Each :meth:`BronchoTop.update` takes one RGB frame and returns an :class:`~localization.types.Estimate`:

1. A: detect lumens on the grayscale frame, then track them (IoU tracker);
2. B: label the tracks with branches of the tree, relative to the previous location S_{t-1};
3. C: camera direction from optical flow against the previous frame (computed before tracking, which
   can move its tracks with the image, see below), then the Bayes update;
4. D: if the update moves the argmax off S_{t-1}, verify the switch (accept / hold / reject).

Flow and the siamese network share one small grayscale copy of the frame (64x64 by default): motion
direction needs only the global expansion, and the siamese input is 64x64, so neither needs more, and
both stay well inside the 3 ms a frame budget. The first frame of a stream has no flow and counts as
``still``. Frames must keep one size within a stream (the tracker's boxes and the flow are in its
pixels); :meth:`reset` starts a new stream.

The localizer never imports the simulator: it sees frames only. Torch is imported only when switch
verification is on.

Defaults are the shipped localizer: each module's docstring says how its constants were chosen (on the
simulator's training sequences with :mod:`localization.tuning`, or in closed loop where it says so). The
tracker runs with :data:`~localization.tracking.BRONCHOTOP`: ``min_hits=3``, new lumens are tracks only
after three consecutive detections, and ``split_merges=True``, a box that joins two labelled lumens
tracked side by side continues neither track, so neither label moves onto the other lumen (the second
chosen from closed-loop failures, not on the training sequences). With ``weak_boxes`` (on in the ``view``
preset, off in ``default`` and ``paper``) the K-means detector's components that fail only its fill test
may continue a lumen tracked in the last frame (:mod:`localization.tracking`, "Weak boxes"); the other
detectors give none.
With ``motion_compensation`` (on in the ``view`` preset, off in ``default`` and ``paper``) the tracker moves
every track's box with the image's motion since the last frame, from the flow computed just before it,
before matching (:mod:`localization.tracking`, "Motion compensation").
With ``recent_first`` (an option, off in every preset) the tracker matches the tracks seen in the last
frame before the lost ones (:mod:`localization.tracking`, "Recent tracks first").
Module D's forward reference frame is the last one showing the branching point, i.e. two or more active
lumens not all inside one child of the current location (:mod:`localization.switch`).
"""

from __future__ import annotations

from collections.abc import Mapping
from time import perf_counter
from typing import TYPE_CHECKING, Any

import numpy as np

from localization.association import ASSOCIATIONS, associate, associate_paper, entered_child
from localization.bayes import TopologicalFilter
from localization.detection import LumenDetector, detector_image, to_gray
from localization.flow import FlowEstimator, MotionSensor
from localization.presets import PRESETS, LocalizerConfig, preset
from localization.tracking import IoUTracker
from localization.tree import AirwayTree
from localization.types import Box, Detector, Estimate

if TYPE_CHECKING:
    from localization.switch import SwitchVerifier

_SHIPPED = PRESETS["default"]


class BronchoTop:
    """The localizer. ``use_switch_verification=False`` is the paper's A+B+C ablation.

    ``verifier`` defaults to a :class:`~localization.switch.SwitchVerifier` loading
    ``localization/weights/siamese.pt`` (an error naming the file if it is absent). ``flow`` is any
    :class:`~localization.flow.FlowEstimator` (DIS by default). ``filter_params`` go to
    :class:`~localization.bayes.TopologicalFilter`, ``verifier_params`` to the default verifier.
    ``association`` is module B's rule (``orifices`` or ``paper``) and ``branching_reference`` module D's
    forward reference (see the module docstring). The defaults are the ``default`` preset
    (:mod:`localization.presets`); :meth:`from_config`, :meth:`default` and :meth:`paper` build a preset.

    After each update, :attr:`timings` holds the seconds spent in each stage on that frame.
    """

    def __init__(
        self,
        tree: AirwayTree | None = None,
        *,
        use_switch_verification: bool = True,
        flow: FlowEstimator | None = None,
        detector: Detector | None = None,
        verifier: SwitchVerifier | None = None,
        small_size: int = 64,
        dead_band: float = _SHIPPED.dead_band,
        iou_threshold: float = _SHIPPED.iou_threshold,
        max_lost: int = _SHIPPED.max_lost,
        min_hits: int = _SHIPPED.min_hits,
        split_merges: bool = _SHIPPED.split_merges,
        filter_params: Mapping[str, Any] | None = None,
        association: str = _SHIPPED.association,
        branching_reference: bool = _SHIPPED.branching_reference,
        verifier_params: Mapping[str, Any] | None = None,
        weak_boxes: bool = _SHIPPED.weak_boxes,
        recent_first: bool = _SHIPPED.recent_first,
        motion_compensation: bool = _SHIPPED.motion_compensation,
    ) -> None:
        if verifier is not None and not use_switch_verification:
            raise ValueError("a verifier was passed with use_switch_verification=False")
        if verifier is not None and verifier_params:
            raise ValueError("verifier_params are for the default verifier; pass them to the verifier given")
        if association not in ASSOCIATIONS:
            raise ValueError(f"association must be one of {', '.join(ASSOCIATIONS)}, got {association!r}")
        self.tree = tree if tree is not None else AirwayTree.load()
        self.detector = detector if detector is not None else _SHIPPED.make_detector()
        self.association = association
        self.branching_reference = branching_reference
        if association == "view":
            from localization.view_association import ViewAssociation
            from localization.view_model import ViewModel

            self._associate: Any = ViewAssociation(ViewModel(self.tree))
        else:
            self._associate = associate if association == "orifices" else associate_paper
        self.tracker = IoUTracker(
            iou_threshold=iou_threshold,
            max_lost=max_lost,
            min_hits=min_hits,
            split_merges=split_merges,
            recent_first=recent_first,
        )
        self.weak_boxes = weak_boxes
        self.motion_compensation = motion_compensation
        self.motion = MotionSensor(flow, small_size, dead_band)
        self.filter = TopologicalFilter(self.tree, **dict(filter_params or {}))
        if use_switch_verification and verifier is None:
            from localization.switch import SwitchVerifier

            verifier = SwitchVerifier(**dict(verifier_params or {}))
        self.verifier = verifier
        self.timings: dict[str, float] = {}
        self._shape: tuple[int, int] | None = None

    @classmethod
    def from_config(cls, config: LocalizerConfig, tree: AirwayTree | None = None, **overrides: Any) -> BronchoTop:
        """The localizer of a preset (:class:`~localization.presets.LocalizerConfig`); ``overrides`` are
        :meth:`__init__` arguments that replace the preset's or add to it (``use_switch_verification``,
        ``detector``, ``verifier``, ``flow``, ...). A ``verifier`` given is used as it is: build it with
        the preset's ``verifier_params``."""
        kwargs: dict[str, Any] = {
            "detector": config.make_detector(),
            "dead_band": config.dead_band,
            "iou_threshold": config.iou_threshold,
            "max_lost": config.max_lost,
            "min_hits": config.min_hits,
            "split_merges": config.split_merges,
            "filter_params": dict(config.filter_params),
            "association": config.association,
            "branching_reference": config.branching_reference,
            "verifier_params": dict(config.verifier_params),
            "weak_boxes": config.weak_boxes,
            "recent_first": config.recent_first,
            "motion_compensation": config.motion_compensation,
        }
        overrides = {k: v for k, v in overrides.items() if not (k == "detector" and v is None)}
        if overrides.get("verifier") is not None or not overrides.get("use_switch_verification", True):
            kwargs["verifier_params"] = None
        kwargs.update(overrides)
        return cls(tree, **kwargs)

    @classmethod
    def named(cls, name: str, tree: AirwayTree | None = None, **overrides: Any) -> BronchoTop:
        """The localizer of the preset called ``name`` (``default`` or ``paper``; a one-line ValueError
        listing them otherwise)."""
        return cls.from_config(preset(name), tree, **overrides)

    @classmethod
    def default(cls, tree: AirwayTree | None = None, **overrides: Any) -> BronchoTop:
        """BronchoTop as it ships (the same as ``BronchoTop()``)."""
        return cls.from_config(PRESETS["default"], tree, **overrides)

    @classmethod
    def paper(cls, tree: AirwayTree | None = None, **overrides: Any) -> BronchoTop:
        """BronchoTop as the paper writes it (:mod:`localization.presets`)."""
        return cls.from_config(PRESETS["paper"], tree, **overrides)

    def reset(self) -> None:
        """Start a new stream: no tracks, no previous frame, all mass at the root (TRA)."""
        self.tracker.reset()
        self.filter.reset()
        if hasattr(self._associate, "reset"):  # module B's per-stream state (the carried roll)
            self._associate.reset()
        if self.verifier is not None:
            self.verifier.reset()
        if hasattr(self.detector, "reset"):  # module A's per-stream state (its field of view)
            self.detector.reset()
        self.timings = {}
        self.motion.reset()
        self._shape = None

    @property
    def node(self) -> str:
        """The current location S_t."""
        return self.filter.node

    def update(self, frame: np.ndarray) -> Estimate:
        """Localize one RGB uint8 frame (H x W x 3). Raises ValueError, changing nothing, on a bad frame."""
        t0 = perf_counter()
        gray = to_gray(frame)
        if self._shape is not None and gray.shape != self._shape:
            raise ValueError(
                f"frame size changed from {self._shape[1]}x{self._shape[0]} to {gray.shape[1]}x{gray.shape[0]}"
                " within a stream; call reset() first"
            )
        small = self.motion.shrink(gray)
        t1 = perf_counter()
        image = detector_image(self.detector, frame, gray)
        weak: list[Box] = []
        if self.weak_boxes and isinstance(self.detector, LumenDetector):
            boxes, weak = self.detector.detect_tiered(image)
            anchors = boxes
        else:
            boxes, anchors = self.detector.detect_anchored(image)
        t2 = perf_counter()
        direction, expansion = self.motion.direction(small)
        t3 = perf_counter()
        motion = self.motion.image_motion((gray.shape[1], gray.shape[0])) if self.motion_compensation else None
        tracks = self.tracker.update(boxes, anchors, weak, motion=None if motion is None else motion.move)
        t4 = perf_counter()
        if hasattr(self._associate, "turn"):  # module B carries the roll by the flow's rotation
            self._associate.turn(self.motion.rotation)
        carried = tracks  # the labels the tracks carry from earlier frames: identities, not this frame's reading
        tracks = self.tracker.set_labels(
            self._associate(tracks, self.filter.node, self.tree, (gray.shape[1], gray.shape[0]))
        )
        t5 = perf_counter()
        roll = getattr(self._associate, "roll", 0.0)
        obs = self.filter.observe(tracks, expansion, (gray.shape[1], gray.shape[0]), roll, carried)
        # Module D's forward reference: a frame showing the branching point of the location the labels
        # were given at (two or more active lumens, not all inside one child of it).
        branching = obs.n_active >= 2 and entered_child(self.tree, self.filter.node, obs.active_labels) is None
        if self.verifier is not None and self.verifier.pending:
            updated = (
                self.filter.propose(obs, direction, expansion, prior=self.verifier.held)
                if self.verifier.folds(direction)
                else None
            )
            belief = self.verifier.wait(obs.n_active, updated)
        else:
            belief = self.filter.propose(obs, direction, expansion)
            proposed = self.tree.nodes[int(np.argmax(belief))]
            here = self.filter.node
            if self.verifier is not None and proposed != here:
                forward = self.tree.is_ancestor(here, proposed)
                belief = self.verifier.check(belief, forward, small, obs.n_active)
        if belief is not None:
            self.filter.commit(belief)
        if self.verifier is not None:
            self.verifier.record(small, obs.n_active, branching=branching if self.branching_reference else None)
        t6 = perf_counter()
        self._shape = gray.shape
        self.timings = {
            "preprocess": t1 - t0,
            "detect": t2 - t1,
            "flow": t3 - t2,
            "track": t4 - t3,
            "associate": t5 - t4,
            "filter_verify": t6 - t5,
            "total": t6 - t0,
        }
        return Estimate(
            probabilities=self.filter.belief,
            node=self.filter.node,
            tracks=tracks,
            direction=direction,
            switch_pending=self.verifier is not None and self.verifier.pending,
        )
