"""Evaluate the scripted expert on ``libero_perturbed`` as a reference row of the benchmark.

The expert reads privileged simulator state, so it is not a LeRobot policy and ``lerobot-eval``
cannot drive it. This module runs it on exactly the env ``lerobot-eval`` builds (same config,
same wrappers: perturbation, episode recorder), with the same seeding (episode ``i`` resets with
``seed + i``, LIBERO's fixed initial states in order), and writes an ``eval_info.json`` in
``lerobot-eval``'s format. It accepts the subset of ``lerobot-eval`` arguments the benchmark
passes: ``--env.*``, ``--eval.n_episodes``, ``--seed`` and ``--output_dir`` (others are ignored).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _split_arguments(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    env_args, other = [], {}
    for arg in argv:
        if not arg.startswith("--") or "=" not in arg:
            raise SystemExit(f"expert_eval: arguments must look like --key=value, got {arg!r}")
        key, value = arg[2:].split("=", 1)
        if key.startswith("env.") and key != "env.type":
            env_args.append(f"--{key[4:]}={value}")
        else:
            other[key] = value
    return env_args, other


def evaluate_expert(env_cfg: Any, n_episodes: int, seed: int, output_dir: Path) -> dict[str, Any]:
    """Roll out the expert on every task of ``env_cfg`` and write ``eval_info.json``.

    Returns:
        The eval info dict (``per_task``, ``per_group``, ``overall``), as lerobot-eval writes it.
    """
    from lerobot_dsvla.envs.rendering import blank_camera_images
    from lerobot_dsvla.experts import ScriptedExpert, raw_observation

    start = time.perf_counter()
    envs = env_cfg.create_envs(n_envs=1, use_async_envs=False)
    per_task = []
    for suite, tasks in envs.items():
        for task_id, vec_env in tasks.items():
            env = vec_env.envs[0]
            horizon = env_cfg.horizon_for(suite)
            successes, rewards = [], []
            for episode in range(n_episodes):
                env.reset(seed=seed + episode)
                # The expert never looks at the cameras: skip their renders (a reset may rebuild them).
                blank_camera_images(env)
                expert = ScriptedExpert.from_env(env)
                success, total = False, 0.0
                for _ in range(horizon):
                    _, reward, terminated, truncated, info = env.step(expert.act(raw_observation(env)))
                    total += float(reward)
                    success = success or bool(info.get("is_success", False))
                    if terminated or truncated:
                        break
                successes.append(success)
                rewards.append(total)
            vec_env.close()
            per_task.append(
                {
                    "task_group": suite,
                    "task_id": task_id,
                    "metrics": {
                        "sum_rewards": rewards,
                        "max_rewards": rewards,
                        "successes": successes,
                        "video_paths": [],
                    },
                }
            )
    elapsed = time.perf_counter() - start
    per_group: dict[str, Any] = {}
    for suite in envs:
        flags = [s for t in per_task if t["task_group"] == suite for s in t["metrics"]["successes"]]
        per_group[suite] = {
            "pc_success": float(np.mean(flags) * 100),
            "n_episodes": len(flags),
            "video_paths": [],
        }
    every = [s for t in per_task for s in t["metrics"]["successes"]]
    info = {
        "per_task": per_task,
        "per_group": per_group,
        "overall": {
            "pc_success": float(np.mean(every) * 100),
            "n_episodes": len(every),
            "eval_s": elapsed,
            "eval_ep_s": elapsed / max(1, len(every)),
            "video_paths": [],
        },
    }
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "eval_info.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def main(argv: list[str] | None = None) -> None:
    """Entry point: ``python -m lerobot_dsvla.benchmark.expert_eval --env.task=... --output_dir=...``."""
    import draccus

    import lerobot_dsvla  # noqa: F401 - registers the env type
    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig

    env_args, other = _split_arguments(list(sys.argv[1:] if argv is None else argv))
    env_cfg = draccus.parse(config_class=LiberoPerturbedEnvConfig, args=env_args)
    if "output_dir" not in other:
        raise SystemExit("expert_eval: --output_dir=DIR is required")
    info = evaluate_expert(
        env_cfg,
        n_episodes=int(other.get("eval.n_episodes", 50)),
        seed=int(other.get("seed", 1000)),
        output_dir=Path(other["output_dir"]),
    )
    print(json.dumps(info["overall"]))


if __name__ == "__main__":
    main()
