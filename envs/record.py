"""Record labelled bronchoscopy sequences: ``python -m envs.record --anatomy 3 --target LB4+5 --out DIR``.

The oracle drives the real scope (actuators, contacts) along a motion profile while every frame is
written with its ground truth. Format of one sequence folder ``DIR``:

- ``frames/000000.png ...``: the tip-camera frames, RGB PNG (256x256 by default);
- ``labels.csv``: header ``frame,node``; the true model node of the tip at each frame;
- ``lumens.json``: ``{"frames": [{"frame": i, "lumens": [{"branch", "node", "box": [x0, y0, x1, y1], "area"}]}]}``,
  every orifice the camera sees at that frame (see :mod:`envs.groundtruth`), boxes in pixels, ``area`` as
  a fraction of the frame;
- ``meta.json``: how it was made (anatomy, target, profile name and its full content, detour, appearance, breathing,
  seed, frame rate, image size, camera field of view, software versions).

Motion profiles are data (:mod:`envs.motion`, files in ``assets/profiles``): ``--profile`` takes a built-in
name or a profile file. ``forward`` goes straight to the target at 40% of full insertion speed (6 mm/s,
some 700-1000 frames, like BronchoTop-Sim); ``forward-backward`` first enters a sibling branch off the
path (the ``detour``) down to the middle of its labelled part, retracts to the branching point and then
goes down to the target, as in real sequences; ``inspect`` adds a pause, rolls, jitter and a retraction at
the target. Each ends one second past its arrival in the target. Writing is atomic: frames go to a
temporary folder that is renamed to ``DIR`` only when the sequence is complete, so an interrupted
recording leaves nothing behind.
``--policy NAME`` records closed-loop motion instead: the navigation policy (``scripted`` or ``ppo``, which
steer by the BronchoTop localizer's estimate) drives from the upper trachea until the target is reached,
or ``--max-frames``; the frames are those the localizer saw, and an episode that fails is kept (``meta.json``:
``"reached": false``, ``"profile": "policy:NAME"``), since what the localizer gets wrong under a policy's
motion (bending in place, backing off blind, retreats) is what such data is for. A profile's motion is
smooth and planned; a policy's is not, and the localizer's accuracy on it differs (see the README).
``--set FILE`` records every sequence listed in a set file (see ``assets/datasets/bronchotop_sim.yaml``; an
entry names a ``profile`` or a ``policy``).
``--breathing MM`` makes the airway breathe (:mod:`envs.breathing`; recorded in ``meta.json``).
``--appearance LEVEL`` randomizes how the frames look (:mod:`envs.appearance`; with ``--set``, for every
sequence); the motion, labels and node sequence stay those of ``none``, and the lumen boxes go through the
same lens distortion and mask as the frames.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

from agents.policies import POLICIES, check_policy, make_policy
from envs.anatomy.registry import anatomy_arg, parse_anatomy
from envs.appearance import APPEARANCE_HELP, AppearanceConfig, appearance_arg
from envs.breathing import BreathingConfig, breathing_arg
from envs.motion import MotionProfile, ProfileRunner, builtin_profiles, load_profile


@dataclass(frozen=True)
class SequenceSpec:
    """One recording: which anatomy, where to, how (a profile name, file or an already built profile, such as
    one changed in memory by :mod:`localization.sweep`), with which episode seed, looks and breathing (mm)."""

    anatomy: int | str
    target: str
    profile: str | MotionProfile
    seed: int
    name: str = ""
    split: str = ""
    appearance: AppearanceConfig = AppearanceConfig()
    breathing: float | BreathingConfig = 0.0
    policy: str | None = None  # a navigation policy (agents.policies) drives in closed loop instead of the profile


def detour_for(tree, target: str) -> str | None:
    """A model node off the path to ``target``: the leftmost other child of its deepest ancestor that has one."""
    path = tree.path_from_root(target)
    for depth in range(len(path) - 2, -1, -1):
        others = [c for c in tree.children(path[depth]) if c != path[depth + 1]]
        if others:
            return others[0]
    return None


class _ProfileDriver:
    """The oracle along a motion profile: observations are the frames; done when the profile is."""

    def __init__(self, env, profile: MotionProfile) -> None:
        self.env = env
        self.profile = profile
        self.detour = detour_for(env.tree, env.target) if profile.uses_detour else None
        self.runner = ProfileRunner(env, profile, env.target, self.detour)

    def reset(self, seed: int) -> tuple[object, dict]:
        return self.env.reset(seed=seed, options={"target": self.runner.first_target()})

    def describe(self) -> dict:
        """What drove the scope, for ``meta.json``."""
        return {"profile": self.profile.name, "profile_content": self.profile.to_json(), "detour": self.detour, "policy": None}

    def frame(self, obs: object) -> object:
        return obs

    def act(self, obs: object, info: dict) -> object | None:
        return self.runner.act(info)


class _PolicyDriver:
    """A navigation policy in closed loop through the localizer (the topological observation); done once
    the target is reached. The frames are the ones the localizer saw."""

    def __init__(self, env, name: str, seed: int) -> None:
        self.env = env
        self.name = name
        self.policy = make_policy(name, env, seed=seed)

    def reset(self, seed: int) -> tuple[object, dict]:
        self.policy.reset()
        return self.env.reset(seed=seed)

    def describe(self) -> dict:
        """What drove the scope, for ``meta.json``."""
        return {"profile": f"policy:{self.name}", "profile_content": None, "detour": None, "policy": self.name}

    def frame(self, obs: object) -> object:
        return self.env.render()

    def act(self, obs: object, info: dict) -> object | None:
        return None if info["success"] else self.policy.act(obs)


def record_sequence(spec: SequenceSpec, out: Path, *, max_frames: int = 3000, image_size: int = 256,
                    progress: Callable[[int, str], None] | None = None) -> dict:
    """Record one sequence into ``out`` (created atomically); returns its metadata.

    With a motion profile, a profile not completed within ``max_frames`` raises RuntimeError; with a
    policy (``spec.policy``), the episode is recorded up to ``max_frames`` whether or not it reached the
    target (``meta["reached"]`` says), since the failures are what closed-loop data is for.
    """
    import cv2
    import mujoco

    from envs.anatomy.model import GEOMETRY_VERSION
    from envs.bronchoscopy_env import FRAME_RATE, BronchoscopyEnv

    profile = None if spec.policy else spec.profile if isinstance(spec.profile, MotionProfile) else load_profile(spec.profile)
    env = BronchoscopyEnv(spec.target, anatomy=spec.anatomy, observation="topological" if spec.policy else "image",
                          image_size=image_size, appearance=spec.appearance, breathing=spec.breathing,
                          render_mode="rgb_array" if spec.policy else None)
    driver = _PolicyDriver(env, spec.policy, spec.seed) if spec.policy else _ProfileDriver(env, profile)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        (tmp / "frames").mkdir()
        obs, info = driver.reset(spec.seed)
        labels: list[tuple[int, str]] = []
        lumens: list[dict] = []
        i = 0
        while i < max_frames:
            frame = driver.frame(obs)
            cv2.imwrite(str(tmp / "frames" / f"{i:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            labels.append((i, info["node"]))
            lumens.append({"frame": i, "lumens": [lu.to_json() for lu in env.visible_lumens()]})
            if progress:
                progress(i, info["node"])
            i += 1
            action = driver.act(obs, info)
            if action is None:
                break
            obs, _, _, _, info = env.step(action)
        else:
            if not spec.policy:
                raise RuntimeError(f"profile {profile.name} not completed within {max_frames} frames: {spec.target} not reached "
                                   f"(anatomy {spec.anatomy})")
        with open(tmp / "labels.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "node"])
            w.writerows(labels)
        (tmp / "lumens.json").write_text(json.dumps({"frames": lumens}))
        meta = {
            "format": "bronchosim-sequence/1",
            "name": spec.name or out.name,
            "split": spec.split,
            "anatomy": spec.anatomy,
            "target": env.target,
            **driver.describe(),
            "reached": bool(info["success"]),
            "appearance": env.appearance.to_json(),
            "breathing": asdict(BreathingConfig.of(spec.breathing)),
            "seed": spec.seed,
            "frames": len(labels),
            "fps": FRAME_RATE,
            "image_size": [image_size, image_size],
            "camera_fovy_deg": float(env.model.cam_fovy[env.model.camera(env.layout.camera).id]),
            "nodes_visited": [n for k, (_, n) in enumerate(labels) if k == 0 or n != labels[k - 1][1]],
            "versions": {"mujoco": mujoco.__version__, "geometry": GEOMETRY_VERSION, "format": 1},
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        os.chmod(tmp, 0o755)  # mkdtemp's 0700 would survive the rename
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
        return meta
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        env.close()


def load_set(path: Path) -> list[SequenceSpec]:
    """The sequences of a set file; a bad entry raises ValueError naming the entry and the field."""
    import yaml

    raw = yaml.safe_load(path.read_text())
    specs = []
    for k, entry in enumerate(raw.get("sequences", [])):
        missing = [f for f in ("name", "split", "anatomy", "target", "seed") if f not in entry]
        if ("profile" in entry) == ("policy" in entry):
            missing.append("exactly one of profile and policy")
        if missing:
            raise ValueError(f"{path}: sequence {k} lacks {', '.join(missing)}")
        policy = entry.get("policy")
        if policy is not None:
            try:
                check_policy(policy)
            except ValueError as exc:
                raise ValueError(f"{path}: sequence {k}: {exc}") from None
        specs.append(SequenceSpec(parse_anatomy(entry["anatomy"]), str(entry["target"]), str(entry.get("profile", "")), int(entry["seed"]),
                                  str(entry["name"]), str(entry["split"]), policy=policy))
    return specs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.record", description="Record labelled bronchoscopy sequences (frames, node labels, lumen boxes).",
                                epilog="Example: python -m envs.record --anatomy 3 --target LB4+5 --profile forward-backward --out data/lb45")
    p.add_argument("--anatomy", type=anatomy_arg, default=0, help="anatomy: procedural seed (0 = nominal) or an imported airway's name, default 0")
    p.add_argument("--target", default="LB4+5", help="target node (tree name or alias), default LB4+5")
    p.add_argument("--profile", default=None, metavar="NAME|FILE",
                   help=f"motion profile: built-in ({', '.join(builtin_profiles())}) or a profile file (see assets/profiles/README.md), default forward")
    p.add_argument("--policy", default=None, choices=POLICIES,
                   help="instead of a profile, a navigation policy drives in closed loop through the localizer's estimate "
                        "(scripted, ppo) or ground truth (oracle, random) until the target is reached or --max-frames; "
                        "a failed episode is recorded too (meta.json: reached)")
    p.add_argument("--seed", type=int, default=0, help="episode seed, default 0")
    p.add_argument("--appearance", type=appearance_arg, default=AppearanceConfig(), metavar="LEVEL", help=APPEARANCE_HELP + " (with --set: for every sequence)")
    p.add_argument("--breathing", type=breathing_arg, default=0.0, metavar="MM",
                   help="breathing amplitude in mm at the deepest airway (envs/breathing.py), default 0 = still (with --set: for every sequence)")
    p.add_argument("--out", type=Path, required=True, help="sequence folder to write (or, with --set, the root folder)")
    p.add_argument("--set", type=Path, default=None, metavar="FILE", help="record every sequence of a set file into OUT/<split>/<name>")
    p.add_argument("--max-frames", type=int, default=3000, help="give up after this many frames, default 3000")
    p.add_argument("--force", action="store_true", help="with --set: re-record sequences that already exist")
    args = p.parse_args(argv)

    from tqdm import tqdm

    from localization.tree import AirwayTree, UnknownNodeError

    tree = AirwayTree.load()
    try:
        if args.set is not None:
            specs = [replace(s, appearance=args.appearance, breathing=args.breathing) for s in load_set(args.set)]
            jobs = [(s, args.out / s.split / s.name) for s in specs]
        else:
            if args.policy is not None and args.profile is not None:
                raise ValueError("give --profile or --policy, not both")
            specs = [SequenceSpec(args.anatomy, args.target, args.profile or "forward", args.seed, appearance=args.appearance,
                                  breathing=args.breathing, policy=args.policy)]
            jobs = [(specs[0], args.out)]
        for s, _ in jobs:
            tree.resolve_target(s.target)
            if s.policy is None:
                load_profile(s.profile, tree)
    except (UnknownNodeError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for spec, out in jobs:
        if args.set is not None and (out / "meta.json").exists() and not args.force:
            print(f"{out}: already recorded, kept")
            continue
        bar = tqdm(total=None, unit="frame", desc=out.name, file=sys.stderr, dynamic_ncols=True)

        def progress(i: int, node: str) -> None:
            bar.update(1)
            bar.set_postfix_str(f"node {node}", refresh=False)

        try:
            meta = record_sequence(spec, out, max_frames=args.max_frames, progress=progress)
        except RuntimeError as exc:
            bar.close()
            print(f"error: {exc}", file=sys.stderr)
            return 1
        bar.close()
        print(f"{out}: {meta['frames']} frames, {' -> '.join(meta['nodes_visited'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
