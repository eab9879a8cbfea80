"""Builders shared by the tests: a tiny backbone, a tiny policy config and a LIBERO-shaped dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dsvla import DSVLAConfig
from lerobot_dsvla.tools.record import FPS, dataset_features

TASK = "put the black bowl on the plate"


def libero_policy_features(image_size: int = 64) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """Input and output features of LeRobot's LIBERO env / datasets."""
    inputs = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (7,))}


def tiny_config(backbone: Path, **overrides) -> DSVLAConfig:
    """A DS-VLA config small enough for CPU tests, on the tiny backbone."""
    inputs, outputs = libero_policy_features()
    fields = {
        "vlm_model_name": str(backbone),
        "input_features": inputs,
        "output_features": outputs,
        "device": "cpu",
        "push_to_hub": False,
        "image_size": 56,
        "vlm_layers": [-1],  # The 2-layer backbone has no hidden_states[-6:-1].
        "query_dim": 32,
        "query_num_heads": 4,
        "gru_hidden_size": 16,
        "film_proj_dim": 16,
        "head_hidden_size": 48,
    }
    fields.update(overrides)
    return DSVLAConfig(**fields)


def random_batch(batch_size: int = 2, image_size: int = 64, history: int = 16, chunk: int = 8, seed: int = 0):
    """A training batch shaped as LeRobot's dataloader gives it for DS-VLA."""
    gen = torch.Generator().manual_seed(seed)
    return {
        "observation.images.image": torch.rand(batch_size, 3, image_size, image_size, generator=gen),
        "observation.images.image2": torch.rand(batch_size, 3, image_size, image_size, generator=gen),
        "observation.state": torch.randn(batch_size, history, 8, generator=gen),
        "action": torch.rand(batch_size, chunk, 7, generator=gen) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, chunk, dtype=torch.bool),
        "task": [TASK] * batch_size,
    }


def write_libero_like_dataset(
    root: Path,
    repo_id: str = "local/libero_like",
    n_episodes: int = 2,
    length: int = 24,
    image_size: int = 64,
) -> Path:
    """A local LeRobotDataset v3 with LIBERO's feature keys and smooth random trajectories."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(image_size),
        root=root,
        robot_type="panda",
        use_videos=False,
    )
    rng = np.random.default_rng(0)
    for _ in range(n_episodes):
        state = rng.normal(size=8).astype(np.float32)
        for _ in range(length):
            action = np.clip(rng.normal(scale=0.3, size=7), -1, 1).astype(np.float32)
            action[6] = 1.0 if rng.random() > 0.5 else -1.0
            state = (state + 0.05 * np.concatenate([action, [action[6]]])).astype(np.float32)
            dataset.add_frame(
                {
                    "observation.images.image": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.images.image2": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.state": state,
                    "action": action,
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


FAKE_ENV_HORIZON = 60


class RecordingEnv(gym.Env):
    """7-d Box actions; stores every action it receives; consumes its own generator in every step."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, max_episode_steps: int = FAKE_ENV_HORIZON, action_dim: int = 7) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), dtype=np.float32)
        self._max_episode_steps = max_episode_steps
        self.actions: list[np.ndarray] = []
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {"reset_info": 1}

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        self._t += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, 0.0, self._t >= self._max_episode_steps, False, {"inner": 1}


class TinyArm(gym.Env):
    """Moves eef by 0.01 * action[:3]; succeeds after ``k`` steps (never if k is None)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, k: int | None = 3, horizon: int = 100, fake_perturbation: bool = False, eef: bool = True
    ):
        self.k, self.horizon, self.fake, self.eef = k, horizon, fake_perturbation, eef
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "robot_state": gym.spaces.Dict(
                    {"eef": gym.spaces.Dict({"pos": gym.spaces.Box(-10, 10, (3,), np.float64)})}
                )
            }
        )
        self.t = 0
        self.pos = np.zeros(3)

    def _obs(self) -> dict[str, Any]:
        return {"robot_state": {"eef": {"pos": self.pos.copy()}}} if self.eef else {"robot_state": {}}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        self.pos = np.array([0.1, 0.2, 0.3])
        return self._obs(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, np.float32)
        info: dict[str, Any] = {}
        executed = action
        if self.fake:
            active = 1 <= self.t < 3
            executed = action + (0.5 if active else 0.0)
            info["perturbation"] = {
                "active": np.bool_(active),
                "step": np.int64(self.t),
                "window_step": np.int64(self.t - 1 if active else -1),
                "policy_action": action.copy(),
                "executed_action": executed.astype(np.float32),
            }
        self.t += 1
        self.pos = self.pos + 0.01 * executed[:3]
        success = self.k is not None and self.t >= self.k
        info["is_success"] = success
        return self._obs(), 0.0, success, self.t >= self.horizon and not success, info
