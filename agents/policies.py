"""The navigation policies by name: what ``--policy`` means in every command line.

A policy is anything with ``reset()`` (at each episode start) and ``act(observation) -> action``. The
scripted and PPO policies read only the topological observation (the localizer's estimate); the oracle
reads simulator ground truth through the environment it was given (privileged, for reference and data);
the random policy draws from the action space.

| name     | observation it needs | what it is                                                     |
|----------|----------------------|----------------------------------------------------------------|
| scripted | topological          | :class:`agents.scripted.ScriptedPolicy`                        |
| ppo      | topological          | PPO (stable-baselines3) loaded from ``agents/weights/ppo.zip`` |
| oracle   | any (privileged)     | :class:`agents.oracle.OraclePolicy`                            |
| random   | any                  | uniform actions from the episode seed                          |
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from envs.bronchoscopy_env import BronchoscopyEnv

POLICIES = ("scripted", "ppo", "oracle", "random")
DEFAULT_PPO = Path(__file__).resolve().parent / "weights" / "ppo.zip"


class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, observation: Any) -> np.ndarray: ...


class _Oracle:
    """The privileged oracle behind the common interface (it ignores the observation)."""

    def __init__(self, env: BronchoscopyEnv) -> None:
        from agents.oracle import OraclePolicy

        self._oracle = OraclePolicy(env)

    def reset(self) -> None:
        self._oracle.reset()

    def act(self, observation: Any) -> np.ndarray:
        return self._oracle.act()


class _Random:
    """Uniform actions; :meth:`seed` fixes the stream (the episode seed)."""

    def __init__(self, env: BronchoscopyEnv) -> None:
        self._space = env.action_space

    def seed(self, seed: int) -> None:
        self._space.seed(seed)

    def reset(self) -> None:
        pass

    def act(self, observation: Any) -> np.ndarray:
        return self._space.sample()


class PPOPolicy:
    """A trained stable-baselines3 PPO policy, deterministic (the distribution's mean).

    The policy's memory and the label relations it was trained with (:class:`agents.features.PolicyMemory`;
    a policy trained before some of them were added gets only those it knows) are worked out here, from its
    own observations and actions, as during training.
    """

    def __init__(self, path: Path = DEFAULT_PPO) -> None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"no PPO policy at {path}; train one with `python -m agents.train --out {path}`")
        from stable_baselines3 import PPO

        from agents.features import PolicyMemory
        from localization.tree import AirwayTree

        self.model = PPO.load(path, device="cpu")
        spaces = getattr(self.model.observation_space, "spaces", {})
        self._keys = tuple(k for k in PolicyMemory.KEYS if k in spaces)
        self._memory = PolicyMemory(AirwayTree.load(), self.model.action_space, spaces["lumens"].shape[0]) if self._keys else None
        self.reset()

    def reset(self) -> None:
        if self._memory is not None:
            self._memory.reset()

    def act(self, observation: Any) -> np.ndarray:
        if self._memory is not None:
            observation = self._memory.augment(observation, self._keys)
        action, _ = self.model.predict(observation, deterministic=True)
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        if self._memory is not None:
            self._memory.record(action)
        return action


def observation_for(policy: str) -> str:
    """The observation mode an environment must use for ``policy``."""
    return "topological" if policy in ("scripted", "ppo") else "state"


def check_policy(name: str) -> str:
    """``name`` if it is a registered policy; else ValueError listing the valid ones."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(POLICIES)}")
    return name


def make_policy(name: str, env: BronchoscopyEnv, *, seed: int = 0, ppo_path: Path | None = None) -> Policy:
    """The policy registered under ``name`` for ``env``; an unknown name lists the valid ones."""
    check_policy(name)
    if name == "scripted":
        from agents.scripted import ScriptedPolicy

        return ScriptedPolicy(env.tree)
    if name == "ppo":
        return PPOPolicy(ppo_path or DEFAULT_PPO)
    if name == "oracle":
        return _Oracle(env)
    policy = _Random(env)  # the one name left
    policy.seed(seed)
    return policy
