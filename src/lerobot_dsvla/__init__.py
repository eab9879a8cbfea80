"""lerobot-dsvla: DS-VLA policy and perturbed-LIBERO benchmark as a LeRobot plugin.

Importing this package registers, with LeRobot's config registries:

- the policy type ``dsvla`` (:class:`DSVLAConfig`, :class:`DSVLAPolicy`,
  :func:`make_dsvla_pre_post_processors`) and its gripper post-processing step;
- the env type ``libero_perturbed`` (LeRobot's LIBERO env plus the closed-loop
  action-perturbation protocol).

Heavy modules (the model, transformers) load lazily on first attribute access, so plugin
discovery stays cheap.
"""

from typing import TYPE_CHECKING, Any

from lerobot_dsvla.data import (
    install_column_queries,
    install_per_key_delta_timestamps,
    install_video_backend_notice,
)
from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig
from lerobot_dsvla.policies.dsvla.processor_dsvla import BinarizeGripperStep, make_dsvla_pre_post_processors

install_per_key_delta_timestamps()
install_column_queries()
install_video_backend_notice()

__version__ = "0.1.0"

__all__ = [
    "BinarizeGripperStep",
    "DSVLAConfig",
    "DSVLAPolicy",
    "LiberoPerturbedEnvConfig",
    "make_dsvla_pre_post_processors",
]

if TYPE_CHECKING:
    from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy


def __getattr__(name: str) -> Any:
    if name == "DSVLAPolicy":
        from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy

        return DSVLAPolicy
    raise AttributeError(f"module 'lerobot_dsvla' has no attribute {name!r}")
