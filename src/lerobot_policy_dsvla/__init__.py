"""Entry module for LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_`` as a
module of that exact name. Importing :mod:`lerobot_dsvla` here registers the ``dsvla`` policy
type and the ``libero_perturbed`` env type.
"""

import lerobot_dsvla  # noqa: F401
