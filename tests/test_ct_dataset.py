"""The CT benchmark set ``assets/datasets/ct.yaml``: it parses, its names are plain folder names that say the
split, its anatomies are the imported CT airways or seeded variations of them (test: the base patients only),
its targets and profiles exist, and one entry records through the real recorder.

patient1 is imported into a temporary cache once per test session (``ct_cache`` of conftest, never the
user's); the other patient's mask is checked to be there to import.
"""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import pytest

from envs.anatomy.registry import parse_anatomy
from envs.appearance import AppearanceConfig
from envs.motion import load_profile
from envs.record import load_set, plain_name, record_sequence
from localization.tree import AirwayTree

ROOT = Path(__file__).resolve().parents[1]
SET = ROOT / "assets" / "datasets" / "ct.yaml"
AIRWAYS = ROOT.parent / "shared" / "data" / "airways"
SPLIT_PREFIX = {"test": "test", "train": "train", "validation": "val"}


@pytest.fixture(scope="module")
def specs():
    return load_set(SET)


def _base(anatomy: int | str) -> str:
    return str(anatomy).partition(":")[0]


def test_set_parses_with_plain_names_and_clear_splits(specs) -> None:
    assert 6 <= len(specs) <= 16
    for s in specs:
        assert plain_name(s.name, "name") == s.name and ":" not in s.name
        assert s.split in SPLIT_PREFIX and s.name.startswith(SPLIT_PREFIX[s.split])
        assert s.policy is None and s.profile in ("forward", "forward-backward")
    assert {s.profile for s in specs if s.split == "test"} == {"forward", "forward-backward"}


def test_test_split_is_the_base_patients_and_variations_are_training(specs) -> None:
    for s in specs:
        assert isinstance(s.anatomy, str) and _base(s.anatomy) in ("patient1", "patient2")
        assert (":" not in s.anatomy) == (s.split == "test"), s.name
    assert {s.anatomy for s in specs if s.split == "test"} == {"patient1", "patient2"}
    assert all(":" in s.anatomy for s in specs if s.split != "test")


def test_targets_and_profiles_exist(specs) -> None:
    tree = AirwayTree.load()
    for s in specs:
        assert tree.resolve_target(s.target) == s.target
        assert load_profile(s.profile, tree).name == s.profile
    assert len({s.target for s in specs}) >= 5


def test_anatomies_are_importable_or_valid_specs(specs, ct_cache) -> None:
    for s in specs:
        assert (AIRWAYS / _base(s.anatomy) / "bronchialTree.nii.gz").is_file(), s.anatomy
        if _base(s.anatomy) == "patient1":
            assert parse_anatomy(s.anatomy) == s.anatomy


def test_an_entry_records_20_frames(specs, ct_cache, tmp_path) -> None:
    spec = next(s for s in specs if s.anatomy == "patient1")
    short = tmp_path / "short.yaml"  # the entry's own profile runs for hundreds of frames
    short.write_text("name: short\nsegments:\n  - {type: roll, angle_deg: 15, rate_deg_s: 30}\n")  # 15 frames
    spec = replace(spec, profile=str(short), appearance=AppearanceConfig.parse("strong"), breathing=10.0)
    out = tmp_path / "seq"
    meta = record_sequence(spec, out, max_frames=20, image_size=64)
    assert 10 <= meta["frames"] <= 20
    assert meta["anatomy"] == "patient1" and meta["split"] == "test" and meta["name"] == spec.name
    assert meta["appearance"]["level"] == "strong" and meta["breathing"]["amplitude_mm"] == 10.0
    assert len(list((out / "frames").glob("*.png"))) == meta["frames"]
    with open(out / "labels.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["node"] for r in rows] == ["TRA"] * meta["frames"]
    assert json.loads((out / "meta.json").read_text())["frames"] == meta["frames"]
