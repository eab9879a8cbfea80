"""Builders shared by the tests: a tiny backbone, a tiny policy config and a LIBERO-shaped dataset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dsvla import DSVLAConfig
from lerobot_dsvla.envs.perturbation import PERTURBATION_PRESETS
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


def lerobot_train(args: list[str]) -> subprocess.CompletedProcess:
    """``lerobot-train`` in a subprocess, offline, one torch thread, output captured."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args]
    return subprocess.run(
        command, capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=900
    )


TINY_PRESET = Path(__file__).resolve().parents[1] / "configs/policy/dsvla_tiny_cpu.json"


def train_tiny(
    backbone: Path,
    dataset: Path,
    repo_id: str,
    output_dir: Path,
    batch_size: int = 4,
    extra: list[str] | None = None,
) -> subprocess.CompletedProcess:
    """Two ``lerobot-train`` steps of the tiny preset (32 neurons) on a local dataset; one checkpoint.

    ``extra`` arguments go last, so they override the preset's."""
    return lerobot_train([
        f"--config_path={TINY_PRESET}",
        f"--policy.vlm_model_name={backbone}", "--policy.head_hidden_size=32",
        f"--dataset.repo_id={repo_id}", f"--dataset.root={dataset}",
        "--steps=2", f"--batch_size={batch_size}", "--save_freq=2", "--log_freq=1",
        f"--output_dir={output_dir}", "--wandb.enable=false", *(extra or []),
    ])  # fmt: skip


def write_libero_like_dataset(
    root: Path,
    repo_id: str = "local/libero_like",
    n_episodes: int = 2,
    length: int = 24,
    image_size: int = 64,
    action_space: str = "delta",
) -> Path:
    """A local LeRobotDataset v3 with LIBERO's feature keys and smooth random trajectories.

    ``action_space="eef_target"`` labels dims 0-2 as end-effector targets, as
    ``lerobot-dsvla-record --action-space eef_target`` does."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.envs.eef_target import delta_to_eef_target

    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(image_size, action_space=action_space),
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
            # The frame's own state gives the end-effector position the target is taken from.
            label = delta_to_eef_target(action, state[:3]) if action_space == "eef_target" else action
            dataset.add_frame(
                {
                    "observation.images.image": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.images.image2": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.state": state,
                    "action": label,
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


# Benchmark cell folders as `lerobot-dsvla-benchmark` writes them, for the report and records tests.


def eval_info_json(suite: str, per_task: dict[int, list[bool]]) -> dict[str, Any]:
    """eval_info.json as lerobot 0.6.1's eval_main writes it (eval_policy_all's return value)."""
    tasks = [
        {
            "task_group": suite,
            "task_id": tid,
            "metrics": {
                "sum_rewards": [float(s) for s in succ],
                "max_rewards": [float(s) for s in succ],
                "successes": succ,
                "video_paths": [],
                "predicted_video_paths": [],
            },
        }
        for tid, succ in per_task.items()
    ]
    flat = [s for succ in per_task.values() for s in succ]
    agg = {"avg_sum_reward": 0.0, "avg_max_reward": 0.0, "pc_success": 100.0 * sum(flat) / len(flat)}
    return {
        "per_task": tasks,
        "per_group": {
            suite: {**agg, "n_episodes": len(flat), "video_paths": [], "predicted_video_paths": []}
        },
        "overall": {**agg, "n_episodes": len(flat), "eval_s": 1.0, "eval_ep_s": 0.1, "video_paths": []},
    }


def cell_json(
    policy: str,
    level: str,
    suite: str,
    task_ids: list[int],
    shard: tuple[int, int] = (0, 1),
    complete: bool = True,
    gate: bool = True,
) -> dict[str, Any]:
    """cell.json as the benchmark writes it, with the protocol that ran (here: the level's preset)."""
    return {
        "policy": policy,
        "policy_path": f"/ckpt/{policy}",
        "policy_info": {"type": "dsvla", "use_inhibitory_gate": gate, "head_type": "dendritic"},
        "level": level,
        "suite": suite,
        "task_ids": task_ids,
        "n_episodes_per_task": 5,
        "shard": list(shard),
        "protocol": PERTURBATION_PRESETS[level].to_dict(),
        "seed": 1000,
        "batch_size": 1,
        "complete": complete,
        "wall_s": 1.0,
    }


def write_cell(folder: Path, meta: dict, eval_info: dict, episodes: list[dict] | None = None) -> None:
    """Write one benchmark cell folder: cell.json, eval_info.json and optional episode records."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cell.json").write_text(json.dumps(meta))
    (folder / "eval_info.json").write_text(json.dumps(eval_info))
    if episodes:
        (folder / "episodes-task0-env0-pid1.jsonl").write_text(
            "".join(json.dumps(e) + "\n" for e in episodes)
        )


def episode_record(
    suite: str,
    task_id: int,
    seed: int | None,
    executed: list[list[float]],
    success_step: int | None,
    loop: list[float],
    inf: list[float],
) -> dict[str, Any]:
    """One episode record (a line of the benchmark's episodes-*.jsonl) under the d1 preset."""
    n = len(executed)
    return {
        "format_version": 1,
        "suite": suite,
        "task_id": task_id,
        "level": "d1",
        "protocol": PERTURBATION_PRESETS["d1"].to_dict(),
        "env_index": 0,
        "episode_key": seed,
        "seeded": seed is not None,
        "success": success_step is not None,
        "success_step": success_step,
        "n_steps": n,
        "ended_by": "terminated",
        "truncated": False,
        "eef_pos_initial": [0.0, 0.0, 0.0],
        "policy_actions": [[0.0] * 7 for _ in range(n)],
        "executed_actions": executed,
        "perturbed": [i == 1 for i in range(n)],
        "eef_pos": [[0.01 * (i + 1), 0.005 * i, 0.002 * i] for i in range(n)],
        "loop_ms": loop,
        "env_ms": [x / 2 for x in loop],
        "gap_ms": [x / 2 for x in loop],
        "inference_ms": inf,
    }
