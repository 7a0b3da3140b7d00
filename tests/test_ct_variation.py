"""Seeded variations of an imported CT airway (``NAME:SEED``, envs/anatomy/variation.py).

The real mask ``../shared/data/airways/patient1`` is imported into a temporary cache once per test session
(``ct_cache`` of conftest); its variations are built there. Checked: the same seed gives the same warp and
anatomy, other seeds differ, topology and labels are kept, the measured lengths, chord angles and radii follow
the draws, the draws lie in tree.yaml's ranges, the warp does not fold, bad specs are one-line errors, and the
environment runs on a variation.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from envs.anatomy import variation as V
from envs.anatomy.registry import UnknownAnatomyError, load_anatomy, parse_anatomies, parse_anatomy
from tests.conftest import CT_MASK

ROOT = Path(__file__).resolve().parents[1]
MM = 1e-3

pytestmark = pytest.mark.skipif(not CT_MASK.is_file(), reason="the real CT masks are not there")


@pytest.fixture(scope="module")
def base(ct_cache):
    return load_anatomy("patient1")


@pytest.fixture(scope="module")
def variant(ct_cache):
    return load_anatomy("patient1:3")


def _folder(name: str, seed: int) -> Path:
    (folder,) = V.cache_root().glob(f"{V.VARIANT_PREFIX}{name}-{seed}-*")
    return folder


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def _chord(anatomy, name: str) -> np.ndarray:
    p = anatomy.centerline.branches[name].points
    return p[-1] - p[0]


def test_parse_forms(ct_cache):
    assert parse_anatomy("patient1:07") == "patient1:7"
    assert parse_anatomy(" patient1:0 ") == "patient1:0"
    assert parse_anatomies("patient1:1-3,patient1,2,patient1:2") == [
        "patient1:1",
        "patient1:2",
        "patient1:3",
        "patient1",
        2,
    ]


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("patient1:-3", ["non-negative integer", "'-3'"]),
        ("patient1:x", ["non-negative integer", "'x'"]),
        ("patient1:1.5", ["non-negative integer"]),
        ("patient1:", ["non-negative integer"]),
        ("nosuch:2", ["unknown anatomy 'nosuch'", "imported anatomies: patient1"]),
        ("3:4", ["imported airway", "procedural"]),
    ],
)
def test_bad_specs_are_one_line(ct_cache, spec, words):
    with pytest.raises(UnknownAnatomyError) as exc:
        parse_anatomy(spec)
    msg = str(exc.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_bad_spec_on_the_command_line(ct_cache):
    r = subprocess.run(
        [sys.executable, "-m", "envs.run", "--anatomy", "patient1:-1", "--target", "RMB"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert any("non-negative integer" in line for line in lines), r.stderr


def test_warp_is_deterministic_and_seeded(base, tree):
    cl, f = base.centerline, base.field
    a = V.Warp(cl, V.draw_changes(cl, tree, 5, 0, 3.5 * MM), f).displacement
    b = V.Warp(cl, V.draw_changes(cl, tree, 5, 0, 3.5 * MM), f).displacement
    c = V.Warp(cl, V.draw_changes(cl, tree, 6, 0, 3.5 * MM), f).displacement
    assert np.array_equal(a, b)
    assert np.abs(a - c).max() > 2 * MM  # another seed moves the airway by millimetres


@pytest.mark.slow
def test_cached_variant_is_the_one_built(base, variant, tree):
    """A fresh build of patient1:3 is the cached one (same draw, field and centerline); seed 4 differs."""
    from envs.anatomy.importer import NARROW
    from envs.anatomy.registry import import_report

    rebuilt, report = V.vary(base, "patient1:3", 3, tree, min_radius=3.5 * MM, need=NARROW)
    assert report.draw == V.read_variant_report(_folder("patient1", 3))["draw"]
    assert np.array_equal(rebuilt.field.values, variant.field.values)
    assert np.array_equal(rebuilt.surface.faces, variant.surface.faces)
    assert np.allclose(rebuilt.surface.vertices, variant.surface.vertices, atol=1e-9)
    for n, t in variant.tiles.items():
        assert np.allclose(t.centers, rebuilt.tiles[n].centers, atol=1e-9), n
    for n, b in variant.centerline.branches.items():
        assert np.allclose(b.points, rebuilt.centerline.branches[n].points, atol=1e-6)
    assert import_report("patient1")["options"]["min_radius_mm"] == 3.5
    other = load_anatomy("patient1:4")
    assert other.surface.vertices.shape != variant.surface.vertices.shape or not np.allclose(
        other.surface.vertices, variant.surface.vertices
    )
    moved = [
        np.linalg.norm(other.centerline.branches[n].points[-1] - variant.centerline.branches[n].points[-1])
        for n in variant.centerline.branches
    ]
    assert max(moved) > 2 * MM


def test_topology_and_labels_kept(base, variant):
    assert variant.name == "patient1:3"
    assert variant.centerline.branch_names == base.centerline.branch_names
    for n, b in base.centerline.branches.items():
        v = variant.centerline.branches[n]
        assert (v.parent, v.node, v.labels) == (b.parent, b.node, b.labels)
        assert len(v.points) == len(b.points)
    assert variant.ringed == base.ringed
    nodes = set(base.centerline.branch_names) & {b.node for b in base.centerline.branches.values()}
    assert nodes <= set(variant.tiles) and nodes <= set(variant.visual)  # every model node has walls and a mesh
    # centerline points clear of the base's wall (thin CT branches are not: 0.8 mm voxels) stay in the lumen,
    # and the model nodes' goals still label as their own nodes
    for n, b in base.centerline.branches.items():
        clear = base.inside(b.points, -0.5 * MM)
        assert variant.inside(variant.centerline.branches[n].points[clear]).all(), n
    for node in ("TRA", "RMB", "LMB", "TriRUL", "LB4+5", "RB9+10", "LB9+10"):
        goal = variant.centerline.goal(node)
        assert variant.centerline.label(variant.centerline.branches[node].points[goal.index])[0] == node


def test_draws_in_range_and_measured(base, variant, tree):
    """The drawn factors lie in tree.yaml's ranges (a model node's radius factor raised to keep it as wide as
    the import's minimum); chord lengths and chord angles change as drawn; radii follow the radius factor."""
    report = V.read_variant_report(_folder("patient1", 3))
    assert report["base"] == "patient1" and report["seed"] == 3 and report["min_jacobian"] >= V.MIN_JACOBIAN
    for n, b in base.centerline.branches.items():
        c, r = report["changes"][n], V.branch_bounds(tree, b, b.parent is None)
        assert r.length[0] <= c["length"] <= r.length[1], n
        assert r.angle_deg[0] <= c["angle_deg"] <= r.angle_deg[1], n
        assert r.azimuth_deg[0] <= c["azimuth_deg"] <= r.azimuth_deg[1], n
        assert r.radius[0] <= c["radius"] <= max(r.radius[1], 1.0), n
        length = np.linalg.norm(_chord(base, n))
        ratio = np.linalg.norm(_chord(variant, n)) / length
        assert ratio == pytest.approx(c["length"], abs=0.01 + 0.2 * MM / length), n
        if b.parent is not None:
            before = _angle(_chord(base, b.parent), _chord(base, n))
            after = _angle(_chord(variant, b.parent), _chord(variant, n))
            # the centerline moves with the displacement grid's interpolation: about 0.2 mm at a branch's end
            short = min(np.linalg.norm(_chord(base, n)), np.linalg.norm(_chord(base, b.parent)))
            assert after - before == pytest.approx(c["angle_deg"], abs=max(0.3, np.degrees(0.2 * MM / short))), n
    tra = tree.branch("TRA")
    assert report["changes"]["TRA"]["angle_deg"] == 0 and report["changes"]["TRA"]["azimuth_deg"] == 0
    assert tra.length_mm.low / tra.length_mm.nominal <= report["changes"]["TRA"]["length"]
    for node in tree.nodes:
        measured = np.median(V.clearance(variant, node)) / np.median(V.clearance(base, node))
        assert measured == pytest.approx(report["changes"][node]["radius"], abs=0.08), node
    spread = [abs(report["changes"][n]["angle_deg"]) for n in tree.nodes if n != "TRA"]
    assert max(spread) > 1.0  # the angles do vary


def test_warp_does_not_fold_and_keeps_volume(base, variant, tree):
    """Jacobian determinant positive around the lumen; the deformed lumen's volume is the integral of the
    determinant over the base lumen (two parts of the airway pushed into one another would lose volume)."""
    report = V.read_variant_report(_folder("patient1", 3))
    cl, f = base.centerline, base.field
    warp = V.Warp(cl, V.draw_changes(cl, tree, 3, report["draw"], 3.5 * MM), f)
    det = warp.jacobian_det()
    pts = warp.origin + np.argwhere(np.ones(warp.shape, bool)) * V.COARSE
    values = f.sample(pts).reshape(warp.shape)
    assert det[values < V.CHECKED].min() >= V.MIN_JACOBIAN
    expected = det[values < 0].sum() * V.COARSE**3
    actual = (variant.field.values < 0).sum() * variant.field.spacing**3
    base_volume = (f.values < 0).sum() * f.spacing**3
    assert actual == pytest.approx(expected, rel=0.05)
    assert abs(actual / base_volume - 1) < 0.4


def test_env_resets_and_steps_on_a_variant(variant):
    import gymnasium as gym

    import envs  # noqa: F401  (registers the environment)

    env = gym.make("Bronchoscopy-v0", anatomy="patient1:3", target="LB4+5", observation="state")
    try:
        obs, info = env.reset(seed=0)
        assert env.unwrapped.anatomy.name == "patient1:3"
        for _ in range(20):
            obs, _, terminated, truncated, info = env.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
            assert info["in_lumen"]
            if terminated or truncated:
                break
    finally:
        env.close()
