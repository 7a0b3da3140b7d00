"""Tests for the procedural airway mucosa textures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from envs.anatomy.texture import mucosa_texture, save_texture

MEMBRANOUS = (0.625, 0.875)


def _neighbour_steps(img: np.ndarray, axis: int) -> tuple[float, np.ndarray]:
    """Mean |difference| across the wrap seam and between all interior neighbours.

    ``axis=0`` compares rows (tiling in v), ``axis=1`` columns (tiling in u).
    """
    a = np.moveaxis(img.astype(np.int16), axis, 0)
    inner = np.abs(np.diff(a, axis=0)).mean(axis=(1, 2))
    seam = float(np.abs(a[-1] - a[0]).mean())
    return seam, inner


def _columns(size: int, interval: tuple[float, float], inside: bool, margin: float) -> np.ndarray:
    """Column indices well inside (or well outside) a possibly wrapping u-interval."""
    u = (np.arange(size) + 0.5) / size
    start, end = interval
    t = (u - start) % 1.0
    length = (end - start) % 1.0
    if inside:
        return np.flatnonzero((t > margin) & (t < length - margin))
    return np.flatnonzero((t > length + margin) & (t < 1.0 - margin))


def _ring_spectrum(img: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Amplitude spectrum (bin k = k cycles per texture) of the row-mean brightness."""
    profile = img[:, cols].astype(np.float64).mean(axis=(1, 2))
    return np.abs(np.fft.rfft(profile - profile.mean()))


def _peak_over_neighbours(spectrum: np.ndarray, k: int) -> float:
    """How far bin ``k`` stands out over the strongest of the 3 bins on each side."""
    neighbours = np.r_[spectrum[k - 3 : k], spectrum[k + 1 : k + 4]]
    return float(spectrum[k] / neighbours.max())


def test_shape_and_dtype() -> None:
    for size, rings in [(512, 0), (128, 4), (200, 8)]:
        img = mucosa_texture(1, size=size, rings=rings)
        assert img.shape == (size, size, 3)
        assert img.dtype == np.uint8


def test_deterministic_per_seed() -> None:
    a = mucosa_texture(7, rings=8)
    np.testing.assert_array_equal(a, mucosa_texture(7, rings=8))
    b = mucosa_texture(8, rings=8)
    assert np.abs(a.astype(np.int16) - b).mean() > 5.0


@pytest.mark.parametrize("rings", [0, 8])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("axis", [0, 1])
def test_tiles_seamlessly(seed: int, rings: int, axis: int) -> None:
    img = mucosa_texture(seed, rings=rings)
    seam, inner = _neighbour_steps(img, axis)
    typical = float(np.median(inner))
    assert seam <= 1.5 * typical, (seam, typical)
    # The measure does detect a real seam: a crop that does not tile fails it.
    crop_seam, _ = _neighbour_steps(np.take(img, np.arange(300), axis=axis), axis)
    assert crop_seam > 1.5 * typical


def test_tiles_at_other_sizes() -> None:
    img = mucosa_texture(3, size=200, rings=5)
    for axis in (0, 1):
        seam, inner = _neighbour_steps(img, axis)
        assert seam <= 1.5 * float(np.median(inner))


@pytest.mark.parametrize("rings", [0, 8])
def test_mean_colour_is_pink_red(rings: int) -> None:
    for seed in range(3):
        r, g, b = mucosa_texture(seed, rings=rings).reshape(-1, 3).mean(axis=0)
        assert r > g + 50 and r > b + 50
        assert 170 < r < 225
        assert 85 < g < 135
        assert 80 < b < 135


def test_has_fine_grain_and_dark_vessels() -> None:
    img = mucosa_texture(4).astype(np.float64)
    lum = img.mean(axis=2)
    # Grain: neighbouring pixels differ by a few grey levels on average.
    assert 2.0 < np.abs(np.diff(lum, axis=1)).mean() < 12.0
    # Vessels: a small fraction of clearly darker, redder pixels.
    dark = lum < np.median(lum) - 25
    assert 0.01 < dark.mean() < 0.25
    assert img[dark, 0].mean() > img[dark, 1].mean() + 60


@pytest.mark.parametrize("rings", [5, 8, 12])
def test_rings_oscillate_outside_membranous_wall(rings: int) -> None:
    img = mucosa_texture(2, rings=rings)
    ringed = _ring_spectrum(img, _columns(512, MEMBRANOUS, inside=False, margin=0.05))
    membranous = _ring_spectrum(img, _columns(512, MEMBRANOUS, inside=True, margin=0.05))
    assert int(np.argmax(ringed[1:])) + 1 == rings
    # The ring frequency towers over everything except its own harmonics.
    others = np.delete(ringed[1:], np.arange(rings, ringed.size - 1, rings) - 1)
    assert ringed[rings] > 5.0 * others.max()
    assert _peak_over_neighbours(ringed, rings) > 5.0
    # The membranous wall shows no such peak: what is left at the ring
    # frequency is the random mucosa pattern, comparable to nearby bins.
    assert _peak_over_neighbours(membranous, rings) < 3.0
    assert membranous[rings] < 0.3 * ringed[rings]


def test_plain_texture_has_no_rings() -> None:
    img = mucosa_texture(2, rings=0)
    spectrum = _ring_spectrum(img, np.arange(512))
    ringed = _ring_spectrum(mucosa_texture(2, rings=8), np.arange(512))
    assert _peak_over_neighbours(spectrum, 8) < 3.0
    assert spectrum[8] < 0.1 * ringed[8]


def test_membranous_interval_may_wrap_through_zero() -> None:
    interval = (0.9, 0.1)
    img = mucosa_texture(5, rings=8, membranous_u=interval)
    ringed = _ring_spectrum(img, _columns(512, interval, inside=False, margin=0.05))
    membranous = _ring_spectrum(img, _columns(512, interval, inside=True, margin=0.04))
    assert int(np.argmax(ringed[1:])) + 1 == 8
    assert _peak_over_neighbours(ringed, 8) > 5.0
    assert _peak_over_neighbours(membranous, 8) < 3.0
    assert membranous[8] < 0.3 * ringed[8]


def _u_over_v_contrast(lum: np.ndarray, cols: np.ndarray, lag: int = 3) -> float:
    """Ratio of brightness changes across u to changes along v in some columns.

    The image is lightly blurred first so pixel grain, which is isotropic,
    does not swamp the measure.  Lines running along v give a ratio above 1.
    """
    smooth = cv2.GaussianBlur(lum.astype(np.float32), (0, 0), 1.0)[:, cols]
    du = np.abs(smooth[:, lag:] - smooth[:, :-lag]).mean()
    dv = np.abs(smooth[lag:] - smooth[:-lag]).mean()
    return float(du / dv)


def test_membranous_wall_has_longitudinal_folds() -> None:
    inside = _columns(512, MEMBRANOUS, inside=True, margin=0.05)
    folded, plain = [], []
    for seed in range(4):
        folded.append(_u_over_v_contrast(mucosa_texture(seed, rings=8).mean(axis=2), inside))
        plain.append(_u_over_v_contrast(mucosa_texture(seed).mean(axis=2), inside))
    assert all(f > p + 0.05 for f, p in zip(folded, plain)), (folded, plain)
    assert np.mean(folded) > 1.2


@pytest.mark.parametrize(
    "kwargs",
    [
        {"size": 8},
        {"rings": -1},
        {"size": 64, "rings": 9},
        {"rings": 8, "membranous_u": (0.5, 1.5)},
    ],
)
def test_rejects_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        mucosa_texture(0, **kwargs)


def test_save_texture_round_trips(tmp_path: Path) -> None:
    img = mucosa_texture(9, size=64, rings=4)
    path = tmp_path / "mucosa.png"
    path.write_bytes(b"stale")
    save_texture(img, path)
    loaded = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(loaded, img)
    assert [p.name for p in tmp_path.iterdir()] == ["mucosa.png"]
