"""A scripted pick-and-place expert for LIBERO that reads privileged simulator state.

The expert drives LIBERO's 7-d delta end-effector action (``[dx, dy, dz, drx, dry, drz, gripper]``,
OSC_POSE controller, a translation of 1.0 moves the controller goal 5 cm, gripper -1 open / +1
close) with a proportional controller through a small state machine per pick-and-place subgoal::

    above object -> descend -> close -> lift -> above target -> lower -> open -> retreat

Object and target poses come from the raw robosuite observation (``<object>_pos``) and, for region
targets such as ``basket_1_contain_region`` or ``flat_stove_1_cook_region``, from the region's
MuJoCo site. The goal comes from the task's parsed BDDL problem
(``env.parsed_problem["goal_state"]``): every ``['in', obj, target]`` / ``['on', obj, target]``
predicate becomes one subgoal, solved in order. Rotation is never commanded (kept at 0).

Reaching the raw observation and the simulator from LeRobot's ``lerobot.envs.libero.LiberoEnv``:
``LiberoEnv._env`` is hf-libero's ``OffScreenRenderEnv`` (created on the first ``reset``) and its
``.env`` is the robosuite task env, which holds ``sim``, ``parsed_problem`` and the observables.
``raw_env._get_observations()`` (without ``force_update``) returns the observables' values cached by
the last ``step``/``reset`` — the same dict ``OffScreenRenderEnv.step`` returned — without
rendering again, so querying it every step is cheap. :func:`raw_env_of` and
:func:`raw_observation` wrap this.

Example:
    >>> env = LiberoEnv(suite, 0, "libero_object", obs_type="pixels_agent_pos")  # doctest: +SKIP
    >>> obs, info = env.reset()  # doctest: +SKIP
    >>> expert = ScriptedExpert.from_env(env)  # doctest: +SKIP
    >>> action = expert.act(raw_observation(env))  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from lerobot_dsvla.envs.perturbation import METRES_PER_ACTION_UNIT

MAX_LEAD = 0.05  # metres below a grasp or release point; more drives the fingers into the table or object
MAX_RELEASE_RADIUS = 0.05  # metres off the place point; the basket's opening reaches 6.1 cm from its centre

# Verified: 5 of 5 fixed initial states (0-4) solved for each listed task, physics-only rollouts,
# 90-130 steps (spatial, object, goal) and 210-240 steps (libero_10's two-object tasks). Left out:
# tasks whose goal is not pick-and-place (drawers, stove knob, pushing), and those measured to fail:
# spatial 4 (bowl in a drawer) and 6, 9; object 1 (the flat cream cheese box sits between the fingers'
# reach and its neighbours); goal 8; libero_10 1 (cream cheese), 5 (book, needs rotation), 7 (4 of 5).
SUPPORTED_TASKS: dict[str, list[int]] = {
    "libero_spatial": [0, 1, 2, 3, 5, 7, 8],
    "libero_object": [0, 2, 3, 4, 5, 6, 7, 8, 9],
    "libero_goal": [1, 2, 4, 6, 9],
    "libero_10": [0, 4, 6],
}
"""Suite -> task ids on which the expert was verified to succeed (see tests/test_expert.py)."""


def supports(suite: str, task_id: int) -> bool:
    """Whether the expert was verified on ``task_id`` of LIBERO suite ``suite``."""
    return int(task_id) in SUPPORTED_TASKS.get(suite, [])


# ---- access to the raw simulator ---------------------------------------------------------------


def raw_env_of(env: Any) -> Any:
    """Return the robosuite task env (with ``sim`` and ``parsed_problem``) behind ``env``.

    Args:
        env: LeRobot's ``LiberoEnv`` (after its first ``reset``), hf-libero's ``OffScreenRenderEnv`` /
            ``ControlEnv``, or the robosuite env itself. Gymnasium wrappers are unwrapped.

    Raises:
        ValueError: No robosuite env can be found (e.g. a ``LiberoEnv`` before its first reset).
    """
    current = env
    for _ in range(8):  # wrapper chains are short; bound the walk
        if hasattr(current, "parsed_problem") and hasattr(current, "sim"):
            return current
        if getattr(current, "_env", None) is not None:  # lerobot LiberoEnv -> OffScreenRenderEnv
            current = current._env
        elif getattr(current, "env", None) is not None:  # OffScreenRenderEnv / gym wrappers
            current = current.env
        else:
            break
    raise ValueError(
        f"No LIBERO robosuite env found behind {type(env).__name__}; a LeRobot LiberoEnv creates it on "
        "its first reset(), so call reset() first."
    )


def raw_observation(env: Any) -> dict[str, np.ndarray]:
    """The raw robosuite observation dict of the last step/reset (cached values, no re-rendering)."""
    return raw_env_of(env)._get_observations()


# ---- geometry helpers ---------------------------------------------------------------------------


def _object_bodies(model: Any, name: str) -> list[int]:
    ids = []
    for body_id in range(model.nbody):
        body_name = model.body_id2name(body_id) or ""
        if body_name == name or body_name.startswith(name + "_"):
            ids.append(body_id)
    return ids


def _world_extent(sim: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World-frame AABB (min, max) of the collision geoms of object ``name``'s bodies."""
    model, data = sim.model, sim.data
    bodies = set(_object_bodies(model, name))
    if not bodies:
        raise ValueError(f"No body named {name!r} (or '{name}_*') in the LIBERO scene.")
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for geom_id in range(model.ngeom):
        if model.geom_bodyid[geom_id] not in bodies:
            continue
        if model.geom_contype[geom_id] == 0 and model.geom_conaffinity[geom_id] == 0:
            continue  # visual-only mesh
        center_local, half = model.geom_aabb[geom_id, :3], model.geom_aabb[geom_id, 3:]
        rot = data.geom_xmat[geom_id].reshape(3, 3)
        center = data.geom_xpos[geom_id] + rot @ center_local
        half_world = np.abs(rot) @ half
        lo = np.minimum(lo, center - half_world)
        hi = np.maximum(hi, center + half_world)
    if not np.all(np.isfinite(lo)):
        raise ValueError(f"Object {name!r} has no collision geometry.")
    return lo, hi


class Phase(Enum):
    """Phases of one pick-and-place subgoal."""

    ABOVE_OBJECT = "above_object"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    ABOVE_TARGET = "above_target"
    LOWER = "lower"
    OPEN = "open"
    RETREAT = "retreat"
    DONE = "done"


@dataclass
class ExpertParams:
    """Gains, tolerances and timeouts of the scripted expert (all distances in metres)."""

    action_scale: float = (
        METRES_PER_ACTION_UNIT  # metres of controller-goal motion per unit translation action
    )
    gain: float = 1.0  # proportional gain on the position error (in action units per action_scale)
    max_action: float = 1.0  # translation action magnitude cap, free space
    max_action_fine: float = 0.5  # cap near contact (descend, lower)
    hover_height: float = 0.08  # above the grasp point before descending
    carry_clearance: float = 0.06  # carried object's bottom above the target's top while moving over
    place_clearance: float = 0.02  # carried object's bottom above the target's top when releasing
    grasp_depth: float = 0.03  # grasp this far below an object's top (capped at half its height)
    rim_depth: float = 0.015  # below a wide object's (bowl's) top when grasping its rim wall
    rim_inset: float = 0.008  # grasp point inward from a wide object's outer extent
    open_half_width: float = 0.035  # objects wider than this (half-extent along the fingers) get rim grasps
    tol_coarse: float = 0.012
    tol_fine: float = 0.006
    close_steps: int = 12
    open_steps: int = 8
    phase_timeout: int = 80
    stall_steps: int = 6  # descend/lower end early once the eef moved < stall_dist for this many steps
    stall_dist: float = 0.001
    max_regrasps: int = 3  # a missed or dropped grasp returns to the object this many times
    drop_dist: float = 0.10  # a carried object this far from its grasp offset was dropped (bowls swing)
    corridor: float = 0.12  # objects within this xy distance of the carry path must be cleared
    retreat_height: float = 0.08
    # Aim this far below the grasp point while descending (grasp_lead) and below the release point
    # while lowering (release_lead), and close or open once the end effector reaches or passes the
    # point. 0 aims at the points themselves. With a lead, a policy that learned a point a few
    # millimetres high still drives through it instead of settling just short, where the gripper's
    # trigger never comes.
    grasp_lead: float = 0.0
    release_lead: float = 0.0
    # Descend inside a cone around the grasp point's vertical: while the end effector is more than
    # tol_fine off the axis horizontally, its goal is raised descent_cone metres per metre of that
    # excess (at most hover_height), so the fingers line up before they reach the object's top instead
    # of landing on it. 0 descends straight.
    descent_cone: float = 0.0
    # Lower inside a funnel above the release point: on the way over the target the goal's height
    # above the lowered goal is place_funnel metres per metre the end effector is more than tol_coarse
    # off the place point horizontally (at most the carry height), so the carried object comes down
    # while it closes in instead of only once it is over the point. 0 moves over at carry height,
    # then lowers straight.
    place_funnel: float = 0.0
    # Open once at or below the release height within this horizontal distance of the place point
    # (it must leave the object inside the target: the basket's contain region reaches 6.1 cm from its
    # centre each way). 0 uses tol_coarse.
    release_radius: float = 0.0

    def __post_init__(self) -> None:
        for name in ("grasp_lead", "release_lead"):
            lead = getattr(self, name)
            if not np.isfinite(lead) or not 0 <= lead <= MAX_LEAD:
                raise ValueError(f"the expert's {name} must be in [0, {MAX_LEAD}] metres, got {lead!r}.")
        for name, measured_from in (("descent_cone", "the grasp axis"), ("place_funnel", "the place point")):
            slope = getattr(self, name)
            if not np.isfinite(slope) or slope < 0:
                raise ValueError(
                    f"the expert's {name} must be a finite slope >= 0 (metres of height per metre off "
                    f"{measured_from}; 0 turns it off), got {slope!r}."
                )
        if not np.isfinite(self.release_radius) or not 0 <= self.release_radius <= MAX_RELEASE_RADIUS:
            raise ValueError(
                f"the expert's release_radius must be in [0, {MAX_RELEASE_RADIUS}] metres (0 uses "
                f"tol_coarse), got {self.release_radius!r}."
            )


@dataclass
class _Subgoal:
    obj: str
    target: str
    relation: str  # "in" or "on"


class ScriptedExpert:
    """A privileged-state pick-and-place expert for LIBERO ``in`` / ``on`` goals.

    Args:
        goal_state: The task's goal predicates, e.g. ``[['in', 'alphabet_soup_1', 'basket_1_contain_region']]``.
        params: Gains, tolerances and timeouts.

    Raises:
        ValueError: A goal predicate is not ``in``/``on`` between an object and a target.
    """

    def __init__(self, goal_state: list[list[str]], params: ExpertParams | None = None) -> None:
        self.params = params or ExpertParams()
        self.subgoals: list[_Subgoal] = []
        for predicate in goal_state:
            if len(predicate) != 3 or predicate[0].lower() not in ("in", "on"):
                raise ValueError(
                    f"ScriptedExpert solves only pick-and-place goals ('in'/'on' obj target); got the "
                    f"predicate {predicate!r} in goal {goal_state!r}."
                )
            self.subgoals.append(
                _Subgoal(obj=predicate[1], target=predicate[2], relation=predicate[0].lower())
            )
        if not self.subgoals:
            raise ValueError("ScriptedExpert needs at least one goal predicate.")
        self._raw_env: Any = None

    @classmethod
    def from_env(cls, env: Any, params: ExpertParams | None = None) -> ScriptedExpert:
        """Build an expert for the task of ``env`` (already reset) and :meth:`reset` it on that env."""
        raw = raw_env_of(env)
        expert = cls(raw.parsed_problem["goal_state"], params=params)
        expert.reset(raw)
        return expert

    # -- episode state -------------------------------------------------------------------------

    def reset(self, raw_env: Any) -> None:
        """Start a new episode on ``raw_env`` (after LIBERO's reset and settle steps).

        Args:
            raw_env: Anything :func:`raw_env_of` accepts; the expert keeps the robosuite env to read
                object extents and region sites.
        """
        self._raw_env = raw_env_of(raw_env)
        sim = self._raw_env.sim
        for subgoal in self.subgoals:
            for name in (subgoal.obj, self._target_owner(subgoal.target)):
                if not _object_bodies(sim.model, name):
                    raise ValueError(f"The goal names {name!r}, which is not an object of this LIBERO scene.")
        self._index = 0
        self._phase = Phase.ABOVE_OBJECT
        self._phase_steps = 0
        self._grasp_offset: np.ndarray | None = None  # object pos - eef pos, fixed at grasp time
        self._carry_below: float = 0.0  # carried object's bottom below the eef
        self._retreat_z: float = 0.0
        self._carry_floor: float = -np.inf  # z the carried object's bottom must clear (obstacles)
        self._prev_eef: np.ndarray | None = None
        self._still_steps = 0
        self._regrasps = 0
        self._plan_grasp()

    @property
    def phase(self) -> Phase:
        """The current phase (``Phase.DONE`` once every subgoal has been placed)."""
        return self._phase

    def grasp_point(self, raw_obs: dict[str, np.ndarray]) -> np.ndarray:
        """Where the end effector closes on the current subgoal's object, in world metres."""
        obj = self.subgoals[min(self._index, len(self.subgoals) - 1)].obj
        return np.asarray(raw_obs[f"{obj}_pos"], dtype=float) + self._grasp_rel

    def object_top(self, raw_obs: dict[str, np.ndarray]) -> float:
        """The height of the current subgoal's object's top, in world metres."""
        obj = self.subgoals[min(self._index, len(self.subgoals) - 1)].obj
        return float(raw_obs[f"{obj}_pos"][2]) + self._obj_bottom_rel + self._obj_height

    def shift_grasp_point(self, offset: np.ndarray) -> None:
        """Move the current subgoal's grasp point by ``offset`` (world metres) until it is planned
        again (after a regrasp or for the next subgoal); :class:`MissedApproach` aims past an object so."""
        self._grasp_rel = self._grasp_rel + np.asarray(offset, dtype=float)

    def release_point(self, raw_obs: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        """Where the end effector opens over the current subgoal's target, and the height it carries
        the object at on the way there (world metres; meaningful once the object is grasped)."""
        p = self.params
        subgoal = self.subgoals[self._index]
        target_xy, target_top = self._target_point(raw_obs)
        offset = self._grasp_offset if self._grasp_offset is not None else np.zeros(3)
        # eef height that puts the carried object's bottom `clearance` above the target's top
        bottom_below_eef = -(offset[2] + self._obj_bottom_rel)
        carry_z = max(target_top, self._carry_floor) + p.carry_clearance + bottom_below_eef
        release = np.array([target_xy[0] - offset[0], target_xy[1] - offset[1], 0.0])
        release[2] = target_top + p.place_clearance + bottom_below_eef
        if subgoal.relation == "in":
            release[2] = min(release[2], carry_z)
        return release, float(carry_z)

    @property
    def done(self) -> bool:
        """Whether every subgoal has been executed."""
        return self._phase is Phase.DONE

    # -- geometry ------------------------------------------------------------------------------

    def _target_owner(self, target: str) -> str:
        """The object/fixture a target belongs to: a region ``basket_1_contain_region`` -> ``basket_1``."""
        model = self._raw_env.sim.model
        if _object_bodies(model, target):
            return target
        parts = target.split("_")
        for cut in range(len(parts) - 1, 0, -1):
            candidate = "_".join(parts[:cut])
            if _object_bodies(model, candidate):
                return candidate
        return target

    def _site_pos(self, name: str) -> np.ndarray | None:
        model = self._raw_env.sim.model
        try:
            site_id = model.site_name2id(name)
        except ValueError:
            return None
        return np.array(self._raw_env.sim.data.site_xpos[site_id])

    def _plan_grasp(self) -> None:
        """Fix the grasp point relative to the current subgoal's object from its geometry."""
        if self._index >= len(self.subgoals):
            return
        p = self.params
        obj = self.subgoals[self._index].obj
        sim = self._raw_env.sim
        pos = np.array(sim.data.body_xpos[_object_bodies(sim.model, obj)[0]])
        lo, hi = _world_extent(sim, obj)
        finger_axis = self._finger_axis()
        half_along_fingers = float(np.abs(finger_axis[:2]) @ ((hi - lo)[:2] / 2.0))
        height = hi[2] - lo[2]
        center = (lo + hi) / 2.0
        offset = np.zeros(3)
        offset[:2] = center[:2] - pos[:2]
        if half_along_fingers > p.open_half_width:
            # Too wide for the open gripper: put the fingers across the wall on the side along the
            # finger axis that is farther from other objects.
            radial = half_along_fingers - p.rim_inset
            options = [offset + sign * radial * finger_axis * np.array([1.0, 1.0, 0.0]) for sign in (1, -1)]
            offset = max(options, key=lambda o: self._clearance(pos + o, exclude=obj))
            grasp_z = hi[2] - p.rim_depth
        else:
            grasp_z = hi[2] - min(p.grasp_depth, height / 2.0)
        offset[2] = grasp_z - pos[2]
        self._grasp_rel = offset  # grasp point minus object pos
        self._obj_height = height
        self._obj_bottom_rel = lo[2] - pos[2]

    def _finger_axis(self) -> np.ndarray:
        """World direction along which the fingers close (gripper's local y axis)."""
        quat = self._raw_env._get_observations()["robot0_eef_quat"]  # x, y, z, w
        x, y, z, w = quat
        # second column of the rotation matrix
        axis = np.array([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])
        axis[2] = 0.0
        return axis / max(np.linalg.norm(axis), 1e-8)

    def _clearance(self, point: np.ndarray, exclude: str) -> float:
        obs = self._raw_env._get_observations()
        others = [
            obs[key][:2]
            for key in obs
            if key.endswith("_pos")
            and not key.startswith("robot")
            and "_to_" not in key
            and key != f"{exclude}_pos"
        ]
        if not others:
            return 0.0
        return float(min(np.linalg.norm(point[:2] - o) for o in others))

    def _obstacle_top(self, start: np.ndarray, end: np.ndarray, exclude: set[str]) -> float:
        """Highest top among scene objects near the straight xy path from ``start`` to ``end``."""
        env = self._raw_env
        names = list(getattr(env, "objects_dict", {}))
        top = -np.inf
        seg = end[:2] - start[:2]
        seg_len2 = max(float(seg @ seg), 1e-9)
        for name in names:
            if name in exclude:
                continue
            lo, hi = _world_extent(env.sim, name)
            center = (lo[:2] + hi[:2]) / 2.0
            t = float(np.clip((center - start[:2]) @ seg / seg_len2, 0.0, 1.0))
            radius = float(np.linalg.norm(hi[:2] - lo[:2]) / 2.0)
            if np.linalg.norm(center - (start[:2] + t * seg)) < self.params.corridor + radius:
                top = max(top, float(hi[2]))
        return top

    def _target_point(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        """Target xy position (as xyz) and the z of the target's top surface."""
        subgoal = self.subgoals[self._index]
        owner = self._target_owner(subgoal.target)
        site = self._site_pos(subgoal.target) if subgoal.target != owner else None
        if site is None:
            site = obs.get(f"{owner}_pos")
        if site is None:
            sim = self._raw_env.sim
            site = np.array(sim.data.body_xpos[_object_bodies(sim.model, owner)[0]])
        _, hi = _world_extent(self._raw_env.sim, owner)
        xy = np.array(site, dtype=float)
        if subgoal.target == owner:  # an object target: aim at its collision box centre
            lo, _ = _world_extent(self._raw_env.sim, owner)
            xy[:2] = (lo[:2] + hi[:2]) / 2.0
        return xy, float(hi[2])

    def _lost_grasp(self, eef: np.ndarray, obj_pos: np.ndarray) -> bool:
        """Whether the carried object is no longer held (only while regrasps remain)."""
        p = self.params
        if self._regrasps >= p.max_regrasps or self._grasp_offset is None:
            return False
        # Finger opening cannot tell a thin bowl wall from nothing; the object's distance can.
        return float(np.linalg.norm(obj_pos - eef - self._grasp_offset)) > p.drop_dist

    # -- control -------------------------------------------------------------------------------

    def _move(self, eef: np.ndarray, goal: np.ndarray, cap: float) -> np.ndarray:
        p = self.params
        delta = p.gain * (goal - eef) / p.action_scale
        norm = np.linalg.norm(delta)
        if norm > cap:
            delta *= cap / norm
        return delta

    def descent_goal(self, eef: np.ndarray, grasp: np.ndarray) -> np.ndarray:
        """Where the descent aims from ``eef``: ``grasp_lead`` below the grasp point, raised by the
        descent cone while the end effector is off the grasp point's vertical."""
        p = self.params
        goal = grasp - np.array([0.0, 0.0, p.grasp_lead])
        if p.descent_cone > 0:
            off_axis = float(np.linalg.norm(grasp[:2] - eef[:2])) - p.tol_fine
            goal[2] += float(np.clip(p.descent_cone * off_axis, 0.0, p.hover_height))
        return goal

    def _reached(
        self, eef: np.ndarray, point: np.ndarray, tol: float, lead: float, radius: float = 0.0
    ) -> bool:
        """Whether the end effector is within ``tol`` of ``point``, or, with a lead or a radius, no
        more than ``tol`` above it and horizontally within ``radius`` (``tol`` when 0)."""
        if np.linalg.norm(point - eef) < tol:
            return True
        if lead <= 0 and radius <= 0:
            return False
        return eef[2] < point[2] + tol and np.linalg.norm(point[:2] - eef[:2]) < (radius or tol)

    def lowering_goal(self, eef: np.ndarray, release: np.ndarray, carry_z: float) -> np.ndarray:
        """Where the carry aims from ``eef`` on the way over the target: ``release_lead`` below the
        release point, raised by the place funnel while the end effector is off the place point
        horizontally (never above ``carry_z``). Without a funnel, the carry height."""
        p = self.params
        goal = release - np.array([0.0, 0.0, p.release_lead])
        if p.place_funnel <= 0:
            goal[2] = carry_z
            return goal
        off_point = float(np.linalg.norm(release[:2] - eef[:2])) - p.tol_coarse
        goal[2] = min(goal[2] + max(p.place_funnel * off_point, 0.0), max(carry_z, goal[2]))
        return goal

    def _next(self, phase: Phase) -> None:
        self._phase = phase
        self._phase_steps = 0

    def act(self, raw_obs: dict[str, np.ndarray]) -> np.ndarray:
        """Return the next 7-d action for the raw robosuite observation ``raw_obs``.

        Args:
            raw_obs: The raw observation dict (``robot0_eef_pos``, ``<object>_pos``, ...), e.g. from
                :func:`raw_observation`.

        Returns:
            A float32 array of shape (7,) in [-1, 1]: translation, zero rotation, gripper.
        """
        if self._raw_env is None:
            raise RuntimeError("Call ScriptedExpert.reset(env) before act().")
        p = self.params
        eef = np.asarray(raw_obs["robot0_eef_pos"], dtype=float)
        translation = np.zeros(3)
        gripper = -1.0
        self._phase_steps += 1
        timed_out = self._phase_steps > p.phase_timeout
        phase = self._phase
        if self._prev_eef is not None and np.linalg.norm(eef - self._prev_eef) < p.stall_dist:
            self._still_steps += 1
        else:
            self._still_steps = 0
        self._prev_eef = eef.copy()
        stalled = self._still_steps >= p.stall_steps and self._phase_steps > p.stall_steps

        if phase is Phase.DONE:
            return np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)

        subgoal = self.subgoals[self._index]
        obj_pos = np.asarray(raw_obs[f"{subgoal.obj}_pos"], dtype=float)

        if phase in (Phase.ABOVE_OBJECT, Phase.DESCEND):
            grasp = self.grasp_point(raw_obs)
            if phase is Phase.ABOVE_OBJECT:
                goal = grasp + np.array([0.0, 0.0, p.hover_height])
                translation = self._move(eef, goal, p.max_action)
                if (
                    np.linalg.norm(goal[:2] - eef[:2]) < p.tol_coarse
                    and abs(goal[2] - eef[2]) < 0.02
                    or timed_out
                ):
                    self._next(Phase.DESCEND)
            else:
                translation = self._move(eef, self.descent_goal(eef, grasp), p.max_action_fine)
                if self._reached(eef, grasp, p.tol_fine, p.grasp_lead) or timed_out or stalled:
                    self._next(Phase.CLOSE)
        elif phase is Phase.CLOSE:
            gripper = 1.0
            translation = self._move(eef, self.grasp_point(raw_obs), p.max_action_fine)
            if self._phase_steps >= p.close_steps:
                self._grasp_offset = obj_pos - eef
                target_xy, _ = self._target_point(raw_obs)
                owner = self._target_owner(subgoal.target)
                self._carry_floor = self._obstacle_top(eef, target_xy, exclude={subgoal.obj, owner})
                self._next(Phase.LIFT)
        elif phase in (Phase.LIFT, Phase.ABOVE_TARGET, Phase.LOWER) and self._lost_grasp(eef, obj_pos):
            # Missed or dropped (e.g. the gripper was forced shut on approach): open and try again.
            self._regrasps += 1
            self._grasp_offset = None
            self._plan_grasp()
            self._next(Phase.ABOVE_OBJECT)
        elif phase in (Phase.LIFT, Phase.ABOVE_TARGET, Phase.LOWER):
            gripper = 1.0
            release, carry_z = self.release_point(raw_obs)
            if phase is Phase.LIFT:
                goal = np.array([eef[0], eef[1], max(carry_z, eef[2])])
                translation = self._move(eef, goal, p.max_action)
                if eef[2] > carry_z - 0.02 or timed_out:
                    self._next(Phase.ABOVE_TARGET)
            elif phase is Phase.ABOVE_TARGET:
                translation = self._move(eef, self.lowering_goal(eef, release, carry_z), p.max_action)
                if p.place_funnel > 0 and self._reached(
                    eef, release, p.tol_coarse, p.release_lead, p.release_radius
                ):
                    self._next(Phase.OPEN)  # the funnel brought it down within reach: let go
                elif np.linalg.norm(release[:2] - eef[:2]) < p.tol_coarse or timed_out:
                    self._next(Phase.LOWER)
            else:
                goal = release - np.array([0.0, 0.0, p.release_lead])
                translation = self._move(eef, goal, p.max_action_fine)
                if (
                    self._reached(eef, release, p.tol_coarse, p.release_lead, p.release_radius)
                    or timed_out
                    or stalled
                ):
                    self._next(Phase.OPEN)
        elif phase is Phase.OPEN:
            gripper = -1.0
            if self._phase_steps >= p.open_steps:
                self._retreat_z = eef[2] + p.retreat_height
                self._next(Phase.RETREAT)
        elif phase is Phase.RETREAT:
            goal = np.array([eef[0], eef[1], self._retreat_z])
            translation = self._move(eef, goal, p.max_action)
            if abs(self._retreat_z - eef[2]) < 0.02 or timed_out:
                self._index += 1
                self._grasp_offset = None
                if self._index >= len(self.subgoals):
                    self._next(Phase.DONE)
                else:
                    self._plan_grasp()
                    self._next(Phase.ABOVE_OBJECT)

        action = np.zeros(7, dtype=np.float32)
        action[:3] = translation
        action[6] = gripper
        return np.clip(action, -1.0, 1.0)
