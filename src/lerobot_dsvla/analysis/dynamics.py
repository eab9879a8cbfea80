"""Plots of the action head's internal dynamics over an episode (no model import).

The policy writes ``dynamics*.jsonl``: one JSON object per episode whose per-prediction lists
hold one value per head layer:

- ``steps`` ``[int...]``: the policy step of each prediction (``[0, 8, 16, ...]`` when the policy
  executes 8 actions per prediction); records without it are read as one prediction per step;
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


def _stack(records: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Policy steps ``[T]`` and the per-step mean over the records ``[T, L]`` on the union of their
    recorded steps (NaN where no record has a value), or None when no record has ``key``."""
    series = []
    for r in records:
        if not r.get(key):
            continue
        values = np.asarray(r[key], dtype=np.float64)
        values = values if values.ndim == 2 else values.reshape(len(values), -1)
        steps = r.get("steps")
        steps = np.arange(len(values)) if steps is None else np.asarray(steps, dtype=np.int64)
        if len(steps) != len(values):
            raise RecordsError(
                f"A dynamics record has {len(steps)} steps but {len(values)} {key} entries; "
                "each prediction needs one step."
            )
        series.append((steps, values))
    if not series:
        return None
    grid = np.unique(np.concatenate([st for st, _ in series]))
    n_layers = max(v.shape[1] for _, v in series)
    out = np.full((len(series), len(grid), n_layers), np.nan)
    for i, (st, v) in enumerate(series):
        out[i, np.searchsorted(grid, st), : v.shape[1]] = v
    with warnings.catch_warnings():  # all-NaN entries (no record at that step) stay NaN quietly
        warnings.simplefilter("ignore", category=RuntimeWarning)
        return grid, np.nanmean(out, axis=0)


def dynamics_figure(records: list[dict[str, Any]], window: tuple[int, int], title: str = "") -> Figure | None:
    """Per-layer curves of firing rate, gate and dendritic state against the recorded policy steps.

    With several records the curves are the per-step means across them. The perturbation window
    ``[start, end)`` (policy steps, the same axis) is shaded.

    Args:
        records: Dynamics records (see module docstring).
        window: ``(start, end)`` policy steps of the applied perturbation window; ``end <= start``
            for none.
        title: Figure title.

    Returns:
        The figure (one Axes per field present, one line per layer), or None (logged) when no
        record holds any of the fields.

    Raises:
        RecordsError: If a record's ``steps`` and values differ in length.
    """
    panels = [(label, data) for key, label in DYNAMICS_FIELDS if (data := _stack(records, key)) is not None]
    if not panels:
        logger.info("dynamics: no dynamics fields in the records; plot skipped.")
        return None
    fig = Figure(figsize=(7, 2.4 * len(panels)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True))
    for ax, (label, (steps, arr)) in zip(axes, panels, strict=True):
        for layer in range(arr.shape[1]):
            ax.plot(
                steps,
                arr[:, layer],
                lw=1.2,
                marker="." if len(steps) < 40 else None,
                label=f"layer {layer + 1}",
            )
        if window[1] > window[0]:
            ax.axvspan(window[0], window[1], color="red", alpha=0.12, label="perturbation")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[-1].set_xlabel("policy step")
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def plot_dynamics(
    records: list[dict[str, Any]], window: tuple[int, int], path: str | Path, title: str = ""
) -> Path | None:
    """Write :func:`dynamics_figure` to ``path`` (PNG); None (logged) when there is nothing to plot."""
    path = Path(path)
    fig = dynamics_figure(records, window, title)
    if fig is None:
        logger.info("%s: plot skipped.", path.name)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, format="png")
    return path
