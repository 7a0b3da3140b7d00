"""A tiny PPO run on the topological observation (warm-started from one scripted episode) trains, saves,
resumes and loads, and the saved policy drives the environment through ``--policy ppo``'s loader."""

from __future__ import annotations

import numpy as np

from agents.train import latest_checkpoint, main


def test_tiny_ppo_run_trains_saves_and_resumes(tmp_path) -> None:
    from stable_baselines3 import PPO

    out = tmp_path / "ppo.zip"
    args = ["--envs", "1", "--anatomies", "21", "--targets", "RMB,LMB", "--image-size", "64", "--out", str(out),
            "--logdir", str(tmp_path / "tb"), "--checkpoint-every", "256"]
    assert main(["--timesteps", "256", "--demos", "1", "--dagger", "1", *args]) == 0
    assert out.exists() and (tmp_path / "ppo_checkpoints" / "ppo_bc_1_steps.zip").exists()  # cloned, then one DAgger round
    first = latest_checkpoint(tmp_path / "ppo_checkpoints")
    assert main(["--timesteps", "512", "--resume", *args]) == 0
    resumed = latest_checkpoint(tmp_path / "ppo_checkpoints")
    assert int(resumed.stem.split("_")[-2]) > int(first.stem.split("_")[-2])
    model = PPO.load(out)
    assert model.num_timesteps >= 512
    assert list(tmp_path.glob("tb/*")), "no TensorBoard log written"
    obs_keys = set(model.observation_space.spaces)
    assert {"probabilities", "lumens", "node", "target", "previous_action", "node_frames", "relations", "heading"} <= obs_keys
    assert np.isfinite(next(iter(model.policy.parameters())).detach().numpy()).all()

    from agents.policies import PPOPolicy
    from envs.bronchoscopy_env import BronchoscopyEnv

    env = BronchoscopyEnv("RMB", anatomy=21, image_size=64)
    policy = PPOPolicy(out)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        action = policy.act(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)
    env.close()


def test_bad_target_exits_2(capsys) -> None:
    assert main(["--targets", "XX", "--timesteps", "10"]) == 2
    assert "valid targets" in capsys.readouterr().err
