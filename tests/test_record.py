"""Recorded sequences: the documented format, ground-truth lumens, atomic writing, bad input."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from envs.record import SequenceSpec, detour_for, main, record_sequence
from localization.tree import AirwayTree


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "rmb"
    meta = record_sequence(SequenceSpec(anatomy=0, target="RMB", profile="forward", seed=0), out)
    return out, meta


def test_sequence_has_the_documented_files(sequence) -> None:
    out, meta = sequence
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == meta["frames"] > 300  # forward at 6 mm/s: hundreds of frames
    assert frames[0].name == "000000.png"
    assert cv2.imread(str(frames[0])).shape == (256, 256, 3)
    rows = list(csv.DictReader(open(out / "labels.csv")))
    assert list(rows[0]) == ["frame", "node"] and len(rows) == len(frames)
    assert rows[0]["node"] == "TRA" and rows[-1]["node"] == "RMB"
    assert meta["target"] == "RMB" and meta["profile"] == "forward" and meta["nodes_visited"] == ["TRA", "RMB"]
    assert json.loads((out / "meta.json").read_text())["anatomy"] == 0


def test_ground_truth_lumens_are_dark_boxes_inside_the_frame(sequence) -> None:
    out, _ = sequence
    frames = json.loads((out / "lumens.json").read_text())["frames"]
    nodes = set(AirwayTree.load().nodes)
    counted = 0
    for entry in frames[::25]:
        gray = cv2.cvtColor(cv2.imread(str(out / "frames" / f"{entry['frame']:06d}.png")), cv2.COLOR_BGR2GRAY)
        for lumen in entry["lumens"]:
            x0, y0, x1, y1 = lumen["box"]
            assert 0 <= x0 < x1 <= 256 and 0 <= y0 < y1 <= 256
            assert lumen["node"] in nodes
            # the box holds the darkest part of the frame
            assert gray[y0:y1, x0:x1].min() <= np.percentile(gray, 5)
            counted += 1
    assert counted > 0
    # above the carina at the end: the RMB's lumen(s) ahead, or in it the lumens of its branching point
    assert frames[-1]["lumens"]


def test_interrupted_recording_leaves_nothing(tmp_path) -> None:
    out = tmp_path / "never"
    with pytest.raises(RuntimeError, match="not reached"):
        record_sequence(SequenceSpec(anatomy=0, target="RB9+10", profile="forward", seed=0), out, max_frames=20)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_forward_backward_detours_off_the_path(tree) -> None:
    assert detour_for(tree, "LB4+5") == "LB1+2"
    assert detour_for(tree, "LB1+2") == "LB4+5"
    assert detour_for(tree, "RLL7") == "RB4+5"
    assert detour_for(tree, "LMB") == "RMB"


def test_bad_arguments_exit_2(tmp_path, capsys) -> None:
    assert main(["--target", "LB11", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "LB11" in err and "LB4+5" in err
    bad_set = tmp_path / "set.yaml"
    bad_set.write_text("sequences:\n  - {name: a, split: test, anatomy: 1, target: RMB, seed: 0}\n")
    assert main(["--set", str(bad_set), "--out", str(tmp_path / "y")]) == 2
    assert "profile" in capsys.readouterr().err
    bad_set.write_text("sequences:\n  - {name: a, split: cl, anatomy: 1, target: RMB, policy: greedy, seed: 0}\n")
    assert main(["--set", str(bad_set), "--out", str(tmp_path / "y")]) == 2
    assert "greedy" in (err := capsys.readouterr().err) and "scripted" in err
    assert main(["--policy", "scripted", "--profile", "forward", "--out", str(tmp_path / "z")]) == 2
    assert "--profile or --policy" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_policy_recording_keeps_the_frames_the_localizer_saw(tmp_path) -> None:
    from agents.scripted import ScriptedPolicy
    from envs.bronchoscopy_env import BronchoscopyEnv
    from localization.pipeline import BronchoTop

    out = tmp_path / "cl"
    meta = record_sequence(SequenceSpec(anatomy=0, target="RMB", profile="", seed=0, policy="scripted"), out, max_frames=80)
    assert meta["policy"] == "scripted" and meta["profile"] == "policy:scripted" and meta["profile_content"] is None
    assert meta["frames"] == 80 and meta["reached"] is False  # stopped by max_frames, kept all the same
    env = BronchoscopyEnv("RMB", anatomy=0)
    policy = ScriptedPolicy(env.tree)
    obs, _ = env.reset(seed=0)
    live = [env.estimate.probabilities]
    for _ in range(79):
        obs, *_ = env.step(policy.act(obs))
        live.append(env.estimate.probabilities)
    env.close()
    replay = BronchoTop()
    for k, path in enumerate(sorted((out / "frames").glob("*.png"))):
        estimate = replay.update(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
        np.testing.assert_allclose(estimate.probabilities, live[k], atol=1e-9)


def test_policy_recording_ends_at_the_target(tmp_path) -> None:
    meta = record_sequence(SequenceSpec(anatomy=0, target="RMB", profile="", seed=0, policy="scripted"), tmp_path / "cl")
    rows = list(csv.DictReader(open(tmp_path / "cl" / "labels.csv")))
    assert meta["reached"] is True and rows[-1]["node"] == "RMB" and rows[-2]["node"] != "RMB"
    assert meta["nodes_visited"][0] == "TRA" and len(rows) == meta["frames"]
