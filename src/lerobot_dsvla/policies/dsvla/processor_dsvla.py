"""Pre- and post-processing pipelines of DS-VLA.

Pre: rename -> add batch dim -> device -> normalise (state MEAN_STD, action MIN_MAX, images as
they are: the VLM's own processor normalises them). The chat template, tokenisation and image
patching happen inside the model, because the number of image tokens depends on the images.

Post: de-normalise the action -> snap the gripper command to LIBERO's -1 (open) / +1 (close) ->
CPU. All steps are LeRobot's stock steps except the gripper one, so lerobot-eval's and fine
tuning's overrides (``device_processor``, ``rename_observations_processor``,
``normalizer_processor``, ``unnormalizer_processor``) apply as for built-in policies.

With ``action_space="eef_target"`` the policy predicts end-effector position targets. The
pre-processor then keeps the raw state of the current observation (LeRobot's own
``RelativeActionsProcessorStep``, disabled, which only caches it) and the post-processor turns the
de-normalised target into the delta LIBERO's controller takes, from that state
(:class:`EefTargetToDeltaStep`). The checkpoint therefore runs in any LIBERO env as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RelativeActionsProcessorStep,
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


@ProcessorStepRegistry.register(name="dsvla_eef_target_to_delta")
@dataclass
class EefTargetToDeltaStep(AbsoluteActionsProcessorStep):
    """Turn predicted end-effector targets (action dims 0-2, metres) into LIBERO's delta commands.

    ``delta = clip((target - eef) / metres_per_unit, -max_delta, max_delta)`` with ``eef`` the first
    three dims of the current raw ``observation.state``, which the pre-processor's
    ``RelativeActionsProcessorStep`` caches. It subclasses LeRobot's ``AbsoluteActionsProcessorStep``
    so that LeRobot's processor loading re-pairs the two steps of a saved checkpoint by itself.
    Applied after de-normalisation; the other dims pass through.

    Args:
        enabled: Whether to convert (a disabled step passes actions through).
        metres_per_unit: Controller-goal motion per translation action unit (LIBERO: 0.05 m).
        max_delta: Clip of the translation command (LIBERO's action bound).
        relative_step: The pre-processor's state cache; wired by the factory, not saved.

    Raises:
        RuntimeError: When called before the pre-processor has seen an observation.
    """

    enabled: bool = True
    metres_per_unit: float = 0.05
    max_delta: float = 1.0

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if not self.enabled or action is None:
            return transition
        state = self.relative_step.get_cached_state() if self.relative_step is not None else None
        if state is None:
            raise RuntimeError(
                "EefTargetToDeltaStep converts end-effector targets with the current observation.state, "
                "but the pre-processor has not cached one: run the policy's pre-processor on the "
                "observation before post-processing its action (lerobot-eval does)."
            )
        if state.ndim == 3:  # a state history [B, H, S]: the current state is the last row
            state = state[:, -1]
        eef = state[..., :3].to(device=action.device, dtype=action.dtype)
        if action.ndim == 3:  # a chunk [B, T, A]: every target from the current position
            eef = eef.unsqueeze(1)
        action = action.clone()
        action[..., :3] = ((action[..., :3] - eef) / self.metres_per_unit).clamp(
            -self.max_delta, self.max_delta
        )
        new_transition = transition.copy()
        new_transition[TransitionKey.ACTION] = action
        return new_transition

    def get_config(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "metres_per_unit": self.metres_per_unit, "max_delta": self.max_delta}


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
    input_steps: list[Any] = [steps.rename_observations, steps.add_batch_dim]
    output_steps: list[Any] = [steps.unnormalize]
    if config.action_space == "eef_target":
        # Disabled, it only caches the raw state (before normalisation) for the post-processor.
        state_cache = RelativeActionsProcessorStep(enabled=False)
        input_steps.append(state_cache)
        output_steps.append(
            EefTargetToDeltaStep(metres_per_unit=config.eef_target_metres_per_unit, relative_step=state_cache)
        )
    input_steps += [steps.to_device, steps.normalize]
    gripper_dim = config.resolved_gripper_dim
    if config.binarize_gripper and gripper_dim is not None:
        output_steps.append(BinarizeGripperStep(gripper_dim=gripper_dim))
    output_steps.append(steps.to_cpu)
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
