"""``python -m localization.detect``: JSON boxes for image files, exit 2 on unreadable ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from localization.synthetic import synthetic_frame
from localization.tracking import iou_matrix
from localization.types import Box

ROOT = Path(__file__).resolve().parents[1]


def detect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "localization.detect", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def write_png(path: Path, rgb: np.ndarray) -> str:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return str(path)


@pytest.mark.parametrize("detector", ["kmeans", "levelset", "refit"])
def test_prints_boxes_of_each_image_in_its_own_pixels(tmp_path, detector):
    small, small_truth = synthetic_frame(256, 256)
    large, large_truth = synthetic_frame(800, 600, mask="octagon", seed=2)
    a, b = write_png(tmp_path / "a.png", small), write_png(tmp_path / "b.png", large)
    result = detect(a, b, "--detector", detector)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert list(out) == [a, b]
    for name, truth in ((a, small_truth), (b, large_truth)):
        boxes = [Box(*b) for b in out[name]]
        assert all(isinstance(v, int) for b in out[name] for v in b)
        assert len(boxes) == len(truth) and (iou_matrix(truth, boxes).max(axis=1) > 0.5).all()


def test_image_without_lumens_gives_an_empty_list(tmp_path):
    path = write_png(tmp_path / "wall.png", synthetic_frame(lumens=(), mask="round")[0])
    result = detect(path)
    assert result.returncode == 0 and json.loads(result.stdout) == {path: []}


def test_missing_or_unreadable_file_exits_2_with_one_line(tmp_path):
    good = write_png(tmp_path / "a.png", synthetic_frame()[0])
    missing = str(tmp_path / "nope.png")
    result = detect(good, missing)
    assert result.returncode == 2 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and missing in lines[0] and "Traceback" not in result.stderr
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG but not really")
    result = detect(str(junk))
    assert result.returncode == 2 and str(junk) in result.stderr and "Traceback" not in result.stderr
    result = detect(str(tmp_path))  # a directory
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_help():
    result = detect("--help")
    assert result.returncode == 0 and "JSON" in result.stdout and "IMAGE" in result.stdout


def test_missing_scorer_weights_exit_2_with_one_line(tmp_path, monkeypatch, capsys):
    from localization import level_sets
    from localization.detect import main

    monkeypatch.setattr(level_sets, "DEFAULT_WEIGHTS", tmp_path / "none.npz")
    path = write_png(tmp_path / "a.png", synthetic_frame()[0])
    assert main([path, "--detector", "levelset"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.strip().splitlines() == [err.strip()] and "none.npz: no lumen scorer weights" in err
