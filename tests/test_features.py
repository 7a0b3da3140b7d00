"""The learned policy's extra input: label relations read off the tree, and the memory of its own past."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents.features import PolicyMemory, Relation, label_rank, wanted
from envs.anatomy.registry import UnknownAnatomyError, parse_anatomies
from localization.tree import AirwayTree, UnknownNodeError

ACTIONS = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)


def observation(tree: AirwayTree, node: str, target: str, labels: list[str | None]) -> dict:
    """A topological observation with one present lumen slot per label, left to right."""
    lumens = np.zeros((6, 7), dtype=np.float32)
    codes = np.zeros(6, dtype=np.int64)
    for k, label in enumerate(labels):
        lumens[k] = [1.0, 0.1 * k, 0.4, 0.1 * k + 0.1, 0.6, 0.0, 1.0]
        codes[k] = 0 if label is None else 1 + tree.branches.index(label)
    return {"node": tree.index(node), "target": tree.index(target), "lumens": lumens, "labels": codes}


def test_label_ranks_follow_the_tree(tree: AirwayTree) -> None:
    path, want = wanted(tree, "TRA", "LB4+5")
    assert want == "LMB"
    assert label_rank(tree, "LMB", path, want) == Relation.ON_PATH
    assert label_rank(tree, "TriLUL", path, want) == Relation.ON_PATH
    assert label_rank(tree, "LLB6", path, want) == Relation.INSIDE_NEXT  # a grandchild seen from the trachea, off the path
    assert label_rank(tree, "RMB", path, want) == Relation.ELSEWHERE
    assert label_rank(tree, None, path, want) == Relation.BEHIND
    path, want = wanted(tree, "LMB", "LB4+5")
    assert label_rank(tree, "LMB", path, want) == Relation.BEHIND  # the branch the scope is already in


def test_relations_mark_each_present_slot_and_the_side_of_the_wanted_branch(tree: AirwayTree) -> None:
    memory = PolicyMemory(tree, ACTIONS, 6)
    obs = memory.augment(observation(tree, "TRA", "LB4+5", ["RMB", "LMB", None]))
    rel = obs["relations"]
    assert rel[:3, :4].argmax(1).tolist() == [Relation.ELSEWHERE, Relation.ON_PATH, Relation.BEHIND]
    assert rel[3:].sum() == 0  # empty slots say nothing
    assert rel[0, 4] == float(tree.left_of("LMB", "RMB"))
    memory.reset()
    flipped = memory.augment(observation(tree, "TRA", "RB4+5", ["LMB"]))["relations"]
    assert flipped[0, 4] == float(tree.left_of("RMB", "LMB")) != rel[0, 4]


def test_memory_counts_frames_at_a_node_and_keeps_the_last_action(tree: AirwayTree) -> None:
    memory = PolicyMemory(tree, ACTIONS, 6)
    frames = [memory.augment(observation(tree, "LMB", "LB4+5", []))["node_frames"][0] for _ in range(4)]
    assert np.diff(frames).min() > 0 and frames[0] == 0
    memory.record(np.array([2.0, -0.5, 0.0, 0.0]))
    moved = memory.augment(observation(tree, "TriLUL", "LB4+5", []))
    assert moved["node_frames"][0] == 0
    assert moved["previous_action"].tolist() == [1.0, -0.5, 0.0, 0.0]  # clipped to the action space
    assert moved["heading"].tolist() == [0.0, 0.0]
    assert memory.augment(observation(tree, "TriLUL", "TriLUL", []))["heading"].tolist() == [0.0, 1.0]
    assert memory.augment(observation(tree, "TriLUL", "RMB", []))["heading"].tolist() == [1.0, 0.0]
    memory.reset()
    assert memory.augment(observation(tree, "TriLUL", "RMB", []))["previous_action"].tolist() == [0.0] * 4


def test_the_augmented_observation_fits_its_spaces(tree: AirwayTree) -> None:
    memory = PolicyMemory(tree, ACTIONS, 6)
    obs = memory.augment(observation(tree, "RMB", "RB9+10", ["TriRUL", "BI"]))
    for key, space in memory.spaces.items():
        assert space.contains(obs[key]), key
    assert set(memory.augment(observation(tree, "RMB", "BI", []), ("previous_action",))) >= {"previous_action", "node"}
    assert "relations" not in memory.augment(observation(tree, "RMB", "BI", []), ("previous_action",))


def test_command_line_lists_of_anatomies_and_targets(tree: AirwayTree) -> None:
    assert parse_anatomies("21-23, 25,21") == [21, 22, 23, 25]
    with pytest.raises(UnknownAnatomyError, match="no-such-airway"):
        parse_anatomies("21,no-such-airway")
    assert tree.resolve_targets("RMB,LB4_5,RMB") == ["RMB", "LB4+5"]
    assert tree.resolve_targets("all") == list(tree.targets)
    with pytest.raises(UnknownNodeError, match="valid targets"):
        tree.resolve_targets("RMB,TRA")


def test_the_scripted_labeller_goes_on_from_the_bend_another_driver_held(tree: AirwayTree) -> None:
    from agents.scripted import ScriptedPolicy

    own, labeller = ScriptedPolicy(tree), ScriptedPolicy(tree)
    obs = observation(tree, "TRA", "LB4+5", ["RMB", "LMB"])  # steering at LMB, off centre
    first = own.act(obs)
    assert np.array_equal(labeller.act(obs), first)
    labeller.follow(first, first)  # what it proposed was done: nothing changes
    assert np.array_equal(labeller.act(obs), own.act(obs))
    held = own.act(obs).copy()
    proposed = labeller.act(obs)
    driven = proposed.copy()
    driven[1] += 0.3  # the driver bent further right than proposed
    labeller.follow(driven, proposed)
    shift = labeller.act(obs)[1:3] - own.act(obs)[1:3]
    assert np.allclose(shift, [0.3, 0.0], atol=1e-6), shift
    assert np.array_equal(held, proposed)
