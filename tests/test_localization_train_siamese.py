"""Siamese training on a tiny synthetic recorded sequence: data format, pairs, threshold, checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from localization.switch import SwitchVerifier
from localization.synthetic import CARINA, synthetic_frame, warp
from localization.train_siamese import PairDataset, choose_threshold, load_sequence, main, make_pairs

# (node, number of lumens) blocks, like a descent: carina, inside LMB, LMB's branching point, TriLUL.
BLOCKS = [("TRA", 2), ("LMB", 1), ("LMB", 2), ("TriLUL", 1), ("TriLUL", 2), ("LB1+2", 1)]


def write_sequence(directory: Path, blocks=BLOCKS, per_block: int = 12, seed: int = 0) -> Path:
    (directory / "frames").mkdir(parents=True)
    rows, lumens = ["frame,node"], []
    index = 0
    for b, (node, count) in enumerate(blocks):
        for k in range(per_block):
            layout = CARINA[:count] if count < 2 else CARINA
            frame, boxes = synthetic_frame(lumens=layout, seed=seed + b, noise_seed=index)
            scale = 1.0 + 0.02 * k
            frame = warp(frame, scale)
            cv2.imwrite(str(directory / "frames" / f"{index:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            rows.append(f"{index},{node}")
            lumens.append({"frame": index, "lumens": [{"node": node, "box": list(map(int, bx))} for bx in boxes]})
            index += 1
    (directory / "labels.csv").write_text("\n".join(rows) + "\n")
    (directory / "lumens.json").write_text(json.dumps({"frames": lumens}))
    return directory


def test_load_sequence_reads_the_recorder_format(tmp_path):
    seq = load_sequence(write_sequence(tmp_path / "seq", per_block=3))
    assert len(seq.frames) == 18 and seq.frames[0].shape == (256, 256) and seq.frames[0].dtype == np.uint8
    assert seq.nodes[:4] == ["TRA", "TRA", "TRA", "LMB"] and seq.counts[:4] == [2, 2, 2, 1]


def test_malformed_sequences_are_reported(tmp_path):
    d = write_sequence(tmp_path / "seq", per_block=2)
    (d / "frames" / "000003.png").unlink()
    with pytest.raises(ValueError, match="000003.png"):
        load_sequence(d)
    (d / "lumens.json").unlink()
    with pytest.raises(ValueError, match="lumens.json"):
        load_sequence(d)


def test_pairs_are_one_vs_several_lumens_or_same_count_at_the_same_node(tmp_path):
    seq = load_sequence(write_sequence(tmp_path / "seq", per_block=4))
    pairs = make_pairs(seq, range(len(seq.frames)), window=6, rng=np.random.default_rng(0))
    assert pairs and {y for *_, y in pairs} == {0.0, 1.0}
    for i, j, y in pairs:
        assert abs(i - j) <= 6 and i != j
        if y == 1.0:
            assert (seq.counts[i] > 1) != (seq.counts[j] > 1)
        else:
            assert (seq.counts[i] > 1) == (seq.counts[j] > 1) and seq.nodes[i] == seq.nodes[j]


def test_node_pairs_straddle_a_location_change_or_stay_at_one_node(tmp_path):
    seq = load_sequence(write_sequence(tmp_path / "seq", per_block=4))
    pairs = make_pairs(seq, range(len(seq.frames)), window=6, rng=np.random.default_rng(0), pairing="node")
    assert {y for *_, y in pairs} == {0.0, 1.0}
    assert all(abs(i - j) <= 6 and (seq.nodes[i] != seq.nodes[j]) == (y == 1.0) for i, j, y in pairs)
    # LMB with one lumen against LMB with two is "same" here (one node), "different" by count.
    assert any(y == 0.0 and seq.counts[i] != seq.counts[j] for i, j, y in pairs)
    with pytest.raises(ValueError, match="pairing"):
        make_pairs(seq, range(4), window=6, rng=np.random.default_rng(0), pairing="lumens")


def test_threshold_maximises_balanced_accuracy():
    scores = np.array([0.1, 0.2, 0.3, 0.6, 0.7, 0.9])
    targets = np.array([0, 0, 0, 1, 1, 1], dtype=np.float32)
    threshold, acc = choose_threshold(scores, targets)
    assert 0.3 < threshold < 0.6 and acc == 1.0
    with pytest.raises(ValueError):
        choose_threshold(scores, np.zeros(6, np.float32))


def test_cli_trains_and_writes_a_checkpoint_the_verifier_loads(tmp_path):
    data = [write_sequence(tmp_path / "a", per_block=8, seed=0), write_sequence(tmp_path / "b", per_block=8, seed=10)]
    out = tmp_path / "weights" / "siamese.pt"
    assert main(["--data", *map(str, data), "--out", str(out), "--epochs", "10", "--window", "15"]) == 0
    verifier = SwitchVerifier(out)
    assert 0.0 <= verifier.threshold <= 1.0
    # On frames it has not seen (another wall texture) the trained verifier calls a branching-point
    # view and a one-lumen view different, and two views with the same count not.
    two, _ = synthetic_frame(lumens=CARINA, seed=99)
    one, _ = synthetic_frame(lumens=CARINA[:1], seed=99)
    two_b, _ = synthetic_frame(lumens=CARINA, seed=99, noise_seed=5)
    gray = [cv2.cvtColor(warp(f, 1.04), cv2.COLOR_RGB2GRAY) for f in (two, one, two_b)]
    assert verifier.score(gray[0], gray[1]) > verifier.threshold >= verifier.score(gray[0], gray[2])


def test_cli_reports_bad_data_without_a_traceback(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "w.pt")]) == 2
    assert "missing" in capsys.readouterr().err


def test_split_keeps_validation_frames_out_of_training(tmp_path):
    seq = load_sequence(write_sequence(tmp_path / "seq", per_block=5))
    train, val = PairDataset.from_sequences([seq], window=8, val_fraction=0.25)
    cut = round(len(seq.frames) * 0.75)
    assert train.pairs and val.pairs
    assert all(i < cut and j < cut for _, i, j, _ in train.pairs)
    assert all(i >= cut and j >= cut for _, i, j, _ in val.pairs)
