"""Evaluate BronchoTop and the baselines on recorded sequences: the paper's Tables II and III, Fig. 5.

    python -m localization.evaluate --data DIR [DIR ...] [--methods BT,BT+D,B1,B2,B3,B4] [--json PATH]
                                    [--plots DIR] [--predictions DIR]

Each DIR is a sequence folder (see :mod:`localization.sequences`) or a folder holding several (searched
recursively). Methods: ``BT`` = BronchoTop without switch verification (A+B+C), ``BT+D`` = full
BronchoTop, ``B1``-``B3`` = the tracking baselines (same A and B, another C), ``B4`` = the CNN + tree
filter baseline (see :mod:`localization.baselines`). BT+D and B4 need trained weights; when the default
weights files are absent they are skipped with a note (weights passed explicitly must exist).

Reported, and how:

* **Localization accuracy** (Table III): the fraction of a sequence's frames whose estimated node equals
  the label; the average is the mean over sequences, as in the paper's per-dataset averages. Every
  method is reset at the start of each sequence and sees its frames in order, online.
* **Latency**: wall time of each ``update`` call, median over all frames (and per sequence). Methods are
  run interleaved frame by frame, so each frame is decoded once and all methods see the same machine
  load.
* **Lumen detection** (Table II), for sequences with ``lumens.json``: module A's detector
  (:class:`~localization.detection.LumenDetector`, or with ``--detector levelset`` the learned
  :class:`~localization.level_sets.LevelSetDetector`, which then also serves BT, BT+D and B1-B3) on
  every frame listed there, against the ground-truth
  boxes. A detection and a ground-truth box match when their IoU exceeds the threshold, one-to-one
  (maximum number of matches, then largest summed IoU, as in the tracker); precision = matches /
  detections and recall = matches / ground-truth boxes, pooled over the frames. Reported at IoU > 0.3,
  the overlap the pipeline itself uses to associate boxes (the tracker's threshold, after Tian et
  al.), and at the stricter detection convention IoU > 0.5. 0.3 is the primary figure: the detector
  boxes the darkest cluster, the deep part of an orifice, while the ground truth boxes the whole region
  deeper than the wall around the camera, so well-placed detections are systematically somewhat smaller.
* **Perfect detection** (``--detector truth``): BT, BT+D and B1-B3 track the sequence's own ground-truth
  boxes (``lumens.json``, which must then list every frame) instead of a detector's, so that what is
  left of their error is modules B-D's (or the ground truth's idea of a lumen). The detection table is
  not reported then (it would compare the ground truth with itself).
* **Plots** (Fig. 5): per sequence, the node over time (frames on the x axis, nodes on the y axis in
  the tree's order, root at the top) for the truth and each method; methods are offset vertically by a
  few hundredths of a row so that coinciding lines stay visible.
* **Predictions**: with ``--predictions DIR``, ``DIR/<sequence folder name>.csv`` (``frame,node``) per
  sequence, for one method: ``--predictions-method``, by default BT+D when it ran, else the first
  method that ran.

Bad input (a missing folder, a sequence without frames, a bad ``labels.csv``, an unknown node name, an
unknown method, missing explicit weights) gives a one-line ``error:`` on stderr and exit status 2.
Every output file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from statistics import median
from time import perf_counter
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from localization.baselines import RULES, tracking_baseline
from localization.detectors import MODULE_A, GroundTruthBoxes, check_truth, make_module_a
from localization.pipeline import BronchoTop
from localization.sequences import Recording, SequenceError, find_sequences, load_recording
from localization.tracking import iou_matrix
from localization.tree import AirwayTree
from localization.types import Box, Detector, Estimate

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METHODS = ("BT", "BT+D", "B1", "B2", "B3", "B4")
PLOT_COLORS = {"BT": "tab:blue", "BT+D": "tab:green", "B1": "tab:orange", "B2": "tab:purple", "B3": "tab:brown",
               "B4": "tab:gray"}
IOU_THRESHOLDS = (0.3, 0.5)
FORMAT = "bronchotop-evaluation-v1"


class Localizer(Protocol):
    """What every evaluated method offers (BronchoTop and the baselines)."""

    def reset(self) -> None: ...

    def update(self, frame: np.ndarray) -> Estimate: ...


class InputError(ValueError):
    """Bad command-line input; reported as one line with exit status 2."""


# ------------------------------------------------------------------------------------------- methods
def parse_methods(text: str) -> list[str]:
    """The comma-separated method names, validated, duplicates dropped, in the order given."""
    names = [m.strip() for m in text.split(",") if m.strip()]
    if not names:
        raise InputError(f"--methods is empty; valid: {','.join(METHODS)}")
    for m in names:
        if m not in METHODS:
            raise InputError(f"unknown method {m!r} in --methods; valid: {','.join(METHODS)}")
    return list(dict.fromkeys(names))


def build_localizers(
    methods: Sequence[str], tree: AirwayTree, siamese_weights: Path | None = None, cnn_weights: Path | None = None,
    detector: Detector | None = None,
) -> tuple[dict[str, Localizer], dict[str, str]]:
    """The localizers of ``methods`` and, for those skipped, why (their default weights are missing).

    ``detector`` is module A's detector for BT, BT+D and B1-B3 (default: the paper's K-means one)."""
    built: dict[str, Localizer] = {}
    skipped: dict[str, str] = {}
    for method in methods:
        if method == "BT":
            built[method] = BronchoTop(tree, use_switch_verification=False, detector=detector)
        elif method == "BT+D":  # torch is imported only for BT+D and B4
            from localization.switch import DEFAULT_WEIGHTS as SIAMESE_DEFAULT
            from localization.switch import SwitchVerifier

            path = _weights_path(siamese_weights, SIAMESE_DEFAULT, method, skipped)
            if path is not None:
                built[method] = BronchoTop(tree, verifier=_load(lambda: SwitchVerifier(path), path), detector=detector)
        elif method in RULES:
            built[method] = tracking_baseline(method, tree, detector=detector)
        else:
            from localization.baselines.keuth import DEFAULT_WEIGHTS as CNN_DEFAULT
            from localization.baselines.keuth import KeuthLocalizer

            path = _weights_path(cnn_weights, CNN_DEFAULT, method, skipped)
            if path is not None:
                built[method] = _load(lambda: KeuthLocalizer(tree, weights=path), path)
    return built, skipped


def _weights_path(given: Path | None, default: Path, method: str, skipped: dict[str, str]) -> Path | None:
    """The weights file to load, or None (and a note) when the default one is absent."""
    if given is not None:
        if not given.is_file():
            raise InputError(f"{method} weights {given}: no such file")
        return given
    if default.is_file():
        return default
    train = "localization.train_siamese" if method == "BT+D" else "localization.train_cnn"
    skipped[method] = f"no weights at {default} (train them with `python -m {train} --data DIR ... --out {default}`)"
    return None


def _load(make: Callable[[], Any], path: Path) -> Any:
    try:
        return make()
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


# ----------------------------------------------------------------------------------------- detection
def count_matches(detections: Sequence[Box], truth: Sequence[Box], threshold: float) -> int:
    """One-to-one matches with IoU above ``threshold``: as many as possible, then the largest IoU sum."""
    overlap = iou_matrix(list(detections), list(truth))
    if overlap.size == 0:
        return 0
    gain = np.where(overlap > threshold, 1.0 + overlap, 0.0)
    rows, cols = linear_sum_assignment(gain, maximize=True)
    return int(np.count_nonzero(gain[rows, cols] > 0.0))


@dataclass
class DetectionCounts:
    """Pooled detection counts of some frames; ``matched`` per IoU threshold."""

    frames: int = 0
    ground_truth: int = 0
    detections: int = 0
    matched: dict[float, int] = field(default_factory=lambda: dict.fromkeys(IOU_THRESHOLDS, 0))
    seconds: list[float] = field(default_factory=list)

    def add(self, detections: Sequence[Box], truth: Sequence[Box], seconds: float) -> None:
        self.frames += 1
        self.ground_truth += len(truth)
        self.detections += len(detections)
        for t in IOU_THRESHOLDS:
            self.matched[t] += count_matches(detections, truth, t)
        self.seconds.append(seconds)

    def merge(self, other: DetectionCounts) -> None:
        self.frames += other.frames
        self.ground_truth += other.ground_truth
        self.detections += other.detections
        for t in IOU_THRESHOLDS:
            self.matched[t] += other.matched[t]
        self.seconds.extend(other.seconds)

    def to_json(self) -> dict[str, Any]:
        def ratio(a: int, b: int) -> float | None:
            return a / b if b else None

        return {
            "frames": self.frames,
            "ground_truth": self.ground_truth,
            "detections": self.detections,
            "latency_ms": _median_ms(self.seconds),
            "iou": {
                str(t): {"matched": m, "precision": ratio(m, self.detections), "recall": ratio(m, self.ground_truth)}
                for t, m in self.matched.items()
            },
        }


# ---------------------------------------------------------------------------------------- evaluation
@dataclass
class SequenceResult:
    """Everything measured on one sequence."""

    recording: Recording
    predictions: dict[str, list[str]]
    seconds: dict[str, list[float]]
    detection: DetectionCounts | None

    def accuracy(self, method: str) -> float:
        truth = self.recording.labels
        return sum(p == t for p, t in zip(self.predictions[method], truth)) / len(truth)


def evaluate_recording(
    rec: Recording, localizers: dict[str, Localizer], detector: Detector | None,
    progress: Callable[[], None] | None = None, truth: GroundTruthBoxes | None = None,
) -> SequenceResult:
    """Run every localizer over ``rec`` (reset first) and the detector over its annotated frames;
    ``truth``, when the localizers track the ground truth, is shown each frame's boxes first."""
    if truth is not None:
        check_truth(str(rec.path), rec.lumens, rec.frame_indices)
    for loc in localizers.values():
        loc.reset()
    predictions: dict[str, list[str]] = {m: [] for m in localizers}
    seconds: dict[str, list[float]] = {m: [] for m in localizers}
    detection = DetectionCounts() if detector is not None and rec.lumens is not None else None
    for index, frame in zip(rec.frame_indices, rec.frames()):
        if truth is not None and rec.lumens is not None:
            truth.show(rec.lumens[index])
        for method, loc in localizers.items():
            t0 = perf_counter()
            estimate = loc.update(frame)
            seconds[method].append(perf_counter() - t0)
            predictions[method].append(estimate.node)
        if detection is not None and rec.lumens is not None and index in rec.lumens:
            t0 = perf_counter()
            boxes = detector(frame)
            detection.add(boxes, rec.lumens[index], perf_counter() - t0)
        if progress is not None:
            progress()
    return SequenceResult(rec, predictions, seconds, detection)


def _median_ms(seconds: Sequence[float]) -> float | None:
    return 1e3 * median(seconds) if seconds else None


def summarize(results: Sequence[SequenceResult], methods: Sequence[str], skipped: dict[str, str],
              predictions_method: str | None) -> dict[str, Any]:
    """The JSON report (see the module docstring of this file and the --help epilog for the schema)."""
    pooled = DetectionCounts()
    sequences = []
    for r in results:
        if r.detection is not None:
            pooled.merge(r.detection)
        sequences.append({
            "name": r.recording.name,
            "path": str(r.recording.path),
            "frames": len(r.recording),
            "meta": r.recording.meta,
            "accuracy": {m: r.accuracy(m) for m in methods},
            "latency_ms": {m: _median_ms(r.seconds[m]) for m in methods},
            "detection": None if r.detection is None else r.detection.to_json(),
        })
    return {
        "format": FORMAT,
        "methods": list(methods),
        "skipped": dict(skipped),
        "sequences": sequences,
        "average_accuracy": {m: float(np.mean([s["accuracy"][m] for s in sequences])) for m in methods},
        "latency_ms": {
            m: {"median": _median_ms([t for r in results for t in r.seconds[m]]),
                "frames": sum(len(r.seconds[m]) for r in results)}
            for m in methods
        },
        "detection": pooled.to_json() if pooled.frames else None,
        "detection_iou_thresholds": list(IOU_THRESHOLDS),
        "predictions_method": predictions_method,
    }


def format_tables(report: dict[str, Any]) -> str:
    """Tables III (accuracy and latency per method) and II (detection) as plain text."""
    methods = report["methods"]
    seqs = report["sequences"]
    width = max([len("Median latency (ms/frame)"), *(len(s["name"]) for s in seqs)])
    out = io.StringIO()
    out.write("Topological localization accuracy (%), Table III style\n")
    out.write(f"{'Sequence':<{width}}" + "".join(f"{m:>8}" for m in methods) + "\n")
    for s in seqs:
        out.write(f"{s['name']:<{width}}" + "".join(f"{100 * s['accuracy'][m]:8.2f}" for m in methods) + "\n")
    label = f"Average ({len(seqs)} sequences)"
    out.write(f"{label:<{width}}" + "".join(f"{100 * report['average_accuracy'][m]:8.2f}" for m in methods) + "\n")
    out.write(f"{'Median latency (ms/frame)':<{width}}"
              + "".join(f"{report['latency_ms'][m]['median']:8.2f}" for m in methods) + "\n")
    for method, why in report["skipped"].items():
        out.write(f"note: {method} skipped: {why}\n")
    training = [s["name"] for s in seqs if (s["meta"] or {}).get("split") == "train"]
    if training:
        out.write(f"note: {len(training)} of the sequences are from the training split (meta.json): {', '.join(training)}\n")

    def pct(v: float | None) -> str:
        return f"{'-':>8}" if v is None else f"{100 * v:8.1f}"

    thresholds = report["detection_iou_thresholds"]
    out.write("\nLumen detection, module A (Table II style): precision / recall (%) at IoU above each threshold\n")
    if report.get("detector") == "truth":
        out.write("not evaluated: with --detector truth the localizers track the ground-truth boxes themselves\n")
        return out.getvalue()
    head = "".join(f"{'P@' + str(t):>8}{'R@' + str(t):>8}" for t in thresholds)
    out.write(f"{'Sequence':<{width}}{'frames':>8}{'truth':>8}{'found':>8}{head}{'ms':>8}\n")
    rows = [(s["name"], s["detection"]) for s in seqs] + [("All (pooled)", report["detection"])]
    for name, d in rows:
        if d is None:
            out.write(f"{name:<{width}}  no lumens.json: not evaluated\n")
            continue
        cells = "".join(pct(d["iou"][str(t)]["precision"]) + pct(d["iou"][str(t)]["recall"]) for t in thresholds)
        ms = f"{d['latency_ms']:8.2f}" if d["latency_ms"] is not None else f"{'-':>8}"
        out.write(f"{name:<{width}}{d['frames']:>8}{d['ground_truth']:>8}{d['detections']:>8}{cells}{ms}\n")
    return out.getvalue()


# ------------------------------------------------------------------------------------------- outputs
def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write`` on a temporary file next to ``path``, then rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_predictions(path: Path, result: SequenceResult, method: str) -> None:
    """``frame,node`` for every frame of the sequence, as estimated by ``method``."""
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "node"])
            w.writerows(zip(result.recording.frame_indices, result.predictions[method]))

    atomic_write(path, write)


def node_plot(result: SequenceResult, methods: Sequence[str], tree: AirwayTree) -> Figure:
    """Fig. 5-style figure: node over time for the truth and each method (root at the top)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    row = {n: i for i, n in enumerate(tree.nodes)}
    x = np.asarray(result.recording.frame_indices)
    fig = Figure(figsize=(10, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.step(x, [row[n] for n in result.recording.labels], where="post", color="red", linewidth=3, alpha=0.6,
            label="truth")
    for k, m in enumerate(methods):
        offset = 0.06 * (k - (len(methods) - 1) / 2)
        ax.step(x, [row[n] + offset for n in result.predictions[m]], where="post", color=PLOT_COLORS[m],
                linewidth=1.3, label=f"{m} ({100 * result.accuracy(m):.1f}%)")
    ax.set_yticks(range(len(tree.nodes)), tree.nodes)
    ax.set_ylim(len(tree.nodes) - 0.5, -0.5)
    ax.set_xlabel("frame")
    ax.set_ylabel("node")
    ax.set_title(result.recording.name)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def plot_sequence(path: Path, result: SequenceResult, methods: Sequence[str], tree: AirwayTree) -> None:
    """Save :func:`node_plot` as a PNG."""
    fig = node_plot(result, methods, tree)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Torch's intra-op thread count set to ``n`` inside the block (unchanged when None or torch unused)."""
    if n is None or "torch" not in sys.modules:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


# ---------------------------------------------------------------------------------------------- main
EPILOG = """\
JSON report (--json): {"format": "bronchotop-evaluation-v1", "methods": [run methods],
"skipped": {method: reason}, "sequences": [{"name", "path", "frames", "meta": meta.json or null,
"accuracy": {method: fraction}, "latency_ms": {method: median ms}, "detection": null or DET}],
"average_accuracy": {method: mean over sequences}, "latency_ms": {method: {"median": ms, "frames": n}},
"detection": pooled DET or null, "detection_iou_thresholds": [0.3, 0.5], "predictions_method": method or null,
"detector": "kmeans", "levelset", "refit" or "truth"}
with DET = {"frames", "ground_truth", "detections", "latency_ms", "iou": {"0.3": {"matched", "precision",
"recall"}, "0.5": {...}}} (precision/recall null when undefined). Exit status 2 on bad input."""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m localization.evaluate",
        description="Run BronchoTop (BT, BT+D) and the baselines (B1-B4) over recorded sequences; print and save "
        "localization accuracy (Table III), lumen detection precision/recall (Table II), per-frame latency, "
        "node-over-time plots (Fig. 5) and predictions.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR",
                        help="sequence folders, or folders holding them (searched recursively)")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {','.join(METHODS)}")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write DIR/<sequence>.png, node over time")
    parser.add_argument("--predictions", type=Path, metavar="DIR", help="write DIR/<sequence>.csv (frame,node)")
    parser.add_argument("--predictions-method", metavar="M",
                        help="method whose predictions --predictions writes (default: BT+D if run, else the first)")
    parser.add_argument("--siamese-weights", type=Path, metavar="PT", help="BT+D weights (default localization/weights/siamese.pt)")
    parser.add_argument("--cnn-weights", type=Path, metavar="PT", help="B4 weights (default localization/weights/cnn.pt)")
    parser.add_argument("--detector", choices=MODULE_A, default="kmeans",
                        help="module A's detector for BT, BT+D, B1-B3 and the detection table: kmeans (default, the "
                        "paper's darkest K-means cluster), levelset (learned level-set components), refit (the "
                        "K-means lumens boxed by their best level-set component; both localization.level_sets), or "
                        "truth (no detector: the localizers track each frame's ground-truth boxes from lumens.json, "
                        "to see their accuracy with perfect detection; no detection table)")
    parser.add_argument("--detector-weights", type=Path, metavar="NPZ",
                        help="lumen scorer for --detector levelset or refit (default localization/weights/lumen_scorer.npz)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for BT+D and B4 (default 1)")
    args = parser.parse_args(argv)

    from tqdm import tqdm

    tree = AirwayTree.load()
    try:
        methods = parse_methods(args.methods)
        if args.predictions_method is not None and args.predictions_method not in methods:
            raise InputError(f"--predictions-method {args.predictions_method!r} is not among --methods {','.join(methods)}")
        if args.threads < 1:
            raise InputError("--threads must be at least 1")
        recordings = [load_recording(d, tree) for d in find_sequences(args.data)]
        names: dict[str, Path] = {}
        for rec in recordings:
            if rec.name in names and (args.plots or args.predictions):
                raise InputError(f"two sequences named {rec.name} ({names[rec.name]}, {rec.path}): output files would clash")
            names[rec.name] = rec.path
        try:
            detector = make_module_a(args.detector, args.detector_weights)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        truth = detector if isinstance(detector, GroundTruthBoxes) else None
        if truth is not None:
            for rec in recordings:
                check_truth(str(rec.path), rec.lumens, rec.frame_indices)
        localizers, skipped = build_localizers(methods, tree, args.siamese_weights, args.cnn_weights, detector)
        if not localizers:
            raise InputError("no method can run: " + "; ".join(f"{m} {why}" for m, why in skipped.items()))
        run = list(localizers)
        target = args.predictions_method or ("BT+D" if "BT+D" in run else run[0])
        if args.predictions is not None and target not in run:
            raise InputError(f"--predictions-method {target} was skipped: {skipped[target]}")
        if truth is not None or not any(r.lumens is not None for r in recordings):
            detector = None
        results = []
        with torch_threads(args.threads), tqdm(total=sum(len(r) for r in recordings), unit="frame",
                                               file=sys.stderr, dynamic_ncols=True) as bar:
            for rec in recordings:
                bar.set_description(rec.name)
                try:
                    results.append(evaluate_recording(rec, localizers, detector, progress=bar.update, truth=truth))
                except SequenceError:
                    raise
                except ValueError as exc:  # a frame the localizers refuse (e.g. its size changed)
                    raise InputError(f"{rec.path}: {exc}") from None
    except ValueError as exc:  # InputError, SequenceError
        print(f"error: {exc}", file=sys.stderr)
        return 2

    report = summarize(results, run, skipped, target if args.predictions is not None else None)
    report["detector"] = args.detector
    print(format_tables(report), end="")
    if args.json is not None:
        atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n"))
    for r in results:
        if args.predictions is not None:
            write_predictions(args.predictions / f"{r.recording.name}.csv", r, target)
        if args.plots is not None:
            plot_sequence(args.plots / f"{r.recording.name}.png", r, run, tree)
    written = [str(p) for p in (args.json, args.plots, args.predictions) if p is not None]
    if written:
        print(f"wrote {', '.join(written)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
