"""Fewer renders: video frames from the last observation, and blank cameras for state-only drivers."""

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


_BLANK_MARK = "_lerobot_dsvla_blank"


def blank_camera_images(env: Any) -> int:
    """Stop a LIBERO env rendering its cameras: their observations become black frames.

    For a driver that reads privileged simulator state only (the scripted expert), the two camera
    renders are nearly all of an env step on a CPU, and nothing looks at them. Each camera
    observable of the robosuite env keeps its name, shape and dtype, so LeRobot's ``LiberoEnv``
    formats its observations as before; only the pixels are zeros. Rendering never writes to the
    simulator's state, so the physics, and every episode, are those of a rendering env.

    A hard reset rebuilds the robosuite env and its observables, so call this again after a reset
    (it is idempotent: observables already blank are left as they are).

    Args:
        env: A LeRobot ``LiberoEnv`` after its first reset, or any env :func:`raw_env_of` unwraps.

    Returns:
        How many camera observables were made blank by this call.
    """
    from robosuite.utils.observables import sensor

    from lerobot_dsvla.experts.pick_place import raw_env_of

    blanked = 0
    for observable in raw_env_of(env)._observables.values():
        if observable.modality != "image" or getattr(observable._sensor, _BLANK_MARK, False):
            continue
        frame = np.zeros(observable._data_shape, dtype=np.uint8)

        @sensor(modality="image")
        def blank(obs_cache: dict, frame: np.ndarray = frame) -> np.ndarray:
            return frame

        setattr(blank, _BLANK_MARK, True)
        observable.set_sensor(blank)
        blanked += 1
    return blanked
