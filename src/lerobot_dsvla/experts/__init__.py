"""Scripted experts: controllers on privileged simulator state that record demonstrations and give
the benchmark its reference row."""

from lerobot_dsvla.experts.missed_approach import MissedApproach
from lerobot_dsvla.experts.pick_place import (
    SUPPORTED_TASKS,
    ExpertParams,
    ScriptedExpert,
    raw_env_of,
    raw_observation,
    supports,
)

__all__ = [
    "SUPPORTED_TASKS",
    "ExpertParams",
    "MissedApproach",
    "ScriptedExpert",
    "raw_env_of",
    "raw_observation",
    "supports",
]
