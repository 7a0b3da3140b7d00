"""The results tables, rendered from ``benchmarks/results/*.json``: ``python -m benchmarks.report [--check]``.

Every table in ``docs/results.md``, and the headline block between the ``results`` markers of
``README.md``, is rendered here from the result files; nothing in them is written by hand. Each table
names the files it reads and, from each file's ``provenance`` (:func:`bronchosim.outputs.provenance`),
the command and the commit that produced it. ``--check`` renders without writing and exits 1, printing a
unified diff, when a committed file differs from what it would render (``tests/test_report.py`` runs it).

A results file that no table reads is refused (remove it: git keeps it), and so is a file that a table
reads and that is missing, unreadable or without ``provenance``: exit 2 with one line on stderr,
nothing written.

Only the standard library is imported, so the report runs in a fraction of a second.
"""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, InputError, entry

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
OUT = ROOT / "docs" / "results.md"
README = ROOT / "README.md"
BEGIN = "<!-- results: begin (rendered by python -m benchmarks.report from benchmarks/results/; do not edit) -->"
END = "<!-- results: end -->"

METHODS = ("BT", "BT+D", "B1", "B2", "B3", "B4")
DETECTORS = ("kmeans", "levelset", "refit", "truth")
DETECTOR_NAMES = {
    "kmeans": "`kmeans` (the paper's, default)",
    "levelset": "`levelset` (learned level sets)",
    "refit": "`refit` (K-means lumens, learned boxes)",
    "truth": "`truth` (ground-truth boxes, no detector)",
}
EVALUATION = {
    "kmeans": "evaluation_sim_test.json",
    "levelset": "evaluation_sim_test_levelset.json",
    "refit": "evaluation_sim_test_refit.json",
    "truth": "evaluation_sim_test_truth.json",
}
LATENCY = {"kmeans": "localization.json", "levelset": "localization_levelset.json", "refit": "localization_refit.json"}
# The same benchmark per localizer preset (K-means detector); `default` is localization.json above.
LATENCY_PRESETS = {"default": "localization.json", "paper": "localization_paper.json", "view": "localization_view.json"}
# Closed-loop navigation, default detector: (what the anatomy set is for, scripted file, behaviour-clone file).
# The clone's files are named navigation_ppo*: they were run as --policy ppo when ppo named the clone.
NAVIGATION = [
    ("evaluation", "navigation_scripted.json", "navigation_ppo.json"),
    ("evaluation", "navigation_scripted_seed1.json", "navigation_ppo_seed1.json"),
    ("evaluation", "navigation_scripted_seed2.json", "navigation_ppo_seed2.json"),
    ("held out for everything", "navigation_scripted_anatomies_111-120.json", "navigation_ppo_anatomies_111-120.json"),
    (
        "held out for everything",
        "navigation_scripted_anatomies_111-120_seed1.json",
        "navigation_ppo_anatomies_111-120_seed1.json",
    ),
    ("validation", "navigation_scripted_anatomies_51-60.json", "navigation_ppo_anatomies_51-60.json"),
    ("clone training; held out for the scripted policy", "navigation_scripted_anatomies_21-26.json", None),
]
# Closed-loop navigation per module A (seed 0): column title -> file per detector.
NAVIGATION_DETECTORS = {
    "scripted, 51-60": {
        d: f"navigation_scripted_anatomies_51-60{'' if d == 'kmeans' else '_' + d}.json" for d in DETECTORS
    },
    "scripted, 101-110": {d: f"navigation_scripted{'' if d == 'kmeans' else '_' + d}.json" for d in DETECTORS[:3]},
    "BC, 101-110": {d: f"navigation_ppo{'' if d == 'kmeans' else '_' + d}.json" for d in DETECTORS[:3]},
}
SWEEPS = ("sweep_default.json", "sweep_speed_2_10.json", "sweep_appearance_breathing.json")


class Results:
    """The result files, each loaded once; remembers which ones the tables read."""

    def __init__(self, folder: Path) -> None:
        if not folder.is_dir():
            raise InputError(f"--results {folder}: not a folder")
        self.folder = folder
        self.read: dict[str, dict[str, Any]] = {}

    def __call__(self, name: str) -> dict[str, Any]:
        if name not in self.read:
            path = self.folder / name
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except FileNotFoundError:
                raise InputError(f"{_shown(path)}: missing (a table in benchmarks/report.py reads it)") from None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(f"{_shown(path)}: not readable JSON ({exc})") from None
            prov = data.get("provenance") if isinstance(data, dict) else None
            if not isinstance(prov, dict) or not isinstance(prov.get("command"), str) or "commit" not in prov:
                raise InputError(f'{_shown(path)}: no "provenance" with the command and commit that produced it')
            self.read[name] = data
        return self.read[name]

    def unread(self) -> list[str]:
        return sorted(p.name for p in self.folder.glob("*.json") if p.name not in self.read)


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def ms(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def sources(res: Results, names: Sequence[str]) -> list[str]:
    """One line per file: its name, the command and the commit that produced it."""
    lines = ["", "From:"]
    for name in names:
        prov = res(name)["provenance"]
        commit = prov.get("commit") or "no git checkout"
        if prov.get("commit"):
            commit = commit[:10] + ("+dirty" if commit.endswith("+dirty") else "")
        note = ", command reconstructed" if prov.get("reconstructed") else ""
        lines.append(f"- `benchmarks/results/{name}`: `{prov['command']}` (commit {commit}{note})")
    return lines


def forward_split(data: dict[str, Any], method: str) -> tuple[float, float]:
    """Mean accuracy of ``method`` over the forward-only and the forward-backward test sequences."""
    fwd = [s["accuracy"][method] for s in data["sequences"] if s["meta"].get("profile") == "forward"]
    back = [s["accuracy"][method] for s in data["sequences"] if s["meta"].get("profile") != "forward"]
    return sum(fwd) / len(fwd), sum(back) / len(back)


def anatomy_range(data: dict[str, Any]) -> str:
    a = data["anatomies"]
    ints = all(isinstance(x, int) for x in a)
    return f"{a[0]}-{a[-1]}" if ints and a == list(range(a[0], a[-1] + 1)) else ",".join(map(str, a))


def reached(data: dict[str, Any] | None) -> str:
    if data is None:
        return "–"
    o = data["overall"]
    return f"{pct(o['success_rate'])} % ({round(o['success_rate'] * o['episodes'])}/{o['episodes']})"


# -- the sections ---------------------------------------------------------------------------------------------


def localization_accuracy(res: Results) -> list[str]:
    rows = []
    for d in DETECTORS:
        data = res(EVALUATION[d])
        fwd, back = forward_split(data, "BT+D")
        rows.append([DETECTOR_NAMES[d], *(pct(data["average_accuracy"][m]) for m in METHODS), pct(fwd), pct(back)])
    kmeans = res(EVALUATION["kmeans"])
    n = len(kmeans["sequences"])
    lines = [
        "## Localization accuracy on the simulated test set",
        "",
        f"Average per-sequence accuracy (%) of BronchoTop without (BT) and with (BT+D) module D and of the "
        f"baselines B1-B4 on the {n} test sequences of `assets/datasets/bronchotop_sim.yaml`, per module A "
        "detector (B4 uses none). The last two columns are BT+D on the forward-only and the "
        "forward-backward sequences.",
        "",
    ]
    lines += table(["module A", *METHODS, "BT+D forward-only", "BT+D forward-backward"], rows)
    lines += ["", "Per sequence, default detector:", ""]
    lines += table(
        ["sequence", "frames", *METHODS],
        [[f"`{s['name']}`", str(s["frames"]), *(pct(s["accuracy"][m]) for m in METHODS)] for s in kmeans["sequences"]],
    )
    return lines + sources(res, [EVALUATION[d] for d in DETECTORS])


def presets(res: Results) -> list[str]:
    data = res("presets.json")
    names = list(data["presets"])
    rows = []
    for name in names:
        r = data["presets"][name]
        fwd = [q["accuracy"]["BT+D"] for q in r["sequences"] if q["profile"] == "forward"]
        back = [q["accuracy"]["BT+D"] for q in r["sequences"] if q["profile"] != "forward"]
        iou = r["detection"]["iou"]["0.3"]
        rows.append(
            [
                f"`{name}`",
                pct(r["average_accuracy"]["BT"]),
                pct(r["average_accuracy"]["BT+D"]),
                pct(sum(fwd) / len(fwd)),
                pct(sum(back) / len(back)),
                f"{pct(iou['precision'])} / {pct(iou['recall'])}",
            ]
        )
    first = data["presets"][names[0]]["sequences"]
    lines = [
        "## Localizer presets",
        "",
        f"Average per-sequence accuracy (%) of BT and BT+D on the {len(first)} test sequences of "
        "`assets/datasets/bronchotop_sim.yaml` with each preset of `localization/presets.py` (`--localizer`): "
        "`default`, BronchoTop as it ships, `paper`, modules A-D as the paper writes them and its authors' "
        "code where the text is silent (its Table III setting), and `view`, `default` with modules B and C under "
        "the view model, module A's weak boxes and motion-compensated tracking (see [The view model]"
        "(#the-view-model)), each with its own "
        "module A; BT+D on the forward-only and forward-backward sequences, and module A's detection precision / "
        "recall at IoU > 0.3. The presets run on the same recordings, made "
        "at the commit below (the first table's files may come from earlier recordings).",
        "",
    ]
    lines += table(["preset", "BT", "BT+D", "BT+D forward-only", "BT+D forward-backward", "detection P / R"], rows)
    lines += ["", "Per sequence:", ""]
    lines += table(
        ["sequence", "frames", *(f"`{n}` {m}" for n in names for m in ("BT", "BT+D"))],
        [
            [
                f"`{q['name']}`",
                str(q["frames"]),
                *(pct(data["presets"][n]["sequences"][i]["accuracy"][m]) for n in names for m in ("BT", "BT+D")),
            ]
            for i, q in enumerate(first)
        ],
    )
    return lines + sources(res, ["presets.json"])


def detection(res: Results) -> list[str]:
    rows = []
    for d in DETECTORS[:3]:
        det = res(EVALUATION[d])["detection"]
        iou = det["iou"]
        rows.append(
            [
                DETECTOR_NAMES[d],
                str(det["ground_truth"]),
                str(det["detections"]),
                f"{pct(iou['0.3']['precision'])} / {pct(iou['0.3']['recall'])}",
                f"{pct(iou['0.5']['precision'])} / {pct(iou['0.5']['recall'])}",
            ]
        )
    lines = [
        "## Lumen detection (module A)",
        "",
        "Precision / recall (%) of each detector's lumen boxes against the simulator's ground-truth boxes "
        "on the test sequences, a box matched at IoU above the threshold.",
        "",
    ]
    lines += table(["module A", "true boxes", "detected boxes", "P / R, IoU > 0.3", "P / R, IoU > 0.5"], rows)
    return lines + sources(res, [EVALUATION[d] for d in DETECTORS[:3]])


def real_frames(res: Results) -> list[str]:
    d = res("real_frames.json")
    variants = d["variants"]
    names = list(variants["shipped"]["frames"])
    rows = []
    for name in names:
        cells = [f"`{name}`", str(variants["shipped"]["frames"][name]["truth"])]
        for v in variants.values():
            f = v["frames"][name]
            cells.append(f"{f['correct']} / {f['detections']}, {f['recalled']}")
        rows.append(cells)
    rows.append(
        ["all: precision / recall (%), boxes over 40 % of the frame", str(variants["shipped"]["truth_boxes"])]
        + [f"{pct(v['precision'])} / {pct(v['recall'])}, {v['oversized']}" for v in variants.values()]
    )
    lines = [
        "## Lumen detection on real frames (module A)",
        "",
        f"`{d['detector']}` on the nine real frames of `../shared/data/real_frames/` against hand-drawn lumen boxes "
        f"(`{d['truth']}`): a detection is correct when its centre lies in a drawn lumen, a lumen recalled when "
        "a detection's centre lies in it. Per frame: correct / detections, recalled. `overlays`: each frame in "
        "dark-grey letterbox bars with text, JPEG-compressed. Nine frames: a check, not a benchmark.",
        "",
    ]
    lines += table(["frame", "lumens", *(f"`{v}`" for v in variants)], rows)
    return lines + sources(res, ["real_frames.json"])


def latency(res: Results) -> list[str]:
    data = {d: res(name) for d, name in LATENCY.items()}
    rows = [[m, *(ms(data[d]["methods"][m]["median_ms"]) for d in LATENCY)] for m in METHODS]
    stages = list(data["kmeans"]["methods"]["BT+D"]["stages_ms"])
    rows += [[f"BT+D: {s}", *(ms(data[d]["methods"]["BT+D"]["stages_ms"][s]) for d in LATENCY)] for s in stages]
    k = data["kmeans"]
    lines = [
        "## Latency",
        "",
        f"Median milliseconds per frame of each localizer's update on one pinned core ({k['frames']} frames of "
        f"{k['frame_size'][0]}x{k['frame_size'][1]}, {k['repeat'] - 1} timed passes after a warm-up), per "
        "module A detector, and the stages of the BT+D update. Differences of a few tenths of a "
        "millisecond between runs are noise.",
        "",
    ]
    lines += table(["method", *(f"`{d}`" for d in LATENCY)], rows)
    presets = {p: res(name) for p, name in LATENCY_PRESETS.items()}
    for p, d in presets.items():
        if d["localizer"] != p or d["detector"] != "kmeans":
            have = f"the {d['localizer']} preset with {d['detector']}"
            raise InputError(f"benchmarks/results/{LATENCY_PRESETS[p]}: {have}, not {p} with kmeans")
    rows = [[m, *(ms(presets[p]["methods"][m]["median_ms"]) for p in presets)] for m in ("BT", "BT+D")]
    rows += [[f"BT+D: {s}", *(ms(presets[p]["methods"]["BT+D"]["stages_ms"][s]) for p in presets)] for s in stages]
    lines += [
        "",
        "Per localizer preset (`--localizer`), K-means detector, the same frames and core: BT and BT+D and the "
        "stages of the BT+D update.",
        "",
    ]
    lines += table(["method", *(f"`{p}`" for p in presets)], rows)
    return lines + sources(res, list(dict.fromkeys([*LATENCY.values(), *LATENCY_PRESETS.values()])))


def closed_loop_recordings(res: Results) -> list[str]:
    data = res("evaluation_closedloop.json")
    det = data["detection"]["iou"]["0.3"]
    frames = sum(s["frames"] for s in data["sequences"])
    lines = [
        "## Localization on closed-loop recordings",
        "",
        f"The same evaluation on the {len(data['sequences'])} sequences of "
        f"`assets/datasets/closedloop_train.yaml` ({frames} frames): the scripted policy's episodes on "
        "training anatomies, the motion a policy makes (bending in place, backing off, retreats). "
        "Accuracy (%), and module A's detection at IoU > 0.3.",
        "",
    ]
    lines += table(
        [*METHODS, "detection P / R"],
        [[*(pct(data["average_accuracy"][m]) for m in METHODS), f"{pct(det['precision'])} / {pct(det['recall'])}"]],
    )
    return lines + sources(res, ["evaluation_closedloop.json"])


def navigation(res: Results) -> list[str]:
    rows, names = [], []
    for role, scripted, ppo in NAVIGATION:
        s = res(scripted)
        p = res(ppo) if ppo else None
        names += [scripted] + ([ppo] if ppo else [])
        if p is not None and (p["anatomies"], p["seed"]) != (s["anatomies"], s["seed"]):
            raise InputError(f"benchmarks/results/{ppo}: other anatomies or seed than {scripted}")
        rows.append(
            [
                f"{anatomy_range(s)} ({role})",
                str(s["seed"]),
                reached(s),
                ms(s["overall"]["spl"]),
                reached(p),
                ms(p["overall"]["spl"]) if p else "–",
            ]
        )
    first = res(NAVIGATION[0][1])
    lines = [
        "## Closed-loop navigation",
        "",
        f"`python -m agents.evaluate`: every one of the {len(first['targets'])} targets in each anatomy of a set, "
        f"at most {first['max_steps']} steps (one minute) an episode, the policy seeing only the localizer's estimate "
        "(default detector). Targets reached (%, episodes) and SPL (success weighted by path length) for the "
        "scripted policy and the shipped behaviour clone (`--policy bc`, `agents/weights/bc.zip`).",
        "",
    ]
    lines += table(["anatomies", "seed", "scripted: reached", "SPL", "BC: reached", "SPL"], rows)
    return lines + sources(res, names)


def navigation_detectors(res: Results) -> list[str]:
    rows, names = [], []
    for d in DETECTORS:
        row = [DETECTOR_NAMES[d]]
        for files in NAVIGATION_DETECTORS.values():
            if d in files:
                names.append(files[d])
                data = res(files[d])
                row.append(f"{reached(data)}, SPL {ms(data['overall']['spl'])}")
            else:
                row.append("–")
        rows.append(row)
    lines = [
        "## Closed-loop navigation per module A",
        "",
        "The same at seed 0 with each of module A's detectors (`--detector`); – where not run.",
        "",
    ]
    lines += table(["module A", *NAVIGATION_DETECTORS], rows)
    return lines + sources(res, list(dict.fromkeys(names)))


def _sweep_rows(data: dict[str, Any]) -> list[list[str]]:
    varied = [p for p, values in data["grid"].items() if len(values) > 1]
    combos = 1
    for p in varied:
        combos *= len(data["grid"][p])
    rows = []
    if combos <= 8:  # a small sweep: every combination, averaged over anatomies, seeds and targets
        groups: dict[tuple[str, ...], list[dict[str, float]]] = {}
        for cell in data["cells"]:
            groups.setdefault(tuple(f"{p}={cell['params'][p]}" for p in varied), []).append(cell["accuracy"])
        for key, accs in groups.items():
            rows.append([", ".join(key), str(len(accs)), *(pct(sum(a[m] for a in accs) / len(accs)) for m in METHODS)])
    else:  # each parameter's value, averaged over every other parameter
        for p in varied:
            for value, summary in data["summary"][p].items():
                rows.append([f"{p}={value}", str(summary["cells"]), *(pct(summary["accuracy"][m]) for m in METHODS)])
    overall = data["summary"]["overall"]
    rows.append(["all cells", str(overall["cells"]), *(pct(overall["accuracy"][m]) for m in METHODS)])
    drop = (data.get("speed_check") or {}).get("drop_points_2_to_10_mm_s")
    if drop:
        rows.append(["drop from 2 to 10 mm/s, points", "", *(f"{drop[m]:.1f}" for m in METHODS)])
    return rows


def sweeps(res: Results) -> list[str]:
    lines = [
        "## Parameter sweeps",
        "",
        "`python -m localization.sweep`: accuracy (%) as the scope's motion and looks change. `speed` in mm/s "
        "(`base`: the profile's own), `roll` in degrees before the descent, `breathing` amplitude in mm, "
        "`appearance` a randomization level; parameters not named stay neutral.",
    ]
    for name in SWEEPS:
        data = res(name)
        varied = [f"`{p}` {', '.join(map(str, v))}" for p, v in data["grid"].items() if len(v) > 1]
        cpu = sum(c["seconds"]["cpu"] for c in data["cells"])
        lines += [
            "",
            f"### {'; '.join(varied)}",
            "",
            f"Anatomies {', '.join(map(str, data['anatomies']))}, seeds {', '.join(map(str, data['seeds']))}, "
            f"targets {', '.join(data['targets'])}, base profile `{data['base_profile']['name']}`: "
            f"{data['cells_done']} of {data['cells_total']} cells, {cpu / 60:.0f} CPU minutes in all.",
            "",
        ]
        lines += table(["cells with", "cells", *METHODS], _sweep_rows(data))
    cost = res("sweep.json")
    full = cost["full_sweep"]
    rows = [
        [
            f"{name} cell ({', '.join(f'{k} {v}' for k, v in c['params'].items())})",
            str(c["frames"]),
            ms(c["per_frame_wall_ms"], 1),
            ms(c["per_frame_cpu_ms"], 1),
        ]
        for name, c in cost["cells"].items()
    ]
    lines += [
        "",
        "### Cost",
        "",
        f"`python -m benchmarks.sweep` times two cells on one core (anatomy {cost['anatomy']}, {cost['target']}) "
        f"and extrapolates the full default sweep ({full['cells']} cells on {full['workers']} workers): "
        f"{full['sweep_wall_s'] / 60:.0f} min wall, {full['sweep_cpu_s'] / 60:.0f} min CPU "
        f"(target {full['target_s'] / 60:.0f} min).",
        "",
    ]
    lines += table(["cell", "frames", "ms per frame, wall", "ms per frame, CPU"], rows)
    return lines + sources(res, [*SWEEPS, "sweep.json"])


def simulation(res: Results) -> list[str]:
    d = res("simulation.json")
    items = [
        ("physics substep (1/240 s)", d["physics"]["substep"], f"{d['physics']['physics_steps_per_s']:.0f} steps/s"),
        (f"physics per env step ({d['physics']['frame_skip']} substeps)", d["physics"]["env_step"], ""),
        (
            "render 256x256, culled",
            d["render"]["culled"]["frame"],
            f"{d['render']['culled']['frames_per_s']:.0f} frames/s",
        ),
        (
            "render 256x256, unculled",
            d["render"]["unculled"]["frame"],
            f"{d['render']['unculled']['frames_per_s']:.0f} frames/s",
        ),
        *(
            (
                f"env.step, {k} observation",
                v["step"],
                f"{v['steps_per_s']:.0f} steps/s "
                f"(target {v['target_steps_per_s']:.0f}: {'met' if v['pass'] else 'not met'})",
            )
            for k, v in d["env_step"].items()
        ),
        ("oracle act()", d["oracle"]["act"], ""),
        ("anatomy, first start (build and cache)", d["startup"]["anatomy_first_start"], ""),
        ("anatomy, cached start", d["startup"]["anatomy_cached_start"], ""),
        ("scene build", d["startup"]["scene_build"], ""),
        ("model compile", d["startup"]["model_compile"], ""),
    ]
    rows = [[name, ms(s["median_ms"]), ms(s["p90_ms"]), ms(s["cpu_median_ms"]), rate] for name, s, rate in items]
    lines = [
        "## Simulation speed",
        "",
        f"`make bench`: one pinned CPU core, single-threaded llvmpipe (`{d['machine']['gl_backend']}`), the "
        f"oracle's trajectory to {d['config']['target']} in anatomy {d['config']['anatomy']} replayed "
        f"({d['config']['timed_passes']} timed rounds). Milliseconds; wall-clock median and p90, CPU median.",
        "",
    ]
    lines += table(["what", "median", "p90", "CPU median", "rate"], rows)
    return lines + sources(res, ["simulation.json"])


def throughput(res: Results) -> list[str]:
    d = res("throughput.json")
    c, m = d["config"], d["machine"]
    rates, split = [], []
    for r in d["runs"]:
        ratio, to_local = r["ratio_to_one"], r.get("ratio_to_local")
        rates.append(
            [
                str(r["workers"]),
                r["backend"],
                f"{r['steps_per_s']:.1f}",
                "–" if ratio is None else f"{ratio:.2f}",
                "–" if to_local is None else f"{to_local:.2f}",
                f"{r['per_worker_steps_per_s']:.1f}",
                f"{r['per_worker_steps_per_cpu_s']:.1f}",
                f"{r['cpu_share_min']:.2f}",
            ]
        )
        step_ms = [sum(w["parts_ms_per_step"].values()) for w in r["per_worker"]]
        split.append(
            [str(r["workers"]), r["backend"], ms(sum(step_ms) / len(step_ms))]
            + [pct(r["shares"][p]) for p in ("physics", "render", "localizer", "policy", "rest")]
        )
    two = next((r for r in d["runs"] if r["workers"] == 2 and r["backend"] != "ray"), None)
    on_ray = [r for r in d["runs"] if r["backend"] == "ray"]
    shared = (
        f" The cores were shared with other processes (load average {m['loadavg'][0]:.1f} before the run; a "
        "worker's CPU time below 90 % of its wall time): the wall-clock rates and ratios are pessimistic, "
        "the CPU rates closer to free cores."
        if d["shared_cores"]
        else ""
    )
    target = (
        f" Target: two workers at least 1.8x one ({two['ratio_to_one']:.2f}x: "
        f"{'met' if two['ratio_to_one'] >= 1.8 else 'not met'})."
        if two is not None and two["ratio_to_one"] is not None
        else ""
    )
    if on_ray:
        worst = min(r["ratio_to_local"] for r in on_ray)
        target += (
            f" Ray actors on this machine (`--ray-address {c['ray_address']}`, the actors started before the timed "
            f"part) against local processes of as many workers: at least {worst:.2f}x; target within 10 % "
            f"({'met' if worst >= 0.9 else 'not met'})."
        )
    lines = [
        "## Throughput",
        "",
        f"`python -m benchmarks.throughput`: closed-loop environment steps per second, {c['observation']} "
        f"observation (the localizer runs on every frame), {c['policy']} policy, anatomy {c['anatomy']}, "
        f"{c['steps']} timed steps per worker, each worker a `bronchosim.pool.WorkerPool` process (one local "
        "worker: the caller's; backend `ray`: a Ray actor) with its own environment and one llvmpipe thread; "
        f"{m['cpu_model']}, {m['logical_cpus']} CPUs. Steps/s: all workers' steps over the wall time from the first "
        "start to the last end, and its ratio to one worker of the same backend (x one) and, for Ray, to the "
        "local run of as many workers (x local); per worker: the mean of each worker's own rate, on the wall "
        "clock and per CPU second of its process; CPU share min: the lowest worker CPU time over its wall "
        f"time (1 on a free core).{target}{shared}",
        "",
    ]
    lines += table(
        ["workers", "backend", "steps/s", "x one", "x local", "per worker", "per worker, CPU", "CPU share min"], rates
    )
    lines += [
        "",
        "Where a step goes (policy `act()` plus `env.step`, mean over the workers): ms per step and % of it.",
        "",
    ]
    lines += table(["workers", "backend", "ms per step", "physics", "render", "localizer", "policy", "rest"], split)
    return lines + sources(res, ["throughput.json"])


# PPO learning curves (python -m benchmarks.learning_curve), each with its figure docs/<same name>.png.
LEARNING = ("learning_state_ppo.json", "learning_state_ppo_all.json")
LEARNED_ON_TEST = "navigation_state_ppo_all_101-110.json"  # the all-targets run's last checkpoint, unseen anatomies


# The baseline row of a learning curve, by the JSON's "baseline" key (benchmarks.learning_curve --baseline).
BASELINE_ROW = {"random": "random policy", "bc": "the clone (`--policy bc`)"}


def learning_curve(name: str, d: dict) -> list[str]:
    """One learning curve (``benchmarks.learning_curve``'s JSON ``name``): its caption and its table, the
    baseline first, then success and SPL at each checkpoint."""
    baseline = d.get("baseline", "random")
    base = d[baseline]
    targets = "all 14" if d["targets"] == "all" else d["targets"]
    rows = [[BASELINE_ROW[baseline], pct(base["success_rate"]), ms(base["spl"])]]
    rows += [[f"{c['steps']:,}", pct(c["success_rate"]), ms(c["spl"])] for c in d["checkpoints"]]
    caption = (
        f"{d['title']}: targets {targets}, anatomies {d['anatomies']} ({base['episodes']} episodes a point), "
        f"trained with `{d['training']}`; figure `docs/{name.removesuffix('.json')}.png`."
    )
    return ["", caption, "", *table(["environment steps", "reached %", "SPL"], rows)]


def learning(res: Results) -> list[str]:
    lines = [
        "## Reinforcement learning",
        "",
        "PPO (stable-baselines3) from scratch on the privileged goal-conditioned `state` observation (target, "
        "route ahead along the centerline, scope pose; `envs.observations.StateObservation`), no demonstrations: "
        "`python -m benchmarks.learning_curve` runs `agents.evaluate --policy ppo` on checkpoints of the run "
        "on the validation anatomies, at most 1800 steps an episode, and the random policy on the same episodes.",
    ]
    for name in LEARNING:
        lines += learning_curve(name, res(name))
    t = res(LEARNED_ON_TEST)
    lines += [
        "",
        f"The all-targets run's last checkpoint (`{Path(t['ppo']).name}`) on the evaluation anatomies "
        f"{anatomy_range(t)}, every target: {reached(t)} reached, SPL {ms(t['overall']['spl'])}.",
    ]
    return lines + sources(res, [*LEARNING, LEARNED_ON_TEST])


# Fine-tuning of the behaviour clone (python -m benchmarks.learning_curve --baseline bc), figures docs/<same name>.png.
FINETUNING = ("learning_bc_finetune.json", "learning_bc_finetune_quiet.json")


def bc_finetuning(res: Results) -> list[str]:
    lines = [
        "## Fine-tuning the behaviour clone",
        "",
        "PPO started from the shipped clone (`agents.train --init agents/weights/bc.zip`) with the critic warm-up "
        "(`--critic-warmup`: the actor held while the value function fits the clone's returns) and the "
        "behaviour-cloning penalty (`--bc-penalty`, `agents/finetune.py`), on the training anatomies; "
        "`python -m benchmarks.learning_curve --baseline bc` runs `agents.evaluate --policy ppo` on its "
        "checkpoints on validation anatomies, every target, and the clone (`--policy bc`) on the same episodes.",
    ]
    for name in FINETUNING:
        lines += learning_curve(name, res(name))
    return lines + sources(res, list(FINETUNING))


# PPO from scratch on the localizer's observation with a depth curriculum (agents.train --curriculum), figure
# docs/<same name>.png.
CURRICULUM_LEARNING = "learning_topological_curriculum.json"


def _reached_on(point: dict, targets: Sequence[str]) -> float | None:
    """The success rate of a learning-curve point over the episodes of ``targets`` alone."""
    rows = [point["per_target"][t] for t in targets if t in point["per_target"]]
    episodes = sum(r["episodes"] for r in rows)
    return sum(r["success_rate"] * r["episodes"] for r in rows) / episodes if episodes else None


def curriculum_learning(res: Results) -> list[str]:
    """The curriculum run's learning curve: per checkpoint, the depths unlocked by then, the rolling training
    success rate the curriculum judges on, and success and SPL on the validation anatomies, over every target
    and over the unlocked ones."""
    d = res(CURRICULUM_LEARNING)
    base = d[d.get("baseline", "random")]
    targets = "all 14" if d["targets"] == "all" else d["targets"]
    rows = [[BASELINE_ROW[d.get("baseline", "random")], "–", "–", pct(base["success_rate"]), "–", ms(base["spl"])]]
    for c in d["checkpoints"]:
        cur = c["curriculum"]
        rolling = f"{pct(cur['success_rate'])} ({cur['window_episodes']})" if cur["success_rate"] is not None else "–"
        depths = f"{cur['shallowest']}-{cur['depth']}" if cur["depth"] > cur["shallowest"] else str(cur["depth"])
        rows.append(
            [
                f"{c['steps']:,}",
                f"{depths} ({len(cur['unlocked'])} targets)",
                rolling,
                pct(c["success_rate"]),
                pct(_reached_on(c, cur["unlocked"])),
                ms(c["spl"]),
            ]
        )
    advances = d.get("curriculum_advances", [])
    unlocked = (
        "; ".join(f"stage {a['stage']} at {a['steps']:,} steps (episode {a['episodes']})" for a in advances)
        if advances
        else "none: the run stayed at the first stage"
    )
    return [
        "## Reinforcement learning with a depth curriculum",
        "",
        "PPO from scratch on the localizer's `topological` observation (with the policy memory), no "
        "demonstrations, with `agents.train --curriculum` (`agents/curriculum.py`): the targets grouped by depth "
        "in the airway tree (edges from TRA), the shallowest first, the next depth added when the success rate "
        "over the last `--curriculum-window` finished training episodes of the stage reaches "
        "`--curriculum-threshold`. `python -m benchmarks.learning_curve` runs `agents.evaluate --policy ppo` on "
        "its checkpoints on validation anatomies, every target, at most 1800 steps an episode, and the random "
        "policy on the same episodes.",
        "",
        f"{d['title']}: targets {targets}, anatomies {d['anatomies']} ({base['episodes']} episodes a point), "
        f"trained with `{d['training']}`; figure `docs/{CURRICULUM_LEARNING.removesuffix('.json')}.png`. Depths "
        f"unlocked: {unlocked}. Training success: the curriculum's rolling rate at the checkpoint, over the "
        "last episodes of the stage (how many in brackets, at most the window); reached % unlocked: on the "
        "validation episodes of the targets unlocked by then.",
        "",
        *table(
            ["environment steps", "depths unlocked", "training success %", "reached %", "reached % unlocked", "SPL"],
            rows,
        ),
        *sources(res, [CURRICULUM_LEARNING]),
    ]


def import_airway(res: Results) -> list[str]:
    d = res("import_airway.json")
    rows = []
    for r in d["rows"]:
        oracle = r.get("oracle")
        reach = f"{sum(v['success'] for v in oracle.values())}/{len(oracle)}" if oracle else "–"
        rows.append(
            [
                f"`{r['name']}`",
                r["input"],
                f"{r['import_s']:.1f}",
                f"{r['cached_import_s']:.2f}",
                str(r["nodes_found"]),
                str(r["branches"]),
                str(r["triangles"]),
                reach,
                "yes" if r["pass"] else "no",
            ]
        )
    lines = [
        "## Importing airways",
        "",
        f"`python -m envs.import_airway` on the two CT masks, one of them in a larger volume, and on "
        f"procedural anatomies voxelized back into masks: seconds to import (target {d['target_s']:.0f} s) and to load "
        "from the cache, the 15 model nodes found, branches and triangles of the anatomy, the oracle's targets "
        "reached, and whether every check passed.",
        "",
    ]
    lines += table(
        ["anatomy", "input", "import s", "cached s", "nodes", "branches", "triangles", "oracle", "pass"], rows
    )
    return lines + sources(res, ["import_airway.json"])


def appearance(res: Results) -> list[str]:
    d = res("appearance.json")
    base = d["results"]["none"]["frame"]["cpu_median_ms"]
    rows = [
        [
            f"`{name}`",
            ms(r["frame"]["median_ms"], 1),
            ms(r["frame"]["cpu_median_ms"], 1),
            f"{r['frame']['cpu_median_ms'] - base:+.1f}",
            ms(r["reset"]["cpu_median_ms"], 0),
        ]
        for name, r in d["results"].items()
    ]
    lines = [
        "## Appearance randomization",
        "",
        f"`python -m benchmarks.appearance`: one pinned core, a {d['image_size']}x{d['image_size']} frame as each "
        "configuration delivers it (`strong:X`: `strong` with the factor X alone; `realistic:X` likewise), along "
        "the oracle's trajectory "
        f"to {d['target']}. Milliseconds: frame wall and CPU median, CPU cost over `none`, and the CPU median "
        "of a reset (new textures and mucus drawn).",
        "",
    ]
    lines += table(["appearance", "frame, wall", "frame, CPU", "CPU over none", "reset, CPU"], rows)
    return lines + sources(res, ["appearance.json"])


def extras(res: Results) -> list[str]:
    d = res("extras.json")
    r = d["results"]
    render, frame = r["render"]["cpu_median_ms"], r["recorded_frame"]["cpu_median_ms"]
    names = {"depth": "depth", "segmentation": "segmentation", "normals": "normals", "flow": "flow", "all": "all four"}
    rows = [
        [n, ms(r[k]["cpu_median_ms"]), f"{r[k]['cpu_median_ms'] / render:.2f}", f"{r[k]['cpu_median_ms'] / frame:.2f}"]
        for k, n in names.items()
    ]
    lines = [
        "## Recording extras",
        "",
        f"`python -m benchmarks.extras`: one pinned core, {d['image_size']}x{d['image_size']} frames along the "
        f"oracle's trajectory to {d['target']}. CPU median ms per frame of each `envs.record --extras` extra (its "
        f"computation and PNG write), and that over the frame's render ({ms(render)} ms) and over the frame as "
        f"recorded without extras ({ms(frame)} ms: render, PNG and the lumen ground truth, whose renders the "
        f"extras reuse). Target: at most {d['target_ratio']:g} times the render.",
        "",
    ]
    lines += table(["extra", "CPU ms", "x render", "x recorded frame"], rows)
    return lines + sources(res, ["extras.json"])


def realism(res: Results) -> list[str]:
    d = res("realism.json")
    rows = [
        [
            f"`{level}`",
            f"{r['auc_repeated_cv']['mean']:.2f} ± {r['auc_repeated_cv']['std']:.2f}",
            f"{r['auc_leave_one_group_out']:.2f}",
            str(r["sim_frames"]),
            f"{r['sim_summary']['brightness_mean']:.0f}",
            f"{r['sim_summary']['grad_p90']:.0f}",
            f"{r['sim_summary']['valid_share']:.2f}",
        ]
        for level, r in d["results"].items()
    ]
    real = d["real_summary"]
    rows.append(
        [
            "real frames",
            "",
            "",
            str(len(d["real_frames"])),
            f"{real['brightness_mean']:.0f}",
            f"{real['grad_p90']:.0f}",
            f"{real['valid_share']:.2f}",
        ]
    )
    lines = [
        "## Realism",
        "",
        f"`python -m benchmarks.realism`: ROC AUC of a classifier ({d['classifier']}) on "
        f"{d['features']} frame statistics (hue-saturation and brightness histograms and gradient statistics "
        "inside the valid image region, its share of the frame) telling simulated frames of each appearance "
        f"level, along oracle trajectories in {len(d['anatomies'])} procedural anatomies ({d['episodes']} "
        f"episodes), from the {len(d['real_frames'])} real frames of `../shared/data/real_frames`. "
        f"Cross-validation: {d['cv']}. 0.5: indistinguishable; 1.0: always told apart. Target for "
        "`realistic`: at most 0.75. Also the mean brightness (0-255), gradient 90th percentile and valid share.",
        "",
    ]
    lines += table(
        ["appearance", "AUC, repeated CV", "AUC, leave one out", "frames", "brightness", "gradient p90", "valid share"],
        rows,
    )
    return lines + sources(res, ["realism.json"])


CT_EVALUATION = "evaluation_ct.json"
# Closed-loop navigation in the CT airways: (what the anatomies are, file).
CT_NAVIGATION = [("the CT patients", "navigation_ct.json"), ("seeded variations", "navigation_ct_variants.json")]


def _looks(meta: dict[str, Any]) -> str:
    """A sequence's appearance level and breathing amplitude, from its ``meta.json``."""
    level = (meta.get("appearance") or {}).get("level", "none")
    mm = (meta.get("breathing") or {}).get("amplitude_mm", 0.0)
    return f"{level}, {mm:g} mm breathing" if mm else f"{level}, still"


def ct_benchmark(res: Results) -> list[str]:
    data = res(CT_EVALUATION)
    methods = data["methods"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for s in data["sequences"]:
        groups.setdefault(_looks(s["meta"]), []).append(s)
    rows = [
        [
            looks,
            str(len(seqs)),
            str(sum(s["frames"] for s in seqs)),
            *(pct(sum(s["accuracy"][m] for s in seqs) / len(seqs)) for m in methods),
        ]
        for looks, seqs in groups.items()
    ]
    rows.append(["all", str(len(data["sequences"])), str(sum(s["frames"] for s in data["sequences"]))])
    rows[-1] += [pct(data["average_accuracy"][m]) for m in methods]
    lines = [
        "## CT airways",
        "",
        "Localization on the test split of `assets/datasets/ct.yaml`: sequences in the two airways imported "
        "from real CT masks (`patient1`, `patient2`; their seeded variations `patientN:SEED` are the set's "
        "train and validation material), recorded plain and with strong appearance randomization and breathing. "
        "Average per-sequence accuracy (%).",
        "",
    ]
    lines += table(["appearance, breathing", "sequences", "frames", *methods], rows)
    lines += ["", "Per sequence:", ""]
    lines += table(
        ["sequence", "anatomy", "profile", "appearance, breathing", "frames", *methods],
        [
            [
                f"`{s['name']}`",
                f"`{s['meta']['anatomy']}`",
                str(s["meta"].get("profile")),
                _looks(s["meta"]),
                str(s["frames"]),
                *(pct(s["accuracy"][m]) for m in methods),
            ]
            for s in data["sequences"]
        ],
    )
    nav = [(role, name, res(name)) for role, name in CT_NAVIGATION]
    first = nav[0][2]
    lines += [
        "",
        f"Closed loop (`python -m agents.evaluate`, {first['policy']} policy through the localizer, the "
        f"{len(first['targets'])} targets, at most {first['max_steps']} steps an episode): targets reached "
        "(%, episodes), SPL and the localizer's accuracy along the episodes.",
        "",
    ]
    lines += table(
        ["anatomies", "seed", "reached", "SPL", "localization accuracy"],
        [
            [
                f"{', '.join(f'`{a}`' for a in d['anatomies'])} ({role})",
                str(d["seed"]),
                reached(d),
                ms(d["overall"]["spl"]),
                pct(d["overall"].get("localization_accuracy")),
            ]
            for role, _, d in nav
        ],
    )
    return lines + sources(res, [CT_EVALUATION, *(name for _, name, _ in nav)])


# The held-out test set (assets/datasets/heldout_test.yaml), evaluated with each preset: (preset, file).
HELDOUT_EVALUATION = [("default", "evaluation_heldout.json"), ("paper", "evaluation_heldout_paper.json")]


def heldout_benchmark(res: Results) -> list[str]:
    """Localization on the held-out test set, per preset, by profile and by appearance and breathing."""
    first = res(HELDOUT_EVALUATION[0][1])
    seqs = first["sequences"]
    anatomies = {s["meta"]["anatomy"] for s in seqs}
    lines = [
        "## Held-out test set",
        "",
        f"Localization on the {len(seqs)} sequences of `assets/datasets/heldout_test.yaml` "
        f"({sum(s['frames'] for s in seqs)} frames) in {len(anatomies)} procedural anatomies that no other file "
        "uses, in the test split of `assets/datasets/splits.yaml`: reported, never used to choose anything (the "
        "tuning and training commands refuse its sequences). Both profiles, targets at every node below the "
        "trachea, a third of the sequences with strong appearance randomization and 10 mm breathing. Average "
        "per-sequence accuracy (%), and module A's detection at IoU > 0.3, per localizer preset "
        "(`--localizer`).",
        "",
    ]
    for preset, name in HELDOUT_EVALUATION:
        data = res(name)
        methods = data["methods"]
        groups: dict[str, list[dict[str, Any]]] = {"all": data["sequences"]}
        for s in data["sequences"]:
            groups.setdefault(str(s["meta"].get("profile")), []).append(s)
        for s in data["sequences"]:
            groups.setdefault(_looks(s["meta"]), []).append(s)
        rows = [
            [
                group,
                str(len(group_seqs)),
                str(sum(s["frames"] for s in group_seqs)),
                *(pct(sum(s["accuracy"][m] for s in group_seqs) / len(group_seqs)) for m in methods),
            ]
            for group, group_seqs in groups.items()
        ]
        det = data["detection"]["iou"]["0.3"] if data.get("detection") else {"precision": None, "recall": None}
        lines += [f"Preset `{preset}` (detection P / R {pct(det['precision'])} / {pct(det['recall'])} %):", ""]
        lines += table(["subset", "sequences", "frames", *methods], rows)
        lines += [""]
    return lines[:-1] + sources(res, [name for _, name in HELDOUT_EVALUATION])


VIEW_VALIDATION = (("default", "evaluation_validation_default.json"), ("view", "evaluation_validation_view.json"))
VIEW_CT_SEQUENCES = (("default", "evaluation_ct.json"), ("view", "evaluation_ct_view.json"))
VIEW_ROLL = (("default", "sweep_roll_default.json"), ("view", "sweep_roll_view.json"))
VIEW_NAVIGATION = (("default", "navigation_scripted_anatomies_51-60.json"), ("view", "navigation_validation_view.json"))
VIEW_NAVIGATION_CT = (
    ("default", "navigation_ct_variants_validation.json"),
    ("view", "navigation_ct_variants_validation_view.json"),
)
VIEW_NAVIGATION_CT_TEST = (("default", "navigation_ct.json"), ("view", "navigation_ct_view.json"))
VIEW_NAVIGATION_CT_HELDOUT = (
    ("default", "navigation_ct_variants_heldout.json"),
    ("view", "navigation_ct_variants_heldout_view.json"),
)


def preset_accuracy(res: Results, group: Sequence[tuple[str, str]]) -> list[str]:
    """The table of BT and BT+D average accuracy of each (preset, localization.evaluate file) of ``group``."""
    rows = []
    for name, file in group:
        data = res(file)
        acc = data["average_accuracy"]
        rows.append([f"`{name}`", str(len(data["sequences"])), pct(acc.get("BT")), pct(acc.get("BT+D"))])
    return table(["preset", "sequences", "BT", "BT+D"], rows)


def view_model(res: Results) -> list[str]:
    check = res("view_model.json")
    models = check["models"]
    ref, vm = models["unit azimuths"], models["view model"]
    rows = [
        [
            f"`{node}`",
            str(vm["nodes"][node]["pairs"]),
            f"{vm['nodes'][node]['median_angle_deg']:.1f}",
            f"{ref['nodes'][node]['median_angle_deg']:.1f}" if node in ref["nodes"] else "",
        ]
        for node in vm["nodes"]
    ]
    rows.append(
        [
            "all",
            str(vm["pooled"]["pairs"]),
            f"{vm['pooled']['median_angle_deg']:.1f}",
            f"{ref['pooled']['median_angle_deg']:.1f}",
        ]
    )
    lines = [
        "## The view model",
        "",
        "`localization/view_model.py` computes, from `tree.yaml` and the camera only, where every orifice of a "
        "node shows, how far it spreads over patients and how likely it is in view; `localization/"
        "view_association.py` assigns the tracked lumens to those orifices (or to clutter) jointly with roll, "
        "scale and shift, the roll carried by the optical flow's rotation, and `localization/view_likelihood.py` "
        "gives module C each reachable node's likelihood of the tracked lumens under its view (the `view` preset, "
        "which also moves the tracked boxes with the flow's image motion before matching). "
        f"`python -m benchmarks.view_model` compares the direction between every two ground-truth lumens of "
        f"one node's orifices ({check['sequences']} recorded sequences of the training and validation splits) "
        "with the model's, and with module B's `orifices` rule (unit vectors in the tree file's azimuths): median "
        f"angle between them, degrees (the median observed pair is {check['length_ratio_median']:.2f} times the "
        "model's length).",
        "",
    ]
    lines += table(["node", "pairs", "view model", "unit azimuths"], rows)
    lines += [
        "",
        "Localization accuracy (%) on the localizer's validation sequences (`assets/datasets/localizer_validation"
        ".yaml`: 24 sequences in anatomies 51-60, a third with strong appearance and 10 mm breathing; and the CT "
        "variants' train and validation sequences of `ct.yaml`, plain and strong), where the view model's "
        "constants were chosen:",
        "",
    ]
    lines += preset_accuracy(res, VIEW_VALIDATION)
    lines += [
        "",
        "On the CT test sequences (`ct.yaml`'s test split, plain and strong: reported, never used to choose):",
        "",
    ]
    lines += preset_accuracy(res, VIEW_CT_SEQUENCES)
    lines += [
        "",
    ]
    sweeps_ = {name: res(file) for name, file in VIEW_ROLL}
    rolls = [str(r) for r in next(iter(sweeps_.values()))["grid"]["roll"]]
    lines += [
        f"Roll (`python -m localization.sweep --param roll={','.join(rolls)}`, validation anatomies): accuracy (%) "
        "by the degrees the scope rolled in the trachea before the descent.",
        "",
    ]
    rows = []
    for name, data in sweeps_.items():
        for method in ("BT", "BT+D"):
            by_roll = {}
            for roll in rolls:
                accs = [c["accuracy"][method] for c in data["cells"] if str(c["params"].get("roll")) == roll]
                by_roll[roll] = sum(accs) / len(accs) if accs else None
            rows.append([f"`{name}` {method}", *(pct(by_roll[r]) for r in rolls)])
    first = next(iter(sweeps_.values()))
    lines += [
        f"Anatomies {', '.join(map(str, first['anatomies']))}, targets {', '.join(first['targets'])}, seeds "
        f"{', '.join(map(str, first['seeds']))}.",
        "",
    ]
    lines += table(["preset, method", *(f"roll {r}" for r in rolls)], rows)
    for group, where in (
        (VIEW_NAVIGATION, "validation anatomies {}"),
        (VIEW_NAVIGATION_CT, "the CT variants {} (validation)"),
        (VIEW_NAVIGATION_CT_TEST, "the CT patients {} (test split: reported, never used to choose)"),
        (VIEW_NAVIGATION_CT_HELDOUT, "the CT variants {} (test split: reported, never used to choose)"),
    ):
        navs = {name: res(file) for name, file in group}
        first = next(iter(navs.values()))
        lines += [
            "",
            f"Closed loop (`python -m agents.evaluate --policy scripted --localizer PRESET`), "
            f"{where.format(anatomy_range(first))}, every target:",
            "",
        ]
        lines += table(
            ["preset", "episodes", "reached", "SPL", "localization"],
            [
                [
                    f"`{name}`",
                    str(d["overall"]["episodes"]),
                    reached(d),
                    f"{d['overall']['spl']:.2f}",
                    pct(d["overall"]["localization_accuracy"]),
                ]
                for name, d in navs.items()
            ],
        )
    groups = (
        VIEW_VALIDATION,
        VIEW_CT_SEQUENCES,
        VIEW_ROLL,
        VIEW_NAVIGATION,
        VIEW_NAVIGATION_CT,
        VIEW_NAVIGATION_CT_TEST,
        VIEW_NAVIGATION_CT_HELDOUT,
    )
    files = ["view_model.json", *(f for group in groups for _, f in group)]
    return lines + sources(res, files)


SECTIONS: list[Callable[[Results], list[str]]] = [
    localization_accuracy,
    heldout_benchmark,
    presets,
    view_model,
    detection,
    real_frames,
    latency,
    closed_loop_recordings,
    navigation,
    navigation_detectors,
    ct_benchmark,
    sweeps,
    simulation,
    throughput,
    learning,
    bc_finetuning,
    curriculum_learning,
    import_airway,
    appearance,
    realism,
    extras,
]


def render(res: Results) -> str:
    """docs/results.md."""
    lines = [
        "# Results",
        "",
        "Rendered by `python -m benchmarks.report` from `benchmarks/results/*.json`; do not edit by hand "
        "(`python -m benchmarks.report --check` fails when this file differs). Each table names its files, "
        "and each file records the command and the commit that produced it (the commit that last wrote the "
        "file, for results measured before the files recorded their own).",
        "",
    ]
    sections = [section(res) for section in SECTIONS]
    lines += [f"- [{s[0].removeprefix('## ')}](#{_anchor(s[0])})" for s in sections]
    for s in sections:
        lines += [""] + s
    return "\n".join(lines) + "\n"


def _anchor(heading: str) -> str:
    text = heading.removeprefix("## ").lower()
    return "".join(c for c in text.replace(" ", "-") if c.isalnum() or c in "-_")


def headline(res: Results) -> str:
    """The README's block: a few headline figures, each also in docs/results.md."""
    ev = res(EVALUATION["kmeans"])
    fwd, back = forward_split(ev, "BT+D")
    det = ev["detection"]["iou"]["0.3"]
    held = res(HELDOUT_EVALUATION[0][1])
    held_fwd, held_back = forward_split(held, "BT+D")
    s, p, rl = res("navigation_scripted.json"), res("navigation_ppo.json"), res(LEARNED_ON_TEST)
    sim = res("simulation.json")["env_step"]
    rows = [
        [
            f"localization, BT+D, {len(ev['sequences'])} test sequences (forward-only / forward-backward)",
            f"{pct(ev['average_accuracy']['BT+D'])} % ({pct(fwd)} / {pct(back)})",
        ],
        [
            f"localization, BT+D, held-out test set, {len(held['sequences'])} sequences (forward-only / "
            "forward-backward)",
            f"{pct(held['average_accuracy']['BT+D'])} % ({pct(held_fwd)} / {pct(held_back)})",
        ],
        ["lumen detection, precision / recall", f"{pct(det['precision'])} / {pct(det['recall'])} %"],
        [
            f"closed loop, scripted policy, anatomies {anatomy_range(s)}",
            f"{reached(s)} reached, SPL {ms(s['overall']['spl'])}",
        ],
        [
            f"closed loop, behaviour clone (bc), anatomies {anatomy_range(p)}",
            f"{reached(p)} reached, SPL {ms(p['overall']['spl'])}",
        ],
        [
            f"closed loop, PPO on the privileged state observation (ppo), anatomies {anatomy_range(rl)}",
            f"{reached(rl)} reached, SPL {ms(rl['overall']['spl'])}",
        ],
        [
            "env steps/s, one core, image / state observation",
            f"{sim['image']['steps_per_s']:.0f} / {sim['state']['steps_per_s']:.0f}",
        ],
    ]
    return "\n".join([BEGIN, *table(["default pipeline", "result"], rows), END]) + "\n"


def readme_with(readme: str, block: str, path: Path) -> str:
    """``readme`` (read from ``path``) with the lines from the begin marker to the end marker replaced by ``block``."""
    start, end = readme.find(BEGIN), readme.find(END)
    if start < 0 or end < start:
        raise InputError(
            f"--readme {_shown(path)}: no results markers (a line {BEGIN.split(' (')[0]} ... and a line {END} after it)"
        )
    return readme[:start] + block + readme[end + len(END) + 1 :]


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="python -m benchmarks.report",
        description=__doc__.splitlines()[0],
        epilog=EXIT_CODES_HELP.replace(
            "1 not reached (episode or profile did not succeed)", "1 a file differs (--check)"
        ),
    )
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 and print the diff when a file differs")
    p.add_argument(
        "--results", type=Path, default=RESULTS, metavar="DIR", help="result files, default benchmarks/results"
    )
    p.add_argument("--out", type=Path, default=OUT, metavar="PATH", help="the tables, default docs/results.md")
    p.add_argument(
        "--readme",
        type=Path,
        default=README,
        metavar="PATH",
        help="the README whose results block is rendered too, default README.md",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from bronchosim.outputs import check_output_file, write_text

    if not args.check:
        check_output_file(args.out, "--out")
        check_output_file(args.readme, "--readme")
    try:
        readme = args.readme.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--readme {args.readme}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    res = Results(args.results)
    rendered = {args.out: render(res), args.readme: readme_with(readme, headline(res), args.readme)}
    unread = res.unread()
    if unread:
        raise InputError(
            f"{_shown(args.results / unread[0])}: no table reads it (remove it, or add its table to "
            f"benchmarks/report.py){f'; {len(unread) - 1} more' if len(unread) > 1 else ''}"
        )
    differs = False
    for path, text in rendered.items():
        try:
            current = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            current = ""
        if current == text:
            continue
        if args.check:
            differs = True
            sys.stdout.writelines(
                difflib.unified_diff(
                    current.splitlines(keepends=True),
                    text.splitlines(keepends=True),
                    f"{_shown(path)} (committed)",
                    f"{_shown(path)} (rendered)",
                )
            )
        else:
            write_text(path, text)
            print(f"wrote {_shown(path)}")
    if differs:
        print(
            "python -m benchmarks.report: the committed results differ from the rendering; "
            "run python -m benchmarks.report",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    entry(main, "python -m benchmarks.report")
