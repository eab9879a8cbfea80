"""Temporally correlated noise on the executed translation, for recording demonstrations.

Noise injection while recording (the demonstrator acts, its executed action is jittered, its own
command is recorded) shows a cloned policy states off the demonstrator's path together with the
correction back to it. Independent per-step noise is undone by the demonstrator within a step or
two, so the arm never strays further than a few millimetres; a policy's own errors are slow drifts
of one or two centimetres. An AR(1) process with correlation ``rho`` holds its offset for about
``1 / (1 - rho)`` steps, so the arm drifts as far as a policy would and the recorded labels are the
demonstrator's recoveries from there.
"""

from typing import Any

import gymnasium as gym
import numpy as np

TRANSLATION_DIMS = slice(0, 3)


class CorrelatedTranslationNoise(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Adds AR(1) Gaussian noise to dims 0-2 of every executed action, clipped to ``[-1, 1]``.

    The noise follows ``n_t = rho * n_{t-1} + sqrt(1 - rho**2) * std * e_t`` with ``e_t`` standard
    normal and ``n_0 = std * e_0``, so every step's noise has standard deviation ``std`` whatever
    ``rho`` is; ``rho = 0`` is independent per-step noise. The generator is re-created at every
    reset from ``[seed, reset_seed]`` (``[seed, 2**31 + k]`` for the k-th reset without a seed),
    so an episode's noise depends only on the two seeds.

    Example:
        >>> class Arm(gym.Env):
        ...     observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
        ...     action_space = gym.spaces.Box(-1.0, 1.0, (7,))
        ...     def reset(self, *, seed=None, options=None):
        ...         return np.zeros(1, np.float32), {}
        ...     def step(self, action):
        ...         return np.zeros(1, np.float32), 0.0, False, False, {"executed": action}
        >>> env = CorrelatedTranslationNoise(Arm(), std=0.3, rho=0.9, seed=0)
        >>> _ = env.reset(seed=4)
        >>> executed = env.step(np.zeros(7, np.float32))[-1]["executed"]
        >>> bool((executed[3:] == 0).all()), bool((executed[:3] != 0).all())
        (True, True)
    """

    def __init__(self, env: gym.Env, std: float, rho: float, seed: int = 0) -> None:
        """Wrap ``env``.

        Args:
            env: Env with a 7-d ``Box`` action space (3 translation, 3 rotation, 1 gripper).
            std: Standard deviation of the noise at every step, in action units (> 0).
            rho: Step-to-step correlation of the noise, in ``[0, 1)``.
            seed: Base seed of the noise's generator.

        Raises:
            ValueError: If the action space is not a 7-d Box, ``std`` is not a positive finite
                number or ``rho`` is outside ``[0, 1)``.
        """
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (7,):
            raise ValueError(
                f"CorrelatedTranslationNoise needs a 7-d Box action space, but the env has {space}."
            )
        if not np.isfinite(std) or std <= 0:
            raise ValueError(f"std must be a positive finite number of action units, got {std!r}.")
        if not np.isfinite(rho) or not 0 <= rho < 1:
            raise ValueError(
                f"rho must be in [0, 1) (0: independent per-step noise; 0.9 holds an offset for about "
                f"10 steps), got {rho!r}."
            )
        gym.utils.RecordConstructorArgs.__init__(self, std=std, rho=rho, seed=seed)
        gym.ActionWrapper.__init__(self, env)
        self.std = float(std)
        self.rho = float(rho)
        self.seed = int(seed)
        self._resets = 0
        self._rng = np.random.default_rng([self.seed, 2**31])
        self._noise: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        key = seed if seed is not None else 2**31 + self._resets
        self._resets += 1
        self._rng = np.random.default_rng([self.seed, key])
        self._noise = None
        return self.env.reset(seed=seed, options=options)

    def next_noise(self) -> np.ndarray:
        """Advance the AR(1) process one step and return its 3 translation values."""
        draw = self._rng.standard_normal(3)
        if self._noise is None:
            self._noise = self.std * draw
        else:
            self._noise = self.rho * self._noise + np.sqrt(1.0 - self.rho**2) * self.std * draw
        return self._noise

    def action(self, action: np.ndarray) -> np.ndarray:
        executed = np.array(action, dtype=np.float32, copy=True)
        executed[TRANSLATION_DIMS] = np.clip(executed[TRANSLATION_DIMS] + self.next_noise(), -1.0, 1.0)
        return executed
