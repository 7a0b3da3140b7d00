"""Shared fixtures. ``envs`` is imported before the other project modules so that the headless GL backend is
chosen before mujoco loads."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import envs  # noqa: F401  (selects MUJOCO_GL before anything imports mujoco)
from localization.tree import AirwayTree

RANDOM_ANATOMIES = (1, 2, 3)
CT_MASK = Path(__file__).resolve().parents[2] / "shared" / "data" / "airways" / "patient1" / "bronchialTree.nii.gz"
"""The real CT mask patient1 is imported from (``../shared``, beside the checkout)."""


@pytest.fixture(scope="session")
def tree() -> AirwayTree:
    return AirwayTree.load()


def _random_walk(env, steps: int, seed: int, on_step: Callable[[dict], None] | None = None) -> float:
    """Random actions, each held 5-40 frames so that the scope goes deep, on ``env`` (reset with ``seed``).

    Asserts on every step that the state is finite and the tip inside the lumen, and at the end that
    MuJoCo raised no warning; ``on_step(info)`` sees every step. Returns the deepest insertion (m).
    """
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    hold, deepest, action = 0, 0.0, np.zeros(4, np.float32)
    for step in range(steps):
        if hold <= 0:
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            action[0] = rng.uniform(-0.3, 1.0)
            hold = int(rng.integers(5, 40))
        hold -= 1
        obs, _, terminated, _, info = env.step(action)
        finite = all(np.all(np.isfinite(p)) for p in (obs.values() if isinstance(obs, dict) else [obs]))
        assert finite and np.all(np.isfinite(env.data.qvel)), f"non-finite state at step {step}"
        assert info["in_lumen"], f"tip left the lumen at step {step}: {info['tip_pos']}"
        deepest = max(deepest, env.data.joint("insert").qpos[0])
        if on_step is not None:
            on_step(info)
        if terminated:
            env.reset()
    assert sum(w.number for w in env.data.warning) == 0
    return deepest


@pytest.fixture
def random_walk() -> Callable[..., float]:
    """:func:`_random_walk`, for the stability tests of the environment with and without breathing."""
    return _random_walk


@pytest.fixture(scope="session")
def rendered() -> list[np.ndarray]:
    """40 tip-camera frames of the nominal airway, the scope advancing down the trachea (real renderer)."""
    from envs.bronchoscopy_env import BronchoscopyEnv

    env = BronchoscopyEnv("RMB", observation="image", image_size=128)
    try:
        frames = [env.reset(seed=0)[0]]
        for _ in range(39):
            frames.append(env.step(np.array([0.0, 0.0, 1.0, 0.0], dtype=np.float32))[0])
    finally:
        env.close()
    return frames


ROOT = Path(__file__).resolve().parents[1]


def command(module: str, *args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """``python -m module args`` in a subprocess, from the checkout, headless."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True, timeout=300, env=env
    )


def refused(result: subprocess.CompletedProcess, *fragments: str) -> str:
    """The one error line of a refused command, after checking its status, its stderr and its fragments."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="session")
def patient1_import(tmp_path_factory) -> Path:
    """A temporary anatomy cache (never the user's) holding patient1 imported from its real CT mask, once a
    session; skipped where the mask is not there."""
    if not CT_MASK.is_file():
        pytest.skip("the real CT masks are not there")
    from envs.anatomy.importer import import_airway

    root = tmp_path_factory.mktemp("ct-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BRONCHOSIM_CACHE", str(root))
        import_airway(CT_MASK, "patient1")
    return root


@pytest.fixture(scope="module")
def ct_cache(patient1_import):
    """:func:`patient1_import`'s cache as ``BRONCHOSIM_CACHE`` for the module that asks for it."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BRONCHOSIM_CACHE", str(patient1_import))
        yield patient1_import
