"""Plots of the action head's internal dynamics over an episode (no model import).

The policy writes ``dynamics*.jsonl``: one JSON object per episode whose per-step lists hold one
value per head layer:

- ``firing_rate`` ``[[L]...]``: mean spike rate of each layer;
- ``gate_mean`` ``[[L]...]``: mean inhibitory gate value (absent for ungated heads);
- ``dendrite_abs_mean`` ``[[L]...]``: mean absolute dendritic branch state.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lerobot_dsvla.analysis.records import RecordsError, read_jsonl

logger = logging.getLogger(__name__)

DYNAMICS_FIELDS: tuple[tuple[str, str], ...] = (
    ("firing_rate", "firing rate"),
    ("gate_mean", "mean inhibitory gate"),
    ("dendrite_abs_mean", "mean |dendritic state|"),
)
"""Per-step fields plotted, with their axis labels."""


def load_dynamics(path: str | Path) -> list[dict[str, Any]]:
    """Read dynamics records from a ``.jsonl`` file or from every ``dynamics*.jsonl`` under a folder.

    Raises:
        RecordsError: If the path does not exist, a folder holds no such file, or a line is
            malformed (the message names file and line).
    """
    path = Path(path)
    if path.is_file():
        return read_jsonl(path)
    if not path.is_dir():
        raise RecordsError(
            f"{path} does not exist; expected a dynamics*.jsonl file or a folder holding them."
        )
    files = sorted(path.rglob("dynamics*.jsonl"))
    if not files:
        raise RecordsError(
            f"No dynamics*.jsonl under {path}; the policy writes them when dynamics logging is on."
        )
    return [r for f in files for r in read_jsonl(f)]


def _stack(records: Sequence[dict[str, Any]], key: str) -> np.ndarray | None:
    """(T, L) per-step mean over the records (NaN-padded to the longest episode), or None."""
    series = [np.asarray(r[key], dtype=np.float64) for r in records if r.get(key)]
    series = [s if s.ndim == 2 else s.reshape(len(s), -1) for s in series]
    if not series:
        return None
    n_layers = max(s.shape[1] for s in series)
    length = max(s.shape[0] for s in series)
    out = np.full((len(series), length, n_layers), np.nan)
    for i, s in enumerate(series):
        out[i, : s.shape[0], : s.shape[1]] = s
    with warnings.catch_warnings():  # all-NaN columns (no record that long) stay NaN quietly
        warnings.simplefilter("ignore", category=RuntimeWarning)
        return np.nanmean(out, axis=0)


def plot_dynamics(records: list[dict[str, Any]], window: tuple[int, int], path: str | Path) -> Path | None:
    """Per-layer curves of firing rate, gate and dendritic state over policy steps.

    With several records the curves are the per-step means across them. The perturbation window
    ``[start, end)`` is shaded.

    Args:
        records: Dynamics records (see module docstring).
        window: ``(start, end)`` policy steps of the perturbation window; ``end <= start`` for none.
        path: PNG to write.

    Returns:
        The path written, or None (logged) when no record holds any of the fields.
    """
    path = Path(path)
    panels = [
        (key, label, arr) for key, label in DYNAMICS_FIELDS if (arr := _stack(records, key)) is not None
    ]
    if not panels:
        logger.info("%s: no dynamics fields in the records; plot skipped.", path.name)
        return None
    fig = Figure(figsize=(7, 2.4 * len(panels)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True))
    for ax, (_key, label, arr) in zip(axes, panels, strict=True):
        steps = np.arange(arr.shape[0])
        for layer in range(arr.shape[1]):
            ax.plot(steps, arr[:, layer], lw=1.2, label=f"layer {layer + 1}")
        if window[1] > window[0]:
            ax.axvspan(window[0], window[1], color="red", alpha=0.12, label="perturbation")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[-1].set_xlabel("policy step")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, format="png")
    return path
