"""A curriculum over target depth for ``python -m agents.train --curriculum``.

The training targets are grouped by their depth in the airway tree (edges from the root, TRA:
:func:`depth_groups`), shallowest first. Training starts with the shallowest group; when the success rate
over the last ``window`` finished training episodes of the current stage reaches ``threshold``, the next
depth's targets are added, and from then on targets of every unlocked depth are drawn
(:class:`DepthCurriculum`). An episode counts for the stage its target was drawn in, so the episodes that
were under way when the stage changed do not count for the new one.

Defaults: :data:`DEFAULT_WINDOW` = 50 episodes puts the standard error of the rolling rate near the
threshold at about 0.06 (sqrt(0.7 * 0.3 / 50)), and :data:`DEFAULT_THRESHOLD` = 0.7 moves on once most
episodes of the stage reach their target, without waiting for the last hard ones; neither is tuned on any
anatomy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from localization.tree import AirwayTree

DEFAULT_WINDOW = 50
DEFAULT_THRESHOLD = 0.7
STATE_VERSION = 1


class CurriculumStateError(ValueError):
    """A saved curriculum state that does not fit the run (other targets, other settings, unreadable)."""


def target_depth(target: str, tree: AirwayTree) -> int:
    """Edges from the root of ``tree`` to ``target``: 1 for LMB (the tree's level, which counts the root as 1)."""
    return tree.level(target) - 1


def depth_groups(targets: Sequence[str], tree: AirwayTree) -> list[tuple[int, tuple[str, ...]]]:
    """``targets`` grouped by depth, shallowest first, each group in the order ``targets`` gives."""
    by_depth: dict[int, list[str]] = {}
    for t in targets:
        by_depth.setdefault(target_depth(t, tree), []).append(t)
    return [(d, tuple(by_depth[d])) for d in sorted(by_depth)]


def curriculum_file(checkpoint: Path) -> Path:
    """Where the curriculum state of a checkpoint ``ppo_<N>_steps.zip`` is kept: ``ppo_<N>_steps.curriculum.json``."""
    return checkpoint.with_suffix(".curriculum.json")


@dataclass
class DepthCurriculum:
    """The stage of a depth curriculum and the successes it is judged on (see the module's docstring).

    ``groups[k]`` are the targets at ``depths[k]``; stage ``k`` draws from ``groups[0..k]``. ``recent`` holds
    the outcomes of the last (at most ``window``) finished episodes of the current stage, ``advances`` the
    environment steps and episode count at which each later stage began."""

    depths: tuple[int, ...]
    groups: tuple[tuple[str, ...], ...]
    window: int = DEFAULT_WINDOW
    threshold: float = DEFAULT_THRESHOLD
    stage: int = 0
    recent: list[bool] = field(default_factory=list)
    episodes: int = 0
    advances: list[dict[str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.groups or len(self.groups) != len(self.depths) or not all(self.groups):
            raise ValueError("a curriculum needs at least one non-empty group of targets, one depth each")
        if self.window < 1 or not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"window must be >= 1 and threshold in [0, 1], got {self.window} and {self.threshold}")
        if not 0 <= self.stage < len(self.groups):
            raise ValueError(f"stage {self.stage} outside 0-{len(self.groups) - 1}")

    @classmethod
    def for_targets(
        cls,
        targets: Sequence[str],
        tree: AirwayTree,
        window: int = DEFAULT_WINDOW,
        threshold: float = DEFAULT_THRESHOLD,
    ) -> DepthCurriculum:
        """The curriculum over ``targets`` at stage 0, grouped by their depth in ``tree``."""
        groups = depth_groups(targets, tree)
        return cls(tuple(d for d, _ in groups), tuple(g for _, g in groups), window, threshold)

    @property
    def unlocked(self) -> list[str]:
        """The targets drawn at the current stage: those of every depth up to the stage's."""
        return [t for group in self.groups[: self.stage + 1] for t in group]

    @property
    def depth(self) -> int:
        """The deepest unlocked depth."""
        return self.depths[self.stage]

    @property
    def final(self) -> bool:
        """Whether every depth is unlocked (the curriculum advances no further)."""
        return self.stage == len(self.groups) - 1

    @property
    def success_rate(self) -> float | None:
        """The success rate over the recent episodes of the current stage (None before the first)."""
        return sum(self.recent) / len(self.recent) if self.recent else None

    def _needed(self) -> int:
        """Successes among ``window`` episodes that reach ``threshold`` (an integer count: no rounding drift)."""
        return max(0, math.ceil(self.threshold * self.window - 1e-9))

    def record(self, success: bool, steps: int = 0) -> bool:
        """Count one finished episode of the current stage (``steps``: the environment steps done, kept with
        an advance); True when it moves the curriculum to the next stage. The rolling window restarts there."""
        self.episodes += 1
        self.recent.append(bool(success))
        del self.recent[: -self.window]
        if self.final or len(self.recent) < self.window or sum(self.recent) < self._needed():
            return False
        self.stage += 1
        self.recent = []
        self.advances.append({"stage": self.stage, "steps": int(steps), "episodes": self.episodes})
        return True

    def state_dict(self) -> dict[str, Any]:
        """The whole state as JSON-friendly values (:meth:`from_state` makes it again)."""
        return {
            "version": STATE_VERSION,
            "depths": list(self.depths),
            "groups": [list(g) for g in self.groups],
            "window": self.window,
            "threshold": self.threshold,
            "stage": self.stage,
            "depth": self.depth,
            "unlocked": self.unlocked,
            "success_rate": self.success_rate,
            "recent": [bool(r) for r in self.recent],
            "episodes": self.episodes,
            "advances": [dict(a) for a in self.advances],
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> DepthCurriculum:
        """The curriculum :meth:`state_dict` saved; :class:`CurriculumStateError` when it is not one."""
        try:
            if state.get("version") != STATE_VERSION:
                raise ValueError(f"version {state.get('version')!r}, not {STATE_VERSION}")
            return cls(
                depths=tuple(int(d) for d in state["depths"]),
                groups=tuple(tuple(str(t) for t in g) for g in state["groups"]),
                window=int(state["window"]),
                threshold=float(state["threshold"]),
                stage=int(state["stage"]),
                recent=[bool(r) for r in state["recent"]][-int(state["window"]) :],
                episodes=int(state["episodes"]),
                advances=[{k: int(v) for k, v in a.items()} for a in state["advances"]],
            )
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise CurriculumStateError(f"not a curriculum state ({exc})") from None

    def check_fits(self, other: DepthCurriculum) -> None:
        """Raise :class:`CurriculumStateError` unless ``other`` (a fresh curriculum for this run) has the
        same groups, window and threshold: a resumed run must go on with the curriculum it saved."""
        for name in ("depths", "groups", "window", "threshold"):
            if getattr(self, name) != getattr(other, name):
                raise CurriculumStateError(
                    f"saved curriculum {name} {getattr(self, name)} differ from this run's {getattr(other, name)}"
                )
