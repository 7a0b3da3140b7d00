"""The robotic bronchoscopy MDP: steer a tendon-driven scope through an airway to a target node."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from envs.anatomy.centerline import Location
from envs.anatomy.model import Anatomy
from envs.anatomy.registry import load_anatomy
from envs.appearance import Appearance, AppearanceConfig, as_config
from envs.breathing import Breathing, BreathingConfig, BreathingField
from envs.camera import TipCamera
from envs.groundtruth import Lumen, LumenOracle
from envs.observations import ObservationContext, ScopeState, make_observation
from envs.scene import TENDONS, SceneLayout, build_scene
from localization.tree import AirwayTree
from localization.types import Box, Estimate

FRAME_RATE = 30.0


class BronchoscopyEnv(gym.Env):
    """A robotic bronchoscope in a human airway, seen through its tip camera.

    ## Description
    MuJoCo simulates a 4 mm scope: a passive insertion tube of capsule links with two hinges each, and a
    40 mm distal bending section pulled by four tendons in two antagonistic pairs. A robotic driver at the
    mouth inserts/retracts it through a guide channel and rolls it about its axis. The airway is one
    patient of the generic 15-node model (``anatomy`` seed; 0 is nominal), lined with convex wall tiles.
    The tip carries a camera and a light with inverse-square falloff. ``envs/scope.xml`` owns the physics.

    ## Action space
    ``Box(-1, 1, (4,), float32)``, each mapped linearly onto the actuator's ``ctrlrange`` in the MJCF:

    | idx | action     | at +1 (defaults of scope.xml)                      | actuator                    |
    |-----|------------|----------------------------------------------------|-----------------------------|
    | 0   | insertion  | advance at 15 mm/s (-1 retracts at 15 mm/s)        | velocity servo on ``insert``|
    | 1   | bend x     | pull tendon ``bend_xp`` 0.5 N: tip turns image-right (-1: ``bend_xn``, left) | tendon motors |
    | 2   | bend y     | pull ``bend_yp`` 0.5 N: tip turns image-up (-1: down) | tendon motors            |
    | 3   | roll rate  | roll at 90 deg/s about the scope axis              | velocity servo on ``roll``  |

    Bending commands set tendon force, so a held command holds a curvature (the bending joints' stiffness
    balances it). One step is one video frame (1/30 s) with ``frame_skip`` physics substeps under it.

    ## Observation space
    Chosen by ``observation``:

    | mode        | space                              | content                                           |
    |-------------|------------------------------------|---------------------------------------------------|
    | topological | ``Dict`` (the default)             | the BronchoTop localizer's estimate from the frames alone: node probabilities, estimated node, target, tracked lumens (6 slots, left to right), their labels, motion direction, switch pending; see :class:`envs.observations.TopologicalObservation`. No simulator ground truth. |
    | image   | ``Box(0, 255, (H, W, 3), uint8)``  | tip-camera RGB frame                                  |
    | state   | ``Box(-inf, inf, (11,), float64)`` | privileged: tip xyz (m), tip quaternion, insertion (m), roll (rad), bending x/y (rad) |

    ## Rewards
    ``reward = progress - wall_penalty + success_bonus`` with ``progress = 100 * (d_{t-1} - d_t)`` (d: distance
    along the centerline to the target, metres, so 1 per cm gained), ``wall_penalty = 0.5 * F`` (F: total
    normal contact force between scope and airway wall, N) and ``success_bonus = 10`` on the step the target
    is reached. Each term is reported in ``info["reward_terms"]``.

    ## Starting state
    Tip in the upper trachea (``start_depth`` in scope.xml below the entry), scope straight and upright (camera
    up = anterior), insertion jittered by up to 1 mm from the episode's RNG.

    ## Episode end
    Terminated when the tip is in the target node (success). Truncated by the time limit
    (``max_episode_steps`` at registration, 1800 steps = 60 s). The scope cannot leave the airway.

    ## Info
    ``node`` (true node at the tip), ``branch`` (geometric branch, incl. segmental), ``tip_pos`` (xyz, m),
    ``tip_quat``, ``distance_to_target`` (m, along the airway), ``wall_force`` (N), ``in_lumen``,
    ``breathing_phase`` (0 end-exhale .. 1 end-inhale; 0 without breathing), ``reward_terms``, ``success``,
    ``target``. ``tip_pos`` is where the tip is; node, branch, distance and ``in_lumen`` are measured in the
    anatomy's rest frame (``env.breathing.to_rest``), so they stay exact while the airway breathes.

    ## Arguments
    ``target`` (any of the 14 non-root nodes or an alias), ``anatomy`` (procedural seed, the name of an airway
    imported with ``python -m envs.import_airway``, or an :class:`Anatomy`),
    ``observation`` ("topological", the default, "image" or "state"), ``image_size`` (int or (height, width); default 256),
    ``frame_skip`` (physics substeps per step; default one video frame), ``render_mode`` ("rgb_array"),
    ``breathing`` (airway motion: amplitude in mm at the deepest airway, or an
    :class:`envs.breathing.BreathingConfig`; default 0 = still; the cycle's start is drawn at reset),
    ``appearance`` (randomized light, optics, sensor and mucosa: "none", "mild", "strong", "LEVEL:FACTOR,..."
    or an :class:`envs.appearance.AppearanceConfig`; drawn at reset; default "none" = the nominal frames),
    ``detector`` (module A of the topological observation's localizer, :mod:`localization.detectors`:
    "kmeans", the paper's and the default, "levelset", the learned one with its shipped weights, "refit",
    the K-means lumens boxed by the learned one, or "truth", no detector: the localizer tracks the ground-truth
    lumens of :meth:`visible_lumens`, so the observation then holds simulator ground truth; an analysis
    setting, navigation with perfect detection).

    ## Version history
    - v0: first release (default observation ``topological``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(FRAME_RATE)}

    def __init__(
        self,
        target: str = "LB4+5",
        *,
        anatomy: int | str | Anatomy = 0,
        observation: str = "topological",
        image_size: int | tuple[int, int] = 256,
        frame_skip: int | None = None,
        render_mode: str | None = None,
        tree: AirwayTree | None = None,
        breathing: float | BreathingConfig = 0.0,
        appearance: str | AppearanceConfig = "none",
        detector: str = "kmeans",
    ) -> None:
        from localization.detectors import check_module_a

        check_module_a(detector)  # built at the first reset, by the topological observation
        self.tree = tree or AirwayTree.load()
        self.target = self.tree.resolve_target(target)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: {', '.join(self.metadata['render_modes'])}")
        self.render_mode = render_mode
        h, w = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        if h < 16 or w < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size!r}")
        self.image_size = (int(h), int(w))
        self.anatomy = anatomy if isinstance(anatomy, Anatomy) else load_anatomy(anatomy, self.tree)
        config = BreathingConfig.of(breathing)
        field = BreathingField(config, self.anatomy) if config.on else None
        spec, self.layout = build_scene(self.anatomy, breathing=field)
        self.appearance = Appearance(as_config(appearance))
        self.appearance.extend_scene(spec)
        self.model: mujoco.MjModel = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.breathing = Breathing(field, self.model, self.layout.slabs, self.layout.branch_geoms)
        self.appearance.attach(self.model, self.anatomy, self.layout.camera, self.breathing)
        step_time = 1.0 / FRAME_RATE
        self.frame_skip = int(frame_skip) if frame_skip is not None else max(1, round(step_time / self.model.opt.timestep))
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip must be >= 1, got {frame_skip!r}")
        self.dt = self.frame_skip * self.model.opt.timestep
        self._obs = make_observation(observation, ObservationContext(*self.image_size, self.tree, lambda: self.target, detector,
                                                                     truth=lambda: [Box(*lu.box) for lu in self.visible_lumens()]))
        self.observation_mode = observation
        self.observation_space = self._obs.space
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self._camera: TipCamera | None = None
        self._lumen_oracle: LumenOracle | None = None
        self._act = {n: self.model.actuator(n).id for n in ("insert", "roll", *TENDONS)}
        self._ctrl_lo = self.model.actuator_ctrlrange[:, 0].copy()
        self._ctrl_hi = self.model.actuator_ctrlrange[:, 1].copy()
        self._insert_qpos = self.model.joint("insert").qposadr[0]
        self._scope_bodies = {self.model.body(n).id for n in self.layout.links}
        self._bend_x = [self.model.joint(f"{n}_x").qposadr[0] for n in self.layout.bending_links]
        self._bend_y = [self.model.joint(f"{n}_y").qposadr[0] for n in self.layout.bending_links]
        self._goal = self.anatomy.centerline.goal(self.target)
        self._distance = 0.0
        self._last_frame: np.ndarray | None = None
        self._frame_current = False

    # ------------------------------------------------------------------ state
    @property
    def camera(self) -> TipCamera:
        if self._camera is None:
            self._camera = TipCamera(self.model, self.layout.camera, list(self.layout.branch_geoms.values()), *self.image_size,
                                     breathing=self.breathing)
        return self._camera

    def visible_lumens(self) -> list[Lumen]:
        """Ground truth: the lumens the tip camera sees now, each with its branch and box
        (:class:`envs.groundtruth.LumenOracle`, through the frames' lens distortion and mask): what
        ``envs.record`` writes to ``lumens.json``, and module A under ``detector="truth"``."""
        if self._lumen_oracle is None:
            self._lumen_oracle = LumenOracle(self.model, self.anatomy, self.camera, self.layout.branch_geoms,
                                             warp=self.appearance.warp)
        return self._lumen_oracle.lumens(self.data)

    def scope_state(self) -> ScopeState:
        """Privileged scope state, read by name."""
        cam = self.data.cam(self.layout.camera)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, cam.xmat)
        return ScopeState(
            tip_pos=cam.xpos.copy(),
            tip_quat=quat,
            insertion=float(self.data.joint("insert").qpos[0]),
            roll=float(self.data.joint("roll").qpos[0]),
            bending=np.array([self.data.qpos[self._bend_x].sum(), self.data.qpos[self._bend_y].sum()]),
        )

    @property
    def estimate(self) -> Estimate | None:
        """The localizer's estimate for the last observed frame (``observation="topological"``), else None.

        For overlays and for measuring localization along an episode; policies read the observation.
        """
        return getattr(self._obs, "estimate", None)

    @property
    def distance_to_target(self) -> float:
        """Distance along the airway from the tip to the target's goal point, metres (as of the last step)."""
        return self._distance

    def wall_force(self) -> float:
        """Total normal force between the scope and the airway wall, newtons."""
        total = 0.0
        force = np.zeros(6)
        body = self.model.geom_bodyid
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if c.efc_address < 0:
                continue
            if (body[c.geom1] in self._scope_bodies) != (body[c.geom2] in self._scope_bodies):
                mujoco.mj_contactForce(self.model, self.data, i, force)
                total += abs(force[0])
        return total

    def _apply_action(self, action: np.ndarray) -> None:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        ctrl = self.data.ctrl

        def span(name: str, x: float) -> float:
            i = self._act[name]
            return self._ctrl_lo[i] + 0.5 * (x + 1.0) * (self._ctrl_hi[i] - self._ctrl_lo[i])

        ctrl[self._act["insert"]] = span("insert", a[0])
        ctrl[self._act["roll"]] = span("roll", a[3])
        for axis, (pos, neg) in ((a[1], ("bend_xp", "bend_xn")), (a[2], ("bend_yp", "bend_yn"))):
            ctrl[self._act[pos]] = self._ctrl_hi[self._act[pos]] * max(axis, 0.0)
            ctrl[self._act[neg]] = self._ctrl_hi[self._act[neg]] * max(-axis, 0.0)

    def _frame(self) -> np.ndarray:
        self._last_frame = self.appearance.render(self.camera, self.data)
        self._frame_current = True
        return self._last_frame

    def _observe(self, state: ScopeState) -> object:
        self._frame_current = False
        frame = self._frame() if self._obs.needs_frame else None
        return self._obs.build(frame, state)

    def _locate(self, state: ScopeState) -> tuple[Location, float]:
        """The tip's place on the centerline and its distance along the airway to the goal."""
        loc = self.anatomy.centerline.locate(self.breathing.to_rest(state.tip_pos))
        return loc, self.anatomy.centerline.geodesic(loc, self._goal)

    def _info(self, state: ScopeState, loc: Location, terms: dict[str, float]) -> dict[str, Any]:
        return {
            "node": loc.node,
            "branch": loc.branch,
            "target": self.target,
            "tip_pos": state.tip_pos,
            "tip_quat": state.tip_quat,
            "distance_to_target": self._distance,
            "wall_force": terms["wall_force"],
            "in_lumen": bool(self.anatomy.inside(self.breathing.to_rest(state.tip_pos)[None])[0]),
            "breathing_phase": self.breathing.phase,
            "reward_terms": terms,
            "success": loc.node == self.target,
        }

    def set_target(self, target: str) -> None:
        """Change the target mid-episode (multi-leg motion profiles); the simulation state is untouched."""
        self.target = self.tree.resolve_target(target)
        self._goal = self.anatomy.centerline.goal(self.target)
        _, self._distance = self._locate(self.scope_state())

    # -------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[object, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "target" in options:
            self.target = self.tree.resolve_target(options["target"])
            self._goal = self.anatomy.centerline.goal(self.target)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._insert_qpos] = float(self.np_random.uniform(0.0, 0.001))
        self.breathing.reset(self.data, self.np_random)
        self.appearance.reset(self.np_random, self._camera)
        mujoco.mj_forward(self.model, self.data)
        self._obs.reset()
        state = self.scope_state()
        loc, self._distance = self._locate(state)
        terms = {"progress": 0.0, "wall_penalty": 0.0, "success_bonus": 0.0, "wall_force": 0.0}
        return self._observe(state), self._info(state, loc, terms)

    def step(self, action: np.ndarray) -> tuple[object, float, bool, bool, dict[str, Any]]:
        self._apply_action(action)
        self.breathing.step(self.data, self.frame_skip)
        force = self.wall_force()
        state = self.scope_state()
        loc, distance = self._locate(state)
        terms = {"progress": 100.0 * (self._distance - distance), "wall_penalty": 0.5 * force, "wall_force": force,
                 "success_bonus": 10.0 if loc.node == self.target else 0.0}
        self._distance = distance
        info = self._info(state, loc, terms)
        reward = terms["progress"] - terms["wall_penalty"] + terms["success_bonus"]
        return self._observe(state), float(reward), bool(info["success"]), False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._last_frame if self._frame_current else self._frame()

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
