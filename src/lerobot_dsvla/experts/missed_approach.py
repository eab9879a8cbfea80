"""A driver that misses the grasp on purpose, so demonstrations show the recovery from a missed grasp.

A cloned policy that misjudges where the object is by a centimetre or two brings the open fingers
down onto the object's top, where the scripted expert never goes, and it has never been shown what to
do there. :class:`MissedApproach` drives the first approach of an episode to a grasp point moved
``distance`` metres past the object along the direction the arm comes from, and descends straight
onto it. As soon as the fingers are down at the object's top (or the descent ends otherwise), it
hands over to the labelling :class:`~lerobot_dsvla.experts.ScriptedExpert`, which drives
the rest of the episode. The expert labels every step, the driven ones included, so the dataset holds
its correction (rise, line up, descend again) from exactly the states a policy's miss leads to.

Example:
    >>> miss = MissedApproach.from_env(env, params, distance=0.025)  # doctest: +SKIP
    >>> label = expert.act(raw)  # doctest: +SKIP
    >>> executed = miss.act(raw)  # None once the miss has handed over  # doctest: +SKIP
    >>> executed = label if executed is None else executed  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from lerobot_dsvla.experts.pick_place import ExpertParams, Phase, ScriptedExpert, raw_env_of, raw_observation

MAX_MISS_DISTANCE = 0.05
"""Metres past the grasp point at most; farther, the fingers come down on the table beside the object."""

LANDED_HEIGHT = 0.008
"""The fingers have landed once the end effector is this far above the object's top or lower."""

_MISSING_PHASES = (Phase.ABOVE_OBJECT, Phase.DESCEND)


class MissedApproach:
    """Drives an episode's first approach past the object and down onto it, then hands over.

    Args:
        goal_state: The task's goal predicates (as for :class:`~lerobot_dsvla.experts.ScriptedExpert`).
        params: The labelling expert's parameters; the miss uses its gains and heights with a straight
            descent (no descent cone, no grasp lead), as a policy that believes it is on the axis would.
        distance: Metres past the first object's grasp point, horizontally, along the direction from
            the end effector's position at reset to that point.

    Attributes:
        miss_point: Where the miss aims its grasp (world metres), set by :meth:`reset`.

    Raises:
        ValueError: ``distance`` is not in ``(0, MAX_MISS_DISTANCE]``, or a goal predicate is not
            pick-and-place.
    """

    def __init__(self, goal_state: list[list[str]], params: ExpertParams, distance: float) -> None:
        if not np.isfinite(distance) or not 0 < distance <= MAX_MISS_DISTANCE:
            raise ValueError(
                f"a missed approach's distance must be in (0, {MAX_MISS_DISTANCE}] metres past the grasp "
                f"point, got {distance!r}."
            )
        self.distance = float(distance)
        straight = replace(params, descent_cone=0.0, grasp_lead=0.0)
        self._expert = ScriptedExpert(goal_state, straight)
        self._driving = False
        self.miss_point: np.ndarray | None = None

    @classmethod
    def from_env(cls, env: Any, params: ExpertParams, distance: float) -> MissedApproach:
        """Build a miss for the task of ``env`` (already reset) and :meth:`reset` it on that env."""
        raw = raw_env_of(env)
        miss = cls(raw.parsed_problem["goal_state"], params, distance)
        miss.reset(raw)
        return miss

    def reset(self, raw_env: Any) -> None:
        """Start a new episode on ``raw_env``: aim ``distance`` past the first grasp point."""
        self._expert.reset(raw_env)
        obs = raw_observation(raw_env)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
        approach = self._expert.grasp_point(obs)[:2] - eef[:2]
        norm = float(np.linalg.norm(approach))
        direction = approach / norm if norm > 1e-6 else np.array([1.0, 0.0])
        self._expert.shift_grasp_point(np.array([*(self.distance * direction), 0.0]))
        self.miss_point = self._expert.grasp_point(obs)
        self._driving = True

    @property
    def driving(self) -> bool:
        """Whether the miss still drives (until the fingers are down at the object's top)."""
        return self._driving

    def act(self, raw_obs: dict[str, np.ndarray]) -> np.ndarray | None:
        """The action that executes the miss, or ``None`` once it has handed over for good.

        Args:
            raw_obs: The raw observation dict (as for :meth:`ScriptedExpert.act`).

        Returns:
            A float32 array of shape (7,) in [-1, 1] with the gripper open, or ``None``.
        """
        if not self._driving:
            return None
        eef_z = float(raw_obs["robot0_eef_pos"][2])
        landed = (
            self._expert.phase is Phase.DESCEND and eef_z < self._expert.object_top(raw_obs) + LANDED_HEIGHT
        )
        action = self._expert.act(raw_obs)
        if landed or self._expert.phase not in _MISSING_PHASES:
            self._driving = False  # down at the object's top, or the descent ended some other way
            return None
        return action
