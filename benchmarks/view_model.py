"""How well the view model predicts where orifices show: its pair directions against the simulator's ground truth.

    python -m benchmarks.view_model [--data DIR ...] [--json benchmarks/results/view_model.json]

For every frame of the recorded sequences (``lumens.json``: the ground-truth lumen boxes, each with the branch
it is the lumen of) and every pair of ground-truth lumens that are two different orifices of the node the tip
is in (a lumen of a deeper branch counts as the orifice it lies beyond), the vector from one box centre to the
other is compared with the vector between the two orifices' positions in the view model
(:mod:`localization.view_model`, from ``tree.yaml`` and the camera only) and, as the reference, in module B's
``orifices`` rule (:func:`localization.association.label_positions`: unit vectors in the tree file's nominal
azimuths). Reported: the median angle between the vectors and the share of pairs within 30 degrees, per node
and pooled, and the median ratio of their lengths (the view model only: the reference has no scale). The
sequences are upright (no roll), so the angle is the model's error plus the tip's pointing.
"""

from __future__ import annotations

import cmath
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from benchmarks.cli import benchmark_parser
from bronchosim.cli import InputError, entry
from bronchosim.outputs import check_output_file, provenance, write_json
from localization.association import label_positions
from localization.sequences import find_sequences, load_recording
from localization.tree import AirwayTree
from localization.types import Box
from localization.view_model import ViewModel, box_offset

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ("data/sim/train", "data/val/validation", "data/ct/train", "data/ct/validation")


def _pairs(folder: Path, tree: AirwayTree) -> list[tuple[str, str, str, complex]]:
    """(node, orifice a, orifice b, observed vector b - a in half-frames) for every ground-truth pair."""
    recording = load_recording(folder, tree)
    labels = dict(zip(recording.frame_indices, recording.labels))
    size = tuple((recording.meta or {}).get("image_size", (256, 256)))  # square frames: (width, height)
    out = []
    for entry_ in json.loads((folder / "lumens.json").read_text())["frames"]:  # with each lumen's branch
        node = labels[entry_["frame"]]
        seen: dict[str, complex] = {}
        for lumen in entry_["lumens"]:
            if lumen["branch"] not in tree.branches:  # an imported airway's unnamed branch
                continue
            orifice = tree.child_toward(node, lumen["branch"])
            if orifice is not None and orifice not in seen:
                seen[orifice] = complex(*box_offset(Box(*lumen["box"]), size))
        names = sorted(seen)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                out.append((node, a, b, seen[b] - seen[a]))
    return out


def measure(data: Sequence[str | Path], tree: AirwayTree | None = None) -> dict:
    """The per-node and pooled agreement (module docstring) over the sequences found under ``data``."""
    tree = tree if tree is not None else AirwayTree.load()
    model = ViewModel(tree)
    folders = [f for f in find_sequences(data) if (f / "lumens.json").exists()]
    errors: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    ratios: list[float] = []
    for folder in folders:
        for node, a, b, seen in _pairs(folder, tree):
            if abs(seen) < 1e-6:
                continue
            view = model.view(node)
            qa, qb = complex(*view.orifice(a).mean), complex(*view.orifice(b).mean)
            ref = label_positions(tree, node)
            predicted = {"view model": qb - qa}
            if a in ref and b in ref:
                predicted["unit azimuths"] = complex(*ref[b]) - complex(*ref[a])
            for name, q in predicted.items():
                if abs(q) > 1e-9:
                    errors[name][node].append(abs(math.degrees(cmath.phase(seen / q))))
            if abs(qb - qa) > 1e-9:
                ratios.append(abs(seen) / abs(qb - qa))

    def summary(values: list[float]) -> dict:
        values = sorted(values)
        return {
            "pairs": len(values),
            "median_angle_deg": values[len(values) // 2] if values else None,
            "within_30_deg": sum(v <= 30.0 for v in values) / len(values) if values else None,
        }

    return {
        "format": "bronchosim-view-model-check/1",
        "sequences": len(folders),
        "models": {
            name: {
                "pooled": summary([v for vs in per_node.values() for v in vs]),
                "nodes": {node: summary(vs) for node, vs in sorted(per_node.items())},
            }
            for name, per_node in errors.items()
        },
        "length_ratio_median": sorted(ratios)[len(ratios) // 2] if ratios else None,
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = benchmark_parser("view_model", __doc__.split("\n")[0])
    p.add_argument(
        "--data", nargs="+", default=list(DEFAULT_DATA), metavar="DIR", help=f"default {' '.join(DEFAULT_DATA)}"
    )
    args = p.parse_args(argv)
    json_path = check_output_file(args.json, "--json")
    found = [d for d in args.data if Path(d).exists()]
    if not found:
        raise InputError(f"no sequence folders in {', '.join(args.data)}")
    result = measure(found)
    result["data"] = found
    result["provenance"] = provenance()
    for name, m in result["models"].items():
        q = m["pooled"]
        print(
            f"{name:14s} pairs {q['pairs']:6d}  median angle {q['median_angle_deg']:5.1f} deg  "
            f"within 30 deg {100 * q['within_30_deg']:5.1f} %"
        )
    write_json(json_path, result)
    print(f"wrote {json_path}")
    return 0


if __name__ == "__main__":
    entry(main, "python -m benchmarks.view_model")
