"""Pre- and post-processing pipelines of DS-VLA.

Pre: rename -> add batch dim -> device -> normalise (state MEAN_STD, action MIN_MAX, images as
they are: the VLM's own processor normalises them). The chat template, tokenisation and image
patching happen inside the model, because the number of image tokens depends on the images.

Post: de-normalise the action -> snap the gripper command to LIBERO's -1 (open) / +1 (close) ->
CPU. All steps are LeRobot's stock steps except the gripper one, so lerobot-eval's and fine
tuning's overrides (``device_processor``, ``rename_observations_processor``,
``normalizer_processor``, ``unnormalizer_processor``) apply as for built-in policies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.processor.pipeline import PolicyActionProcessorStep, ProcessorStepRegistry

from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig


@ProcessorStepRegistry.register(name="dsvla_binarize_gripper")
@dataclass
class BinarizeGripperStep(PolicyActionProcessorStep):
    """Snap one action dim to -1 / +1 by its sign (0 counts as open, -1).

    LIBERO's gripper command is binary; a regressed value near 0 would leave the gripper half
    closed. Applied after de-normalisation.

    Args:
        gripper_dim: Index of the gripper command in the action's last axis.
    """

    gripper_dim: int = 6

    def action(self, action: PolicyAction) -> PolicyAction:
        if action.shape[-1] <= self.gripper_dim:
            raise ValueError(
                f"Cannot binarize gripper dim {self.gripper_dim} of an action with {action.shape[-1]} dims."
            )
        action = action.clone()
        gripper = action[..., self.gripper_dim]
        action[..., self.gripper_dim] = torch.where(gripper > 0, 1.0, -1.0).to(action.dtype)
        return action

    def get_config(self) -> dict[str, Any]:
        return {"gripper_dim": self.gripper_dim}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_dsvla_pre_post_processors(
    config: DSVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the DS-VLA processors.

    Args:
        config: The policy config (features, normalisation mapping, device, gripper options).
        dataset_stats: Normalisation statistics of the training data.

    Returns:
        The pre-processor and the post-processor.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps = [steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize]
    output_steps: list[Any] = [steps.unnormalize]
    gripper_dim = config.resolved_gripper_dim
    if config.binarize_gripper and gripper_dim is not None:
        output_steps.append(BinarizeGripperStep(gripper_dim=gripper_dim))
    output_steps.append(steps.to_cpu)
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
