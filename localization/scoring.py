"""Scoring localizers on recorded sequences: what ``python -m localization.evaluate`` and the parameter
sweep (:mod:`envs.sweep`) measure, as a library.

:func:`build_localizers` makes the methods by name (``BT`` = BronchoTop without switch verification
(A+B+C), ``BT+D`` = full BronchoTop, ``B1``-``B3`` = the tracking baselines, ``B4`` = the CNN + tree
filter baseline; BT+D and B4 are skipped with a note when their default weights are absent);
:func:`evaluate_recording` runs them over one recording, interleaved frame by frame, and module A's
detector over its annotated frames; :func:`summarize` and :func:`format_tables` make the report
(accuracy per sequence and on average, median latency, detection precision and recall pooled over
frames); :func:`node_plot` is the node-over-time figure. The measures themselves are described in
:mod:`localization.evaluate`, the command line.
"""

from __future__ import annotations

import csv
import io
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

from bronchosim.cli import InputError
from bronchosim.outputs import atomic_write
from bronchosim.splits import SPLITS, sequence_split
from localization.baselines import RULES, tracking_baseline
from localization.detectors import GroundTruthBoxes, check_truth
from localization.pipeline import BronchoTop
from localization.presets import preset
from localization.sequences import Recording
from localization.tracking import iou_matrix
from localization.tree import AirwayTree
from localization.types import Box, Detector, Estimate

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METHODS = ("BT", "BT+D", "B1", "B2", "B3", "B4")
PLOT_COLORS = {
    "BT": "tab:blue",
    "BT+D": "tab:green",
    "B1": "tab:orange",
    "B2": "tab:purple",
    "B3": "tab:brown",
    "B4": "tab:gray",
}
IOU_THRESHOLDS = (0.3, 0.5)
FORMAT = "bronchotop-evaluation-v1"
UNASSIGNED = "unassigned"  # the split of a sequence whose anatomy is in no split and whose meta.json names none


class Localizer(Protocol):
    """What every evaluated method offers (BronchoTop and the baselines)."""

    def reset(self) -> None: ...

    def update(self, frame: np.ndarray) -> Estimate: ...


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
    methods: Sequence[str],
    tree: AirwayTree,
    siamese_weights: Path | None = None,
    cnn_weights: Path | None = None,
    detector: Detector | None = None,
    localizer: str = "default",
) -> tuple[dict[str, Localizer], dict[str, str]]:
    """The localizers of ``methods`` and, for those skipped, why (their default weights are missing).

    ``detector`` is module A's detector for BT, BT+D and B1-B3 (default: the preset's K-means one for BT
    and BT+D, the shipped K-means one for B1-B3). ``localizer``: BT's and BT+D's preset
    (:mod:`localization.presets`, ``default`` or ``paper``)."""
    config = preset(localizer)
    built: dict[str, Localizer] = {}
    skipped: dict[str, str] = {}
    for method in methods:
        if method == "BT":
            built[method] = BronchoTop.from_config(config, tree, use_switch_verification=False, detector=detector)
        elif method == "BT+D":  # torch is imported only for BT+D and B4
            from localization.switch import DEFAULT_WEIGHTS as SIAMESE_DEFAULT
            from localization.switch import SwitchVerifier

            path = _weights_path(siamese_weights, SIAMESE_DEFAULT, method, skipped)
            if path is not None:
                verifier = _load(lambda p=path: SwitchVerifier(p, **dict(config.verifier_params)), path)
                built[method] = BronchoTop.from_config(config, tree, verifier=verifier, detector=detector)
        elif method in RULES:
            built[method] = tracking_baseline(method, tree, detector=detector)
        else:
            from localization.baselines.keuth import DEFAULT_WEIGHTS as CNN_DEFAULT
            from localization.baselines.keuth import KeuthLocalizer

            path = _weights_path(cnn_weights, CNN_DEFAULT, method, skipped)
            if path is not None:
                built[method] = _load(lambda p=path: KeuthLocalizer(tree, weights=p), path)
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
    rec: Recording,
    localizers: dict[str, Localizer],
    detector: Detector | None,
    progress: Callable[[], None] | None = None,
    truth: GroundTruthBoxes | None = None,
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


def summarize(
    results: Sequence[SequenceResult], methods: Sequence[str], skipped: dict[str, str], predictions_method: str | None
) -> dict[str, Any]:
    """The JSON report (its schema is in ``python -m localization.evaluate --help``)."""
    pooled = DetectionCounts()
    sequences = []
    for r in results:
        if r.detection is not None:
            pooled.merge(r.detection)
        sequences.append(
            {
                "name": r.recording.name,
                "path": str(r.recording.path),
                "frames": len(r.recording),
                "meta": r.recording.meta,
                "split": sequence_split(r.recording.meta) or UNASSIGNED,
                "accuracy": {m: r.accuracy(m) for m in methods},
                "latency_ms": {m: _median_ms(r.seconds[m]) for m in methods},
                "detection": None if r.detection is None else r.detection.to_json(),
            }
        )
    return {
        "format": FORMAT,
        "methods": list(methods),
        "skipped": dict(skipped),
        "sequences": sequences,
        "average_accuracy": {m: float(np.mean([s["accuracy"][m] for s in sequences])) for m in methods},
        "latency_ms": {
            m: {
                "median": _median_ms([t for r in results for t in r.seconds[m]]),
                "frames": sum(len(r.seconds[m]) for r in results),
            }
            for m in methods
        },
        "detection": pooled.to_json() if pooled.frames else None,
        "detection_iou_thresholds": list(IOU_THRESHOLDS),
        "predictions_method": predictions_method,
        "splits": split_averages(sequences, methods),
    }


def split_averages(sequences: Sequence[dict[str, Any]], methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per split (each sequence's ``"split"``: its anatomy's in ``assets/datasets/splits.yaml``, else its
    ``meta.json``'s, :func:`bronchosim.splits.sequence_split`), the number of sequences and frames and each
    method's mean accuracy over them; train, validation and test first, :data:`UNASSIGNED` last."""
    names = list(dict.fromkeys(s["split"] for s in sequences))
    order = [n for n in SPLITS if n in names] + sorted(n for n in names if n not in SPLITS and n != UNASSIGNED)
    order += [UNASSIGNED] if UNASSIGNED in names else []
    out = {}
    for name in order:
        group = [s for s in sequences if s["split"] == name]
        out[name] = {
            "sequences": len(group),
            "frames": sum(s["frames"] for s in group),
            "average_accuracy": {m: float(np.mean([s["accuracy"][m] for s in group])) for m in methods},
        }
    return out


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
    for split, group in report.get("splits", {}).items():
        label = f"  {split} split ({group['sequences']})"
        out.write(f"{label:<{width}}" + "".join(f"{100 * group['average_accuracy'][m]:8.2f}" for m in methods) + "\n")
    out.write(
        f"{'Median latency (ms/frame)':<{width}}"
        + "".join(f"{report['latency_ms'][m]['median']:8.2f}" for m in methods)
        + "\n"
    )
    for method, why in report["skipped"].items():
        out.write(f"note: {method} skipped: {why}\n")
    training = [s["name"] for s in seqs if (s["meta"] or {}).get("split") == "train"]
    if training:
        out.write(
            f"note: {len(training)} of the sequences are from the training split (meta.json): {', '.join(training)}\n"
        )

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
def write_predictions(path: Path, result: SequenceResult, method: str) -> None:
    """``frame,node`` for every frame of the sequence, as estimated by ``method``."""

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "node"])
            w.writerows(zip(result.recording.frame_indices, result.predictions[method]))

    atomic_write(path, write, suffix=".csv")


def node_plot(result: SequenceResult, methods: Sequence[str], tree: AirwayTree) -> Figure:
    """Fig. 5-style figure: node over time for the truth and each method (root at the top)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    row = {n: i for i, n in enumerate(tree.nodes)}
    x = np.asarray(result.recording.frame_indices)
    fig = Figure(figsize=(10, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.step(
        x, [row[n] for n in result.recording.labels], where="post", color="red", linewidth=3, alpha=0.6, label="truth"
    )
    for k, m in enumerate(methods):
        offset = 0.06 * (k - (len(methods) - 1) / 2)
        ax.step(
            x,
            [row[n] + offset for n in result.predictions[m]],
            where="post",
            color=PLOT_COLORS[m],
            linewidth=1.3,
            label=f"{m} ({100 * result.accuracy(m):.1f}%)",
        )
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
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"), suffix=".png")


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
