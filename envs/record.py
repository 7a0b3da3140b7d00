"""Record labelled bronchoscopy sequences: ``python -m envs.record --anatomy 3 --target LB4+5 --out DIR``.

The oracle drives the real scope (actuators, contacts) along a motion profile while every frame is
written with its ground truth. Format of one sequence folder ``DIR``:

- ``frames/000000.png ...``: the tip-camera frames, RGB PNG (256x256 by default);
- ``labels.csv``: header ``frame,node``; the true model node of the tip at each frame;
- ``lumens.json``: ``{"frames": [{"frame": i, "lumens": [{"branch", "node", "box": [x0, y0, x1, y1], "area"}]}]}``,
  every orifice the camera sees at that frame (see :mod:`envs.groundtruth`), boxes in pixels, ``area`` as
  a fraction of the frame;
- ``meta.json``: how it was made (``"format": "bronchosim-sequence/1"``, anatomy, target, profile name and its
  full content, detour, appearance, breathing, seed, frame rate, image size, camera field of view, software versions).

``--extras depth,segmentation,normals,flow`` (any comma-separated subset) adds per frame, each in its own folder
of ``NNNNNN.png`` files (encodings, units and the camera model: :mod:`envs.extras`; the same description is in
``meta.json``'s ``extras``, present only then):

- ``depth/``: 16-bit PNG, distance along the camera axis in 0.01 mm units (0: no surface; 65535: 655.35 mm
  or more);
- ``segmentation/``: 8-bit indexed PNG, which branch mesh and model node of the airway wall each pixel shows,
  the index table in ``meta.json`` (``extras.segmentation.labels``; 0: no airway wall);
- ``normals/``: 8-bit RGB PNG, the camera-frame surface normal from depth gradients, ``round((n + 1) * 127.5)``;
- ``flow/``: forward optical flow to the next frame (every frame but the last) from the known camera motion
  and depth, KITTI's 16-bit PNG (u, v, valid), occluded points and points leaving the view invalid.

Without ``--extras`` the recording is what it is without the option.

Motion profiles are data (:mod:`envs.motion`, files in ``assets/profiles``): ``--profile`` takes a built-in
name or a profile file. ``forward`` goes straight to the target at 40% of full insertion speed (6 mm/s,
some 700-1000 frames, like BronchoTop-Sim); ``forward-backward`` first enters a sibling branch off the
path (the ``detour``) down to the middle of its labelled part, retracts to the branching point and then
goes down to the target, as in real sequences; ``inspect`` adds a pause, rolls, jitter and a retraction at
the target. Each ends one second past its arrival in the target.
``--policy NAME`` records closed-loop motion instead: the navigation policy (``scripted`` or ``bc``, which
steer by the BronchoTop localizer's estimate; ``ppo`` steers by the privileged state observation) drives
from the upper trachea until the target is reached, or ``--max-frames``; the frames are the camera's, and an
episode that fails is kept (``meta.json``: ``"reached": false``, ``"profile": "policy:NAME"``), since what
the localizer gets wrong under a policy's motion (bending in place, backing off blind, retreats) is what such
data is for. A profile's motion is
smooth and planned; a policy's is not, and the localizer's accuracy on it differs (see the README).
``--set FILE`` records every sequence listed in a set file (see ``assets/datasets/bronchotop_sim.yaml``; an
entry names a ``profile`` or a ``policy``) into ``OUT/<split>/<name>``. An entry may also give its own
``appearance`` (a level, or ``LEVEL:FACTOR,...``, as ``--appearance``) and ``breathing`` (mm, as ``--breathing``);
an entry without them takes the command's options (see ``assets/datasets/heldout_test.yaml``).
``--breathing MM`` makes the airway breathe (:mod:`envs.breathing`; recorded in ``meta.json``).
``--appearance LEVEL`` randomizes how the frames look (:mod:`envs.appearance`; with ``--set``, for every
sequence whose entry gives none); the motion, labels and node sequence stay those of ``none``, and the lumen
boxes go through the same lens distortion and mask as the frames.

What is written where (:func:`check_sequence_out`, checked for every sequence before the first is recorded):
the recorder deletes or replaces only what it wrote. A new path or an empty folder is filled; a previous
recording (its ``meta.json`` says ``"format": "bronchosim-sequence/1"`` and the folder holds nothing else) is
replaced whole; any other non-empty folder is refused unless ``--force``, and then only ``frames/``,
``labels.csv``, ``lumens.json`` and ``meta.json`` in it are replaced, with the extras folders this recording
writes and those the previous recording's ``meta.json`` lists (removed when not written again); everything else
is kept (a ``frames/`` or extras folder holding anything but ``NNNNNN.png`` files is refused even then; an
extras folder that no ``meta.json`` lists and that is not written is kept). With ``--set``, a sequence already recorded
is kept unless ``--force``, and a root folder holding anything but the set's split folders is refused unless
``--force``. Writing is atomic: a sequence is filled in a temporary folder (``.NAME.<pid>.<random>.tmp``,
:mod:`bronchosim.outputs`) that replaces the destination only when complete; Ctrl-C (exit 130) and SIGTERM
(exit 143) remove it, and one left by a killed process is removed by the next recording into the same place.
Exit status: 0 done, 1 a profile not completed, 2 bad input, 3 internal error (:mod:`bronchosim.cli`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from agents.policies import POLICIES, POLICY_FILES, check_policy, make_policy, observation_for
from agents.profile_runner import ProfileRunner
from bronchosim.cli import EXIT_CODES_HELP, NOT_REACHED, ArgumentParser, InputError, entry, run
from bronchosim.outputs import atomic_folder, check_output_folder, temp_beside
from envs.anatomy.registry import anatomy_arg, parse_anatomy
from envs.appearance import APPEARANCE_HELP, AppearanceConfig, appearance_arg
from envs.breathing import BreathingConfig, breathing_arg, check_amplitude
from envs.extras import EXTRAS, extras_arg
from envs.motion import MotionProfile, builtin_profiles, load_profile
from localization.presets import PRESET_HELP, PRESET_NAMES
from localization.sequences import RECORDING_ENTRIES, foreign_entries

PROG = "python -m envs.record"
SEQUENCE_FORMAT = "bronchosim-sequence/1"
SET_FIELDS = ("name", "split", "anatomy", "target", "seed", "profile", "policy", "appearance", "breathing")
_OURS = "frames/, labels.csv, lumens.json, meta.json and the --extras folders (depth/, segmentation/, normals/, flow/)"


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
    localizer: str = "default"  # the preset of the localizer a policy steers by (localization.presets)


def detour_for(tree, target: str) -> str | None:
    """A model node off the path to ``target``: the leftmost other child of its deepest ancestor that has one."""
    path = tree.path_from_root(target)
    for depth in range(len(path) - 2, -1, -1):
        others = [c for c in tree.children(path[depth]) if c != path[depth + 1]]
        if others:
            return others[0]
    return None


def is_recording(path: Path) -> bool:
    """Whether ``path`` holds a recording of this recorder: a ``meta.json`` whose ``format`` is
    :data:`SEQUENCE_FORMAT`."""
    meta = path / "meta.json"
    if path.is_symlink() or meta.is_symlink() or not meta.is_file():
        return False
    try:
        raw = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(raw, dict) and raw.get("format") == SEQUENCE_FORMAT


def _some(names: list[str], limit: int = 3) -> str:
    more = len(names) - limit
    return ", ".join(names[:limit]) + (f" and {more} more" if more > 0 else "")


def _holds_cwd(path: Path) -> bool:
    """Whether ``path`` is the current folder or one above it (such a folder is filled in place, never moved)."""
    here, there = Path.cwd().resolve(), path.resolve()
    return there == here or there in here.parents


def check_sequence_out(out: Path, *, force: bool = False, flag: str = "--out") -> str:
    """How a sequence is written to ``out``, decided before any work; raises :class:`InputError` where it may not.

    Returns ``"replace"`` for a new path or a previous recording holding nothing else (the temporary folder
    replaces it whole), ``"into"`` for an empty folder, the current folder, or, with ``force``, a folder that
    holds other files too (only the recording's entries in it are replaced). Refused: a path that is not a
    folder or a symbolic link, a folder that cannot be written, a non-empty folder that is not a recording
    (without ``force``), and one whose ``frames/`` (or another of the recording's names) holds what the
    recorder does not write (even with ``force``).
    """
    check_output_folder(out, flag)
    if out.is_symlink():
        raise InputError(f"{flag} {out}: is a symbolic link; name a folder or a new path")
    if not out.exists():
        return "replace"
    try:
        foreign = foreign_entries(out)  # a temporary that a killed recorder left is not listed (it is removed later)
    except OSError as exc:
        raise InputError(f"{flag} {out}: cannot be read ({exc.strerror})") from None
    if not foreign and not any((out / n).exists() or (out / n).is_symlink() for n in RECORDING_ENTRIES):
        return "into"  # empty
    if not foreign and is_recording(out):
        return "into" if _holds_cwd(out) else "replace"
    clash = [f for f in foreign if f.split("/")[0] in RECORDING_ENTRIES]
    if clash:
        raise InputError(
            f"{flag} {out}: {_some(clash)} is not what the recorder writes there (frames/ and the extras "
            "folders hold only NNNNNN.png files; labels.csv, lumens.json and meta.json are files); "
            "not replaced, even with --force"
        )
    if not force:
        what = (
            f"holds files that the recorder did not write ({_some(foreign)})"
            if foreign
            else f'is not a recording of envs.record (no meta.json with "format": "{SEQUENCE_FORMAT}")'
        )
        raise InputError(
            f"{flag} {out}: {what}; use a new or empty folder, or give --force to replace only {_OURS} "
            "in it (everything else is kept)"
        )
    return "into"


@contextlib.contextmanager
def sequence_folder(out: Path, mode: str) -> Iterator[Path]:
    """Yield a temporary folder to fill with a recording; on success it goes to ``out`` as ``mode`` says
    (:func:`check_sequence_out`). ``"into"`` moves the entries into ``out`` one by one, ``meta.json`` (removed
    first) last, so that a folder interrupted midway is not taken for a complete recording."""
    if mode != "into":
        with atomic_folder(out) as tmp:
            yield tmp
        return
    tmp = temp_beside(out / "frames", folder=True)  # .frames.<pid>.<random>.tmp inside out
    old: list[Path] = []
    try:
        yield tmp
        clash = [f for f in foreign_entries(out) if f.split("/")[0] in RECORDING_ENTRIES]
        if clash:
            raise InputError(f"{out}: {_some(clash)} appeared while recording; not replaced")
        listed = _listed_extras(out)  # the previous recording's extras folders: its own, removed if not rewritten
        (out / "meta.json").unlink(missing_ok=True)
        for name in ("frames", *EXTRAS):
            if (out / name).is_dir() and ((tmp / name).exists() or name in listed):
                old.append(temp_beside(out / "frames", folder=True))
                os.rmdir(old[-1])
                os.replace(out / name, old[-1])
        for name in ("frames", *EXTRAS, "labels.csv", "lumens.json", "meta.json"):
            if (tmp / name).exists():
                os.replace(tmp / name, out / name)
    finally:
        for t in (tmp, *old):
            if t.exists():
                shutil.rmtree(t, ignore_errors=True)


def _listed_extras(out: Path) -> set[str]:
    """The extras folders that the recording in ``out`` (if any) lists in its ``meta.json``."""
    if not is_recording(out):
        return set()
    raw = json.loads((out / "meta.json").read_text(encoding="utf-8")).get("extras")
    return {n for n in EXTRAS if isinstance(raw, dict) and n in raw}


class _ProfileDriver:
    """The oracle along a motion profile: observations are the frames; done when the profile is."""

    def __init__(self, env, profile: MotionProfile) -> None:
        self.env = env
        self.profile = profile
        self.detour = detour_for(env.tree, env.target) if profile.uses_detour else None
        self.runner = ProfileRunner(env, profile, env.target, self.detour)

    def reset(self, seed: int) -> tuple[object, dict]:
        return self.env.reset(seed=seed, options={"target": self.runner.first_target(), "stop_at_target": False})

    def describe(self) -> dict:
        """What drove the scope, for ``meta.json``."""
        return {
            "profile": self.profile.name,
            "profile_content": self.profile.to_json(),
            "detour": self.detour,
            "policy": None,
        }

    def frame(self, obs: object) -> object:
        return obs

    def act(self, obs: object, info: dict) -> object | None:
        return self.runner.act(info)


class _PolicyDriver:
    """A navigation policy in closed loop through the localizer (the topological observation; ``ppo`` reads
    its file's observation, the privileged state one for the shipped file); done once the target is reached.
    The frames are the ones the localizer saw (rendered for the recording under the state observation)."""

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


def record_sequence(
    spec: SequenceSpec,
    out: Path,
    *,
    max_frames: int = 3000,
    image_size: int = 256,
    progress: Callable[[int, str], None] | None = None,
    force: bool = True,
    extras: tuple[str, ...] = (),
) -> dict:
    """Record one sequence into ``out`` (written atomically, as :func:`check_sequence_out` allows with
    ``force``, checked before the episode starts); returns its metadata.

    ``force`` defaults to True here, for callers that keep their own files beside a recording (the sweep
    writes ``predictions.csv`` into each cell's folder): only the recording's entries are replaced, nothing
    else is removed. The command line passes ``--force``, so without it a folder that is not a recording is refused.

    With a motion profile, a profile not completed within ``max_frames`` raises RuntimeError; with a
    policy (``spec.policy``), the episode is recorded up to ``max_frames`` whether or not it reached the
    target (``meta["reached"]`` says), since the failures are what closed-loop data is for. Bad input
    (``max_frames`` < 1, a negative seed, an output it may not write, an unknown extra) raises :class:`InputError`.

    ``extras`` (names of :data:`envs.extras.EXTRAS`) adds those folders of per-frame ground truth and their
    description as ``meta["extras"]``; without them nothing of the recording changes.
    """
    import cv2
    import mujoco

    from envs.anatomy.model import GEOMETRY_VERSION
    from envs.bronchoscopy_env import FRAME_RATE, BronchoscopyEnv

    out = Path(out)
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise InputError(f"max_frames {max_frames!r}: must be an integer >= 1")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, int) or spec.seed < 0:
        raise InputError(f"seed {spec.seed!r}: must be an integer >= 0")
    unknown = [e for e in extras if e not in EXTRAS]
    if unknown:
        raise InputError(f"extras: unknown extra {unknown[0]!r}; the extras are {', '.join(EXTRAS)}")
    mode = check_sequence_out(out, force=force)
    profile = (
        None if spec.policy else spec.profile if isinstance(spec.profile, MotionProfile) else load_profile(spec.profile)
    )
    env = BronchoscopyEnv(
        spec.target,
        anatomy=spec.anatomy,
        observation=(observation_for(spec.policy) if spec.policy in POLICY_FILES else "topological")
        if spec.policy
        else "image",
        image_size=image_size,
        appearance=spec.appearance,
        breathing=spec.breathing,
        render_mode="rgb_array" if spec.policy else None,
        localizer=spec.localizer,
    )
    try:
        driver = _PolicyDriver(env, spec.policy, spec.seed) if spec.policy else _ProfileDriver(env, profile)
        with sequence_folder(out, mode) as tmp:
            (tmp / "frames").mkdir()
            obs, info = driver.reset(spec.seed)
            extra = None
            if extras:
                from envs.extras import ExtrasRecorder

                extra = ExtrasRecorder(env, tuple(extras))  # after the reset: the episode's lens and mask
                for name in extra.extras:
                    (tmp / name).mkdir()
            labels: list[tuple[int, str]] = []
            lumens: list[dict] = []
            i = 0
            while i < max_frames:
                frame = driver.frame(obs)
                cv2.imwrite(
                    str(tmp / "frames" / f"{i:06d}.png"),
                    cv2.cvtColor(frame, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1],
                )
                labels.append((i, info["node"]))
                lumens.append({"frame": i, "lumens": [lu.to_json() for lu in env.visible_lumens()]})
                if extra is not None:
                    extra.add(tmp, i, *env.ground_truth_renders())
                if progress:
                    progress(i, info["node"])
                i += 1
                action = driver.act(obs, info)
                if action is None:
                    break
                obs, _, _, _, info = env.step(action)
            else:
                if not spec.policy:
                    raise RuntimeError(
                        f"profile {profile.name} not completed within {max_frames} frames: "
                        f"{spec.target} not reached (anatomy {spec.anatomy})"
                    )
            with open(tmp / "labels.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["frame", "node"])
                w.writerows(labels)
            (tmp / "lumens.json").write_text(json.dumps({"frames": lumens}))
            meta = {
                "format": SEQUENCE_FORMAT,
                "name": spec.name or out.resolve().name,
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
            if extra is not None:
                meta["extras"] = extra.describe()
            if spec.localizer != "default":
                meta["localizer"] = spec.localizer
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        return meta
    finally:
        env.close()


def plain_name(value: Any, where: str) -> str:
    """``value`` as one folder name (a set file's ``name`` or ``split``); else :class:`InputError` naming ``where``."""
    text = str(value) if isinstance(value, (str, int)) and not isinstance(value, bool) else None
    if (
        text is None
        or not text.strip()
        or text in (".", "..")
        or text.startswith(".")
        or "/" in text
        or "\\" in text
        or any(ord(c) < 32 for c in text)
    ):
        raise InputError(
            f"{where}: {value!r} is not a plain name (one folder name: not empty, no '/' or '\\', "
            "not '.' or '..', not starting with '.')"
        )
    return text


def load_set(path: Path, *, appearance: AppearanceConfig | None = None, breathing: float = 0.0) -> list[SequenceSpec]:
    """The sequences of a set file; a bad file or entry raises :class:`InputError` naming the file, the
    sequence (its index) and the field. ``appearance`` and ``breathing`` are those of an entry that does not
    give its own (the command's ``--appearance`` and ``--breathing``; None: ``none``)."""
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--set {path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"{path}: not valid YAML{f' (line {mark.line + 1})' if mark is not None else ''}") from None
    entries = raw.get("sequences") if isinstance(raw, dict) else None
    if not isinstance(entries, list) or not entries:
        raise InputError(
            f"{path}: expected a mapping with a non-empty 'sequences' list (see assets/datasets/bronchotop_sim.yaml)"
        )
    specs = []
    seen: dict[tuple[str, str], int] = {}
    for k, item in enumerate(entries):
        where = f"{path}: sequence {k}"
        if not isinstance(item, dict):
            raise InputError(f"{where}: expected a mapping of fields ({', '.join(SET_FIELDS)})")
        unknown = sorted(str(f) for f in item if f not in SET_FIELDS)
        if unknown:
            raise InputError(f"{where}: unknown field {unknown[0]!r}; the fields are {', '.join(SET_FIELDS)}")
        missing = [f for f in ("name", "split", "anatomy", "target", "seed") if f not in item]
        if ("profile" in item) == ("policy" in item):
            missing.append("exactly one of profile and policy")
        if missing:
            raise InputError(f"{where} lacks {', '.join(missing)}")
        name = plain_name(item["name"], f"{where}: field 'name'")
        split = plain_name(item["split"], f"{where}: field 'split'")
        if (split, name) in seen:
            raise InputError(
                f"{where}: field 'name': {split}/{name} is also sequence {seen[split, name]}; "
                "names within a split must differ"
            )
        seen[split, name] = k
        seed = item["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"{where}: field 'seed': {seed!r} is not an integer >= 0")
        try:
            anatomy = parse_anatomy(item["anatomy"])
        except ValueError as exc:
            raise InputError(f"{where}: field 'anatomy': {exc}") from None
        target = item["target"]
        if not isinstance(target, str):
            raise InputError(f"{where}: field 'target': {target!r} is not a node name")
        policy = item.get("policy")
        if policy is not None:
            try:
                check_policy(policy)
            except ValueError as exc:
                raise InputError(f"{where}: field 'policy': {exc}") from None
        profile = item.get("profile", "")
        if not isinstance(profile, str):
            raise InputError(f"{where}: field 'profile': {profile!r} is not a profile name or file")
        looks = appearance if appearance is not None else AppearanceConfig()
        if "appearance" in item:
            value = item["appearance"]
            try:
                if not isinstance(value, str):
                    raise ValueError(f"{value!r} is not a level name")
                looks = AppearanceConfig.parse(value)
            except ValueError as exc:
                raise InputError(f"{where}: field 'appearance': {exc} ({APPEARANCE_HELP})") from None
        breath = breathing
        if "breathing" in item:
            try:
                breath = check_amplitude(item["breathing"])
            except ValueError as exc:
                raise InputError(f"{where}: field 'breathing': {exc}") from None
        specs.append(
            SequenceSpec(anatomy, target, profile, seed, name, split, appearance=looks, breathing=breath, policy=policy)
        )
    return specs


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description="Record labelled bronchoscopy sequences (frames, node labels, lumen boxes).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Example: python -m envs.record --anatomy 3 --target LB4+5 --profile forward-backward --out data/lb45\n"
        "Not reached (exit 1) means a profile not completed within --max-frames.\n" + EXIT_CODES_HELP,
    )
    p.add_argument(
        "--anatomy",
        type=anatomy_arg,
        default=0,
        help="anatomy: procedural seed (0 = nominal), an imported airway's name, or NAME:SEED for that airway "
        "varied by SEED, default 0",
    )
    p.add_argument("--target", default="LB4+5", help="target node (tree name or alias), default LB4+5")
    p.add_argument(
        "--profile",
        default=None,
        metavar="NAME|FILE",
        help=f"motion profile: built-in ({', '.join(builtin_profiles())}) or a profile file "
        "(see assets/profiles/README.md), default forward",
    )
    p.add_argument(
        "--policy",
        default=None,
        choices=POLICIES,
        help="instead of a profile, a navigation policy drives in closed loop through the localizer's "
        "estimate "
        "(scripted, bc) or simulator state (ppo: privileged state observation; oracle, random) until the "
        "target is reached or --max-frames; "
        "a failed episode is recorded too (meta.json: reached)",
    )
    p.add_argument(
        "--localizer",
        default="default",
        choices=PRESET_NAMES,
        help=PRESET_HELP + " (with --policy: the localizer the policy steers by; meta.json names a non-default one)",
    )
    p.add_argument("--seed", type=int, default=0, help="episode seed, an integer >= 0, default 0")
    p.add_argument(
        "--appearance",
        type=appearance_arg,
        default=AppearanceConfig(),
        metavar="LEVEL",
        help=APPEARANCE_HELP + " (with --set: for every sequence whose entry gives no appearance)",
    )
    p.add_argument(
        "--breathing",
        type=breathing_arg,
        default=0.0,
        metavar="MM",
        help="breathing amplitude in mm at the deepest airway (envs/breathing.py), default 0 = still "
        "(with --set: for every sequence whose entry gives no breathing)",
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="sequence folder to write: a new path, an empty folder or a previous recording (replaced); "
        "with --set, the root folder",
    )
    p.add_argument(
        "--set",
        type=Path,
        default=None,
        metavar="FILE",
        help="record every sequence of a set file into OUT/<split>/<name> (an entry may give its own "
        "appearance and breathing)",
    )
    p.add_argument(
        "--extras",
        type=extras_arg,
        default=(),
        metavar="LIST",
        help=f"also write per-frame ground truth, comma-separated: {', '.join(EXTRAS)} (folders of the same "
        "names; encodings in envs/extras.py and meta.json)",
    )
    p.add_argument("--max-frames", type=int, default=3000, help="give up after this many frames (>= 1), default 3000")
    p.add_argument(
        "--force",
        action="store_true",
        help=f"write into a folder that holds other files too, replacing only {_OURS} there "
        "(the rest is kept); "
        "with --set, also re-record sequences already recorded and allow a root holding other files",
    )
    return p


def _plan_set(args: argparse.Namespace, tree) -> list[tuple[SequenceSpec, Path, bool]]:
    """The set's sequences with their folders and whether each is recorded (False: already recorded, kept),
    every target, profile and folder checked before the first is recorded."""
    from localization.tree import UnknownNodeError

    specs = [
        replace(s, localizer=args.localizer)
        for s in load_set(args.set, appearance=args.appearance, breathing=args.breathing)
    ]
    for k, s in enumerate(specs):
        field = "target"
        try:
            tree.resolve_target(s.target)
            if s.policy is None:
                field = "profile"
                load_profile(s.profile, tree)
        except (UnknownNodeError, ValueError) as exc:
            raise InputError(f"{args.set}: sequence {k}: field '{field}': {exc}") from None
    root: Path = args.out
    check_output_folder(root, "--out")
    splits = {s.split for s in specs}
    if root.is_dir():
        other = sorted(e.name for e in root.iterdir() if not (e.name in splits and e.is_dir() and not e.is_symlink()))
        if other and not args.force:
            raise InputError(
                f"--out {root}: holds entries that are not split folders of {args.set} ({_some(other)}); "
                f"use a new or empty folder, or give --force (only {root}/<split>/<name> is written, "
                "the rest is kept)"
            )
    jobs = []
    for s in specs:
        out = root / s.split / s.name
        if not args.force and is_recording(out):
            jobs.append((s, out, False))
            continue
        check_sequence_out(out, force=args.force)
        jobs.append((s, out, True))
    return jobs


def _record(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.max_frames < 1:
        raise InputError(f"--max-frames {args.max_frames}: must be an integer >= 1")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: must be an integer >= 0")

    from localization.tree import AirwayTree, UnknownNodeError

    tree = AirwayTree.load()
    if args.set is not None:
        jobs = _plan_set(args, tree)
    else:
        if args.policy is not None and args.profile is not None:
            raise InputError("give --profile or --policy, not both")
        spec = SequenceSpec(
            args.anatomy,
            args.target,
            args.profile or "forward",
            args.seed,
            appearance=args.appearance,
            breathing=args.breathing,
            policy=args.policy,
            localizer=args.localizer,
        )
        try:
            tree.resolve_target(spec.target)
            if spec.policy is None:
                load_profile(spec.profile, tree)
        except (UnknownNodeError, ValueError) as exc:
            raise InputError(str(exc)) from None
        check_sequence_out(args.out, force=args.force)
        jobs = [(spec, args.out, True)]

    from tqdm import tqdm

    for spec, out, todo in jobs:
        if not todo:
            print(f"{out}: already recorded, kept")
            continue
        bar = tqdm(total=None, unit="frame", desc=out.name, file=sys.stderr, dynamic_ncols=True)

        def progress(i: int, node: str, bar=bar) -> None:
            bar.update(1)
            bar.set_postfix_str(f"node {node}", refresh=False)

        try:
            meta = record_sequence(
                spec, out, max_frames=args.max_frames, progress=progress, force=args.force, extras=args.extras
            )
        except RuntimeError as exc:  # the profile could not be completed (exit status 1)
            bar.close()
            print(f"error: {exc}", file=sys.stderr)
            return NOT_REACHED
        finally:
            bar.close()  # before the line that an interruption prints
        print(f"{out}: {meta['frames']} frames, {' -> '.join(meta['nodes_visited'])}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line; returns its exit status (:mod:`bronchosim.cli`: 0 done, 1 a profile not completed,
    2 bad input with one line on stderr, 3 internal error, 130 Ctrl-C, 143 SIGTERM)."""
    return run(_record, argv, PROG)


if __name__ == "__main__":
    entry(main, PROG)
