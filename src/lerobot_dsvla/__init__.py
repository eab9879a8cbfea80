"""lerobot-dsvla: DS-VLA policy and perturbed-LIBERO benchmark as a LeRobot plugin.

Importing this package registers, with LeRobot's config registries:

- the policy type ``dsvla`` (:class:`DSVLAConfig`, :class:`DSVLAPolicy`,
  :func:`make_dsvla_pre_post_processors`);
- the env type ``libero_perturbed`` (LeRobot's LIBERO env plus the closed-loop
  action-perturbation protocol).

Heavy modules (the model, transformers) load lazily on first attribute access, so plugin
discovery stays cheap.
"""

from typing import TYPE_CHECKING, Any

from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

__version__ = "0.1.0"

__all__ = [
    "DSVLAConfig",
    "DSVLAPolicy",
    "LiberoPerturbedEnvConfig",
    "make_dsvla_pre_post_processors",
]

if TYPE_CHECKING:
    from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
    from lerobot_dsvla.policies.dsvla.processor_dsvla import make_dsvla_pre_post_processors


def __getattr__(name: str) -> Any:
    if name == "DSVLAPolicy":
        from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy

        return DSVLAPolicy
    if name == "make_dsvla_pre_post_processors":
        from lerobot_dsvla.policies.dsvla.processor_dsvla import make_dsvla_pre_post_processors

        return make_dsvla_pre_post_processors
    raise AttributeError(f"module 'lerobot_dsvla' has no attribute {name!r}")
