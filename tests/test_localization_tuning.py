"""The tuning command's replay with another module A, the ground truth included, on synthetic training folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from localization import tuning
from localization.detection import LumenDetector
from localization.detectors import GroundTruthBoxes
from localization.sequences import write_recording
from localization.synthetic import CARINA, synthetic_frame, warp, warp_box


def write_training_sequence(directory: Path, *, lumens: bool = True) -> Path:
    """Zoom towards the carina's two lumens, then into one: TRA, then LMB; a training-split folder."""
    frames, labels, boxes = [], [], []
    for node, count in (("TRA", 2), ("LMB", 1)):
        for k in range(10):
            frame, truth = synthetic_frame(lumens=CARINA[:count], seed=count, noise_seed=len(frames))
            frames.append(warp(frame, 1.03**k))
            labels.append(node)
            boxes.append([warp_box(b, 256, 256, 1.03**k) for b in truth])
    return write_recording(directory, frames, labels, boxes if lumens else None, {"split": "train"})


@pytest.fixture(scope="module")
def training(tmp_path_factory) -> list[tuning.LoadedSequence]:
    return tuning.load_sequences([write_training_sequence(tmp_path_factory.mktemp("train") / "seq")])


def test_the_truth_detector_replays_each_frames_ground_truth_boxes(training):
    replay = tuning.Replay.record(training, GroundTruthBoxes())
    for seq in training:
        expected = [(list(seq.lumens[i]), list(seq.lumens[i])) for i in seq.indices]
        assert replay.boxes[seq.name] == expected  # this frame's boxes, not the previous frame's
        assert len(replay.flows[seq.name]) == len(seq.frames) - 1


def test_each_replayed_sequence_finds_its_own_field_of_view(tmp_path):
    # Two sequences behind an octagonal mask: the detector's field of view is a stream's state, so the
    # second sequence estimates its own instead of inheriting the first one's.
    seqs = []
    for k in range(2):
        frames = [synthetic_frame(mask="octagon", seed=k, noise_seed=i)[0] for i in range(3)]
        seqs.append(write_recording(tmp_path / f"seq{k}", frames, ["TRA"] * 3, None, {"split": "train"}))
    detector = LumenDetector()
    tuning.Replay.record(tuning.load_sequences(seqs), detector)
    assert detector.fov_tracker.estimates == 2


def test_the_localizer_stage_runs_its_grid_alone_on_another_detector(training):
    lines: list[str] = []
    grid = {
        "min_hits": (1, 3),
        "p_forward": (0.005,),
        "miss_strong": (0.8,),
        "miss_weak": (0.9,),
        "grandchild_strong": (True,),
    }
    best = tuning.tune_localizer(training, grid, out=lines.append, detector=GroundTruthBoxes())
    assert best in tuning.grid_points(grid)
    assert not any(line.startswith("localizer detector") for line in lines)  # no K-means candidates
    assert sum(line.startswith("localizer {") for line in lines) == 2 and lines[-1].startswith("best localizer")


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--detector", "truth"], "--detector truth is for --stage localizer or switch"),
        (["--detector", "levelset", "--stage", "detection"], "--detector levelset is for --stage localizer or switch"),
    ],
)
def test_the_detector_option_is_refused_for_the_detection_stage(training, tmp_path, capsys, args, fragment):
    folder = write_training_sequence(tmp_path / "seq")
    assert tuning.main(["--data", str(folder), *args]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [err.strip()] and fragment in err


def test_the_truth_detector_needs_ground_truth_boxes(tmp_path, capsys):
    folder = write_training_sequence(tmp_path / "bare", lumens=False)
    assert tuning.main(["--data", str(folder), "--stage", "localizer", "--detector", "truth"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [err.strip()] and "bare: no lumens.json; --detector truth needs" in err
