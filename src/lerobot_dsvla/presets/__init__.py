"""Ready-made ``lerobot-train`` configs shipped with the package.

``dsvla_tiny_cpu.json`` is the quickstart's CPU setting (``configs/policy/dsvla_tiny_cpu.json`` in a
checkout links to it). It departs from the paper's setting where a small model must learn within
minutes on a CPU and act well at that size; ``benchmarks/RESULTS.md`` has the measurements:

- ``tbptt_steps=16``: gradients cross the round boundary. With the cut at 8 the final round cannot
  shape the neuron states it inherits, and its L1 stayed at 0.42 after 400 steps, against 0.15.
- ``surrogate_slope=5``: a wider surrogate (L1 0.131 against 0.169 at 600 steps).
- ``n_action_steps=8``: it executes whole chunks (starVLA's LIBERO setting). The readout's running
  mean restarts each round, so a chunk's first action rests on one membrane sample and is its
  least accurate (L1 0.14 against 0.08-0.11 for positions 1-7); re-planning every step executes
  only that one.
- ``vlm_layers=[-1]``: the tiny backbone has two decoder layers, so no ``hidden_states[-6:-1]``.

``lerobot-dsvla-quickstart`` records its demonstrations with end-effector targets as actions (which
the policy follows from the dataset's action names; ``--action-space delta`` keeps LIBERO's deltas)
and executes them with ``n_action_steps=1, temporal_ensemble_coeff=0.01``: a policy of this size
learns the mean path but not the expert's feedback from the state, and replaying waypoints corrects
its drift where replaying deltas accumulates it. Its expert descends inside a cone over the object
(``--demo-descent-cone 9``) and aims 2 cm through its grasp and release points (``--demo-grasp-lead``,
``--demo-release-lead``), so the waypoints near the can line the fingers up and then drive through.
"""

import json
from importlib import resources
from typing import Any

TINY_CPU_PRESET = "dsvla_tiny_cpu.json"


def load_preset(name: str = TINY_CPU_PRESET) -> dict[str, Any]:
    """A preset as the dict ``lerobot-train --config_path`` would read.

    Args:
        name: File name of the preset in this package.

    Raises:
        FileNotFoundError: If the package has no such preset.
    """
    path = resources.files(__name__).joinpath(name)
    if not path.is_file():
        available = sorted(p.name for p in resources.files(__name__).iterdir() if p.name.endswith(".json"))
        raise FileNotFoundError(f"No preset {name!r} in lerobot_dsvla.presets; available: {available}.")
    return json.loads(path.read_text())


def tiny_cpu_policy() -> dict[str, Any]:
    """The tiny preset's policy fields, without the backbone path (the caller supplies its own)."""
    policy = dict(load_preset(TINY_CPU_PRESET)["policy"])
    policy.pop("vlm_model_name", None)
    return policy
