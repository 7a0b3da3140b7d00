"""The depth curriculum of ``agents.train --curriculum``: targets grouped by depth in the airway tree, the
next depth unlocked when the rolling success of the stage reaches the threshold (not before, never past the
deepest), its state round-tripping through JSON and checkpoints, the stage reaching environments in worker
processes, and a short training run on the real environment that advances, logs and resumes the stage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import agents.train as train_module
from agents.curriculum import (
    CurriculumStateError,
    DepthCurriculum,
    curriculum_file,
    depth_groups,
)
from agents.train import main, make_env
from bronchosim.cli import run

ALL = ["LMB", "RMB", "TriLUL", "LLB6", "BI", "TriRUL", "LB1+2", "LB4+5", "TriLLB", "RLL7", "RB4+5"]
ALL += ["LB9+10", "TriRLL", "RB9+10"]


def test_targets_are_grouped_by_edges_from_the_trachea_shallowest_first(tree) -> None:
    groups = depth_groups(list(tree.targets), tree)
    assert [d for d, _ in groups] == [1, 2, 3, 4, 5]
    assert groups[0][1] == ("LMB", "RMB") and groups[-1][1] == ("RB9+10",)
    assert sorted(t for _, g in groups for t in g) == sorted(ALL)
    # the order of --targets is kept inside a depth; depths without a target are left out
    assert depth_groups(["BI", "RMB", "LMB", "TriRUL"], tree) == [(1, ("RMB", "LMB")), (2, ("BI", "TriRUL"))]


def test_the_stage_advances_when_the_window_reaches_the_threshold_and_not_before(tree) -> None:
    c = DepthCurriculum.for_targets(ALL, tree, window=10, threshold=0.7)
    assert c.stage == 0 and c.unlocked == ["LMB", "RMB"] and c.success_rate is None
    for _ in range(9):  # 9 successes: the window is not full yet
        assert not c.record(True, steps=1)
    assert c.stage == 0 and c.success_rate == 1.0
    c = DepthCurriculum.for_targets(ALL, tree, window=10, threshold=0.7)
    outcomes = [False] * 4 + [True] * 6  # 6 of 10: below 0.7
    assert not any(c.record(o) for o in outcomes) and c.stage == 0
    assert not c.record(False)  # the window slides: still 6 of the last 10
    assert c.record(True, steps=500)  # 7 of the last 10 = 0.7: at the threshold, it advances
    assert c.stage == 1 and c.depth == 2 and c.unlocked == ALL[:6]
    assert c.recent == [] and c.success_rate is None  # the new stage is judged on its own episodes
    assert c.advances == [{"stage": 1, "steps": 500, "episodes": 12}]


def test_a_threshold_that_is_not_exact_in_binary_counts_whole_episodes(tree) -> None:
    c = DepthCurriculum.for_targets(ALL, tree, window=10, threshold=0.3)  # 0.3 * 10 is 3.0000000000000004
    assert not any(c.record(o) for o in [True] * 2 + [False] * 7)
    assert c.record(True) and c.stage == 1


def test_the_curriculum_never_goes_past_the_deepest_depth(tree) -> None:
    c = DepthCurriculum.for_targets(ALL, tree, window=1, threshold=0.0)
    advanced = [c.record(False, steps=k) for k in range(20)]
    assert sum(advanced) == 4 and advanced[:4] == [True] * 4
    assert c.final and c.stage == 4 and c.depth == 5 and c.unlocked == ALL
    assert c.success_rate == 0.0 and c.episodes == 20  # the last stage keeps its rolling rate
    one = DepthCurriculum.for_targets(["RMB", "LMB"], tree)
    assert one.final and not any(one.record(True) for _ in range(100)) and one.stage == 0


def test_the_state_round_trips_through_json_and_goes_on_the_same_way(tree) -> None:
    c = DepthCurriculum.for_targets(ALL, tree, window=4, threshold=0.5)
    for k, o in enumerate([True, False, True, True, False, True, False]):
        c.record(o, steps=10 * k)
    state = json.loads(json.dumps(c.state_dict()))
    back = DepthCurriculum.from_state(state)
    assert back == c and back.state_dict() == c.state_dict()
    more = [False, True, True, True, True, False, True]
    assert [back.record(o, 5) for o in more] == [c.record(o, 5) for o in more] and back == c
    back.check_fits(DepthCurriculum.for_targets(ALL, tree, window=4, threshold=0.5))
    with pytest.raises(CurriculumStateError, match="window"):
        back.check_fits(DepthCurriculum.for_targets(ALL, tree, window=5, threshold=0.5))
    with pytest.raises(CurriculumStateError, match="groups"):
        back.check_fits(DepthCurriculum.for_targets([t for t in ALL if t != "BI"], tree, window=4, threshold=0.5))
    for broken in ({}, {**state, "stage": 9}, {**state, "version": 0}, {**state, "recent": None}):
        with pytest.raises(CurriculumStateError):
            DepthCurriculum.from_state(broken)


def test_the_target_drawing_wrapper_draws_the_unlocked_targets_and_tags_the_episodes_stage() -> None:
    env = make_env(21, ["LMB", "RMB"], "state", 64, stage=0)()
    drawn = set()
    for seed in range(6):
        env.reset(seed=seed)
        drawn.add(env.unwrapped.target)
    assert drawn == {"LMB", "RMB"}
    *_, info = env.step(env.action_space.sample() * 0)
    assert info["curriculum_stage"] == 0
    env.set_curriculum(["LMB", "RMB", "BI"], 1)
    *_, info = env.step(env.action_space.sample() * 0)
    assert info["curriculum_stage"] == 0  # the episode under way keeps the stage it was drawn in
    seen = set()
    for _ in range(30):
        env.reset()
        seen.add(env.unwrapped.target)
    *_, info = env.step(env.action_space.sample() * 0)
    assert seen == {"LMB", "RMB", "BI"} and info["curriculum_stage"] == 1
    env.close()
    plain = make_env(21, ["LMB"], "state", 64)()  # without a curriculum the info is the environment's own
    plain.reset(seed=0)
    assert "curriculum_stage" not in plain.step(plain.action_space.sample() * 0)[-1]
    plain.close()


# the privileged state observation renders no frame (about 1 ms a step); episodes cut short so that some end
STATE = ["--observation", "state", "--anatomies", "21,22", "--envs", "2", "--n-steps", "32"]
STATE += ["--curriculum", "--curriculum-window", "1", "--curriculum-threshold", "0"]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    from stable_baselines3 import PPO

    return PPO.load(path, device="cpu").policy.state_dict()


def _states(folder: Path) -> dict[int, dict]:
    return {int(f.name.split("_")[1]): json.loads(f.read_text()) for f in folder.glob("ppo_*_steps.curriculum.json")}


def test_the_stage_reaches_environments_in_worker_processes_and_the_same_seed_gives_the_same_run(
    tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setattr(train_module, "TRAIN_EPISODE_STEPS", 24)
    runs = {}
    for name, workers in (("one", "1"), ("again", "1"), ("two", "2")):
        out = tmp_path / f"{name}.zip"
        args = [*STATE, "--timesteps", "192", "--checkpoint-every", "64", "--workers", workers]
        assert main([*args, "--out", str(out), "--logdir", str(tmp_path / "tb")]) == 0
        runs[name] = (json.loads(out.with_suffix(".json").read_text())["curriculum"], _weights(out))
    state, weights = runs["one"]
    assert state["stage"] >= 1 and len(state["advances"]) == state["stage"]
    for other in ("again", "two"):  # one process or two: the same stages at the same steps, the same network
        assert runs[other][0] == state
        assert all(torch.equal(v, runs[other][1][k]) for k, v in weights.items())


def test_a_short_curriculum_run_on_the_localizer_observation_advances_logs_and_resumes(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.setattr(train_module, "TRAIN_EPISODE_STEPS", 30)
    out = tmp_path / "ppo.zip"
    args = ["--curriculum", "--curriculum-window", "1", "--curriculum-threshold", "0", "--envs", "2"]
    args += ["--workers", "1", "--anatomies", "21", "--image-size", "64", "--n-steps", "32"]
    args += ["--checkpoint-every", "64", "--out", str(out), "--logdir", str(tmp_path / "tb")]
    assert main([*args, "--timesteps", "192"]) == 0
    folder = tmp_path / "ppo_checkpoints"
    states = _states(folder)
    assert sorted(states) == [64, 128, 192] == sorted(int(f.stem.split("_")[1]) for f in folder.glob("ppo_*.zip"))
    stages = [states[n]["stage"] for n in sorted(states)]
    assert stages == sorted(stages) and stages[-1] >= 1  # it moved on, and never back
    assert json.loads(out.with_suffix(".json").read_text())["curriculum"] == states[192]
    assert json.loads((folder / "config.json").read_text())["config"]["curriculum"] is True
    events = b"".join(f.read_bytes() for f in (tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert b"curriculum/stage" in events and b"curriculum/depth" in events
    capsys.readouterr()

    # resumed from the checkpoint at 128 steps: the run goes on at the stage saved there
    (folder / "ppo_192_steps.zip").unlink()
    (folder / "ppo_192_steps.curriculum.json").unlink()
    assert main(["--resume", str(folder / "ppo_128_steps.zip"), "--timesteps", "256"]) == 0
    err = capsys.readouterr().err
    at128 = DepthCurriculum.from_state(states[128])
    assert f"curriculum: stage {at128.stage} " in err
    resumed = _states(folder)[256]
    assert resumed["stage"] >= at128.stage and resumed["episodes"] > at128.episodes
    assert resumed["advances"][: len(at128.advances)] == at128.advances

    # a run trained without the curriculum is not resumed with it
    plain = tmp_path / "plain.zip"
    plain_args = [*STATE[:8], "--timesteps", "32", "--checkpoint-every", "32", "--logdir", str(tmp_path / "tb")]
    assert main([*plain_args, "--out", str(plain)]) == 0
    capsys.readouterr()
    code = run(main, ["--resume", str(tmp_path / "plain_checkpoints"), "--curriculum"], "python -m agents.train")
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--curriculum True (the run's: False)" in err and len(err.splitlines()) == 1


def test_a_bad_window_or_threshold_is_refused_in_one_line(capsys) -> None:
    for extra in (["--curriculum-window", "0"], ["--curriculum-threshold", "1.5"]):
        assert run(main, ["--curriculum", *extra, "--timesteps", "10"], "python -m agents.train") == 2
        err = capsys.readouterr().err.strip()
        assert "--curriculum-" in err and len(err.splitlines()) == 1


def test_the_curriculum_file_sits_beside_its_checkpoint() -> None:
    assert curriculum_file(Path("r/ppo_64_steps.zip")) == Path("r/ppo_64_steps.curriculum.json")
