"""Train module D's siamese network on recorded sequences, and pick its threshold on held-out frames.

    python -m localization.train_siamese --data DIR [DIR ...] --out localization/weights/siamese.pt

The shipped weights: ``--data data/sim/train/* data/sim/switch/* --threshold 0.5`` (the benchmark's two
training sequences and ``assets/datasets/switch_train.yaml``'s eight, all on training anatomies).

A sequence directory holds ``frames/000000.png ...`` (RGB), ``labels.csv`` (columns ``frame,node``) and
``lumens.json`` (``{"frames": [{"frame": 0, "lumens": [{"node": "RMB", "box": [x0, y0, x1, y1]}, ...]}]}``,
the ground-truth lumens of each frame). Test sequences (their ``meta.json`` anatomy in the test split of
``assets/datasets/splits.yaml``, or ``"split": "test"`` in ``meta.json``) are refused unless ``--allow-test``.

Pairs (``--pairing``). What module D asks is whether the location changed between I_last and I_change,
so by default (``node``) a *different* pair is two frames of one sequence at two nodes (it straddles a
location change) and a *same* pair two frames at one node, whatever their lumen counts. The paper's
pairs (``count``: "trained to compute similarity between frames with one and more than one lumen") are
one frame with exactly one ground-truth lumen against one with more, and *same* two frames of one count
class (one, or more than one) at one node; on our frames they taught the network the lumen count, which
the recount already knows, and the verifier held nearly every real switch (see
:mod:`localization.switch`). Frames without a lumen are not used. Both frames of a pair lie within
``window`` frames of each other, because the verifier compares I_change with a recent I_last, and the
hard cases are the nearby ones. Each usable frame anchors one pair of each kind when it has a partner,
so the classes are balanced.

Validation: the last ``val_fraction`` of every sequence is held out as one block (pairs never straddle
it), so that near-identical neighbouring frames do not leak from training into validation. The
threshold is the one maximising balanced accuracy on the validation pairs, unless ``--threshold`` gives
one (the shipped checkpoint stores 0.5, chosen by the localizer's accuracy on the training sequences,
see :mod:`localization.switch`).

Training augments each image of a pair independently with a random multiple of 90 degrees and a flip:
roll of the scope must not count as a change of scene. Torch's global random state is left as it was.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, entry
from bronchosim.outputs import check_output_file
from bronchosim.splits import check_training_sequence
from localization.frames import read_frame
from localization.sequences import read_meta
from localization.switch import SiameseNet, preprocess, save_checkpoint, untrained_net


@dataclass(frozen=True)
class RecordedSequence:
    """One recorded sequence: grayscale frames with their ground-truth node and lumen count."""

    name: str
    frames: list[np.ndarray]
    nodes: list[str]
    counts: list[int]


def load_sequence(directory: str | Path) -> RecordedSequence:
    """Read a sequence directory; ValueError with the offending file on a malformed one."""
    d = Path(directory)
    labels_path, lumens_path = d / "labels.csv", d / "lumens.json"
    for p in (labels_path, lumens_path, d / "frames"):
        if not p.exists():
            raise ValueError(f"{d}: missing {p.name}")
    with open(labels_path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"frame", "node"} <= set(reader.fieldnames):
            raise ValueError(f"{labels_path}: expected columns frame,node")
        nodes = {int(row["frame"]): row["node"] for row in reader}
    with open(lumens_path, encoding="utf-8") as fh:
        lumens = {int(f["frame"]): len(f["lumens"]) for f in json.load(fh)["frames"]}
    frames, frame_nodes, counts = [], [], []
    for index in sorted(nodes):
        if index not in lumens:
            raise ValueError(f"{lumens_path}: no entry for frame {index}")
        path = d / "frames" / f"{index:06d}.png"
        frames.append(read_frame(path, gray=True))  # ValueError naming the file
        frame_nodes.append(nodes[index])
        counts.append(lumens[index])
    return RecordedSequence(d.name, frames, frame_nodes, counts)


PAIRINGS = ("count", "node")


def make_pairs(
    seq: RecordedSequence, indices: Sequence[int], window: int, rng: np.random.Generator, pairing: str = "count"
) -> list[tuple[int, int, float]]:
    """``(i, j, target)`` pairs among ``indices`` of one sequence; target 1.0 = different, 0.0 = same.

    ``pairing="count"`` (the paper's): different = one lumen against several, same = the same count
    class at the same node. ``pairing="node"``: different = two nodes (the pair straddles a location
    change), same = one node, whatever the counts.
    """
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {', '.join(PAIRINGS)}, got {pairing!r}")
    usable = [i for i in indices if seq.counts[i] >= 1]
    allowed = set(usable)
    pairs = []
    for i in usable:
        near = [j for j in range(i - window, i + window + 1) if j != i and j in allowed]
        if pairing == "node":
            different = [j for j in near if seq.nodes[j] != seq.nodes[i]]
            same = [j for j in near if seq.nodes[j] == seq.nodes[i]]
        else:
            multi = seq.counts[i] > 1
            different = [j for j in near if (seq.counts[j] > 1) != multi]
            same = [j for j in near if (seq.counts[j] > 1) == multi and seq.nodes[j] == seq.nodes[i]]
        if different:
            pairs.append((i, int(rng.choice(different)), 1.0))
        if same:
            pairs.append((i, int(rng.choice(same)), 0.0))
    return pairs


class PairDataset(Dataset):
    """Image pairs with targets, preprocessed once; optional roll/flip augmentation per image."""

    def __init__(
        self,
        sequences: Sequence[RecordedSequence],
        pairs: Sequence[tuple[int, int, int, float]],
        augment: bool = False,
        seed: int = 0,
    ) -> None:
        cache: dict[tuple[int, int], torch.Tensor] = {}
        for s, i, j, _ in pairs:
            for k in (i, j):
                if (s, k) not in cache:
                    cache[(s, k)] = preprocess(sequences[s].frames[k])
        self._images = cache
        self._pairs = list(pairs)
        self.augment = augment
        self._rng = np.random.default_rng(seed)

    @classmethod
    def from_sequences(
        cls,
        sequences: Sequence[RecordedSequence],
        *,
        window: int = 30,
        val_fraction: float = 0.2,
        seed: int = 0,
        pairing: str = "count",
    ) -> tuple[PairDataset, PairDataset]:
        """Training and validation pairs: the last ``val_fraction`` of each sequence is validation."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        rng = np.random.default_rng(seed)
        train_pairs, val_pairs = [], []
        for s, seq in enumerate(sequences):
            cut = int(round(len(seq.frames) * (1.0 - val_fraction)))
            train_pairs += [(s, i, j, y) for i, j, y in make_pairs(seq, range(cut), window, rng, pairing)]
            held = make_pairs(seq, range(cut, len(seq.frames)), window, rng, pairing)
            val_pairs += [(s, i, j, y) for i, j, y in held]
        return cls(sequences, train_pairs, augment=True, seed=seed), cls(sequences, val_pairs)

    def __len__(self) -> int:
        return len(self._pairs)

    @property
    def pairs(self) -> list[tuple[int, int, int, float]]:
        """``(sequence, frame i, frame j, target)``; target 1.0 = different, 0.0 = same."""
        return list(self._pairs)

    @property
    def targets(self) -> np.ndarray:
        return np.array([y for *_, y in self._pairs], dtype=np.float32)

    def _view(self, x: torch.Tensor) -> torch.Tensor:
        if not self.augment:
            return x
        x = torch.rot90(x, int(self._rng.integers(4)), dims=(1, 2))
        return torch.flip(x, dims=(2,)) if self._rng.random() < 0.5 else x

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s, i, j, y = self._pairs[index]
        return self._view(self._images[(s, i)]), self._view(self._images[(s, j)]), torch.tensor(y)


@dataclass(frozen=True)
class TrainResult:
    net: SiameseNet
    threshold: float
    metrics: dict[str, float]


def balanced_accuracy(scores: np.ndarray, targets: np.ndarray, threshold: float) -> float:
    """Mean of the recalls of "different" (score above ``threshold``) and "same" pairs."""
    pos, neg = targets > 0.5, targets <= 0.5
    return float(((scores[pos] > threshold).mean() + (scores[neg] <= threshold).mean()) / 2.0)


def choose_threshold(scores: np.ndarray, targets: np.ndarray) -> tuple[float, float]:
    """The threshold on "different" scores with the best balanced accuracy, and that accuracy.

    Candidates are the midpoints between consecutive distinct scores (and the ends); ties go to the
    middle candidate of the best run, the one farthest from both classes.
    """
    if len(scores) == 0 or targets.min() == targets.max():
        raise ValueError("choosing a threshold needs validation pairs of both classes")
    values = np.unique(scores)
    candidates = np.concatenate([[0.0], (values[:-1] + values[1:]) / 2.0, [1.0]])
    acc = np.array([balanced_accuracy(scores, targets, c) for c in candidates])
    best = np.flatnonzero(acc == acc.max())
    return float(candidates[best[len(best) // 2]]), float(acc.max())


def evaluate(net: SiameseNet, data: PairDataset, batch_size: int = 256) -> np.ndarray:
    """Sigmoid "different" scores of every pair of ``data``, in order."""
    net.eval()
    out = []
    with torch.inference_mode():
        for a, b, _ in DataLoader(data, batch_size=batch_size):
            out.append(torch.sigmoid(net(a, b)).numpy())
    return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)


def train(
    pairs_dataset: PairDataset,
    val_dataset: PairDataset,
    *,
    epochs: int = 15,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    num_threads: int = 1,
    progress: Callable[[int, int, float], None] | None = None,
) -> TrainResult:
    """Train a :class:`SiameseNet` (Adam, binary cross-entropy) and pick its threshold on ``val_dataset``.

    ``progress(step, total_steps, loss)`` is called after every batch (the command line draws a bar).
    ``num_threads`` is torch's intra-op thread count while training (restored afterwards). One by
    default: the network is tiny, so extra threads gain little, and on a shared 2-core machine two
    threads measured 16 times slower than one (21.6 s against 1.3 s for the same 30 steps), the
    OpenMP workers spinning against the other load.
    """
    if len(pairs_dataset) == 0:
        raise ValueError("no training pairs: the sequences need frames with one and with several lumens")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        return _train(pairs_dataset, val_dataset, epochs, batch_size, lr, seed, progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(
    pairs_dataset: PairDataset,
    val_dataset: PairDataset,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    progress: Callable[[int, int, float], None] | None,
) -> TrainResult:
    net = untrained_net(seed)
    optimiser = torch.optim.Adam(net.parameters(), lr=lr)
    loss_fn = nn.BCEWithLogitsLoss()
    generator = torch.Generator().manual_seed(seed)
    loader = DataLoader(pairs_dataset, batch_size=batch_size, shuffle=True, generator=generator)
    total = epochs * len(loader)
    step = 0
    for _ in range(epochs):
        net.train()
        for a, b, y in loader:
            optimiser.zero_grad()
            loss = loss_fn(net(a, b), y)
            loss.backward()
            optimiser.step()
            step += 1
            if progress is not None:
                progress(step, total, loss.item())
    scores = evaluate(net, val_dataset)
    threshold, balanced = choose_threshold(scores, val_dataset.targets)
    net.eval()
    return TrainResult(
        net,
        threshold,
        {
            "val_balanced_accuracy": balanced,
            "val_pairs": float(len(val_dataset)),
            "train_pairs": float(len(pairs_dataset)),
        },
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m localization.train_siamese",
        description="Train BronchoTop's switch-verification siamese network on recorded sequences, pick its "
        "threshold on the held-out tail of each sequence, and save weights and threshold.",
        epilog="Each DIR holds frames/000000.png ... (RGB), labels.csv (frame,node) and lumens.json "
        '({"frames": [{"frame": 0, "lumens": [{"node": ..., "box": [x0, y0, x1, y1]}]}]}). ' + EXIT_CODES_HELP,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DIR",
        help="sequence directories (frames/, labels.csv, lumens.json); test-split anatomies "
        "(assets/datasets/splits.yaml) are refused unless --allow-test",
    )
    parser.add_argument(
        "--allow-test",
        action="store_true",
        help="accept test-split sequences too (module D is then no longer unseen on them)",
    )
    parser.add_argument(
        "--out", required=True, type=Path, help="checkpoint to write, e.g. localization/weights/siamese.pt"
    )
    parser.add_argument("--epochs", type=int, default=15, help="passes over the training pairs")
    parser.add_argument("--batch-size", type=int, default=64, help="pairs per optimiser step")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    parser.add_argument("--window", type=int, default=30, help="largest frame distance within a pair")
    parser.add_argument(
        "--pairing",
        choices=PAIRINGS,
        default="node",
        help="what a 'different' pair is: two nodes (node) or one lumen against several (count, the paper's)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="store this threshold instead of the one with the best balanced accuracy on the "
        "validation pairs (both are reported)",
    )
    parser.add_argument("--val-fraction", type=float, default=0.2, help="held-out tail of each sequence")
    parser.add_argument("--seed", type=int, default=0, help="seed for pairing, initialisation and shuffling")
    parser.add_argument("--threads", type=int, default=1, help="torch threads while training")
    args = parser.parse_args(argv)
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        print(f"error: --threshold must be in [0, 1], got {args.threshold}", file=sys.stderr)
        return 2
    try:
        check_output_file(args.out, "--out")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    try:
        if not args.allow_test:
            for d in args.data:
                check_training_sequence(d, read_meta(d))
        sequences = [load_sequence(d) for d in args.data]
        train_set, val_set = PairDataset.from_sequences(
            sequences, window=args.window, val_fraction=args.val_fraction, seed=args.seed, pairing=args.pairing
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{sum(len(s.frames) for s in sequences)} frames, {len(train_set)} training pairs, "
        f"{len(val_set)} validation pairs",
        file=sys.stderr,
    )
    bar = tqdm(total=1, desc="training", unit="batch")

    def progress(step: int, total: int, loss: float) -> None:
        bar.total = total
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{loss:.3f}")

    try:
        result = train(
            train_set,
            val_set,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            seed=args.seed,
            num_threads=args.threads,
            progress=progress,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    threshold = result.threshold if args.threshold is None else args.threshold
    metrics = dict(result.metrics, val_best_threshold=result.threshold)
    if args.threshold is not None:
        metrics["val_balanced_accuracy_at_threshold"] = balanced_accuracy(
            evaluate(result.net, val_set), val_set.targets, threshold
        )
    save_checkpoint(args.out, result.net, threshold, metrics)
    print(
        f"wrote {args.out}: threshold {threshold:.3f} (best on validation {result.threshold:.3f}), "
        "validation balanced accuracy "
        f"{result.metrics['val_balanced_accuracy']:.3f}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    entry(main, "python -m localization.train_siamese")
