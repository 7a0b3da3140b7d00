"""Train baseline B4's frame classifier (ResNet9 over the 15 model nodes) on recorded training sequences.

    python -m localization.train_cnn --data DIR [DIR ...] --out localization/weights/cnn.pt

Each DIR is a sequence folder (``frames/``, ``labels.csv``; see :mod:`localization.sequences`) or a
folder holding several. Test sequences (their ``meta.json`` anatomy in the test split of
``assets/datasets/splits.yaml``, or ``"split": "test"`` in ``meta.json``) are refused unless ``--allow-test``:
B4 is trained on training sequences only.

Choices, and why:

* **Validation** is every fifth block of ``--val-block`` consecutive frames of each sequence (with the
  default ``--val-fraction 0.2``), not the tail of each sequence: a forward sequence ends deep in the
  tree, so holding out its tail would hold out whole classes. Blocks keep near-identical neighbouring
  frames mostly on one side. Validation frames are not trained on; their accuracy (per frame, before
  the filter) is reported and stored in the checkpoint.
* **Augmentation**, per sample: rotation by a uniform angle in +-``--rotate`` degrees (scope roll is
  arbitrary; exact inside the disc the network sees, see :mod:`localization.baselines.keuth`),
  brightness gain and contrast in ``1 +- --brightness`` and ``1 +- --contrast``, and a horizontal flip
  with probability ``--flip`` (0 by default: a mirror image swaps the chirality of the orifices around
  the view, which under arbitrary roll is the one cue left to tell, e.g., the left main bronchus's
  branching point from the right one's).
* **Optimiser**: AdamW with a one-cycle learning-rate schedule and plain cross-entropy, seeded
  (initialisation, shuffling, augmentation); torch's global random state and thread count are
  restored afterwards. One torch thread by default, as for the siamese network (on a shared 2-core
  machine more threads measured slower).
* **Filter parameter**: ``p_move`` is estimated from the training labels
  (:func:`~localization.baselines.keuth.transition_rate`) and stored with the weights.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, entry
from bronchosim.outputs import check_output_file
from bronchosim.splits import check_training_sequence
from localization.baselines.keuth import (
    DEFAULT_INPUT_SIZE,
    CNNCheckpoint,
    ResNet9,
    disc_mask,
    prepare,
    save_checkpoint,
    to_tensor,
    transition_rate,
    untrained_cnn,
)
from localization.sequences import Recording, SequenceError, find_sequences, load_recording
from localization.tree import AirwayTree


@dataclass(frozen=True)
class Augment:
    """Random roll, optional mirror, brightness and contrast of a prepared (disc-masked) image."""

    rotate_deg: float = 180.0
    flip: float = 0.0
    brightness: float = 0.25
    contrast: float = 0.25

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        s = image.shape[0]
        angle = float(rng.uniform(-self.rotate_deg, self.rotate_deg))
        m = cv2.getRotationMatrix2D(((s - 1) / 2.0, (s - 1) / 2.0), angle, 1.0)
        out = cv2.warpAffine(image, m, (s, s), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)).astype(np.float32)
        if rng.random() < self.flip:
            out = out[:, ::-1]
        mask = disc_mask(s)
        mean = float(out.sum() / max(3 * int(mask.sum()), 1))
        out = (out - mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + mean
        out *= rng.uniform(1 - self.brightness, 1 + self.brightness)
        return np.clip(out, 0, 255).astype(np.uint8) * mask


class FrameDataset(Dataset):
    """Prepared frames with their node indices; augmented per sample when ``augment`` is given."""

    def __init__(self, images: np.ndarray, targets: np.ndarray, augment: Augment | None = None, seed: int = 0) -> None:
        self.images = images
        self.targets = np.asarray(targets, dtype=np.int64)
        self.augment = augment
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.targets)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image = self.images[index]
        if self.augment is not None:
            image = self.augment(image, self._rng)
        return to_tensor(image[None])[0], torch.tensor(self.targets[index])


def validation_blocks(n: int, block: int, fraction: float) -> np.ndarray:
    """Boolean mask of the frames held out: one block of ``block`` frames in every ``1 / fraction``."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {fraction}")
    if block < 1:
        raise ValueError(f"val_block must be at least 1, got {block}")
    if fraction == 0.0:
        return np.zeros(n, dtype=bool)
    period = max(2, round(1.0 / fraction))
    return (np.arange(n) // block) % period == period // 2


def load_frames(
    recordings: Sequence[Recording],
    tree: AirwayTree,
    size: int,
    stride: int,
    progress: Callable[[int], None] | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every ``stride``-th frame of each recording, prepared at ``size``, with node indices."""
    images, targets = [], []
    for rec in recordings:
        keep = range(0, len(rec), stride)
        imgs = np.zeros((len(keep), size, size, 3), np.uint8)
        k = 0
        for position, frame in enumerate(rec.frames()):
            if position % stride == 0:
                imgs[k] = prepare(frame, size)
                k += 1
            if progress is not None:
                progress(1)
        images.append(imgs)
        targets.append(np.array([tree.index(rec.labels[p]) for p in keep], dtype=np.int64))
    return images, targets


def accuracy(net: ResNet9, data: FrameDataset, batch_size: int = 256) -> float:
    """Per-frame top-1 accuracy of ``net`` on ``data`` (NaN when empty)."""
    if len(data) == 0:
        return float("nan")
    net.eval()
    correct = 0
    with torch.inference_mode():
        for x, y in DataLoader(data, batch_size=batch_size):
            correct += int((net(x).argmax(dim=1) == y).sum())
    return correct / len(data)


def train(
    train_set: FrameDataset,
    val_set: FrameDataset,
    n_classes: int,
    *,
    epochs: int = 6,
    batch_size: int = 64,
    lr: float = 3e-3,
    seed: int = 0,
    num_threads: int = 1,
    progress: Callable[[int, int, float], None] | None = None,
) -> tuple[ResNet9, dict[str, float]]:
    """Train a :class:`ResNet9`; returns it (in eval mode) with training and validation metrics.

    ``progress(step, total_steps, loss)`` is called after every batch.
    """
    if len(train_set) == 0:
        raise ValueError("no training frames")
    if epochs < 1:
        raise ValueError(f"epochs must be at least 1, got {epochs}")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return _train(train_set, val_set, n_classes, epochs, batch_size, lr, seed, progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(
    train_set: FrameDataset,
    val_set: FrameDataset,
    n_classes: int,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    progress: Callable[[int, int, float], None] | None,
) -> tuple[ResNet9, dict[str, float]]:
    net = untrained_cnn(n_classes, seed)
    loader = DataLoader(
        train_set,
        batch_size=batch_size,
        shuffle=True,
        drop_last=len(train_set) > batch_size,
        generator=torch.Generator().manual_seed(seed),
    )
    total = epochs * len(loader)
    optimiser = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=5e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=lr, total_steps=total)
    loss_fn = nn.CrossEntropyLoss()
    step, running = 0, 0.0
    for _ in range(epochs):
        net.train()
        for x, y in loader:
            optimiser.zero_grad()
            loss = loss_fn(net(x), y)
            loss.backward()
            optimiser.step()
            schedule.step()
            step += 1
            running = loss.item() if step == 1 else 0.95 * running + 0.05 * loss.item()
            if progress is not None:
                progress(step, total, running)
    metrics = {
        "train_loss": running,
        "val_accuracy": accuracy(net, val_set),
        "train_frames": float(len(train_set)),
        "val_frames": float(len(val_set)),
    }
    return net.eval(), metrics


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m localization.train_cnn",
        description="Train baseline B4's ResNet9 frame classifier (15 model nodes) on recorded training "
        "sequences and save it with the transition rate of its online tree filter.",
        epilog="Each DIR is a sequence folder (frames/000000.png ..., labels.csv with frame,node) or a folder "
        "holding several. " + EXIT_CODES_HELP,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DIR",
        help="training sequence folders (test-split anatomies, assets/datasets/splits.yaml, are refused unless "
        "--allow-test)",
    )
    parser.add_argument(
        "--allow-test",
        action="store_true",
        help="accept test-split sequences too (B4 is then no longer unseen on them)",
    )
    parser.add_argument("--out", required=True, type=Path, help="checkpoint to write, e.g. localization/weights/cnn.pt")
    parser.add_argument("--epochs", type=int, default=6, help="passes over the training frames")
    parser.add_argument("--batch-size", type=int, default=64, help="frames per optimiser step")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak AdamW learning rate (one-cycle schedule)")
    parser.add_argument("--size", type=int, default=DEFAULT_INPUT_SIZE, help="network input size in pixels")
    parser.add_argument("--stride", type=int, default=1, help="use every STRIDE-th frame")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="fraction of frames held out (in blocks)")
    parser.add_argument("--val-block", type=int, default=50, help="frames per held-out block")
    parser.add_argument("--rotate", type=float, default=180.0, help="largest augmentation rotation, degrees")
    parser.add_argument("--flip", type=float, default=0.0, help="probability of a horizontal flip")
    parser.add_argument("--brightness", type=float, default=0.25, help="brightness gain range 1 +- this")
    parser.add_argument("--contrast", type=float, default=0.25, help="contrast range 1 +- this")
    parser.add_argument("--seed", type=int, default=0, help="seed for initialisation, shuffling, augmentation")
    parser.add_argument("--threads", type=int, default=1, help="torch threads while training")
    args = parser.parse_args(argv)

    from tqdm import tqdm

    tree = AirwayTree.load()
    try:
        if args.size < 16 or args.stride < 1 or args.threads < 1:
            raise ValueError("--size must be at least 16, --stride and --threads at least 1")
        check_output_file(args.out, "--out")
        recordings = [load_recording(d, tree) for d in find_sequences(args.data)]
        if not args.allow_test:
            for rec in recordings:
                check_training_sequence(rec.path, rec.meta)
        masks = [
            validation_blocks(len(range(0, len(r), args.stride)), args.val_block, args.val_fraction) for r in recordings
        ]
    except ValueError as exc:  # SequenceError included
        print(f"error: {exc}", file=sys.stderr)
        return 2
    reading = tqdm(total=sum(len(r) for r in recordings), desc="reading frames", unit="frame", file=sys.stderr)
    try:
        images, targets = load_frames(recordings, tree, args.size, args.stride, progress=reading.update)
    except SequenceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        reading.close()
    all_images, all_targets, val = np.concatenate(images), np.concatenate(targets), np.concatenate(masks)
    augment = Augment(args.rotate, args.flip, args.brightness, args.contrast)
    train_set = FrameDataset(all_images[~val], all_targets[~val], augment, seed=args.seed)
    val_set = FrameDataset(all_images[val], all_targets[val])
    p_move = transition_rate(tree, [r.labels for r in recordings])
    print(
        f"{len(recordings)} sequences: {len(train_set)} training frames, {len(val_set)} validation frames, "
        f"p_move {p_move:.4f}",
        file=sys.stderr,
    )
    bar = tqdm(total=1, desc="training", unit="batch", file=sys.stderr)

    def progress(step: int, total: int, loss: float) -> None:
        bar.total = total
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{loss:.3f}")

    try:
        net, metrics = train(
            train_set,
            val_set,
            len(tree.nodes),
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
    provenance = {
        "sequences": [str(r.path) for r in recordings],
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    save_checkpoint(args.out, CNNCheckpoint(net, tree.nodes, args.size, p_move, metrics), provenance)
    print(
        f"wrote {args.out}: validation accuracy {metrics['val_accuracy']:.3f} (per frame, before the filter)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    entry(main, "python -m localization.train_cnn")
