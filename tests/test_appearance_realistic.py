"""Level realistic: seeded, each of its factors switchable and visible, real mask shapes, old levels unchanged."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from envs.appearance import (
    ALL_FACTORS,
    MASK_SHAPES,
    REALISTIC_FACTORS,
    AppearanceConfig,
    RealisticDraw,
    _colour,
    appearance_arg,
    mask_image,
)
from envs.bronchoscopy_env import BronchoscopyEnv

ROOT = Path(__file__).resolve().parents[1]
SIZE = 64
ACTIONS = [np.array([1.0, 1.0, 0.0, 0.5], dtype=np.float32)] * 3

# sha256 of json.dumps(env.appearance.to_json(), sort_keys=True) after reset(seed) in RMB, anatomy 0, 64 px,
# computed with envs/appearance.py as it was before level realistic existed: the old levels draw the same.
OLD_DRAWS = {
    ("strong", 0): "f7ff830141999567d369c6e28187d02cbd3a95cb07cbfc19a2fa1e16781e1780",
    ("strong:mask", 2): "1f6b657eeeb2f3c1cbe0f3599be2e18c109def34c76e87afa6f2fb10a330108f",
}


def _frames(appearance, seed: int = 0, env: BronchoscopyEnv | None = None) -> tuple[list[np.ndarray], BronchoscopyEnv]:
    env = env or BronchoscopyEnv("RMB", observation="image", image_size=SIZE, appearance=appearance)
    frames = [env.reset(seed=seed)[0]]
    frames += [env.step(a)[0] for a in ACTIONS]
    return frames, env


def _seed_with(env: BronchoscopyEnv, factor: str) -> int:
    """The first episode seed whose realistic draw includes ``factor`` (some are drawn with a probability)."""
    for seed in range(40):
        env.reset(seed=seed)
        if PRESENT[factor](env.appearance):
            return seed
    raise AssertionError(f"no seed under 40 draws {factor}")


PRESENT = {
    "colour": lambda a: a.xdraw.saturation != 1.0,
    "instrument": lambda a: a.xdraw.instrument is not None,
    "strands": lambda a: bool(a.xdraw.strands),
    "compression": lambda a: a.xdraw.jpeg_quality is not None,
    "overlay": lambda a: bool(a.xdraw.overlay) and "text" in a.xdraw.overlay,
    "resolution": lambda a: a.xdraw.resolution < 0.8,
}


def test_realistic_is_deterministic_per_seed() -> None:
    a, env = _frames("realistic", seed=5)
    env.close()
    b, env = _frames("realistic", seed=5)
    env.close()
    c, env = _frames("realistic", seed=6)
    env.close()
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not any(np.array_equal(x, y) for x, y in zip(a, c))


@pytest.mark.parametrize("factor", REALISTIC_FACTORS)
def test_each_realistic_factor_alone_changes_the_frame(factor: str) -> None:
    env = BronchoscopyEnv(
        "RMB", observation="image", image_size=SIZE, appearance=AppearanceConfig.only("realistic", factor)
    )
    seed = _seed_with(env, factor)
    nominal, plain = _frames("none", seed=seed)
    qpos = plain.data.qpos.copy()
    plain.close()
    frames, env = _frames(None, seed=seed, env=env)
    assert np.array_equal(env.data.qpos, qpos)  # the motion does not depend on the appearance
    diff = np.abs(frames[-1].astype(int) - nominal[-1].astype(int)).max(axis=2)
    assert diff.max() > 20, f"{factor} left the frame (nearly) unchanged"
    if factor == "instrument":  # a bright shaft, and the ground truth knows the wall behind it is hidden
        alpha = env.appearance._instrument[1][..., 0]
        assert alpha.mean() > 0.01 and frames[-1][alpha > 0.9].mean() > nominal[-1][alpha > 0.9].mean()
        seg = env.appearance.warp(env.camera.segmentation(env.data), -1)
        assert (seg[alpha >= 0.5] == -1).all()
    if factor == "compression":  # artefacts, not a new picture
        assert np.abs(frames[-1].astype(float) - nominal[-1]).mean() < 4.0
    if factor == "overlay":  # text lines at the top and a timestamp at the bottom; the band between untouched
        assert (diff[36:50, 16:48] == 0).all() and diff[:32].max() > 20
    env.close()
    off = AppearanceConfig("realistic", **{factor: False})
    assert (
        factor not in off.factors
        and factor not in off.to_json()["factors"]
        and len(off.factors) == len(ALL_FACTORS) - 1
    )


def test_realistic_mucosa_is_paler_with_fewer_vessels() -> None:
    env = BronchoscopyEnv(
        "RMB", observation="image", image_size=SIZE, appearance=AppearanceConfig.only("realistic", "mucosa")
    )
    for seed in range(40):
        env.reset(seed=seed)
        if env.appearance.xdraw.pale > 0.3 and env.appearance.xdraw.vessel_fade[1] > 0.7:
            break
    tex = env.appearance._texture(env.appearance._tex["mucosa"]).astype(float)
    nominal = env.appearance._tex_nominal["mucosa"].astype(float)
    assert tex.mean() > nominal.mean() + 10  # paler
    assert (tex[..., 1] / tex[..., 0]).mean() > (nominal[..., 1] / nominal[..., 0]).mean()  # less red
    assert tex.std(axis=(0, 1)).mean() < nominal.std(axis=(0, 1)).mean()  # vessels faded
    env.close()


def test_processor_saturates_the_wall_but_keeps_whites_white() -> None:
    """Strong saturation turns a reddish wall red but leaves a near-white sheath and a clipped glint near
    neutral (a glint with two channels clipped is not pushed to yellow), and the tinted black level lifts
    a black lumen to a dim cool colour."""
    img = np.zeros((8, 8, 3), np.float32)
    img[0] = (180.0, 110.0, 100.0)  # wall
    img[1] = (230.0, 226.0, 228.0)  # white sheath, not clipped
    img[2] = (400.0, 390.0, 300.0)  # glint: red and green clip, blue nearly
    x = RealisticDraw(saturation=4.0, white_balance=(1.0, 0.95, 0.9), lift=20.0, lift_tint=(0.8, 0.8, 1.4))
    out = _colour(img, x)

    def sat(p: np.ndarray) -> float:
        return float((p.max() - p.min()) / p.max())

    assert sat(out[0, 0]) > 0.8 and sat(img[0, 0]) < 0.5  # the wall: saturated
    assert sat(out[1, 0]) < 0.2  # the sheath: near-white (linear saturation x4 would give 0.43)
    assert sat(out[2, 0]) < 0.15 and out[2, 0].min() > 220  # the glint: near-white, not yellow
    lumen = out[7, 7]
    assert 10 < lumen.max() < 40 and lumen[2] > lumen[0] and lumen[2] > lumen[1]  # dim and cool, not black


@pytest.mark.parametrize("shape", MASK_SHAPES)
def test_mask_shapes_have_their_geometry(shape: str) -> None:
    h = w = 128
    m = mask_image(
        shape, h, w, {"crop": 0.0, "round": 0.8, "octagon": 0.2, "cut_rect": 0.1, "letterbox": 0.1}[shape], (0.9, 0.8)
    )
    assert m.shape == (h, w) and m.dtype == np.float32 and 0.0 <= m.min() and m.max() <= 1.0
    assert m[h // 2, w // 2] == 1.0
    area = float(m.mean())
    expected = {
        "crop": 1.0,
        "round": np.pi * 0.4**2,
        "octagon": 1.0 - 2 * 0.2**2,
        "cut_rect": 0.9 * 0.8 - 2 * 0.1**2,
        "letterbox": 0.8,
    }[shape]
    assert area == pytest.approx(expected, abs=0.02)
    if shape != "crop":
        assert m[0, 0] == 0.0 and m[-1, -1] == 0.0
    if shape == "round":
        assert m[h // 2, 5] == 0.0 and m[h // 2, 20] == 1.0  # edge at 0.1 w from the side
    if shape == "octagon":
        assert m[h // 2, 0] > 0.5 and m[0, w // 2] > 0.5  # sides touch the frame, corners cut
    if shape == "cut_rect":
        assert m[h // 2, 2] == 0.0 and m[h // 2, 10] == 1.0 and m[5, w // 2] == 0.0 and m[16, w // 2] == 1.0
    if shape == "letterbox":
        assert (m[:12] == 0.0).all() and (m[14:-14] == 1.0).all() and (m[-12:] == 0.0).all()


def test_unknown_mask_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="valid shapes: crop, round"):
        mask_image("hexagon", 32, 32, 0.1)


@pytest.mark.parametrize(("level", "seed"), list(OLD_DRAWS))
def test_old_levels_draw_what_they_drew(level: str, seed: int) -> None:
    env = BronchoscopyEnv("RMB", observation="image", image_size=SIZE, appearance=level)
    env.reset(seed=seed)
    text = json.dumps(env.appearance.to_json(), sort_keys=True)
    env.close()
    assert hashlib.sha256(text.encode()).hexdigest() == OLD_DRAWS[(level, seed)], text


def test_old_levels_ignore_the_realistic_switches() -> None:
    a, env = _frames("strong", seed=1)
    env.close()
    b, env = _frames(AppearanceConfig("strong", **{f: False for f in REALISTIC_FACTORS}), seed=1)
    env.close()
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert AppearanceConfig("strong").factors == set(ALL_FACTORS) - set(REALISTIC_FACTORS)
    assert AppearanceConfig("realistic").factors == set(ALL_FACTORS)


def test_level_and_factor_names() -> None:
    assert appearance_arg("realistic").level == "realistic"
    assert AppearanceConfig.parse("realistic:overlay,mask").factors == {"overlay", "mask"}
    with pytest.raises(ValueError, match="exists only at level realistic, not at strong"):
        AppearanceConfig.parse("strong:overlay")
    with pytest.raises(ValueError, match="valid levels: none, mild, strong, realistic"):
        AppearanceConfig("realist")


def test_gym_make_and_command_lines_take_realistic() -> None:
    env = gym.make("Bronchoscopy-v0", target="RMB", observation="image", image_size=SIZE, appearance="realistic")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (SIZE, SIZE, 3) and obs.dtype == np.uint8
    env.close()
    for module in ("envs.run", "envs.record"):
        done = subprocess.run(
            [sys.executable, "-m", module, "--appearance", "realistc"], cwd=ROOT, capture_output=True, text=True
        )
        lines = [line for line in done.stderr.splitlines() if "realistc" in line]
        assert done.returncode == 2 and len(lines) == 1 and "valid levels" in lines[0], done.stderr
        assert "Traceback" not in done.stderr
