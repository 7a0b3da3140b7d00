"""Choose BronchoTop's parameters on training sequences, reproducibly: small grid searches that print accuracy.

    python -m localization.tuning --data data/sim/train [--stage detection|localizer|switch|all]
                                  [--detector kmeans|levelset|refit|truth]

Only training and validation sequences may be given (the point is to never choose a parameter by test
accuracy); the command refuses folders whose ``meta.json`` anatomy lies in the test split of
``assets/datasets/splits.yaml`` or whose ``meta.json`` says ``"split": "test"`` (:mod:`bronchosim.splits`),
unless ``--allow-test``. Stages:

* ``detection``: module A's detector (:class:`~localization.detection.LumenDetector`) against the
  ground-truth boxes of ``lumens.json``, precision and recall at IoU > 0.3 (one-to-one matching, as in
  :mod:`localization.evaluate`), over a grid of the detector's shape and merge parameters.
* ``localizer``: BronchoTop without switch verification (A+B+C), mean per-sequence accuracy over a
  grid of track confirmation, filter time constants and the flow dead band. The detector's boxes and
  the optical flow of every frame are computed once and replayed (:class:`Replay`), so a grid point
  costs only tracking, association and filtering.
* ``switch``: full BronchoTop (A+B+C+D) with the trained siamese network, over the verifier's hold
  length ``n_f`` and its threshold (the checkpoint's, chosen on held-out pairs, and a few around it).

``--detector`` gives the localizer and switch stages another module A (:mod:`localization.detectors`;
``truth``: each frame's ground-truth boxes, to see which constants suit perfect detection); the K-means
candidates of the localizer stage and the detection stage, which tunes the K-means detector, are then
left out. Every stage prints one line per grid point and the best one; the shipped values are the defaults
of the classes (and the pipeline's presets). Ties are broken towards the earlier grid point, which lists the
simpler or paper-like value first. The detection and localizer stages take about 6 minutes on one core on
the two training sequences of ``data/sim/train``.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np

from bronchosim.splits import check_training_sequence
from localization.detection import LumenDetector
from localization.detectors import MODULE_A, GroundTruthBoxes, check_truth, make_module_a
from localization.scoring import count_matches
from localization.sequences import find_sequences, load_recording
from localization.tree import AirwayTree
from localization.types import Box, Detector


@dataclass
class LoadedSequence:
    """A recorded sequence decoded into memory: RGB frames, true nodes, ground-truth lumen boxes."""

    name: str
    frames: list[np.ndarray]
    labels: tuple[str, ...]
    lumens: dict[int, tuple[Box, ...]] | None
    indices: tuple[int, ...]
    meta: dict[str, Any] | None = None


def load_sequences(
    paths: Iterable[str | Path], tree: AirwayTree | None = None, *, allow_test: bool = False
) -> list[LoadedSequence]:
    """Every sequence folder given or found below ``paths``, decoded. A test sequence (its anatomy in the test
    split, :func:`bronchosim.splits.check_training_sequence`) raises, before any is decoded, unless allowed."""
    tree = tree if tree is not None else AirwayTree.load()
    recordings = [load_recording(folder, tree) for folder in find_sequences(paths)]
    if not allow_test:
        for rec in recordings:
            check_training_sequence(rec.path, rec.meta)
    out = []
    for rec in recordings:
        out.append(LoadedSequence(rec.name, list(rec.frames()), rec.labels, rec.lumens, rec.frame_indices, rec.meta))
    if not out:
        raise ValueError("no sequence folders found")
    return out


def run_sequence(localizer: Any, seq: LoadedSequence) -> tuple[list[str], list[float]]:
    """Reset, then update on every frame in order: the estimated nodes and the seconds per update."""
    localizer.reset()
    nodes, seconds = [], []
    for frame in seq.frames:
        t0 = perf_counter()
        nodes.append(localizer.update(frame).node)
        seconds.append(perf_counter() - t0)
    return nodes, seconds


def accuracy(predicted: Sequence[str], truth: Sequence[str]) -> float:
    return sum(p == t for p, t in zip(predicted, truth)) / len(truth)


def detection_scores(
    detector: LumenDetector, seqs: Sequence[LoadedSequence], threshold: float = 0.3
) -> tuple[float, float]:
    """Pooled (precision, recall) of ``detector`` against the ground-truth boxes at IoU > ``threshold``."""
    detections = truth = matched = 0
    for seq in seqs:
        if seq.lumens is None:
            continue
        for index, frame in zip(seq.indices, seq.frames):
            if index not in seq.lumens:
                continue
            boxes = detector(frame)
            detections += len(boxes)
            truth += len(seq.lumens[index])
            matched += count_matches(boxes, seq.lumens[index], threshold)
    return (matched / detections if detections else 0.0, matched / truth if truth else 0.0)


@dataclass
class Replay:
    """Per-frame detector boxes and optical flow computed once, handed back in order.

    :meth:`detector` and :meth:`flow` give objects that stand in for the pipeline's detector and flow
    estimator; :meth:`start` rewinds both to the first frame of a sequence (call it before each run,
    after the localizer's reset). Used only to make grid searches fast: replayed and live runs give
    identical estimates (the replayed values are the live ones).
    """

    boxes: dict[str, list[tuple[list[Box], list[Box]]]] = field(default_factory=dict)  # (boxes, anchors) per frame
    flows: dict[str, list[np.ndarray]] = field(default_factory=dict)
    _name: str = ""
    _i: int = 0
    _j: int = 0

    @classmethod
    def record(cls, seqs: Sequence[LoadedSequence], detector: Detector | None = None, small_size: int = 64) -> Replay:
        """Boxes of ``detector`` (default the K-means one; a :class:`GroundTruthBoxes` is shown each
        frame's ground-truth boxes) and the flow, for every frame of ``seqs``."""
        import cv2

        from localization.detection import detector_image, to_gray
        from localization.flow import DISFlow

        detector = detector if detector is not None else LumenDetector()
        truth = isinstance(detector, GroundTruthBoxes)
        replay = cls()
        for seq in seqs:
            if truth:
                check_truth(seq.name, seq.lumens, seq.indices)
            if hasattr(detector, "reset"):  # each sequence is its own stream, as after the pipeline's reset
                detector.reset()
            dis = DISFlow()
            prev = None
            replay.boxes[seq.name], replay.flows[seq.name] = [], []
            for index, frame in zip(seq.indices, seq.frames):
                gray = to_gray(frame)
                if truth and seq.lumens is not None:
                    detector.show(seq.lumens[index])
                small = cv2.resize(gray, (small_size, small_size), interpolation=cv2.INTER_AREA)
                replay.boxes[seq.name].append(detector.detect_anchored(detector_image(detector, frame, gray)))
                if prev is not None:
                    replay.flows[seq.name].append(dis(prev, small))
                prev = small
        return replay

    def start(self, name: str) -> None:
        self._name, self._i, self._j = name, 0, 0

    def detector(self) -> Any:
        replay = self

        class _Detector:
            def detect_anchored(self, gray: np.ndarray) -> tuple[list[Box], list[Box]]:
                boxes = replay.boxes[replay._name][replay._i]
                replay._i += 1
                return boxes

        return _Detector()

    def flow(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        replay = self

        def _flow(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
            f = replay.flows[replay._name][replay._j]
            replay._j += 1
            return f

        return _flow


def replay_accuracies(make: Callable[..., Any], replay: Replay, seqs: Sequence[LoadedSequence]) -> list[float]:
    """Per-sequence accuracy of ``make(detector=..., flow=...)`` run on replayed boxes and flow."""
    loc = make(detector=replay.detector(), flow=replay.flow())
    out = []
    for seq in seqs:
        loc.reset()
        replay.start(seq.name)
        nodes = [loc.update(frame).node for frame in seq.frames]
        out.append(accuracy(nodes, seq.labels))
    return out


# ------------------------------------------------------------------------------------------- grids
DETECTION_GRID: dict[str, Sequence[Any]] = {
    "min_area_fraction": (0.002, 0.004, 0.006),
    "min_fill": (0.0, 0.4, 0.5),
    "max_aspect": (1e9, 3.0, 2.0),
    "merge_fraction": (0.0, 0.25, 0.5),
    "core_boxes": (True,),
}
"""The detector grid (``core_boxes=False``, whole-component boxes, was 2 to 6 points of recall worse
at every other setting when this was chosen, so it is left out to keep the run short)."""

DETECTOR_CANDIDATES: tuple[dict[str, Any], ...] = (
    {},
    {"merge_fraction": 0.5},
    {"max_aspect": 2.0},
    {"min_fill": 0.5},
    {"min_area_fraction": 0.002},
    {"min_area_fraction": 0.006, "merge_fraction": 0.5},
)
"""Detectors (changes from the defaults) the localizer stage runs with: the defaults and the best
points of the detection grid. The best detection score is not the best localizer: merging more
(``merge_fraction=0.5``) gains 2 points of precision and merges the two lumens of the right main
bronchus' branching point into one."""

LOCALIZER_GRID: dict[str, Sequence[Any]] = {
    "min_hits": (1, 3, 5),
    "p_forward": (0.1, 0.02, 0.005, 0.002),
    "miss_strong": (0.2, 0.5, 0.8, 0.9),
    "miss_weak": (0.5, 0.9, 0.95),
    "grandchild_strong": (False, True),
}
"""BT (A+B+C) grid; run once with every :data:`DETECTOR_CANDIDATES` detector at the default filter, and
in full with the default detector. ``p_forward=0.1, miss_strong=0.2, miss_weak=0.5, min_hits=1,
grandchild_strong=False`` is the localizer as first written against synthetic frames.

Two rules pick the point, both for the same reason (two training sequences are few):

* **Calibrated delay.** The filter's delay for the paper's entry (a labelled lumen left alone in view,
  its sibling lost for ``M_track`` frames, then gone; :func:`entry_lag`) must lie within the delays the
  training labels show between the sibling lumen leaving the view and the label changing
  (:func:`label_lags`: 15 to 26 frames here). Slower filters scored as well on the training sequences
  only by making their wrong moves later (``p_forward=0.002`` entered LMB 36 frames after the label
  did, and the wrong branch after a detour 31 frames later).
* **Neighbourhood.** Among those, the point maximising the mean accuracy of itself and its grid
  neighbours (one step away in one parameter), not its own: the single best point can sit on a cliff
  edge (``min_hits=1`` was 0.7 points better than 3 at ``miss_strong=0.8`` and 7 points worse at 0.5).
"""

SWITCH_GRID: dict[str, Sequence[Any]] = {
    "n_f": (5, 10, 15),
    "threshold": (None, 0.5),
    "recount": ("count", "class"),
}
"""BT+D grid over the verifier; ``threshold=None`` is the checkpoint's (chosen on held-out pairs by
:mod:`localization.train_siamese`), ``n_f=10, recount="count"`` the paper's. The point is chosen by the
neighbourhood rule of :data:`LOCALIZER_GRID`."""


def grid_points(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    keys = list(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]


def tune_detection(
    seqs: Sequence[LoadedSequence],
    grid: Mapping[str, Sequence[Any]] = DETECTION_GRID,
    out: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Grid over detector parameters; the best point maximises min(precision, recall)."""
    best: tuple[float, dict[str, Any]] | None = None
    for point in grid_points(grid):
        p, r = detection_scores(LumenDetector(**point), seqs)
        out(f"detection {point}  precision {p:.3f}  recall {r:.3f}")
        if best is None or min(p, r) > best[0]:
            best = (min(p, r), point)
    assert best is not None
    out(f"best detection: {best[1]}  min(P, R) {best[0]:.3f}")
    return best[1]


def _make_bt(point: Mapping[str, Any], **kwargs: Any) -> Any:
    from localization.pipeline import BronchoTop

    filter_keys = {
        "p_forward",
        "p_backward",
        "miss_strong",
        "miss_weak",
        "miss_backward",
        "rise_window",
        "grandchild_strong",
    }
    fp = {k: v for k, v in point.items() if k in filter_keys}
    rest = {k: v for k, v in point.items() if k not in filter_keys}
    return BronchoTop(filter_params=fp, **rest, **kwargs)


def _summary(seqs: Sequence[LoadedSequence], accs: Sequence[float]) -> str:
    return "  ".join(f"{s.name} {a:.3f}" for s, a in zip(seqs, accs)) + f"  mean {float(np.mean(accs)):.3f}"


def tune_localizer(
    seqs: Sequence[LoadedSequence],
    grid: Mapping[str, Sequence[Any]] = LOCALIZER_GRID,
    detectors: Sequence[Mapping[str, Any]] = DETECTOR_CANDIDATES,
    out: Callable[[str], None] = print,
    detector: Detector | None = None,
) -> dict[str, Any]:
    """BT (A+B+C) mean accuracy: each candidate K-means detector at the default filter, then the grid
    with the default detector, on replayed detections and flow. Returns the best grid point. With
    ``detector``, the grid alone, on that detector's boxes."""
    for det in detectors if detector is None else ():
        replay = Replay.record(seqs, LumenDetector(**det))
        accs = replay_accuracies(lambda **kw: _make_bt({}, use_switch_verification=False, **kw), replay, seqs)
        out(f"localizer detector {dict(det)}  " + _summary(seqs, accs))
    lags = label_lags(seqs)
    low, high = (min(lags), max(lags)) if lags else (0, 10**9)
    out(f"label delays after the sibling lumen left the view: {lags} frames")
    replay = Replay.record(seqs, detector)
    points = grid_points(grid)
    means: dict[tuple[Any, ...], float] = {}
    allowed = []
    for point in points:
        accs = replay_accuracies(
            lambda point=point, **kw: _make_bt(point, use_switch_verification=False, **kw), replay, seqs
        )
        lag = entry_lag(point)
        out(f"localizer {point}  " + _summary(seqs, accs) + f"  entry delay {lag}")
        means[tuple(point.values())] = float(np.mean(accs))
        if low <= lag <= high:
            allowed.append(point)
    candidates = allowed or points
    best = max(candidates, key=lambda p: (round(neighbourhood_mean(p, grid, means), 9), -points.index(p)))
    out(
        f"best localizer: {best}  mean accuracy {means[tuple(best.values())]:.3f}, with its neighbours "
        f"{neighbourhood_mean(best, grid, means):.3f}, entry delay {entry_lag(best)} (allowed {low}-{high})"
    )
    return best


def label_lags(seqs: Sequence[LoadedSequence], longest: int = 40) -> list[int]:
    """Frames between the last ground-truth frame with two or more lumens and the label moving into a
    child, for the label changes that follow such a frame within ``longest`` frames (deeper entries,
    where the ground truth never goes back to one lumen, and entries seen from one lumen only, are
    left out)."""
    tree = AirwayTree.load()
    lags = []
    for seq in seqs:
        if seq.lumens is None:
            continue
        counts = [len(seq.lumens.get(i, ())) for i in seq.indices]
        for t in range(1, len(seq.labels)):
            before, after = seq.labels[t - 1], seq.labels[t]
            if after not in tree.children(before):
                continue
            last = next((k for k in range(t - 1, -1, -1) if counts[k] >= 2), None)
            if last is not None and 1 < t - last <= longest:
                lags.append(t - last)
    return sorted(lags)


def entry_lag(point: Mapping[str, Any], max_lost: int = 5) -> int:
    """Frames the filter of ``point`` takes to enter LMB from a long stay at the carina (LMB and RMB in
    view) once RMB is lost for ``max_lost`` frames and then gone, advancing (1000 if it never does)."""
    from localization.bayes import Observation, TopologicalFilter
    from localization.types import Direction

    keys = {"p_forward", "p_backward", "miss_strong", "miss_weak", "miss_backward", "rise_window", "grandchild_strong"}
    f = TopologicalFilter(AirwayTree.load(), **{k: v for k, v in point.items() if k in keys})
    both = Observation(n_active=2, n_lost=0, active_labels=("LMB", "RMB"), rise_age=None)
    for _ in range(200):
        f.commit(f.propose(both, Direction.FORWARD))
    for k in range(1000):
        alone = Observation(n_active=1, n_lost=int(k < max_lost), active_labels=("LMB",), rise_age=None)
        f.commit(f.propose(alone, Direction.FORWARD))
        if f.node == "LMB":
            return k + 1
    return 1000


def neighbourhood_mean(
    point: Mapping[str, Any], grid: Mapping[str, Sequence[Any]], means: Mapping[tuple[Any, ...], float]
) -> float:
    """Mean of ``means`` over ``point`` and the grid points one step away from it in one parameter."""
    keys = list(grid)
    values = [point[k] for k in keys]
    scores = [means[tuple(values)]]
    for i, key in enumerate(keys):
        j = list(grid[key]).index(values[i])
        for step in (-1, 1):
            if 0 <= j + step < len(grid[key]):
                other = list(values)
                other[i] = grid[key][j + step]
                scores.append(means[tuple(other)])
    return float(np.mean(scores))


def tune_switch(
    seqs: Sequence[LoadedSequence],
    weights: str | Path | None = None,
    grid: Mapping[str, Sequence[Any]] = SWITCH_GRID,
    out: Callable[[str], None] = print,
    detector: Detector | None = None,
) -> dict[str, Any]:
    """BT+D mean accuracy over the verifier's parameters (default BT parameters); also prints BT.
    ``detector``: module A (default the K-means one)."""
    from localization.switch import DEFAULT_WEIGHTS, SwitchVerifier

    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    replay = Replay.record(seqs, detector)
    accs = replay_accuracies(lambda **kw: _make_bt({}, use_switch_verification=False, **kw), replay, seqs)
    out("switch BT (no D)  " + _summary(seqs, accs))
    points = grid_points(grid)
    means: dict[tuple[Any, ...], float] = {}
    for point in points:
        kwargs = {k: v for k, v in point.items() if v is not None}
        accs = replay_accuracies(
            lambda kwargs=kwargs, **kw: _make_bt({}, verifier=SwitchVerifier(path, **kwargs), **kw), replay, seqs
        )
        out(f"switch {point}  " + _summary(seqs, accs))
        means[tuple(point.values())] = float(np.mean(accs))
    best = max(points, key=lambda p: (round(neighbourhood_mean(p, grid, means), 9), -points.index(p)))
    out(
        f"best switch: {best}  mean accuracy {means[tuple(best.values())]:.3f}, with its neighbours "
        f"{neighbourhood_mean(best, grid, means):.3f}"
    )
    return best


def main(argv: Sequence[str] | None = None) -> int:
    from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser

    parser = ArgumentParser(
        prog="python -m localization.tuning", description=__doc__.split("\n")[0], epilog=EXIT_CODES_HELP
    )
    parser.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DIR",
        help="training or validation sequence folders (test-split anatomies, assets/datasets/splits.yaml, are "
        "refused unless --allow-test)",
    )
    parser.add_argument(
        "--allow-test",
        action="store_true",
        help="accept test-split sequences too (then the constants chosen are no longer chosen without "
        "looking at the test set)",
    )
    parser.add_argument("--stage", choices=("detection", "localizer", "switch", "all"), default="all")
    parser.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="siamese checkpoint for the switch stage (default localization/weights/siamese.pt)",
    )
    parser.add_argument(
        "--detector",
        choices=MODULE_A,
        default="kmeans",
        help="module A for the localizer and switch stages: kmeans (default), levelset, refit, or "
        "truth (each frame's ground-truth boxes from lumens.json); the detection stage always "
        "tunes the K-means detector and runs only with kmeans",
    )
    args = parser.parse_args(argv)
    try:
        seqs = load_sequences(args.data, allow_test=args.allow_test)
        detector: Detector | None = None
        if args.detector != "kmeans":
            if args.stage in ("detection", "all"):
                raise ValueError(
                    f"--detector {args.detector} is for --stage localizer or switch (the detection "
                    "stage tunes the K-means detector)"
                )
            detector = make_module_a(args.detector)
            if isinstance(detector, GroundTruthBoxes):
                for seq in seqs:
                    check_truth(seq.name, seq.lumens, seq.indices)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(seqs)} sequences, {sum(len(s.frames) for s in seqs)} frames", flush=True)

    def out(line: str) -> None:
        print(line, flush=True)

    if args.stage in ("detection", "all"):
        tune_detection(seqs, out=out)
    if args.stage in ("localizer", "all"):
        tune_localizer(seqs, out=out, detector=detector)
    if args.stage in ("switch", "all"):
        tune_switch(seqs, args.weights, out=out, detector=detector)
    return 0


if __name__ == "__main__":
    from bronchosim.cli import entry

    entry(main, "python -m localization.tuning")
