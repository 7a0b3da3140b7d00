"""The view model (what the camera sees from each node, from the tree file and the camera), module B's
inference under it, and the optical flow's rotation that carries the roll."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from localization.flow import DISFlow, expansion, gradient_weights, similarity_motion
from localization.pipeline import BronchoTop
from localization.types import Box, Track
from localization.view_association import ViewAssociation
from localization.view_model import SIDE_VISIBILITY, Camera, ViewModel, box_offset

SIZE = (256, 256)


@pytest.fixture(scope="module")
def model(tree) -> ViewModel:
    return ViewModel(tree)


def test_camera_projects_the_axis_to_the_centre_and_the_half_field_of_view_to_the_edge():
    cam = Camera(fovy_deg=90.0)
    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, -1.0, 1.0], [0.0, 0.0, -1.0]])
    xy = cam.project(pts)
    assert np.allclose(xy[:3], [[0.0, 0.0], [1.0, 0.0], [0.0, -1.0]])
    assert np.isnan(xy[3]).all()  # behind the camera
    assert box_offset(Box(0, 0, 256, 256), SIZE) == (0.0, 0.0)
    assert box_offset(Box(192, 0, 256, 64), SIZE) == (0.75, -0.75)


def test_every_node_shows_every_branch_opening_at_it_in_the_tree_files_left_to_right_order(model, tree):
    for node in tree.nodes:
        view = model.view(node)
        assert {o.name for o in view.direct} == set(tree.all_children(node))
        kids = [o.name for o in view.direct if o.kind == "child"]
        assert kids == [c for c in tree.children(node) if c in kids] or kids == list(tree.children(node))
        for child, group in view.deeper.items():
            assert {o.name for o in group} == set(tree.all_children(child))
            assert all(o.via == child for o in group)
        for o in view.all:
            assert 0.0 <= o.p_visible <= 1.0 and o.size > 0.0
            assert np.all(np.linalg.eigvalsh(np.array(o.cov)) > 0.0)


def test_model_children_left_to_right_as_the_tree_file_orders_them(model, tree):
    for node in tree.nodes:
        order = [o.name for o in model.view(node).direct if o.name in tree.children(node)]
        xs = {o.name: o.mean[0] for o in model.view(node).direct}
        listed = list(tree.children(node))
        if len(listed) >= 2 and all(abs(xs[a] - xs[b]) > 0.05 for a, b in zip(listed, listed[1:])):
            assert order == listed, node


def test_side_openings_come_out_of_the_geometry(model):
    assert model.view("BI").orifice("RB6").kind == "side"
    assert model.view("LLB6").orifice("LB6").kind == "side"
    assert model.view("BI").orifice("RB6").p_visible < SIDE_VISIBILITY
    assert model.view("TRA").orifice("LMB").p_visible > 0.9 and model.view("TRA").orifice("RMB").p_visible > 0.9
    # a steep child is seen less with a narrower field of view
    narrow = ViewModel(model.tree, Camera(fovy_deg=60.0))
    wide = ViewModel(model.tree, Camera(fovy_deg=110.0))
    assert narrow.view("RMB").orifice("TriRUL").p_visible < wide.view("RMB").orifice("TriRUL").p_visible


def test_the_view_model_is_deterministic(model, tree):
    again = ViewModel(tree)
    for node in ("TRA", "BI", "LMB"):
        assert again.view(node) == model.view(node)


def _rotated_pair(degrees: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((64, 64)).astype(np.float32), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    m = cv2.getRotationMatrix2D((31.5, 31.5), -degrees, 1.0)  # OpenCV: positive = counter-clockwise
    return img, cv2.warpAffine(img, m, (64, 64), borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("degrees", [-4.0, 3.0])
def test_flow_rotation_has_the_sign_and_size_of_the_images_rotation(degrees):
    a, b = _rotated_pair(degrees)
    flow = DISFlow()(a, b)
    e, w = similarity_motion(flow, gradient_weights(a))
    assert math.degrees(w) == pytest.approx(degrees, abs=1.0)
    assert abs(e) < 0.01  # a rotation is no expansion
    assert expansion(flow, gradient_weights(a)) == e


def _track(i: int, x: float, y: float, label: str | None = None, active: bool = True, half: float = 0.1) -> Track:
    cx, cy = (x + 1.0) * 128.0, (y + 1.0) * 128.0
    h = half * 128.0
    return Track(i, Box(cx - h, cy - h, cx + h, cy + h), label, active, 0 if active else 1)


def test_two_lumens_at_the_main_carina_are_the_main_bronchi(model, tree):
    assoc = ViewAssociation(model)
    labels = assoc([_track(1, -0.5, 0.0), _track(2, 0.35, 0.0)], "TRA", tree, SIZE)
    assert labels == {1: "LMB", 2: "RMB"}
    assoc.reset()
    mirrored = assoc([_track(1, 0.5, 0.0), _track(2, -0.35, 0.0)], "TRA", tree, SIZE)
    assert mirrored == {1: "RMB", 2: "LMB"}


def test_a_rolled_view_is_labelled_by_the_roll_the_flow_carried(model, tree):
    # the carina seen after the scope rolled 90 degrees: LMB's lumen above, RMB's below
    rolled = [_track(1, 0.0, 0.5), _track(2, 0.0, -0.35)]
    assoc = ViewAssociation(model)
    assoc.turn(-math.pi / 2)  # counter-clockwise on the image: left goes down
    assert assoc(rolled, "TRA", tree, SIZE) == {1: "LMB", 2: "RMB"}
    assoc.reset()
    assoc.turn(math.pi / 2)
    assert assoc(rolled, "TRA", tree, SIZE) == {1: "RMB", 2: "LMB"}


def test_labels_persist_and_a_lone_new_lumen_takes_none(model, tree):
    assoc = ViewAssociation(model)
    # labels kept where the tip points aside (shift) and nearer (scale)
    kept = assoc([_track(1, -0.1, 0.4, "LMB"), _track(2, 0.9, 0.35, "RMB")], "TRA", tree, SIZE)
    assert kept == {1: "LMB", 2: "RMB"}
    # but not against a view that contradicts them (the lumens the other way round)
    swapped = assoc([_track(1, 0.5, 0.0, "LMB"), _track(2, -0.35, 0.0, "RMB")], "TRA", tree, SIZE)
    assert swapped != {1: "LMB", 2: "RMB"}
    assert assoc([_track(3, 0.0, 0.0)], "TRA", tree, SIZE) == {3: None}
    # nor at RMB, whose one shallow child the default module B names the lone lumen after
    assert assoc([_track(4, 0.0, 0.0)], "RMB", tree, SIZE) == {4: None}
    # a lost track keeps its label, and a new lumen beside it takes it only as the same lumen
    labels = assoc([_track(1, -0.5, 0.0, "LMB", active=False), _track(2, 0.35, 0.0, "RMB")], "TRA", tree, SIZE)
    assert labels == {1: "LMB", 2: "RMB"}


@pytest.mark.parametrize(("where", "same"), [((-0.45, 0.05), True), ((-0.5, 0.5), False), ((-0.6, -0.3), False)])
def test_a_lost_label_goes_only_to_a_lumen_touching_where_it_was_lost(model, tree, where, same):
    # LMB's track lost at the left, RMB's active: a new lumen whose box touches LMB's last box is LMB
    # detected again; one apart from it is another lumen and leaves LMB's label where it was.
    lost, new, rmb = _track(1, -0.5, 0.0, "LMB", active=False), _track(2, *where), _track(3, 0.35, 0.0, "RMB")
    labels = ViewAssociation(model)([lost, new, rmb], "TRA", tree, SIZE)
    assert labels[3] == "RMB"
    assert (labels[2], labels[1]) == (("LMB", None) if same else (None, "LMB"))


def test_one_lumen_seen_through_a_child_is_the_childs_and_two_resolve_it(model, tree):
    assoc = ViewAssociation(model)
    # from the trachea, the tip turned towards RMB: its far end lies nearer the centre, where BI's orifice is
    assert assoc([_track(1, -0.44, 0.0), _track(2, 0.15, 0.0)], "TRA", tree, SIZE) == {1: "LMB", 2: "RMB"}
    # from LMB, LLB6's lumen where its own orifice TriLLB lies: still LLB6 (entering it is entering LLB6)
    assert assoc([_track(1, -0.32, -0.32), _track(2, -0.11, 0.18)], "LMB", tree, SIZE) == {1: "TriLUL", 2: "LLB6"}
    # two lumens through RLL7 resolve it into its orifices
    bi = [_track(1, -0.33, -0.07), _track(2, -0.06, 0.09), _track(3, 0.29, -0.29)]
    assert assoc(bi, "BI", tree, SIZE) == {1: "RB7", 2: "TriRLL", 3: "RB4+5"}


def test_the_view_localizer_runs_deterministically_on_rendered_frames(tree, rendered):
    frames = rendered

    def run() -> list[tuple]:
        bt = BronchoTop.named("view", tree, use_switch_verification=False)
        bt.reset()
        return [(e.node, tuple((t.id, t.label) for t in e.tracks)) for e in map(bt.update, frames)]

    first = run()
    assert first == run()
    assert any(tracks for _, tracks in first)


def test_the_view_likelihood_reads_entries_and_branching_points(tree):
    from localization.view_likelihood import ViewLikelihood

    vl = ViewLikelihood(tree)
    # both main bronchi in view, labelled at the carina: the scope is at the trachea's branching point
    both = vl.costs([_track(1, -0.5, 0.0, "LMB"), _track(2, 0.35, 0.0, "RMB")], "TRA", SIZE, 0.0)
    assert both["TRA"] < both["LMB"] and both["TRA"] < both["RMB"]
    # the left main bronchus's lumen alone, centred, its sibling gone: the scope has entered it
    entered = vl.costs([_track(1, 0.0, 0.0, "LMB")], "TRA", SIZE, 0.0)
    assert entered["LMB"] < entered["TRA"] and entered["LMB"] < entered["RMB"]
    # an unlabelled lone lumen is the trachea's own far end, not a child no track led into
    far = vl.costs([_track(1, 0.0, 0.0)], "TRA", SIZE, 0.0)
    assert far["TRA"] < far["LMB"] and far["TRA"] < far["RMB"]
    # a child is resolved into its orifices only where one of them shows: the steep upper lobe out of view
    # is priced as missing, so a lone BI lumen at the right main bronchus reads as BI
    lone_bi = vl.costs([_track(1, -0.1, 0.05, "BI")], "RMB", SIZE, 0.0)
    assert lone_bi["BI"] < lone_bi["RMB"]
    lik = vl.likelihood([_track(1, 0.0, 0.0, "LMB")], "TRA", SIZE, 0.0)
    assert lik.shape == (len(tree.nodes),) and lik.max() == 1.0 and lik.min() > 0.0


def test_the_view_models_camera_is_the_simulated_scopes():
    import xml.etree.ElementTree as ET
    from pathlib import Path

    from localization.view_model import SCOPE_FOVY_DEG

    xml = ET.parse(Path(__file__).resolve().parents[1] / "envs" / "scope.xml")
    fovys = {float(c.get("fovy")) for c in xml.iter("camera") if c.get("fovy") is not None}
    assert fovys == {SCOPE_FOVY_DEG}


def test_the_view_model_benchmark_reads_real_ground_truth(tmp_path):
    """benchmarks.view_model on a real recording (anatomy 1, down to TriLUL): the model's orifice pairs point
    where the ground-truth lumens do, in both image axes (LMB's orifices lie one above the other)."""
    import subprocess
    import sys

    from benchmarks.view_model import measure

    out = tmp_path / "seq"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "envs.record",
            "--anatomy",
            "1",
            "--target",
            "TriLUL",
            "--profile",
            "forward",
            "--seed",
            "0",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    report = measure([out])
    model = report["models"]["view model"]
    assert report["sequences"] == 1 and model["pooled"]["pairs"] > 50
    assert sum(n["pairs"] for n in model["nodes"].values()) == model["pooled"]["pairs"]
    assert model["nodes"]["TRA"]["median_angle_deg"] < 20.0
    assert model["nodes"]["LMB"]["median_angle_deg"] < 30.0
