"""The DS-VLA policy (``dsvla``): config, model and processors.

As LeRobot's own policy packages, this one exports the config, the policy and the processor
factory. The policy and the factory load on first use, so that LeRobot's plugin discovery, which
imports the config, does not also import the model code (and ``transformers``).
"""

from typing import Any

from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

__all__ = ["DSVLAConfig", "DSVLAPolicy", "make_dsvla_pre_post_processors"]

_LAZY = {
    "DSVLAPolicy": "lerobot_dsvla.policies.dsvla.modeling_dsvla",
    "make_dsvla_pre_post_processors": "lerobot_dsvla.policies.dsvla.processor_dsvla",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
