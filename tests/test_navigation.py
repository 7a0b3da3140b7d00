"""Closed-loop navigation on the localizer's estimate: the observation carries no ground truth, and the
scripted policy steers by it alone to a target."""

from __future__ import annotations

import numpy as np
import pytest

from agents.scripted import ScriptedPolicy
from envs.bronchoscopy_env import BronchoscopyEnv
from envs.observations import ObservationContext, ScopeState, TopologicalObservation
from localization.tree import AirwayTree

TREE = AirwayTree.load()


def _state(rng: np.random.Generator) -> ScopeState:
    q = rng.normal(size=4)
    return ScopeState(
        tip_pos=rng.normal(size=3),
        tip_quat=q / np.linalg.norm(q),
        insertion=float(rng.uniform(0, 0.2)),
        roll=float(rng.uniform(-3, 3)),
        bending=rng.normal(size=2),
    )


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def test_topological_observation_depends_on_the_frames_only() -> None:
    env = BronchoscopyEnv("LMB", observation="image", image_size=128)
    env.reset(seed=0)
    frames = [env.step(np.array([1.0, 0.05 * np.sin(t / 5), 0.0, 0.0]))[0] for t in range(60)]
    env.close()
    ctx = ObservationContext(128, 128, TREE, lambda: "LB4+5")
    builders = [TopologicalObservation(ctx), TopologicalObservation(ctx)]
    rngs = [np.random.default_rng(1), np.random.default_rng(2)]
    for b in builders:
        b.reset()
    for frame in frames:
        first, second = (b.build(frame, _state(r)) for b, r in zip(builders, rngs))
        assert _equal(first, second)
        assert builders[0].space.contains(first)
    assert any(first["lumens"].reshape(6, 7)[:, 0] > 0), "the localizer should be tracking a lumen after 60 frames"


def _obs(node: str, target: str, boxes: list[tuple[float, float, float, float]], labels: list[str | None]) -> dict:
    lumens = np.zeros((6, 7), dtype=np.float32)
    codes = np.zeros(6, dtype=np.int64)
    ahead = set(TREE.path(node, target)[1:])
    for k, (box, label) in enumerate(zip(boxes, labels)):
        lumens[k] = [1.0, *box, float(label in ahead), 1.0]
        codes[k] = 0 if label is None else 1 + TREE.branches.index(label)
    return {"node": TREE.index(node), "target": TREE.index(target), "lumens": lumens, "labels": codes}


def test_scripted_policy_retracts_from_a_wrong_branch() -> None:
    action = ScriptedPolicy(TREE).act(_obs("RMB", "LMB", [(0.4, 0.4, 0.6, 0.6)], [None]))
    assert action[0] < 0


def test_scripted_policy_turns_towards_the_labelled_lumen_of_the_path() -> None:
    # TRA's branching point seen from close: LMB on the left, RMB on the right, both wide.
    boxes = [(0.0, 0.3, 0.4, 0.7), (0.6, 0.3, 1.0, 0.7)]
    to_left = ScriptedPolicy(TREE).act(_obs("TRA", "LB4+5", boxes, ["LMB", "RMB"]))
    to_right = ScriptedPolicy(TREE).act(_obs("TRA", "RB4+5", boxes, ["LMB", "RMB"]))
    assert to_left[1] < 0 < to_right[1]
    assert to_left[0] > 0 and to_right[0] > 0


def test_scripted_policy_looks_beside_the_visible_lumens_for_an_unseen_one() -> None:
    # Only RMB's lumen is in view and LMB is wanted: LMB lies left of RMB, so the tip bends left.
    policy = ScriptedPolicy(TREE)
    for _ in range(5):
        action = policy.act(_obs("TRA", "LMB", [(0.4, 0.4, 0.6, 0.6)], ["RMB"]))
    assert action[1] < 0


def test_scripted_policy_looks_where_the_tree_puts_an_unseen_side_opening() -> None:
    # Inside TriLUL with only LB3 in view: the lingula leaves more steeply and opens below LB3, so the
    # tip bends down; from LMB with only LLB6 (the way on) in view, TriLUL opens above it: up.
    def bend(node: str, target: str, label: str, steps: int = 5) -> np.ndarray:
        policy = ScriptedPolicy(TREE)
        for _ in range(steps):
            action = policy.act(_obs(node, target, [(0.4, 0.4, 0.6, 0.6)], [label]))
        return action

    down = bend("TriLUL", "LB4+5", "LB3")
    assert down[2] < 0 and abs(down[1]) < 1e-6
    up = bend("LMB", "LB4+5", "LLB6")
    assert up[2] > 0 and abs(up[1]) < 1e-6
    # The way on, shallower than the lumen in view, is looked for beside it as in the paper's order:
    # LLB6 right of TriLUL (LB9+10 wanted from LMB), not below it.
    aside = bend("LMB", "LB9+10", "TriLUL")
    assert aside[1] > 0 and abs(aside[2]) < 1e-6


def test_scripted_policy_advances_on_rmbs_far_end_looking_for_the_upper_lobe() -> None:
    # In RMB with one unlabelled lumen ahead (BI's way on): heading for TriRUL, which opens on the side
    # wall right of BI, the tip advances with the lumen held left of centre; heading for BI, straight on.
    def act(target: str) -> np.ndarray:
        policy = ScriptedPolicy(TREE)
        for _ in range(5):
            action = policy.act(_obs("RMB", target, [(0.4, 0.4, 0.6, 0.6)], [None]))
        return action

    side, ahead, settling = act("TriRUL"), act("BI"), act("RMB")
    gains = ScriptedPolicy(TREE).gains
    assert side[1] > 0 and side[0] >= gains.min_advance * gains.search_speed
    assert abs(ahead[1]) < 1e-6 and ahead[0] > side[0]
    assert abs(settling[1]) < 1e-6 and settling[0] > 0  # in the target, settling in straight


def test_scripted_policy_settles_into_the_target_then_holds() -> None:
    policy = ScriptedPolicy(TREE)
    obs = _obs("LMB", "LMB", [(0.4, 0.4, 0.6, 0.6)], [None])
    actions = [policy.act(obs) for _ in range(policy.gains.settle + 5)]
    assert actions[0][0] > 0 and np.allclose(actions[-1][0], 0.0)


@pytest.mark.parametrize("target", ["LB4+5"])
def test_scripted_policy_reaches_the_target_in_the_nominal_anatomy(target: str) -> None:
    env = BronchoscopyEnv(target, observation="topological")
    policy = ScriptedPolicy(env.tree)
    obs, info = env.reset(seed=0)
    visited = [info["node"]]
    for _ in range(1500):
        obs, _, terminated, _, info = env.step(policy.act(obs))
        if info["node"] != visited[-1]:
            visited.append(info["node"])
        if terminated:
            break
    env.close()
    assert info["success"], f"did not reach {target}: visited {visited}"
