"""End-effector position targets as actions: a policy says where the gripper should be, not how to move.

LIBERO's operational-space controller takes a translation *delta*: the controller goal is the current
end-effector position plus :data:`~lerobot_dsvla.envs.perturbation.METRES_PER_ACTION_UNIT` metres per
action unit. A cloned policy that predicts deltas must learn the expert's feedback (move left when the
gripper is right of the object) from the state to correct its own drift; the small policies here do
not (``lerobot-dsvla-state-gain`` measures it), so their errors add up along the episode.

In the ``eef_target`` action space, dims 0-2 of an action are that controller goal itself, in world
coordinates (metres): ``target = eef + METRES_PER_ACTION_UNIT * delta``. The conversion is exact and
invertible at every step, so a dataset converts frame by frame (the frame's own state gives ``eef``;
``lerobot-dsvla-record --action-space eef_target`` records it so) and a policy's targets turn back
into the deltas the controller takes from the end effector's position when the action is executed.
A policy that predicts the demonstrations' waypoints then corrects any offset of the arm by
construction. Rotation (dims 3-5) and the gripper (dim 6) stay as they are.

DS-VLA does the conversion back in its own post-processor (``--policy.action_space=eef_target``), so
its checkpoints run in a plain LIBERO env. :class:`EefTargetActionWrapper`
(``--env.action_space=eef_target``) does it in the env instead, for any other LeRobot policy trained
on such data; never use both for one policy.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_dsvla.envs.perturbation import METRES_PER_ACTION_UNIT
from lerobot_dsvla.policies.dsvla.configuration_dsvla import ACTION_SPACES, EEF_TARGET_NAMES

TARGET_DIMS = slice(0, 3)
"""Action dims that hold the translation (delta or target); the state's dims 0-2 are the eef position."""

EEF_TARGET_ACTION_NAMES = [*EEF_TARGET_NAMES, "roll", "pitch", "yaw", "gripper"]
"""Dataset names of the action dims in the ``eef_target`` space."""


def check_action_space(action_space: str, option: str = "action_space") -> str:
    """Return ``action_space`` if it is known, else raise a ``ValueError`` that names ``option``."""
    if action_space not in ACTION_SPACES:
        raise ValueError(
            f"{option}={action_space!r} is not an action space; use one of {', '.join(ACTION_SPACES)}."
        )
    return action_space


def delta_to_eef_target(
    action: np.ndarray, eef_pos: np.ndarray, metres_per_unit: float = METRES_PER_ACTION_UNIT
) -> np.ndarray:
    """Turn a delta action into an end-effector target action.

    Args:
        action: Delta actions ``[..., 7]`` (translation in action units in dims 0-2).
        eef_pos: End-effector positions ``[..., 3]`` in metres, at the frames the actions were taken.
        metres_per_unit: Controller-goal motion per translation action unit.

    Returns:
        A copy with dims 0-2 replaced by ``eef_pos + metres_per_unit * action[..., 0:3]``.
    """
    action = np.asarray(action)
    out = action.copy()
    out[..., TARGET_DIMS] = np.asarray(eef_pos, dtype=np.float64) + metres_per_unit * action[..., TARGET_DIMS]
    return out.astype(action.dtype, copy=False)


def eef_target_to_delta(
    action: np.ndarray,
    eef_pos: np.ndarray,
    metres_per_unit: float = METRES_PER_ACTION_UNIT,
    max_delta: float | None = 1.0,
) -> np.ndarray:
    """Turn an end-effector target action into the delta action the controller takes.

    Args:
        action: Target actions ``[..., 7]`` (world positions in metres in dims 0-2).
        eef_pos: The end effector's current positions ``[..., 3]`` in metres.
        metres_per_unit: Controller-goal motion per translation action unit.
        max_delta: Clip the translation to ``[-max_delta, max_delta]`` (LIBERO clips to 1 anyway);
            None leaves it unclipped, which makes this the exact inverse of :func:`delta_to_eef_target`.

    Returns:
        A copy with dims 0-2 replaced by ``(target - eef_pos) / metres_per_unit``.
    """
    action = np.asarray(action)
    out = action.copy()
    delta = (
        action[..., TARGET_DIMS].astype(np.float64) - np.asarray(eef_pos, dtype=np.float64)
    ) / metres_per_unit
    if max_delta is not None:
        delta = np.clip(delta, -max_delta, max_delta)
    out[..., TARGET_DIMS] = delta
    return out.astype(action.dtype, copy=False)


class EefTargetActionWrapper(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Let a LIBERO env take end-effector position targets in action dims 0-2.

    Each ``step`` reads the end effector's position from the simulator, converts the target to the
    controller's delta with :func:`eef_target_to_delta` and steps the wrapped env with it. Wrap the
    env *outside* any action perturbation, so the perturbation still acts on the deltas the
    controller executes.

    Args:
        env: A LeRobot ``LiberoEnv`` (or a wrapper of one) with a 7-d ``Box`` action space.
        metres_per_unit: Controller-goal motion per translation action unit.
        eef_position: Callable giving the current end-effector position from ``env``; defaults to the
            robosuite observation ``robot0_eef_pos`` (the first three dims of LIBERO's state).

    Raises:
        ValueError: If the action space is not a 7-d Box.
    """

    def __init__(
        self,
        env: gym.Env,
        metres_per_unit: float = METRES_PER_ACTION_UNIT,
        eef_position: Any = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, metres_per_unit=metres_per_unit)
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (7,):
            raise ValueError(f"EefTargetActionWrapper needs a 7-d Box action space, got {space}.")
        low, high = space.low.copy(), space.high.copy()
        low[TARGET_DIMS], high[TARGET_DIMS] = -np.inf, np.inf
        self.action_space = gym.spaces.Box(low, high, dtype=space.dtype)
        self.metres_per_unit = float(metres_per_unit)
        self._eef_position = eef_position or _simulator_eef_position

    def action(self, action: Any) -> np.ndarray:
        return eef_target_to_delta(
            np.asarray(action, dtype=np.float32), self._eef_position(self.env), self.metres_per_unit
        )


def _simulator_eef_position(env: gym.Env) -> np.ndarray:
    from lerobot_dsvla.experts.pick_place import raw_observation

    return np.asarray(raw_observation(env)["robot0_eef_pos"], dtype=np.float64)
