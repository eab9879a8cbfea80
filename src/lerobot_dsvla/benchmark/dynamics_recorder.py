"""Per-step neural dynamics of the action head during rollouts, written as JSON lines.

A :class:`DynamicsRecorder` is a dynamics hook of the DS-VLA policy
(``DSVLAPolicy.register_dynamics_hook``): the benchmark attaches one to the policy that
``lerobot-eval`` builds (``lerobot-dsvla-benchmark --record-dynamics``; the eval launcher's
``--dsvla.dynamics_dir=DIR``), so the policy itself does no file I/O. At every prediction it keeps
the final round's per-layer firing rate, mean inhibitory-gate value and mean absolute dendritic
state (averaged over the round's internal steps and the layer's neurons), indexed by the policy
step of the episode, so they line up with the perturbation window of the episode records. One line
per episode and batch element goes to ``DIR/dynamics-pid<pid>.jsonl``; ``lerobot-dsvla-report``
plots them (``lerobot_dsvla.analysis.dynamics``).
"""

from __future__ import annotations

import atexit
import json
import os
from pathlib import Path

from torch import Tensor

RECORDED_FIELDS = ("firing_rate", "gate_mean", "dendrite_abs_mean")


class DynamicsRecorder:
    """Collect per-step head diagnostics of the current episode and append them to a file.

    Args:
        directory: Folder of the ``dynamics-pid<pid>.jsonl`` file.
    """

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / f"dynamics-pid{os.getpid()}.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.episode = -1
        self._rows: list[dict[str, list]] = []
        atexit.register(self.flush)

    def start_episode(self) -> None:
        """Write the finished episode (if any) and start a new one."""
        self.flush()
        self.episode += 1
        self._rows = []

    def add(self, step: int, dynamics: dict[str, Tensor]) -> None:
        """Record one prediction's dynamics (values ``[L, B, T]``) at policy step ``step``."""
        if not dynamics:
            return
        first = next(iter(dynamics.values()))
        batch = first.shape[1]
        while len(self._rows) < batch:
            self._rows.append({"steps": [], **{k: [] for k in RECORDED_FIELDS if k in dynamics}})
        means = {k: v.float().mean(dim=-1) for k, v in dynamics.items() if k in RECORDED_FIELDS}  # [L, B]
        for b, row in enumerate(self._rows[:batch]):
            row["steps"].append(step)
            for key, value in means.items():
                row[key].append([round(float(x), 6) for x in value[:, b]])

    def flush(self) -> None:
        """Append the current episode's rows to the file (once)."""
        if not self._rows or not self._rows[0]["steps"]:
            return
        with self.path.open("a") as f:
            for b, row in enumerate(self._rows):
                f.write(json.dumps({"episode": self.episode, "batch_index": b, **row}) + "\n")
        self._rows = []
