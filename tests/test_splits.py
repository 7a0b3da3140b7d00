"""The benchmark protocol: the anatomy splits of ``assets/datasets/splits.yaml``, the set files that agree with
them, the tuning and training commands that refuse test anatomies, per-entry looks and breathing in set
files, and ``localization.evaluate``'s per-split averages."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import yaml

from bronchosim.cli import InputError
from bronchosim.splits import (
    SPLITS,
    SPLITS_FILE,
    check_not_test,
    check_training_sequence,
    load_splits,
    sequence_split,
    split_of,
)
from envs.appearance import AppearanceConfig
from envs.record import _plan_set, load_set
from localization.sequences import write_recording
from localization.synthetic import CARINA, synthetic_frame
from tests.conftest import command, refused

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT / "assets" / "datasets"
SET_FILES = sorted(p for p in DATASETS.glob("*.yaml") if p.name != "splits.yaml")
HELDOUT = DATASETS / "heldout_test.yaml"


# --- the splits file ----------------------------------------------------------------------------------------


def test_the_splits_file_holds_the_project_conventions():
    splits = load_splits()
    assert set(splits.values()) == set(SPLITS)
    for anatomies, split in (
        ((21, 26, 50, 61, 90, "patient1:7"), "train"),
        ((51, 60, "patient2:7"), "validation"),
        ((11, 14, 101, 110, 111, 120, 201, 224, "patient1", "patient2"), "test"),
        ((0, 1, 2, 3, 15, 91, 121, 225, "patient1:8", "patient3"), None),
    ):
        for anatomy in anatomies:
            assert split_of(anatomy) == split, anatomy
    assert split_of("201") == "test" and split_of(" patient1 ") == "test"  # as meta.json or a set file writes them
    assert split_of(True) is None and split_of(None) is None and split_of(2.0) is None


def test_no_anatomy_lies_in_two_splits():
    raw = yaml.safe_load(SPLITS_FILE.read_text())
    listed = {split: set() for split in raw}
    for anatomy, split in load_splits().items():
        listed[split].add(anatomy)
    for a in SPLITS:
        for b in SPLITS:
            assert a == b or not listed[a] & listed[b], (a, b)
    assert sum(map(len, listed.values())) == len(load_splits())


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("train: [21-30]\ntest: [25]\n", "anatomy 25 is in both train and test"),
        ("train: [21]\nheld: [3]\n", "unknown split 'held'"),
        ("train: 21\n", "expected a list of anatomies"),
        ("train: [30-21]\n", "'30-21' is an empty span"),
        ("train: [-4]\n", "-4 is not an anatomy"),
        ("[1, 2]\n", "expected a mapping of splits"),
    ],
)
def test_a_bad_splits_file_is_one_line_naming_the_file(tmp_path, text, fragment):
    path = tmp_path / "splits.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_splits(path)
    assert str(path) in str(err.value) and fragment in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("path", SET_FILES, ids=lambda p: p.name)
def test_every_set_file_entry_lies_in_the_split_it_claims(path):
    """An entry of split train, validation or test has its anatomy in that split; the other entries
    (closedloop, switch: training data of the localizer) never use a test or validation anatomy."""
    for spec in load_set(path):
        split = split_of(spec.anatomy)
        if spec.split in SPLITS:
            assert split == spec.split, (spec.name, spec.anatomy, split)
        else:
            assert split == "train", (spec.name, spec.anatomy, split)


def test_the_navigation_anatomies_agree_with_the_splits():
    from agents.evaluate import EVAL_ANATOMIES
    from agents.train import DEFAULT_ANATOMIES, EVALUATION_ANATOMIES, VALIDATION_ANATOMIES

    assert {split_of(a) for a in DEFAULT_ANATOMIES} == {"train"}
    assert {split_of(a) for a in VALIDATION_ANATOMIES} == {"validation"}
    assert {split_of(a) for a in (*EVALUATION_ANATOMIES, *EVAL_ANATOMIES)} == {"test"}


def test_the_held_out_test_set_is_large_spread_and_new():
    specs = load_set(HELDOUT)
    anatomies = {s.anatomy for s in specs}
    assert len(specs) >= 40 and len(anatomies) >= 20
    assert {s.split for s in specs} == {"test"} and {split_of(a) for a in anatomies} == {"test"}
    assert anatomies.isdisjoint({s.anatomy for p in SET_FILES if p != HELDOUT for s in load_set(p)})
    from localization.tree import AirwayTree

    tree = AirwayTree.load()
    targets = set(tree.nodes) - {tree.root}
    assert {s.target for s in specs} == targets  # all 14 nodes below the trachea
    for profile in ("forward", "forward-backward"):
        assert {s.target for s in specs if s.profile == profile} == targets
        assert sum(s.profile == profile for s in specs) == len(specs) // 2
    varied = [s for s in specs if s.appearance.level == "strong"]
    assert len(varied) >= len(specs) // 3 and all(s.breathing == 10.0 for s in varied)
    assert {s.target for s in varied} == targets
    assert all(s.appearance == AppearanceConfig() and s.breathing == 0.0 for s in specs if s not in varied)


# --- the check helpers --------------------------------------------------------------------------------------


def test_the_check_names_the_anatomy_and_its_split():
    check_not_test(21)
    check_not_test(55)
    check_not_test(3)
    with pytest.raises(InputError, match=r"^run 7: anatomy 201 is in the test split \(assets/datasets/splits.yaml\)"):
        check_not_test(201, "run 7")
    with pytest.raises(InputError, match="give --allow-held-out"):
        check_not_test("patient2", flag="--allow-held-out")


def test_a_sequence_is_a_test_sequence_by_its_anatomy_or_its_meta_split():
    check_training_sequence("s", {"anatomy": 21, "split": "train"})
    check_training_sequence("s", None)
    with pytest.raises(InputError, match="s: anatomy 201 is in the test split"):
        check_training_sequence("s", {"anatomy": 201, "split": "train"})  # the anatomy decides, whatever the set says
    with pytest.raises(InputError, match='s: a test sequence \\(meta.json "split": "test"\\)'):
        check_training_sequence("s", {"split": "test"})
    assert sequence_split({"anatomy": 21, "split": "closedloop"}) == "train"
    assert sequence_split({"anatomy": 3, "split": "closedloop"}) == "closedloop"
    assert sequence_split({"anatomy": 3}) is None and sequence_split(None) is None


# --- per-entry appearance and breathing ---------------------------------------------------------------------


def write_set(path: Path, *extras: str) -> Path:
    """A set file of one entry per ``extras`` (fields appended to a good entry), named a0, a1, ..."""
    path.write_text(
        "sequences:\n"
        + "".join(
            f"  - {{name: a{k}, split: train, anatomy: 21, target: LMB, profile: forward, seed: 0{e}}}\n"
            for k, e in enumerate(extras)
        )
    )
    return path


def test_set_entries_may_give_their_own_appearance_and_breathing(tmp_path, tree):
    path = write_set(tmp_path / "set.yaml", ", appearance: strong, breathing: 10", ", appearance: 'mild:blur'", "")
    mild = AppearanceConfig("mild")
    args = argparse.Namespace(
        set=path, out=tmp_path / "out", force=False, localizer="default", appearance=mild, breathing=3.0
    )
    (strong, _, _), (mild_blur, _, _), (plain, _, _) = _plan_set(args, tree)
    assert (strong.appearance.level, strong.breathing) == ("strong", 10.0)
    assert mild_blur.appearance == AppearanceConfig.parse("mild:blur") and mild_blur.breathing == 3.0
    assert plain.appearance == AppearanceConfig("mild") and plain.breathing == 3.0  # the command's options


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (", appearance: loud", "field 'appearance': unknown appearance level 'loud'"),
        (", appearance: 3", "field 'appearance': 3 is not a level name"),
        (", breathing: 100", "field 'breathing': breathing amplitude must be a number of mm from 0"),
        (", breathing: ten", "field 'breathing'"),
        (", breathing: -1", "field 'breathing'"),
        (", looks: strong", "unknown field 'looks'"),
    ],
)
def test_a_bad_appearance_or_breathing_field_is_one_line_naming_it(tmp_path, extra, fragment):
    path = write_set(tmp_path / "set.yaml", extra)
    result = command("envs.record", "--set", str(path), "--out", str(tmp_path / "out"))
    line = refused(result, f"{path}: sequence 0", fragment)
    assert "\n" not in line and not (tmp_path / "out").exists()


# --- a real recording in a test anatomy, refused by every tuning and training command -----------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """One short sequence recorded by envs.record in the held-out anatomy 201 with strong looks and breathing;
    its set entry claims the train split, so only its anatomy makes it a test sequence."""
    root = tmp_path_factory.mktemp("rec")
    path = root / "set.yaml"
    path.write_text(
        "sequences:\n  - {name: s, split: train, anatomy: 201, target: LMB, profile: forward, seed: 3, "
        "appearance: strong, breathing: 10}\n"
    )
    result = command("envs.record", "--set", str(path), "--out", str(root / "out"))
    assert result.returncode == 0, result.stderr
    return root / "out" / "train" / "s"


def test_the_recording_keeps_the_entrys_appearance_and_breathing(recorded):
    meta = json.loads((recorded / "meta.json").read_text())
    assert meta["anatomy"] == 201 and meta["split"] == "train"
    assert meta["appearance"]["level"] == "strong" and meta["breathing"]["amplitude_mm"] == 10.0


@pytest.mark.parametrize(
    "module",
    ["localization.tuning", "localization.train_siamese", "localization.train_detector", "localization.train_cnn"],
)
def test_tuning_and_training_commands_refuse_a_test_anatomy(recorded, tmp_path, module):
    out = tmp_path / "w.pt"
    args = ["--data", str(recorded)] + ([] if module == "localization.tuning" else ["--out", str(out)])
    refused(command(module, *args), str(recorded), "anatomy 201 is in the test split", "--allow-test")
    assert not out.exists()
    assert "--allow-test" in command(module, "--help").stdout


def test_allow_test_lets_a_test_sequence_through(recorded):
    from localization import tuning

    with pytest.raises(InputError, match="anatomy 201"):
        tuning.load_sequences([recorded])
    (seq,) = tuning.load_sequences([recorded], allow_test=True)
    assert seq.meta["anatomy"] == 201 and len(seq.frames) == seq.meta["frames"]


def test_policy_training_refuses_test_anatomies(tmp_path):
    out = tmp_path / "p.zip"
    result = command("agents.train", "--anatomies", "21,201-202", "--demos", "1", "--timesteps", "0", "--out", str(out))
    refused(result, "201, 202 are test anatomies (the test split of assets/datasets/splits.yaml)", "--allow-held-out")
    result = command("agents.train", "--anatomies", "patient1", "--demos", "1", "--timesteps", "0", "--out", str(out))
    refused(result, "patient1 is a test anatomy")
    assert not out.exists()


# --- localization.evaluate per split ------------------------------------------------------------------------


def test_evaluate_reports_the_average_of_each_split(tmp_path, capsys):
    from bronchosim.cli import run
    from localization.evaluate import main

    def sequence(name: str, meta: dict | None, count: int) -> None:
        frames, labels = [], []
        for k in range(6):
            frame, _ = synthetic_frame(lumens=CARINA[:count], seed=count, noise_seed=k)
            frames.append(frame)
            labels.append("TRA" if count == 2 else "LMB")
        write_recording(tmp_path / "data" / name, frames, labels, None, meta)

    sequence("a_test", {"anatomy": 201, "split": "train"}, 2)  # the anatomy's split wins over meta.json's
    sequence("b_test", {"anatomy": "patient1", "split": "test"}, 1)
    sequence("c_train", {"anatomy": 21, "split": "closedloop"}, 2)
    sequence("d_named", {"anatomy": 3, "split": "closedloop"}, 1)  # no split: meta.json's name
    sequence("e_none", None, 2)
    code = run(main, ["--data", str(tmp_path / "data"), "--methods", "BT,B1", "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert code == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert [s["split"] for s in report["sequences"]] == ["test", "test", "train", "closedloop", "unassigned"]
    assert list(report["splits"]) == ["train", "test", "closedloop", "unassigned"]
    test = report["splits"]["test"]
    assert test["sequences"] == 2 and test["frames"] == 12
    for m in ("BT", "B1"):
        accuracies = [s["accuracy"][m] for s in report["sequences"][:2]]
        assert test["average_accuracy"][m] == pytest.approx(sum(accuracies) / 2)
        assert report["splits"]["unassigned"]["average_accuracy"][m] == report["sequences"][4]["accuracy"][m]
    assert set(report) >= {"format", "sequences", "average_accuracy", "latency_ms", "detection", "provenance"}
    assert "  test split (2)" in out and "  unassigned split (1)" in out
