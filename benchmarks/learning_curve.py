"""A PPO run's learning curve on held-out anatomies: ``python -m benchmarks.learning_curve --run runs/state_ppo.zip``.

Evaluates every checkpoint that ``agents.train`` wrote beside the policy file
(``<name>_checkpoints/ppo_<N>_steps.zip``; only those of ``--steps`` when given) and the final policy with
``agents.evaluate --policy ppo`` on the validation anatomies (51-60 by default) and the run's targets, and
the random policy (or, ``--baseline bc``, the behaviour clone a fine-tuning run starts from) on the same
episodes as the baseline, under its own key (``random``, ``bc``); writes success rate and SPL against environment
steps as JSON (with its ``provenance``) and as a PNG (matplotlib). Each evaluation is kept in
``--evaluations`` (``agents.evaluate --resume`` continues it), so a rerun after an interruption or with a
new checkpoint evaluates only what is missing.

A run trained with ``agents.train --curriculum`` keeps its curriculum's state beside each checkpoint
(:func:`agents.curriculum.curriculum_file`); each point then also holds the stage reached by then (the
deepest unlocked depth, its targets and the rolling training success rate), the JSON the environment steps
at which each depth was unlocked, and the figure marks them.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, InputError, entry
from bronchosim.outputs import atomic_write, check_output_file, check_output_folder, provenance, write_json


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """(environment steps, file) of every checkpoint beside the policy file ``run`` and of ``run`` itself if it
    is there yet (its step count read from the file), in order of steps."""
    from agents.policies import load_ppo

    found = {int(p.stem.split("_")[-2]): p for p in (run.parent / f"{run.stem}_checkpoints").glob("ppo_*_steps.zip")}
    if run.is_file():
        found.setdefault(int(load_ppo(run).num_timesteps), run)
    return sorted(found.items())


def curriculum_at(file: Path) -> dict[str, Any] | None:
    """The curriculum stage a checkpoint (or the run's policy file, from its ``.json``) was saved at: stage,
    deepest unlocked depth, unlocked targets, rolling training success rate and the episodes it is over;
    None for a run without a curriculum."""
    from agents.curriculum import DepthCurriculum, curriculum_file

    state = None
    if curriculum_file(file).is_file():
        state = json.loads(curriculum_file(file).read_text(encoding="utf-8"))
    elif file.with_suffix(".json").is_file():
        state = json.loads(file.with_suffix(".json").read_text(encoding="utf-8")).get("curriculum")
    if not isinstance(state, dict):
        return None
    c = DepthCurriculum.from_state(state)
    return {
        "stage": c.stage,
        "depth": c.depth,
        "unlocked": c.unlocked,
        "success_rate": c.success_rate,
        "episodes": c.episodes,
        "advances": c.advances,
        "window_episodes": len(c.recent),
        "stages": len(c.groups),
        "shallowest": c.depths[0],
    }


def evaluate(policy: str, ppo: Path | None, anatomies: str, targets: str, workers: int, json_path: Path) -> dict:
    """``agents.evaluate`` of ``policy`` (resumed from ``json_path`` when it holds some of the episodes)."""
    from agents.evaluate import main as evaluate_main

    argv = ["--policy", policy, "--anatomies", anatomies, "--targets", targets, "--workers", str(workers)]
    argv += ["--json", str(json_path), "--no-progress"] + (["--ppo", str(ppo)] if ppo else [])
    if json_path.is_file():
        argv.append("--resume")
    code = evaluate_main(argv)
    if code:
        raise InputError(f"agents.evaluate {' '.join(argv)}: exit status {code}")
    return json.loads(json_path.read_text())


def summary(doc: dict[str, Any]) -> dict[str, Any]:
    """Success rate and SPL overall and per target, from an ``agents.evaluate`` document."""
    pick = ("episodes", "success_rate", "spl", "steps_to_reach_mean", "wall_force_mean")
    return {
        **{k: doc["overall"][k] for k in pick},
        "per_target": {t: {k: v[k] for k in pick} for t, v in doc["per_target"].items()},
    }


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    steps = [c["steps"] for c in doc["checkpoints"]]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    for ax, key, label in ((axes[0], "success_rate", "success rate"), (axes[1], "spl", "SPL")):
        ax.plot(steps, [c[key] for c in doc["checkpoints"]], "o-", label=doc.get("label", "PPO from scratch"))
        baseline = doc.get("baseline", "random")
        ax.axhline(doc[baseline][key], color="grey", ls="--", label=f"{baseline} policy")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.set_xlim(left=0)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    stages = [c["curriculum"] for c in doc["checkpoints"] if c.get("curriculum")]
    if stages:  # the steps at which each depth was unlocked, and the deepest unlocked depth at each point
        for k, advance in enumerate(stages[-1]["advances"]):
            for ax in axes:
                ax.axvline(
                    advance["steps"], color="tab:orange", ls=":", lw=1, label=None if k else "next depth unlocked"
                )
        for c in doc["checkpoints"]:
            if c.get("curriculum"):
                axes[0].annotate(
                    f"d≤{c['curriculum']['depth']}",
                    (c["steps"], c["success_rate"]),
                    textcoords="offset points",
                    xytext=(0, 6),
                    ha="center",
                    fontsize=7,
                )
    axes[0].legend(loc="upper left" if stages else "lower right")  # clear of the depth labels
    fig.suptitle(
        f"{doc['title']}: anatomies {doc['anatomies']}, targets {doc['targets']}",
        fontsize=10,
    )
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110), suffix=".png")
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(
        prog="python -m benchmarks.learning_curve",
        description=__doc__.split("\n\n")[0],
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--run", type=Path, required=True, help="the policy file agents.train writes (--out); its checkpoints are read"
    )
    p.add_argument("--steps", default="", help="comma-separated step counts: evaluate only these checkpoints")
    p.add_argument("--training", default="", help="the agents.train command line of the run, recorded in the JSON")
    p.add_argument("--title", default="PPO from scratch, state observation", help="the figure's title")
    p.add_argument("--anatomies", default="51-60", help="evaluation anatomies, default 51-60 (validation)")
    p.add_argument("--targets", default="RMB,LMB", help="targets, default RMB,LMB")
    p.add_argument("--workers", type=int, default=2, help="agents.evaluate workers, default 2")
    p.add_argument(
        "--baseline",
        choices=("random", "bc"),
        default="random",
        help="the policy drawn as the baseline: random, or bc (agents.evaluate --policy bc, the shipped clone "
        "that agents.train --init fine-tunes), default random",
    )
    p.add_argument("--label", default="PPO from scratch", help="the figure's name for the run's curve")
    p.add_argument("--evaluations", type=Path, required=True, help="folder keeping each checkpoint's evaluation")
    p.add_argument("--json", type=Path, required=True, help="the learning curve as JSON")
    p.add_argument("--png", type=Path, required=True, help="the learning curve as PNG")
    args = p.parse_args(argv)
    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    try:
        chosen = {int(v) for v in args.steps.split(",")} if args.steps else None
    except ValueError:
        raise InputError(f"--steps must be comma-separated step counts of checkpoints, got {args.steps!r}") from None
    check_output_file(args.json, "--json")
    check_output_file(args.png, "--png")
    check_output_folder(args.evaluations, "--evaluations")
    found = [(n, f) for n, f in checkpoints(args.run) if chosen is None or n in chosen]
    if not found:
        raise InputError(f"--run {args.run}: no policy file or checkpoint (of the --steps asked for) there yet")
    args.evaluations.mkdir(parents=True, exist_ok=True)
    where = (args.anatomies, args.targets, args.workers)
    baseline = evaluate(args.baseline, None, *where, args.evaluations / f"{args.baseline}.json")
    points = []
    for steps, file in found:
        doc = evaluate("ppo", file, *where, args.evaluations / f"ppo_{steps}_steps.json")
        stage = curriculum_at(file)
        points.append(
            {"steps": steps, "policy_file": str(file), **summary(doc), **({"curriculum": stage} if stage else {})}
        )
        where_in = f", curriculum depth <= {stage['depth']}" if stage else ""
        print(
            f"{steps:>8} steps: success {100 * doc['overall']['success_rate']:5.1f} %, "
            f"SPL {doc['overall']['spl']:.3f}{where_in}"
        )
    out = {
        "provenance": provenance(),
        "title": args.title,
        "training": args.training,
        "anatomies": args.anatomies,
        "targets": args.targets,
        "label": args.label,
        "baseline": args.baseline,
        args.baseline: summary(baseline),
        "checkpoints": points,
    }
    last = next((c["curriculum"] for c in reversed(points) if "curriculum" in c), None)
    if last is not None:  # the depths unlocked during training, by the last evaluated point
        out["curriculum_advances"] = last["advances"]
    write_json(args.json, out)
    plot(out, args.png)
    print(f"learning curve written to {args.json} and {args.png}")
    return 0


if __name__ == "__main__":
    entry(main, "python -m benchmarks.learning_curve")
