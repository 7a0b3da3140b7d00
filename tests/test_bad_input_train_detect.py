"""What the policy, training and detection command lines refuse: each a one-line error, exit status 2,
nothing written.

PPO policy files (``envs.run --policy ppo --ppo F``, ``agents.evaluate --policy ppo --ppo F``,
``agents.train --init F``; one loader, :func:`agents.policies.load_ppo`):

- a missing file, a folder, an empty file, a file that is not a zip archive (a truncated policy), a zip
  archive without stable-baselines3's ``data`` and ``policy.pth``, one whose ``data`` is damaged, a policy
  whose actions are not the environment's 4 controls, a policy made for another observation.

Frames (``localization.detect IMAGE``, and every recorded sequence frame the training commands read;
one reader, :func:`localization.frames.read_frame`):

- a file declaring more than 4096x4096 pixels (refused from its header, before decoding), a file that is
  not an image, floating-point pixels. 16-bit files holding 8- or 12-bit values are not refused: they are
  scaled by the depth their values use, so they read as their 8-bit copies do.

Training (``agents.train``):

- ``--anatomies`` naming validation (51-60) or evaluation (101-120) anatomies, unless ``--allow-held-out``;
- an ``--out`` that is a folder or a device, refused before any work (the default is ``runs/ppo.zip``: the
  shipped weights in ``agents/weights/`` are written only when ``--out`` names it).

``localization.train_cnn``, ``train_siamese`` and ``train_detector`` refuse an ``--out`` that is a folder
before reading any data.
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from agents.policies import DEFAULT_BC, MissingPolicyError, PolicyFileError, load_ppo
from localization.frames import MAX_FRAME_PIXELS, read_frame
from localization.synthetic import synthetic_frame
from tests.conftest import command, refused

# --- PPO policy files ------------------------------------------------------------------------------------


def _rezip(src: Path, dest: Path, replace: dict[str, bytes | None]) -> Path:
    with zipfile.ZipFile(src) as old, zipfile.ZipFile(dest, "w") as new:
        for name in old.namelist():
            data = replace.get(name, old.read(name))
            if data is not None:
                new.writestr(name, data)
    return dest


def _bad_policy_files(folder: Path) -> dict[str, tuple[Path, str]]:
    """Each kind of unusable policy file, with a fragment its error names."""
    (folder / "empty.zip").write_bytes(b"")
    shipped = DEFAULT_BC.read_bytes()  # its first half holds no whole zip archive (a .pth inside is one)
    (folder / "truncated.zip").write_bytes(shipped[: len(shipped) // 2])
    (folder / "folder.zip").mkdir()
    with zipfile.ZipFile(folder / "other.zip", "w") as z:
        z.writestr("notes.txt", "not a policy")
    return {
        "missing": (folder / "missing.zip", "no such file"),
        "folder": (folder / "folder.zip", "not a file"),
        "empty": (folder / "empty.zip", "empty file"),
        "truncated": (folder / "truncated.zip", "not a zip archive"),
        "other zip": (folder / "other.zip", "without stable-baselines3's data and policy.pth"),
        "no weights": (_rezip(DEFAULT_BC, folder / "noweights.zip", {"policy.pth": None}), "policy.pth"),
        "damaged data": (
            _rezip(DEFAULT_BC, folder / "baddata.zip", {"data": b"{not json"}),
            "cannot be loaded as a stable-baselines3 PPO policy",
        ),
    }


def test_every_unusable_policy_file_is_one_policy_file_error_naming_it(tmp_path):
    for kind, (path, fragment) in _bad_policy_files(tmp_path).items():
        with pytest.raises(PolicyFileError) as caught:
            load_ppo(path)
        message = str(caught.value)
        assert str(path) in message and fragment in message and "\n" not in message, (kind, message)
    with pytest.raises(FileNotFoundError):  # a missing file is also what callers catching that expect
        load_ppo(tmp_path / "missing.zip")
    assert issubclass(MissingPolicyError, PolicyFileError)


def _tiny_ppo(path: Path, observation, action) -> Path:
    import gymnasium as gym
    from stable_baselines3 import PPO

    class Tiny(gym.Env):
        observation_space = observation
        action_space = action

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, a):
            return self.observation_space.sample(), 0.0, False, False, {}

    policy = "MultiInputPolicy" if isinstance(observation, gym.spaces.Dict) else "MlpPolicy"
    PPO(policy, Tiny(), n_steps=8, batch_size=8).save(path)
    return path


def test_a_policy_for_other_actions_or_another_observation_is_refused(tmp_path):
    import gymnasium as gym

    from agents.policies import make_policy
    from envs.bronchoscopy_env import BronchoscopyEnv

    box = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    one_action = _tiny_ppo(
        tmp_path / "one.zip", gym.spaces.Box(0.0, 1.0, (3,), np.float32), gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    )
    with pytest.raises(PolicyFileError, match="not the environment's 4 controls"):
        load_ppo(one_action)
    lumens = gym.spaces.Dict({"lumens": gym.spaces.Box(0.0, 1.0, (3,), np.float32)})
    other = _tiny_ppo(tmp_path / "other.zip", lumens, box)
    env = BronchoscopyEnv("RMB", anatomy=0, image_size=64)
    try:
        with pytest.raises(PolicyFileError, match="made for another observation"):
            make_policy("ppo", env, ppo_path=other)
    finally:
        env.close()


def test_envs_run_refuses_a_damaged_policy_file(tmp_path):
    bad = _bad_policy_files(tmp_path)
    for kind in ("empty", "truncated"):
        path, fragment = bad[kind]
        result = command("envs.run", "--policy", "ppo", "--ppo", str(path), "--max-steps", "2", cwd=tmp_path)
        refused(result, str(path), fragment)


def test_agents_evaluate_refuses_a_damaged_policy_file_and_writes_nothing(tmp_path):
    path, fragment = _bad_policy_files(tmp_path)["other zip"]
    out = tmp_path / "eval.json"
    result = command(
        "agents.evaluate",
        "--policy",
        "ppo",
        "--ppo",
        str(path),
        "--anatomies",
        "101",
        "--targets",
        "RMB",
        "--max-steps",
        "2",
        "--json",
        str(out),
        cwd=tmp_path,
    )
    refused(result, str(path), fragment)
    assert not out.exists()


def test_agents_train_init_refuses_a_damaged_policy_file(tmp_path):
    bad = _bad_policy_files(tmp_path)
    for kind in ("empty", "damaged data"):
        path, fragment = bad[kind]
        result = command("agents.train", "--init", str(path), "--timesteps", "8", "--out", str(tmp_path / "p.zip"))
        refused(result, "--init", str(path), fragment)
    assert not (tmp_path / "p.zip").exists() and not (tmp_path / "p_checkpoints").exists()


# --- frames ----------------------------------------------------------------------------------------------


def _png(path: Path, image: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), image)
    return path


def test_16_bit_frames_read_at_the_depth_their_values_use(tmp_path):
    rgb, _ = synthetic_frame(256, 256)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    eight = _png(tmp_path / "eight.png", bgr)
    in16 = _png(tmp_path / "in16.png", bgr.astype(np.uint16))  # 8-bit values in a 16-bit file
    twelve = _png(tmp_path / "twelve.png", bgr.astype(np.uint16) << 4)  # 12-bit values
    full = _png(tmp_path / "full.png", (bgr.astype(np.uint16) << 8) | 0xFF)  # all 16 bits
    for path in (in16, twelve, full):
        assert np.array_equal(read_frame(path), rgb), path
        gray_gap = read_frame(path, gray=True).astype(int) - read_frame(eight, gray=True)
        assert np.abs(gray_gap).max() <= 1, path  # converted to gray at 16 bits, then scaled: rounding differs
    result = command("localization.detect", str(eight), str(in16), str(twelve))
    assert result.returncode == 0, result.stderr
    boxes = json.loads(result.stdout)
    assert boxes[str(eight)] and boxes[str(in16)] == boxes[str(eight)] == boxes[str(twelve)]


def _declared_png(path: Path, width: int, height: int) -> Path:
    """A PNG whose header declares ``width`` x ``height`` pixels (the pixel data is left out: the header is
    what is refused)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
    )
    return path


def test_a_frame_declaring_more_than_4096x4096_pixels_is_refused_from_its_header(tmp_path):
    huge = _declared_png(tmp_path / "huge.png", 16000, 16000)
    refused(command("localization.detect", str(huge)), str(huge), "16000x16000", "4096x4096")
    jpeg = tmp_path / "wide.jpg"
    assert cv2.imwrite(str(jpeg), np.zeros((4000, 5000, 3), np.uint8))
    with pytest.raises(ValueError, match="5000x4000"):
        read_frame(jpeg)
    at_limit = _png(tmp_path / "limit.png", np.zeros((4096, 4096), np.uint8))
    assert MAX_FRAME_PIXELS == 4096 * 4096 and read_frame(at_limit).shape == (4096, 4096, 3)


def test_a_frame_that_is_not_an_image_or_has_float_pixels_is_refused(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    refused(command("localization.detect", str(text)), str(text), "not an image")
    floats = tmp_path / "float.tiff"
    assert cv2.imwrite(str(floats), np.full((32, 32), 0.5, np.float32))
    refused(command("localization.detect", str(floats)), str(floats), "floating-point pixels")


# --- agents.train ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("anatomies", "named"),
    [("101", "101 is an evaluation anatomy (101-120)"), ("21,55-56", "55, 56 are validation anatomies (51-60)")],
)
def test_training_on_held_out_anatomies_is_refused(tmp_path, anatomies, named):
    out = tmp_path / "p.zip"
    result = command("agents.train", "--anatomies", anatomies, "--demos", "1", "--timesteps", "0", "--out", str(out))
    refused(result, named, "--allow-held-out", "21-50")
    assert not out.exists()


def test_allow_held_out_lets_the_anatomies_through_and_a_refused_out_still_stops_it(tmp_path):
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "marker").write_text("mine")
    result = command(
        "agents.train",
        "--anatomies",
        "101",
        "--allow-held-out",
        "--demos",
        "1",
        "--timesteps",
        "0",
        "--out",
        str(folder),
    )
    refused(result, "--out", "is a folder")  # past the anatomy check, stopped by --out before any episode
    assert (folder / "marker").read_text() == "mine" and sorted(p.name for p in folder.iterdir()) == ["marker"]
    refused(
        command("agents.train", "--demos", "1", "--timesteps", "0", "--out", "/dev/null"),
        "/dev/null",
        "not a regular file",
    )


def test_the_default_output_is_under_runs_not_the_shipped_weights():
    from agents.train import DEFAULT_OUT

    assert DEFAULT_OUT == Path("runs/ppo.zip")
    result = command("agents.train", "--help")
    assert result.returncode == 0 and "runs/ppo.zip" in result.stdout and "exit status" in result.stdout


# --- the localizer's training commands --------------------------------------------------------------------


@pytest.mark.parametrize(
    "module", ["localization.train_cnn", "localization.train_siamese", "localization.train_detector"]
)
def test_localizer_training_refuses_an_output_folder_before_reading_data(tmp_path, module):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "marker").write_text("mine")
    result = command(module, "--data", str(tmp_path / "no-such-data"), "--out", str(folder))
    refused(result, "--out", str(folder), "is a folder")
    assert (folder / "marker").read_text() == "mine"
    shutil.rmtree(folder)
