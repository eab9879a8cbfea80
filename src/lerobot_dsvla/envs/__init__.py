"""Environments: the action-perturbation wrapper and the ``libero_perturbed`` env type."""

from lerobot_dsvla.envs.perturbation import (
    PERTURBATION_PRESETS,
    ActionPerturbationWrapper,
    PerturbationProtocol,
)

__all__ = ["PERTURBATION_PRESETS", "ActionPerturbationWrapper", "PerturbationProtocol"]
