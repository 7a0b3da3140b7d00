"""Train the lumen scorer of the learned module-A detector (:mod:`localization.level_sets`).

    python -m localization.train_detector [--data DIR ...] [--out PATH] [--every N] [--seed S] [--members M]

Every ``--every``-th annotated frame of the training sequences (``lumens.json``; test sequences, whose
anatomy lies in the test split of ``assets/datasets/splits.yaml`` or whose ``meta.json`` says
``"split": "test"``, are refused unless ``--allow-test``) gives the level-set candidates of
:func:`~localization.level_sets.candidates`, each labelled 1 when it matches a ground-truth lumen box at
IoU > 0.3 (the pipeline's own overlap), else 0.
``--members`` perceptrons (two hidden layers of 32, ReLU; torch seeds ``--seed`` onwards) are fitted by
full-batch Adam on the binary cross-entropy, and the scorer is their mean logit. Why an ensemble: one
perceptron's precision and recall move by up to a few points with the seed alone, and the average of
five is steadier (see :mod:`localization.level_sets`), for about 0.1 ms a frame more.

The score threshold is chosen on held-out sequences: the scorer is first fitted without every fourth
sequence, and the threshold is the one (0.20 to 0.70 in steps of 0.05) that maximises min(precision,
recall) on those; then the scorer is refitted on all sequences and saved with it. Deterministic for a
seed. Minutes on one core.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.linalg import block_diag

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, entry
from bronchosim.outputs import check_output_file
from bronchosim.splits import check_training_sequence
from localization.detection import to_gray
from localization.level_sets import DEFAULT_WEIGHTS, FEATURES, LumenScorer, candidates, frame_boxes, select
from localization.scoring import count_matches
from localization.sequences import SequenceError, find_sequences, load_recording
from localization.tracking import iou_matrix
from localization.tree import AirwayTree
from localization.types import Box

MATCH_IOU = 0.3
THRESHOLDS = np.round(np.arange(0.20, 0.701, 0.05), 2)


@dataclass
class FrameCandidates:
    """One annotated frame: its candidates' features and boxes (frame pixels), and the true boxes."""

    features: np.ndarray
    boxes: np.ndarray
    truth: list[Box]

    @property
    def labels(self) -> np.ndarray:
        if not len(self.boxes) or not self.truth:
            return np.zeros(len(self.boxes), np.float32)
        iou = iou_matrix([Box(*b) for b in self.boxes], self.truth)
        return (iou.max(axis=1) > MATCH_IOU).astype(np.float32)


def collect(
    paths: Sequence[str | Path],
    every: int,
    options: Mapping[str, float],
    progress: bool = True,
    *,
    allow_test: bool = False,
) -> list[list[FrameCandidates]]:
    """Per training sequence, the candidates (``options`` for :func:`candidates`) of every ``every``-th
    annotated frame. A test sequence (:func:`bronchosim.splits.check_training_sequence`) raises before any
    frame is read, unless ``allow_test``."""
    from tqdm import tqdm

    tree = AirwayTree.load()
    out = []
    recordings = [load_recording(folder, tree) for folder in find_sequences(paths)]
    if not allow_test:
        for rec in recordings:
            check_training_sequence(rec.path, rec.meta)
    for rec in tqdm(recordings, unit="sequence", file=sys.stderr, disable=not progress):
        if rec.lumens is None:
            continue
        frames = []
        for k, (index, frame) in enumerate(zip(rec.frame_indices, rec.frames())):
            if k % every or index not in rec.lumens:
                continue
            cand = candidates(to_gray(frame), **options)
            frames.append(FrameCandidates(cand.features, frame_boxes(cand).astype(np.float32), list(rec.lumens[index])))
        out.append(frames)
    if not any(out):
        raise SequenceError("no annotated frames (lumens.json) in the training sequences")
    return out


def fit(
    frames: Sequence[FrameCandidates],
    *,
    hidden: int = 32,
    epochs: int = 400,
    seed: int = 0,
    members: int = 1,
    threshold: float = 0.5,
) -> LumenScorer:
    """The scorer fitted on the candidates of ``frames``: the mean logit of ``members`` perceptrons
    (torch seeds ``seed``, ``seed + 1``, ...), stored as one perceptron ``members`` times as wide with
    block-diagonal weights, so that :class:`LumenScorer` runs it unchanged."""
    import torch

    x = torch.tensor(np.concatenate([f.features for f in frames]))
    y = torch.tensor(np.concatenate([f.labels for f in frames]))
    mean, std = x.mean(0), x.std(0) + 1e-6
    xn = (x - mean) / std
    nets = []
    for member in range(members):
        torch.manual_seed(seed + member)
        net = torch.nn.Sequential(
            torch.nn.Linear(len(FEATURES), hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, 1),
        )
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        for _ in range(epochs):
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xn).squeeze(1), y)
            loss.backward()
            opt.step()
        nets.append(
            [(m.weight.detach().numpy().T, m.bias.detach().numpy()) for m in net if isinstance(m, torch.nn.Linear)]
        )
    (w_in, b_in), (w_hidden, b_hidden), (w_out, b_out) = (zip(*layer) for layer in zip(*nets))
    layers = (
        (np.concatenate(w_in, axis=1), np.concatenate(b_in)),
        (block_diag(*w_hidden), np.concatenate(b_hidden)),
        (np.concatenate(w_out, axis=0) / members, np.mean(b_out, axis=0)),
    )
    layers = tuple((w.astype(np.float32), b.astype(np.float32)) for w, b in layers)
    return LumenScorer(mean.numpy(), std.numpy(), layers, threshold)


def precision_recall(
    scorer: LumenScorer, frames: Sequence[FrameCandidates], threshold: float, nest: float = 0.5
) -> tuple[float, float]:
    """Pooled precision and recall at IoU > 0.3 of the boxes kept at ``threshold``."""
    detections = truth = matched = 0
    for f in frames:
        truth += len(f.truth)
        if not len(f.boxes):
            continue
        kept = select(f.boxes, scorer(f.features), threshold, nest)
        detections += len(kept)
        matched += count_matches([Box(*f.boxes[i]) for i in kept], f.truth, MATCH_IOU)
    return (matched / detections if detections else 0.0, matched / truth if truth else 0.0)


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m localization.train_detector",
        description="Train the lumen scorer of the learned level-set detector on recorded training sequences.",
        epilog=EXIT_CODES_HELP,
    )
    parser.add_argument(
        "--data",
        nargs="+",
        default=["data/sim/train", "data/sim/switch"],
        metavar="DIR",
        help="training sequence folders or folders holding them (default data/sim/train data/sim/switch); "
        "test-split anatomies (assets/datasets/splits.yaml) are refused unless --allow-test",
    )
    parser.add_argument(
        "--allow-test",
        action="store_true",
        help="accept test-split sequences too (the detector is then no longer unseen on them)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS, help=f"weights file (default {DEFAULT_WEIGHTS})")
    parser.add_argument("--every", type=int, default=3, help="use every N-th annotated frame (default 3)")
    parser.add_argument("--epochs", type=int, default=400, help="full-batch Adam steps (default 400)")
    parser.add_argument("--seed", type=int, default=0, help="torch seed of the first member (default 0)")
    parser.add_argument(
        "--members",
        type=int,
        default=5,
        help="perceptrons averaged (their mean logit), seeds --seed onwards (default 5)",
    )
    parser.add_argument("--levels", type=int, default=16, help="grey levels per frame (default 16)")
    parser.add_argument(
        "--work-size", type=int, default=128, help="frames are downscaled to this longer side first (default 128)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        if args.every < 1 or args.epochs < 1 or args.members < 1:
            raise ValueError("--every, --epochs and --members must be at least 1")
        if args.levels < 2 or args.work_size < 16:
            raise ValueError("--levels must be at least 2 and --work-size at least 16")
        check_output_file(args.out, "--out")
        options = {"n_levels": args.levels, "work_size": args.work_size, "min_area_fraction": 0.002}
        per_sequence = collect(
            args.data, args.every, options, progress=not args.no_progress, allow_test=args.allow_test
        )
    except ValueError as exc:  # SequenceError included
        print(f"error: {exc}", file=sys.stderr)
        return 2
    held = [f for i, s in enumerate(per_sequence) for f in s if i % 4 == 3]
    rest = [f for i, s in enumerate(per_sequence) for f in s if i % 4 != 3]
    if held and rest:
        first = fit(rest, epochs=args.epochs, seed=args.seed, members=args.members)
        scores = {float(t): precision_recall(first, held, float(t)) for t in THRESHOLDS}
        for t, (p, r) in scores.items():
            print(f"held-out threshold {t:.2f}: precision {p:.3f} recall {r:.3f}")
        threshold = max(scores, key=lambda t: min(scores[t]))
    else:
        threshold = 0.5
        print("fewer than four sequences: no held-out threshold choice, 0.5")
    every = [f for s in per_sequence for f in s]
    scorer = fit(every, epochs=args.epochs, seed=args.seed, members=args.members, threshold=threshold)
    p, r = precision_recall(scorer, every, threshold)
    scorer = LumenScorer(
        scorer.mean,
        scorer.std,
        scorer.layers,
        threshold,
        options,
        {
            "data": [str(d) for d in args.data],
            "every": args.every,
            "epochs": args.epochs,
            "seed": args.seed,
            "members": args.members,
            "frames": len(every),
        },
    )
    scorer.save(args.out)
    print(f"threshold {threshold:.2f}; on all training frames precision {p:.3f} recall {r:.3f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    entry(main, "python -m localization.train_detector")
