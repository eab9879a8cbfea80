"""Video frames from the last observation instead of a second render."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class LastObservationFrameWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Serve ``render()`` from the camera image of the last observation.

    LeRobot's ``LiberoEnv.render()`` asks robosuite for fresh observations, which renders every
    camera again: on a CPU that doubles the cost of each recorded step. The frame it returns is the
    first camera of the current observation, flipped in both axes; this wrapper returns exactly that
    from the observation it already has.

    Args:
        env: A LeRobot ``LiberoEnv`` (observations with a ``"pixels"`` dict).
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self._frame: np.ndarray | None = None

    def _keep(self, observation: Any) -> None:
        pixels = observation.get("pixels") if isinstance(observation, dict) else None
        if isinstance(pixels, dict) and pixels:
            self._frame = np.asarray(next(iter(pixels.values())))[::-1, ::-1]

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        self._keep(observation)
        return observation, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._keep(observation)
        return observation, reward, terminated, truncated, info

    def render(self) -> Any:
        if self._frame is None:
            return self.env.render()
        return self._frame.copy()
