"""The localizer presets: ``default`` is what ships (``BronchoTop()``), ``paper`` the paper's modules as
written, and ``--localizer paper|default`` on every command that runs the localizer."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from bronchosim.cli import run
from localization.association import associate_paper, paper_layouts
from localization.bayes import Observation, TopologicalFilter
from localization.pipeline import BronchoTop
from localization.presets import PRESETS, LocalizerConfig, preset
from localization.sequences import write_recording
from localization.switch import SwitchVerifier
from localization.types import Box, Direction, Track


def _run(loc: BronchoTop, frames: list[np.ndarray]) -> list[tuple[str, np.ndarray, tuple]]:
    loc.reset()
    out = []
    for f in frames:
        e = loc.update(f)
        out.append((e.node, e.probabilities, tuple((t.id, tuple(t.box), t.label, t.active) for t in e.tracks)))
    return out


def test_the_default_preset_is_what_ships(rendered, tree):
    assert LocalizerConfig() == PRESETS["default"]
    shipped, default = _run(BronchoTop(tree), rendered), _run(BronchoTop.default(tree), rendered)
    assert [s[0] for s in shipped] == [d[0] for d in default]
    assert all(np.array_equal(s[1], d[1]) and s[2] == d[2] for s, d in zip(shipped, default))
    assert any(s[2] for s in shipped)  # lumens were tracked, so the comparison means something


def test_the_options_reach_the_modules_they_set(tree):
    config = dataclasses.replace(PRESETS["default"], detector_params=(("bodies", True),), recent_first=True)
    loc = BronchoTop.from_config(config, tree, use_switch_verification=False)
    assert loc.detector.bodies and loc.tracker.recent_first
    shipped = BronchoTop.default(tree, use_switch_verification=False)
    assert not shipped.detector.bodies and not shipped.tracker.recent_first and not shipped.weak_boxes


def test_the_view_preset_is_the_default_with_modules_b_and_c_under_the_view_model_weak_boxes_and_motion(tree):
    view = BronchoTop.named("view", tree, use_switch_verification=False)
    assert view.association == "view" and view.weak_boxes and view.motion_compensation
    assert view.filter.likelihood_rule == "view"
    shipped = BronchoTop.default(tree, use_switch_verification=False)
    assert not shipped.motion_compensation and shipped.filter.likelihood_rule == "events"
    as_default = dataclasses.replace(
        PRESETS["view"],
        name="default",
        association="orifices",
        filter_params=(),
        weak_boxes=False,
        motion_compensation=False,
    )
    assert as_default == PRESETS["default"]  # nothing else differs


def test_the_paper_preset_uses_the_papers_modules(rendered, tree):
    bt = BronchoTop.paper(tree)
    assert bt.detector.k == 5 and not bt.detector.core_boxes and bt.detector.merge_fraction == 0.0
    assert (bt.tracker.iou_threshold, bt.tracker.max_lost, bt.tracker.min_hits) == (0.3, 5, 5)
    assert bt.detector.min_area_fraction == 0.01 and not bt.detector.open_speckle
    assert not bt.tracker.split_merges
    assert bt.verifier is not None and bt.verifier.n_f == 10 and bt.verifier.recount == "count"
    assert not bt.verifier.fold and not bt.branching_reference
    assert bt.filter.likelihood_rule == "count" and bt.filter.expansion_unit is None
    assert bt.association == "paper"
    shipped = BronchoTop(tree)
    assert shipped.filter.likelihood_rule == "events" and shipped.association == "orifices"
    paper, default = _run(bt, rendered), _run(BronchoTop.default(tree), rendered)
    assert any(p[2] != d[2] or not np.array_equal(p[1], d[1]) for p, d in zip(paper, default))
    assert not BronchoTop.paper(tree, use_switch_verification=False).verifier
    with pytest.raises(ValueError, match="unknown localizer 'x'; valid: paper, default, view"):
        preset("x")
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["paper"].max_lost = 3  # type: ignore[misc]


def _track(i: int, x: float, label: str | None = None, active: bool = True) -> Track:
    box = Box(x - 10, 118, x + 10, 138)
    return Track(id=i, box=box, label=label, active=active, n_lost=0 if active else 1, anchor=box)


def test_paper_association_labels_children_then_grandchildren_left_to_right(tree):
    left, right = tree.children("TRA")
    two = associate_paper([_track(0, 60), _track(1, 190)], "TRA", tree, (256, 256))
    assert two == {0: left, 1: right}
    three = [_track(0, 40), _track(1, 128), _track(2, 220)]
    layout = next(ls for ls, _ in paper_layouts(tree, "TRA") if len(ls) == 3)
    assert associate_paper(three, "TRA", tree, (256, 256)) == dict(enumerate(layout))
    # a lone lumen takes no new label, a labelled one keeps it; a label not below the location is cleared
    assert associate_paper([_track(0, 128)], "TRA", tree, (256, 256)) == {0: None}
    assert associate_paper([_track(0, 128, left), _track(1, 30, right, False)], "TRA", tree, (256, 256)) == {
        0: left,
        1: right,
    }
    assert associate_paper([_track(0, 128, "TRA")], "TRA", tree, (256, 256)) == {0: None}


def _dark_squares(sides: list[int], bar: bool = False) -> np.ndarray:
    """A 128x128 RGB frame: a shaded wall (five grey bands) with black squares of the given sides along
    its middle row and, with ``bar``, a black bar 2 px wide and 120 px long (1.5 % of the frame)."""
    gray = np.repeat(np.linspace(90, 230, 128).astype(np.uint8)[None, :], 128, axis=0)
    x = 4
    for side in sides:
        gray[40 : 40 + side, x : x + side] = 0
        x += side + 8
    if bar:
        gray[100:102, 4:124] = 0
    return np.repeat(gray[:, :, None], 3, axis=2)


def test_the_paper_detector_keeps_components_over_one_percent_unopened():
    paper = PRESETS["paper"].make_detector()
    # 12x12 = 0.88 % of the frame, 14x14 = 1.2 %: the paper's detector keeps the second only, the shipped
    # one (0.4 %) both.
    assert len(paper(_dark_squares([12, 14]))) == 1
    assert paper(_dark_squares([12, 14]))[0].area == 14 * 14
    assert len(BronchoTop().detector(_dark_squares([12, 14]))) == 2
    # no opening: a 2 px wide dark bar over 1 % is a component; the 3x3 opening removes it
    assert len(paper(_dark_squares([14], bar=True))) == 2
    opened = dataclasses.replace(paper, open_speckle=True)
    assert len(opened(_dark_squares([14], bar=True))) == 1


def test_the_paper_tracker_confirms_a_lumen_on_its_fifth_frame(tree):
    tracker = BronchoTop.paper(tree).tracker
    box = Box(40, 40, 60, 60)
    assert [len(tracker.update([box])) for _ in range(6)] == [0, 0, 0, 0, 1, 1]


def test_paper_grandchildren_come_from_the_child_whose_lumen_splits(tree):
    left, right = tree.children("TRA")
    for split, kept in ((right, left), (left, right)):
        x = 190.0 if split == right else 60.0
        tracks = [_track(0, 250.0 - x, kept), _track(1, x - 15, split), _track(2, x + 15)]
        labels = associate_paper(tracks, "TRA", tree, (256, 256))
        assert labels[0] == kept and split not in labels.values()
        assert [labels[1], labels[2]] == sorted(tree.children(split), key=lambda g: tree.image_direction(g)[0])


def test_the_count_likelihood_enters_only_when_one_lumen_is_left(tree):
    both_in_lmb = Observation(n_active=2, n_lost=0, active_labels=("TriLUL", "LLB6"), rise_age=None)
    alone = Observation(n_active=1, n_lost=1, active_labels=("LMB",), rise_age=None)
    events, count = TopologicalFilter(tree), TopologicalFilter(tree, likelihood="count")
    assert events.target(both_in_lmb, Direction.FORWARD)[0] == "LMB"
    assert count.target(both_in_lmb, Direction.FORWARD) == ("TRA", count.miss_strong)
    assert count.target(alone, Direction.FORWARD) == ("LMB", count.miss_strong)
    assert count.target(alone, Direction.BACKWARD)[0] == "TRA"
    with pytest.raises(ValueError, match="likelihood"):
        TopologicalFilter(tree, likelihood="bogus")


def test_the_papers_hold_folds_no_evidence():
    v = SwitchVerifier(untrained=True, fold=False, threshold=1.0)
    proposal = np.full(3, 1 / 3)
    assert v.check(proposal, True, np.zeros((64, 64), np.uint8), 1) is None
    assert not v.folds(Direction.FORWARD)
    for _ in range(9):
        assert v.wait(1) is None
    assert np.array_equal(v.wait(1), proposal)


def _status(main, argv: list[str]) -> int:
    """A command's exit status, whether its ``main`` returns it or argparse raises it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


@pytest.mark.parametrize(
    "module",
    [
        "envs.run",
        "agents.evaluate",
        "localization.evaluate",
        "envs.sweep",
        "envs.drive",
        "envs.record",
        "benchmarks.localization",
    ],
)
def test_every_localizer_command_takes_the_flag_and_refuses_a_bad_name(module, capsys):
    import importlib

    main = importlib.import_module(module).main
    assert _status(main, ["--help"]) == 0
    assert "--localizer {paper,default,view}" in capsys.readouterr().out
    assert _status(main, ["--localizer", "papr", "--data", "x", "--out", "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--localizer" in err[0] and "'paper', 'default', 'view'" in err[0]


def test_the_env_and_envs_run_run_the_paper_preset(tmp_path, capsys):
    from envs.bronchoscopy_env import BronchoscopyEnv
    from envs.run import main

    with pytest.raises(ValueError, match="unknown localizer 'x'"):
        BronchoscopyEnv("RMB", localizer="x")
    out = tmp_path / "run.json"
    args = ["--target", "RMB", "--max-steps", "3", "--image-size", "32", "--no-progress", "--localizer", "paper"]
    assert run(main, [*args, "--video", str(tmp_path / "run.mp4"), "--json", str(out)]) == 1
    summary = json.loads(out.read_text())
    assert summary["localizer"] == "paper" and summary["localization_accuracy"] is not None


def test_localization_evaluate_records_the_preset(tmp_path, capsys):
    from localization.evaluate import main
    from localization.synthetic import CARINA, synthetic_frame

    frames = [synthetic_frame(lumens=CARINA[:2], seed=0, noise_seed=k)[0] for k in range(4)]
    write_recording(tmp_path / "data" / "seq", frames, ["TRA"] * 4)
    report = tmp_path / "report.json"
    args = ["--data", str(tmp_path / "data"), "--methods", "BT", "--localizer", "paper", "--json", str(report)]
    assert run(main, args) == 0
    assert json.loads(Path(report).read_text())["localizer"] == "paper"
