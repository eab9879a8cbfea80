"""The closed-loop action perturbation on any Gymnasium env with LIBERO's 7-d actions.

Run: ``python examples/perturbation_wrapper.py``. A toy env stands in for a robot here; on LIBERO
use ``lerobot-eval --env.type=libero_perturbed --env.perturb=d2`` (or wrap LeRobot's LiberoEnv).
"""

import gymnasium as gym
import numpy as np

from lerobot_dsvla.envs import PERTURBATION_PRESETS, ActionPerturbationWrapper


class ToyArm(gym.Env):
    """A point that integrates translation commands (1.0 = 5 cm) with a binary gripper."""

    action_space = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = np.zeros(3)
        return np.zeros(4, dtype=np.float32), {}

    def step(self, action):
        self.pos += 0.05 * np.asarray(action[:3])
        return np.append(self.pos, action[6]).astype(np.float32), 0.0, False, False, {}


def main() -> None:
    print({level: (p.start, p.end) for level, p in PERTURBATION_PRESETS.items()})
    env = ActionPerturbationWrapper(ToyArm(), "d2")
    env.reset(seed=1000)  # the perturbation's generator is keyed by this seed
    policy_action = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0, -1.0], dtype=np.float32)
    for step in range(40):
        _, _, _, _, info = env.step(policy_action)
        applied = info["perturbation"]
        if step in (9, 10, 19, 20, 27, 28, 35):
            print(
                f"step {step:2d} active={bool(applied['active'])} executed={np.round(applied['executed_action'], 3)}"
            )


if __name__ == "__main__":
    main()
