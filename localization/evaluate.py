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
* **Per split**: the same average over the sequences of each split (``"splits"``): a sequence's split is its
  ``meta.json`` anatomy's in ``assets/datasets/splits.yaml`` (:mod:`bronchosim.splits`), else the
  ``split`` its ``meta.json`` names (a set file's split folder), else ``unassigned``; only the test split's
  figures are results, the train and validation ones are what was fitted or chosen on.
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
unknown method, missing explicit weights, an output path that is a folder, a device or not writable)
gives a one-line ``error:`` on stderr and exit status 2, before anything is written. Every output file is
written to a temporary name and renamed into place; the JSON report records its ``provenance``.

The measuring itself is the library module :mod:`localization.scoring`; this module parses the command
line, checks the outputs, calls it and reports.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, InputError, entry
from bronchosim.outputs import check_output_file, check_output_folder, provenance, write_json
from localization.detectors import MODULE_A, GroundTruthBoxes, check_truth, make_module_a
from localization.presets import PRESET_HELP, PRESET_NAMES, PRESETS
from localization.scoring import (
    METHODS,
    build_localizers,
    evaluate_recording,
    format_tables,
    parse_methods,
    plot_sequence,
    summarize,
    torch_threads,
    write_predictions,
)
from localization.sequences import SequenceError, find_sequences, load_recording
from localization.tree import AirwayTree

EPILOG = (
    """\
JSON report (--json): {"format": "bronchotop-evaluation-v1", "methods": [run methods],
"skipped": {method: reason}, "sequences": [{"name", "path", "frames", "meta": meta.json or null,
"accuracy": {method: fraction}, "latency_ms": {method: median ms}, "detection": null or DET}],
"average_accuracy": {method: mean over sequences}, "latency_ms": {method: {"median": ms, "frames": n}},
"detection": pooled DET or null, "detection_iou_thresholds": [0.3, 0.5], "predictions_method": method or null,
"detector": "kmeans", "levelset", "refit" or "truth", "localizer": "default" or "paper",
"splits": {split: {"sequences": n, "frames": n, "average_accuracy": {method: mean over its sequences}}},
"provenance": {"command", "commit"}}
Each sequence's "split" (also in its entry) is its meta.json anatomy's split in assets/datasets/splits.yaml
(train, validation or test), else the "split" its meta.json names, else "unassigned".
with DET = {"frames", "ground_truth", "detections", "latency_ms", "iou": {"0.3": {"matched", "precision",
"recall"}, "0.5": {...}}} (precision/recall null when undefined).

"""
    + EXIT_CODES_HELP
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m localization.evaluate",
        description="Run BronchoTop (BT, BT+D) and the baselines (B1-B4) over recorded sequences; print and save "
        "localization accuracy (Table III), lumen detection precision/recall (Table II), per-frame latency, "
        "node-over-time plots (Fig. 5) and predictions.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DIR",
        help="sequence folders, or folders holding them (searched recursively)",
    )
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {','.join(METHODS)}")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write DIR/<sequence>.png, node over time")
    parser.add_argument("--predictions", type=Path, metavar="DIR", help="write DIR/<sequence>.csv (frame,node)")
    parser.add_argument(
        "--predictions-method",
        metavar="M",
        help="method whose predictions --predictions writes (default: BT+D if run, else the first)",
    )
    parser.add_argument(
        "--siamese-weights", type=Path, metavar="PT", help="BT+D weights (default localization/weights/siamese.pt)"
    )
    parser.add_argument(
        "--cnn-weights", type=Path, metavar="PT", help="B4 weights (default localization/weights/cnn.pt)"
    )
    parser.add_argument(
        "--detector",
        choices=MODULE_A,
        default="kmeans",
        help="module A's detector for BT, BT+D, B1-B3 and the detection table: kmeans (default, the "
        "paper's darkest K-means cluster), levelset (learned level-set components), refit (the "
        "K-means lumens boxed by their best level-set component; both localization.level_sets), or "
        "truth (no detector: the localizers track each frame's ground-truth boxes from lumens.json, "
        "to see their accuracy with perfect detection; no detection table)",
    )
    parser.add_argument(
        "--detector-weights",
        type=Path,
        metavar="NPZ",
        help="lumen scorer for --detector levelset or refit (default localization/weights/lumen_scorer.npz)",
    )
    parser.add_argument(
        "--localizer",
        default="default",
        choices=PRESET_NAMES,
        help=PRESET_HELP + "; BT and BT+D run the preset, and with --detector kmeans its K-means detector is "
        "module A of every method and of the detection table",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads for BT+D and B4 (default 1)")
    args = parser.parse_args(argv)

    from tqdm import tqdm

    tree = AirwayTree.load()
    try:
        methods = parse_methods(args.methods)
        if args.predictions_method is not None and args.predictions_method not in methods:
            raise InputError(
                f"--predictions-method {args.predictions_method!r} is not among --methods {','.join(methods)}"
            )
        if args.threads < 1:
            raise InputError("--threads must be at least 1")
        if args.json is not None:
            check_output_file(args.json, "--json")
        for flag, folder in (("--plots", args.plots), ("--predictions", args.predictions)):
            if folder is not None:
                check_output_folder(folder, flag)
        recordings = [load_recording(d, tree) for d in find_sequences(args.data)]
        names: dict[str, Path] = {}
        for rec in recordings:
            if rec.name in names and (args.plots or args.predictions):
                raise InputError(
                    f"two sequences named {rec.name} ({names[rec.name]}, {rec.path}): output files would clash"
                )
            names[rec.name] = rec.path
        try:
            detector = make_module_a(args.detector, args.detector_weights)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        if args.detector == "kmeans":
            detector = PRESETS[args.localizer].make_detector()
        truth = detector if isinstance(detector, GroundTruthBoxes) else None
        if truth is not None:
            for rec in recordings:
                try:
                    check_truth(str(rec.path), rec.lumens, rec.frame_indices)
                except ValueError as exc:  # the sequence lacks boxes that --detector truth needs
                    raise InputError(str(exc)) from None
        localizers, skipped = build_localizers(
            methods, tree, args.siamese_weights, args.cnn_weights, detector, localizer=args.localizer
        )
        if not localizers:
            raise InputError("no method can run: " + "; ".join(f"{m} {why}" for m, why in skipped.items()))
        run = list(localizers)
        target = args.predictions_method or ("BT+D" if "BT+D" in run else run[0])
        if args.predictions is not None and target not in run:
            raise InputError(f"--predictions-method {target} was skipped: {skipped[target]}")
        if truth is not None or not any(r.lumens is not None for r in recordings):
            detector = None
        results = []
        with (
            torch_threads(args.threads),
            tqdm(total=sum(len(r) for r in recordings), unit="frame", file=sys.stderr, dynamic_ncols=True) as bar,
        ):
            for rec in recordings:
                bar.set_description(rec.name)
                try:
                    results.append(evaluate_recording(rec, localizers, detector, progress=bar.update, truth=truth))
                except SequenceError:
                    raise
                except ValueError as exc:  # a frame the localizers refuse (e.g. its size changed)
                    raise InputError(f"{rec.path}: {exc}") from None
    except SequenceError as exc:  # a missing or malformed sequence: bad input, one line
        raise InputError(str(exc)) from None

    report = summarize(results, run, skipped, target if args.predictions is not None else None)
    report["detector"] = args.detector
    report["localizer"] = args.localizer
    report["provenance"] = provenance()
    print(format_tables(report), end="")
    if args.json is not None:
        write_json(args.json, report)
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
    entry(main, "python -m localization.evaluate")
