"""The DS-VLA policy (``dsvla``): config, model and processors."""

from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

__all__ = ["DSVLAConfig"]
