"""One patient's airway, ready for the simulator: field, surface, per-branch visuals and tiles, centerline.

``procedural_anatomy(seed)`` builds it from the tree model (seed 0 is nominal) and caches it on disk, keyed
by the tree file, the seed, the build parameters, the building code and :data:`GEOMETRY_VERSION`, so the second start of
the same anatomy reads a few arrays instead of rebuilding. The cache folder is
``assets/airway/generated/`` (override with ``BRONCHOSIM_CACHE``); each entry is written to a temporary
folder and renamed into place, so an interrupted build never leaves a half-written entry.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import fast_simplification
import numpy as np

from envs.anatomy.centerline import Centerline
from envs.anatomy.collision import Tiles, wall_tiles
from envs.anatomy.field import LumenField, segment_field
from envs.anatomy.skeleton import build_skeleton
from envs.anatomy.surface import Surface, VisualMesh, extract_surface, split_visual
from localization.tree import AirwayTree

GEOMETRY_VERSION = "1"
DEFAULT_CACHE = Path(__file__).resolve().parents[2] / "assets" / "airway" / "generated"
VISUAL_TRIANGLES = 12000
ENTRY_CLEARANCE = 2.6e-3  # radius kept free of tiles where the scope enters the trachea


@dataclass(frozen=True)
class Anatomy:
    """Everything the scene, the environment and the oracle need to know about one airway.

    ``surface`` is the full-resolution watertight lumen (what ``--export`` writes); the per-branch
    ``visual`` meshes are a decimated copy (rendering cost grows with triangles), which need not be closed.
    """

    name: str
    field: LumenField
    surface: Surface
    visual: dict[str, VisualMesh]
    tiles: dict[str, Tiles]
    centerline: Centerline
    ringed: frozenset[str]

    def inside(self, points: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        """True where points are in the lumen."""
        return self.field.inside(points, tolerance)

    def node_of_branch(self, branch: str) -> str:
        return self.centerline.branches[branch].node


def cache_root() -> Path:
    return Path(os.environ.get("BRONCHOSIM_CACHE", DEFAULT_CACHE))


def _decimate(surface: Surface, triangles: int) -> Surface:
    if surface.triangle_count <= triangles:
        return surface
    v, f = fast_simplification.simplify(
        surface.vertices.astype(np.float32), surface.faces.astype(np.int32), target_reduction=1 - triangles / surface.triangle_count
    )
    return Surface(v.astype(np.float64), f.astype(np.int64))


def assemble(name: str, field: LumenField, centerline: Centerline, ringed: frozenset[str]) -> Anatomy:
    """Surface, visual split and tiles of a lumen field with its labelled centerline."""
    surface = extract_surface(field)
    visual = split_visual(_decimate(surface, VISUAL_TRIANGLES), field, centerline)
    tiles = wall_tiles(surface, field, keep_free=(np.zeros(3), ENTRY_CLEARANCE))
    owner, _ = centerline.nearest_branch(tiles.centers)
    per_branch = {n: tiles.subset(owner == i) for i, n in enumerate(centerline.branch_names)}
    return Anatomy(name, field, surface, visual, {n: t for n, t in per_branch.items() if len(t)}, centerline, ringed)


def _code_digest() -> bytes:
    """Hash of the anatomy-building code, so a code change never reads a stale cache entry."""
    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.read_bytes())
    return h.digest()


def _key(tree: AirwayTree, seed: int) -> str:
    h = hashlib.sha256()
    h.update(GEOMETRY_VERSION.encode())
    h.update(_code_digest())
    h.update(Path(tree.source).read_bytes() if tree.source else b"")
    h.update(f"seed={seed};tri={VISUAL_TRIANGLES}".encode())
    return h.hexdigest()[:16]


def save_anatomy(anatomy: Anatomy, folder: Path) -> None:
    """Write an anatomy into ``folder`` atomically (temporary sibling folder, then rename).

    Processes building the same cache entry at once (parallel test workers or evaluation workers) all
    succeed: the first rename wins and the others drop their copy, which is the same anatomy, since the
    entry's name is a hash of the code, the tree and the seed.
    """
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        arrays: dict[str, np.ndarray] = {
            "field_values": anatomy.field.values,
            "field_origin": anatomy.field.origin,
            "field_spacing": np.array(anatomy.field.spacing),
            "surface_vertices": anatomy.surface.vertices,
            "surface_faces": anatomy.surface.faces,
        }
        for n, m in anatomy.visual.items():
            for k in ("vertices", "faces", "normals", "texcoords"):
                arrays[f"visual|{n}|{k}"] = getattr(m, k)
        for n, t in anatomy.tiles.items():
            for k in ("centers", "rotations", "half_sizes"):
                arrays[f"tiles|{n}|{k}"] = getattr(t, k)
        np.savez(tmp / "geometry.npz", **arrays)
        (tmp / "centerline.json").write_text(json.dumps(anatomy.centerline.to_json()))
        (tmp / "meta.json").write_text(json.dumps({"name": anatomy.name, "ringed": sorted(anatomy.ringed), "version": GEOMETRY_VERSION}))
        if folder.exists() and not (folder / "meta.json").exists():
            shutil.rmtree(folder)  # left by something other than this function
        try:
            os.replace(tmp, folder)
        except OSError:
            if not (folder / "meta.json").exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another process wrote this entry first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_anatomy(folder: Path) -> Anatomy:
    """Read an anatomy written by :func:`save_anatomy`."""
    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "geometry.npz") as z:
        arrays = {k: z[k] for k in z.files}
    field = LumenField(arrays["field_origin"], float(arrays["field_spacing"]), arrays["field_values"])
    surface = Surface(arrays["surface_vertices"], arrays["surface_faces"])
    visual: dict[str, dict[str, np.ndarray]] = {}
    tiles: dict[str, dict[str, np.ndarray]] = {}
    for k, a in arrays.items():
        kind, _, rest = k.partition("|")
        if kind in ("visual", "tiles"):
            branch, _, attr = rest.partition("|")
            (visual if kind == "visual" else tiles).setdefault(branch, {})[attr] = a
    centerline = Centerline.from_json(json.loads((folder / "centerline.json").read_text()))
    return Anatomy(
        meta["name"],
        field,
        surface,
        {n: VisualMesh(**v) for n, v in visual.items()},
        {n: Tiles(**t) for n, t in tiles.items()},
        centerline,
        frozenset(meta["ringed"]),
    )


def procedural_anatomy(seed: int, tree: AirwayTree | None = None, *, use_cache: bool = True) -> Anatomy:
    """The anatomy of one generated patient (seed 0: nominal), from the cache when it is there."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"anatomy seed must be a non-negative integer, got {seed!r}")
    tree = tree or AirwayTree.load()
    folder = cache_root() / f"seed{seed}-{_key(tree, int(seed))}"
    if use_cache and (folder / "meta.json").exists():
        return read_anatomy(folder)
    segments = build_skeleton(tree, int(seed))
    centerline = Centerline.from_segments(segments)
    anatomy = assemble(f"seed{seed}", segment_field(segments), centerline, frozenset(n for n, s in segments.items() if s.rings))
    if use_cache:
        save_anatomy(anatomy, folder)
        return read_anatomy(folder)  # what every later start reads (rounded), so cold and warm caches agree
    return anatomy
