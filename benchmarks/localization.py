"""Per-frame latency of BronchoTop's stages and of every localizer, on one CPU core, at 256x256.

    python -m benchmarks.localization [--data DIR ...] [--json PATH] [--frames N] [--repeat R]
                                      [--detector kmeans|levelset|refit] [--localizer paper|default|view]

The process is pinned to one core (``os.sched_setaffinity``) with one torch and one OpenCV thread, so
the numbers are those of a single core whatever the machine. Frames are the first ``--frames`` frames of
the given sequence folders (resized to 256x256 if they are not), or synthetic bronchoscopy-like frames
(:mod:`localization.synthetic`: a scope advancing towards a branching point and into one lumen, four
scenes) when no ``--data`` is given. Each localizer is reset and run over the frames ``--repeat``
times; the first pass is a warm-up and is not counted.

Reported: the median milliseconds of each BronchoTop stage (:attr:`BronchoTop.timings`) and of the whole
``update`` for BT (A+B+C) and BT+D (A+B+C+D), against the 3 ms per frame target, and the median
``update`` of the baselines B1-B3 and B4, with module A's detector for BT, BT+D and B1-B3 chosen by
``--detector`` (``kmeans``, the paper's, by default; ``levelset`` and ``refit``,
:mod:`localization.level_sets`). BT+D and B4 use their trained weights when present and otherwise
randomly initialised networks of the same architecture (marked ``untrained``; the cost is the same,
the decisions, and so how often the verifier runs, are not).

Writes JSON (default ``benchmarks/results/localization.json``)::

    {"format": "bronchotop-benchmark-v1", "cpu": core, "torch_threads": 1, "opencv_threads": 1,
     "frame_size": [256, 256], "frames": n, "repeat": r, "source": "synthetic" or [dirs],
     "target_ms": 3.0, "detector": "kmeans" | "levelset" | "refit", "localizer": "paper" | "default" | "view",
     "methods": {name: {"median_ms": ms, "p90_ms": ms, "weights": "trained" | "untrained" | null,
                        "stages_ms": {stage: median ms} (BT and BT+D only),
                        "meets_target": bool (BT and BT+D only)}}}
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from time import perf_counter
from typing import Any

import cv2
import numpy as np

from benchmarks.cli import benchmark_parser
from bronchosim.cli import InputError, entry
from bronchosim.outputs import check_output_file, provenance, write_json
from localization.detectors import DETECTORS, make_detector
from localization.presets import PRESET_HELP, PRESET_NAMES, PRESETS

TARGET_MS = 3.0
SIZE = 256
STAGES = ("preprocess", "detect", "track", "associate", "flow", "filter_verify")


def pin_to_one_core() -> int:
    """Restrict this process to the lowest-numbered core it may use; returns that core."""
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def synthetic_frames(n: int) -> list[np.ndarray]:
    """``n`` frames: four scenes of a scope zooming towards two lumens, then into the left one."""
    from localization.synthetic import CARINA, synthetic_frame, warp

    frames: list[np.ndarray] = []
    scene = 0
    while len(frames) < n:
        for k in range(20):
            frame, _ = synthetic_frame(
                SIZE,
                SIZE,
                lumens=CARINA if k < 10 else CARINA[:1],
                seed=scene,
                noise_seed=1000 * scene + k,
                mask="round" if scene % 2 else None,
            )
            frames.append(warp(frame, 1.02**k))
        scene += 1
    return frames[:n]


def recorded_frames(dirs: Sequence[str], n: int) -> list[np.ndarray]:
    """Up to ``n`` frames from the sequence folders, in order, resized to 256x256 if needed."""
    from localization.sequences import find_sequences, load_recording
    from localization.tree import AirwayTree

    tree = AirwayTree.load()
    frames: list[np.ndarray] = []
    for d in find_sequences(dirs):
        for frame in load_recording(d, tree).frames():
            if frame.shape[:2] != (SIZE, SIZE):
                frame = cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
            frames.append(frame)
            if len(frames) == n:
                return frames
    return frames


def run(
    update: Callable[[np.ndarray], Any],
    reset: Callable[[], None],
    frames: Sequence[np.ndarray],
    repeat: int,
    stage_timings: Callable[[], dict[str, float]] | None = None,
) -> tuple[list[float], dict[str, list[float]]]:
    """Seconds per ``update`` over ``repeat`` passes (the first not counted), and per stage if available."""
    totals: list[float] = []
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    for rep in range(repeat):
        reset()
        for frame in frames:
            t0 = perf_counter()
            update(frame)
            dt = perf_counter() - t0
            if rep == 0:
                continue
            totals.append(dt)
            if stage_timings is not None:
                timings = stage_timings()
                for s in STAGES:
                    stages[s].append(timings[s])
    return totals, stages


def ms(values: Sequence[float], q: float = 50.0) -> float:
    return float(1e3 * np.percentile(values, q))


def main(argv: Sequence[str] | None = None) -> int:
    parser = benchmark_parser(
        "localization", "Median per-frame latency of BronchoTop's stages and of the baselines on one core."
    )
    parser.add_argument("--data", nargs="+", metavar="DIR", help="sequence folders (default: synthetic frames)")
    parser.add_argument("--frames", type=int, default=200, help="frames per pass (default 200)")
    parser.add_argument("--repeat", type=int, default=4, help="passes, the first a warm-up (default 4)")
    parser.add_argument(
        "--detector",
        choices=DETECTORS,
        default="kmeans",
        help="module A's detector for BT, BT+D and B1-B3 (default kmeans; for BT and BT+D the preset's K-means one)",
    )
    parser.add_argument("--localizer", default="default", choices=PRESET_NAMES, help=PRESET_HELP)
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeat < 2:
        raise InputError(f"--frames must be at least 1 and --repeat at least 2, got {args.frames} and {args.repeat}")
    check_output_file(args.json, "--json")

    core = pin_to_one_core()
    cv2.setNumThreads(1)
    import torch

    torch.set_num_threads(1)
    from localization.baselines import RULES, tracking_baseline
    from localization.baselines.keuth import DEFAULT_INPUT_SIZE, CNNCheckpoint, KeuthLocalizer, untrained_cnn
    from localization.baselines.keuth import DEFAULT_WEIGHTS as CNN_WEIGHTS
    from localization.pipeline import BronchoTop
    from localization.switch import DEFAULT_WEIGHTS as SIAMESE_WEIGHTS
    from localization.switch import SwitchVerifier
    from localization.tree import AirwayTree

    try:
        frames = recorded_frames(args.data, args.frames) if args.data else synthetic_frames(args.frames)
        detector = make_detector(args.detector)
    except ValueError as exc:  # SequenceError, a bad detector
        raise InputError(str(exc)) from None
    tree = AirwayTree.load()
    siamese_trained = SIAMESE_WEIGHTS.is_file()
    cnn_trained = CNN_WEIGHTS.is_file()
    own = None if args.detector == "kmeans" else detector  # BT and BT+D: the preset's K-means detector
    params = dict(PRESETS[args.localizer].verifier_params)
    localizers: dict[str, tuple[Any, str | None]] = {
        "BT": (BronchoTop.named(args.localizer, tree, use_switch_verification=False, detector=own), None),
        "BT+D": (
            BronchoTop.named(
                args.localizer,
                tree,
                verifier=SwitchVerifier(**params) if siamese_trained else SwitchVerifier(untrained=True, **params),
                detector=own,
            ),
            "trained" if siamese_trained else "untrained",
        ),
        **{name: (tracking_baseline(name, tree, detector=detector), None) for name in RULES},
        "B4": (
            KeuthLocalizer(tree)
            if cnn_trained
            else KeuthLocalizer(
                tree, weights=CNNCheckpoint(untrained_cnn(len(tree.nodes)), tree.nodes, DEFAULT_INPUT_SIZE, 0.01)
            ),
            "trained" if cnn_trained else "untrained",
        ),
    }
    methods: dict[str, dict[str, Any]] = {}
    for name, (loc, weights) in localizers.items():
        staged = isinstance(loc, BronchoTop)
        totals, stages = run(
            loc.update, loc.reset, frames, args.repeat, (lambda loc=loc: loc.timings) if staged else None
        )
        entry: dict[str, Any] = {"median_ms": ms(totals), "p90_ms": ms(totals, 90.0), "weights": weights}
        if staged:
            entry["stages_ms"] = {s: ms(v) for s, v in stages.items()}
            entry["meets_target"] = entry["median_ms"] <= TARGET_MS
        methods[name] = entry

    report = {
        "provenance": provenance(),
        "format": "bronchotop-benchmark-v1",
        "cpu": core,
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "frame_size": [SIZE, SIZE],
        "frames": len(frames),
        "repeat": args.repeat,
        "source": list(args.data) if args.data else "synthetic",
        "target_ms": TARGET_MS,
        "detector": args.detector,
        "localizer": args.localizer,
        "methods": methods,
    }
    print(
        f"one core (cpu {core}), {len(frames)} frames of {SIZE}x{SIZE} x {args.repeat - 1} timed passes, "
        f"source: {'synthetic' if not args.data else ', '.join(args.data)}, detector {args.detector}"
    )
    print(f"{'stage (median ms)':<20}{'BT':>9}{'BT+D':>9}")
    for s in STAGES:
        print(f"{s:<20}{methods['BT']['stages_ms'][s]:9.3f}{methods['BT+D']['stages_ms'][s]:9.3f}")
    print(f"{'whole update':<20}{methods['BT']['median_ms']:9.3f}{methods['BT+D']['median_ms']:9.3f}")
    for name in ("BT", "BT+D"):
        verdict = "meets" if methods[name]["meets_target"] else "MISSES"
        print(f"{name}: {verdict} the {TARGET_MS:g} ms/frame target (p90 {methods[name]['p90_ms']:.3f} ms)")
    print(f"{'method':<20}{'median':>9}{'p90':>9}  weights")
    for name, entry in methods.items():
        print(f"{name:<20}{entry['median_ms']:9.3f}{entry['p90_ms']:9.3f}  {entry['weights'] or '-'}")
    write_json(args.json, report)
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    entry(main, "python -m benchmarks.localization")
