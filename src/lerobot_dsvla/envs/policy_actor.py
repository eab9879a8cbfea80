"""A LeRobot policy checkpoint acting in one LIBERO env, through ``lerobot-eval``'s own pipeline.

The recorder uses it to roll a trained policy out while the scripted expert labels every visited
state (DAgger-style data collection): the policy chooses where the arm goes, the expert says what
it should have done there. Observations and actions pass through exactly the steps of LeRobot's
``rollout``: the env processor (already applied by the caller), the policy's saved preprocessor,
``select_action`` (so action chunking and its queue behave as in evaluation), the postprocessor
and the env's action postprocessor.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def require_checkpoint(pretrained_path: str | Path) -> Path:
    """The checkpoint folder as a path, once it is known to hold a policy ``config.json``.

    Raises:
        FileNotFoundError: ``pretrained_path`` has no ``config.json``.
    """
    path = Path(pretrained_path).expanduser()
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"{path} is not a policy checkpoint (no config.json). Pass a pretrained_model folder, e.g. "
            "outputs/train/RUN/checkpoints/last/pretrained_model."
        )
    return path


class PolicyActor:
    """Load a ``pretrained_model`` folder (any LeRobot policy type) and act on processed observations.

    Args:
        pretrained_path: A ``pretrained_model`` folder, e.g.
            ``outputs/train/run/checkpoints/last/pretrained_model``.
        env_cfg: The LeRobot env config the observations come from (gives the policy its features
            and the action postprocessor, as in ``lerobot-eval``).
        device: Torch device of the policy.
        overrides: Policy config fields replaced after loading (e.g. ``{"n_action_steps": 1}``), as
            ``lerobot-eval --policy.FIELD=VALUE`` would.

    Raises:
        FileNotFoundError: ``pretrained_path`` has no ``config.json``.
        ValueError: An override names a field the policy config does not have.
    """

    def __init__(
        self,
        pretrained_path: str | Path,
        env_cfg: Any,
        device: str = "cpu",
        overrides: dict[str, Any] | None = None,
    ) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        path = require_checkpoint(pretrained_path)
        config = PreTrainedConfig.from_pretrained(str(path))
        for key, value in (overrides or {}).items():
            if not hasattr(config, key):
                raise ValueError(f"The {config.type} policy config has no field {key!r} to override.")
            setattr(config, key, value)
        config.pretrained_path = str(path)
        config.device = device
        self.policy = make_policy(cfg=config, env_cfg=env_cfg)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=config,
            pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        _, self.env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=config)

    def reset(self) -> None:
        """Start a new episode: empty the policy's action queue and internal state."""
        self.policy.reset()

    def act(self, processed: dict[str, Any]) -> np.ndarray:
        """The env action (7-d numpy) for an observation batch that the env processor has made.

        Args:
            processed: One-env batch after ``preprocess_observation`` and the env preprocessor,
                with ``"task"`` set (as ``lerobot-eval`` builds it).
        """
        import torch
        from lerobot.utils.constants import ACTION

        batch = self.preprocessor(dict(processed))
        with torch.inference_mode():
            action = self.policy.select_action(batch)
        action = self.postprocessor(action)
        action = self.env_postprocessor({ACTION: action})[ACTION]
        return action.to("cpu").numpy()[0].astype(np.float32)
