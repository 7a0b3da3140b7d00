"""The oracle: a privileged policy that follows the centerline to the target with the real actuators.

It reads simulator ground truth (tip pose, the anatomy's labelled centerline), so it proves that an
anatomy is traversable by the physical scope and records datasets with sensible motion; it is never an
observation-only agent. Control: aim at a look-ahead point on the centerline route (up to the common
ancestor, then down to the target), steer the bending section with a PI law on the angle between the
camera axis and that point (tendon force sets curvature, so holding an angle needs the integral), insert
while aligned, retract when the point is behind the tip. When the scope is stuck against the wall it
backs off while rolling (alternating the direction between attempts), as a bronchoscopist rotates the
scope to free a jammed tip: the bending plane then meets the junction from another side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.bronchoscopy_env import BronchoscopyEnv


@dataclass
class OracleGains:
    """Controller constants (dimensionless unless stated)."""

    lookahead: float = 0.007  # metres along the route
    speed: float = 1.0  # fraction of the insertion actuator's speed used when aligned
    kp: float = 0.6
    ki: float = 0.12
    align_power: float = 4.0  # insertion speed scales with cos(angle error) ** align_power
    stuck_force: float = 0.25  # newtons of wall force that, with no progress, count as stuck
    backoff_steps: int = 12


class OraclePolicy:
    """Follows the route to ``env.target``; call :meth:`reset` at each episode start."""

    def __init__(self, env: BronchoscopyEnv, gains: OracleGains | None = None) -> None:
        self.env = env
        self.gains = gains or OracleGains()
        self.reset()

    def reset(self) -> None:
        self._integral = np.zeros(2)
        self._backoff = 0
        self._stalled = 0
        self._attempts = 0
        self._last_distance: float | None = None

    def _aim_point(self, tip: np.ndarray) -> np.ndarray:
        cl = self.env.anatomy.centerline
        route = cl.route(cl.locate(tip), cl.goal(self.env.target))
        if len(route) < 2:
            return route[-1]
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        i = int(np.searchsorted(arc, self.gains.lookahead))
        if i >= len(route):
            # Near the goal: keep aiming ahead along the target branch's own axis.
            direction = route[-1] - route[max(0, len(route) - 6)]
            n = np.linalg.norm(direction)
            return route[-1] + (direction / n * self.gains.lookahead if n > 0 else 0.0)
        return route[i]

    def act(self) -> np.ndarray:
        """The next action from the current simulator state."""
        env, g = self.env, self.gains
        cam = env.data.cam(env.layout.camera)
        tip = cam.xpos.copy()
        rot = cam.xmat.reshape(3, 3)
        # the centerline is in the airway's rest frame; with breathing the airway moves under it
        aim = env.breathing.to_world(self._aim_point(env.breathing.to_rest(tip)))
        v = rot.T @ (aim - tip)
        forward = -v[2]
        angles = np.arctan2(v[:2], max(forward, 1e-6)) if forward > 0 else np.sign(v[:2]) * np.pi / 2
        err = float(np.linalg.norm(angles))

        distance = env.distance_to_target
        progressing = self._last_distance is None or distance < self._last_distance - 1e-4
        self._last_distance = distance
        force = env.wall_force()
        self._stalled = self._stalled + 1 if (force > g.stuck_force and not progressing) else 0
        if self._stalled > 8:
            self._backoff, self._stalled = g.backoff_steps, 0
            self._attempts += 1

        self._integral = np.clip(self._integral + g.ki * angles, -1.0, 1.0)
        bend = np.clip(g.kp * angles + self._integral, -1.0, 1.0)
        if self._backoff > 0:
            self._backoff -= 1
            roll = 1.0 if self._attempts % 2 else -1.0
            return np.array([-0.6, bend[0], bend[1], roll], dtype=np.float32)
        if forward <= 0:
            # The route runs behind the camera (wrong branch, or past a turn): back out, straightening.
            self._integral *= 0.9
            return np.array([-1.0, 0.5 * bend[0], 0.5 * bend[1], 0.0], dtype=np.float32)
        speed = g.speed * float(np.cos(min(err, np.pi / 2)) ** g.align_power)
        return np.array([speed, bend[0], bend[1], 0.0], dtype=np.float32)


def drive_to(env: BronchoscopyEnv, target: str, *, seed: int = 0, max_steps: int = 1500) -> tuple[dict, bool]:
    """Reset ``env`` for ``target`` and let the oracle drive until success or ``max_steps``.

    Returns the last step's info and whether the tip stayed inside the lumen on every step.
    """
    _, info = env.reset(seed=seed, options={"target": target})
    oracle = OraclePolicy(env)
    inside = bool(info["in_lumen"])
    for _ in range(max_steps):
        _, _, terminated, _, info = env.step(oracle.act())
        inside &= bool(info["in_lumen"])
        if terminated:
            break
    return info, inside
