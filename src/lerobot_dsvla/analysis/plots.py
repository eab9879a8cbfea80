"""Report figures (matplotlib, Agg canvas, PNG). Only analysis code imports this module.

Each ``*_figure`` function builds and returns the figure (so its plotted data can be read back
from the Axes), or None after logging why the plot was skipped (missing data never raises); each
``plot_*`` function writes that figure as a PNG and returns the path, or None. Figures use matplotlib's object API with an Agg canvas, so no global backend is
switched and nothing opens a window.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lerobot_dsvla.analysis.records import level_order, suite_order
from lerobot_dsvla.envs.perturbation import METRES_PER_ACTION_UNIT

logger = logging.getLogger(__name__)

"""LIBERO's controller moves the goal about 5 cm per unit of translation command."""


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, format="png")
    return path


def _finite(x: float | None) -> bool:
    return x is not None and not math.isnan(x)


class Rate(NamedTuple):
    """A success rate (%) and its 95% interval (%); every success plot draws the interval."""

    value: float
    low: float
    high: float


def _yerr(rates: Sequence[Rate | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values, and lower / upper error-bar lengths (NaN where there is no rate)."""
    v = np.array([r.value if r is not None else np.nan for r in rates], dtype=np.float64)
    lo = np.array([r.low if r is not None else np.nan for r in rates], dtype=np.float64)
    hi = np.array([r.high if r is not None else np.nan for r in rates], dtype=np.float64)
    return v, np.clip(v - lo, 0, None), np.clip(hi - v, 0, None)


def success_vs_difficulty_figure(averages: Mapping[str, Mapping[str, Rate]]) -> Figure | None:
    """One line per policy: average SR (%) with its 95% interval over the levels (Fig. 5).

    Args:
        averages: ``{policy: {level: Rate}}``.

    Returns:
        The figure (one Axes: one line and one error-bar set per policy), or None with fewer than
        two levels.
    """
    levels = sorted({lv for by_level in averages.values() for lv in by_level}, key=level_order)
    if not averages or len(levels) < 2:
        logger.info("success_vs_difficulty: fewer than two levels evaluated; plot skipped.")
        return None
    fig = _figure(6, 4)
    ax = fig.subplots()
    policies = sorted(averages)
    for i, policy in enumerate(policies):
        by_level = averages[policy]
        x = np.arange(len(levels)) + 0.06 * (i - (len(policies) - 1) / 2)  # dodge: intervals stay apart
        y, lo, hi = _yerr([by_level.get(lv) for lv in levels])
        ax.errorbar(x, y, yerr=np.vstack([lo, hi]), marker="o", capsize=3, label=policy)
        for xi, yi in zip(x, y, strict=True):
            if _finite(yi):
                ax.annotate(
                    f"{yi:.1f}", (xi, yi), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=8
                )
    ax.set_xticks(np.arange(len(levels)), [lv.upper() if lv != "none" else "clean" for lv in levels])
    ax.set_xlabel("perturbation difficulty")
    ax.set_ylabel("average success rate (%), 95% interval")
    ax.set_ylim(0, 108)
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def plot_success_vs_difficulty(averages: Mapping[str, Mapping[str, Rate]], path: Path) -> Path | None:
    """Write :func:`success_vs_difficulty_figure` to ``path`` (PNG); None when skipped."""
    fig = success_vs_difficulty_figure(averages)
    return None if fig is None else _save(fig, path)


def suite_bars_figure(table: Mapping[str, Mapping[str, Mapping[str, Rate]]]) -> Figure | None:
    """Grouped bars: per suite, one bar per (policy, level), with 95% error bars.

    Every bar carries its value as text, so a 0% bar (zero height) still reads "0"; a missing
    (policy, level, suite) has no bar and no text.

    Args:
        table: ``{policy: {level: {suite: Rate}}}``.

    Returns:
        The figure (one Axes; bars in series order, suites within a series), or None without rates.
    """
    series = [
        (f"{p} / {lv}", rates)
        for p, by_level in sorted(table.items())
        for lv, rates in sorted(by_level.items(), key=lambda kv: level_order(kv[0]))
    ]
    suites = sorted({s for _, rates in series for s in rates}, key=suite_order)
    if not suites:
        logger.info("suite_bars: no success rates; plot skipped.")
        return None
    fig = _figure(max(6, 1.2 * len(suites) * max(1, len(series)) ** 0.5 + 2), 4.5)
    ax = fig.subplots()
    x = np.arange(len(suites))
    width = 0.8 / len(series)
    for i, (label, rates) in enumerate(series):
        pos = x - 0.4 + width * (i + 0.5)
        y, lo, hi = _yerr([rates.get(s) for s in suites])
        bars = ax.bar(pos, np.nan_to_num(y), width, label=label)
        ax.errorbar(pos, y, yerr=np.vstack([lo, hi]), fmt="none", ecolor="black", elinewidth=0.8, capsize=2)
        for xi, yi, bar in zip(pos, y, bars, strict=True):
            if _finite(yi):
                ax.text(xi, yi + 1, f"{yi:.0f}", ha="center", va="bottom", fontsize=6)
            else:
                bar.set_visible(False)
    ax.set_xticks(x, suites)
    ax.set_ylabel("success rate (%), 95% Wilson interval")
    ax.set_ylim(0, 110)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=max(1, len(series) // 8 + 1), loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def plot_suite_bars(table: Mapping[str, Mapping[str, Mapping[str, Rate]]], path: Path) -> Path | None:
    """Write :func:`suite_bars_figure` to ``path`` (PNG); None when skipped."""
    fig = suite_bars_figure(table)
    return None if fig is None else _save(fig, path)


def ablation_figure(
    gated: Mapping[str, Mapping[str, Rate]],
    ungated: Mapping[str, Mapping[str, Rate]],
    averages: tuple[Mapping[str, Rate], Mapping[str, Rate]],
    perturbed_level: str,
    names: tuple[str, str] = ("gated", "ungated"),
) -> Figure | None:
    """Gated vs ungated SR on clean and perturbed runs, per suite and on average (Fig. 6), with 95%
    error bars.

    Args:
        gated: ``{level: {suite: Rate}}`` of the gated policy (levels ``"none"`` and ``perturbed_level``).
        ungated: The same for the ungated policy.
        averages: ``({level: Rate}, {level: Rate})``: the macro averages over the common suites of
            the gated and the ungated policy.
        perturbed_level: Which perturbed level to show.
        names: Legend names of the two policies.
    """
    bars = [
        (f"{names[0]} clean", gated.get("none", {}), averages[0].get("none")),
        (f"{names[1]} clean", ungated.get("none", {}), averages[1].get("none")),
        (f"{names[0]} {perturbed_level}", gated.get(perturbed_level, {}), averages[0].get(perturbed_level)),
        (f"{names[1]} {perturbed_level}", ungated.get(perturbed_level, {}), averages[1].get(perturbed_level)),
    ]
    bars = [b for b in bars if b[1]]
    suites = sorted(set.intersection(*(set(r) for _, r, _ in bars)), key=suite_order) if bars else []
    if len(bars) < 2 or not suites:
        logger.info("ablation: gated and ungated results on common suites are missing; plot skipped.")
        return None
    groups = [*suites, "Average"]
    fig = _figure(1.5 * len(groups) + 2, 4.5)
    ax = fig.subplots()
    x = np.arange(len(groups))
    width = 0.8 / len(bars)
    colours = ["tab:blue", "tab:orange", "tab:cyan", "tab:red"]
    for i, (label, rates, average) in enumerate(bars):
        y, lo, hi = _yerr([*(rates[s] for s in suites), average])
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(
            pos,
            np.nan_to_num(y),
            width,
            label=label,
            color=colours[i % len(colours)],
            hatch="//" if i >= 2 else None,
        )
        ax.errorbar(pos, y, yerr=np.vstack([lo, hi]), fmt="none", ecolor="black", elinewidth=0.8, capsize=2)
        for xi, v in zip(pos, y, strict=True):
            if _finite(v):
                ax.text(xi, v + 1, f"{v:.1f}", ha="center", fontsize=6, rotation=90)
    ax.set_xticks(x, groups)
    ax.set_ylabel("success rate (%), 95% interval")
    ax.set_ylim(0, 115)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def plot_ablation(
    gated: Mapping[str, Mapping[str, Rate]],
    ungated: Mapping[str, Mapping[str, Rate]],
    averages: tuple[Mapping[str, Rate], Mapping[str, Rate]],
    perturbed_level: str,
    path: Path,
    names: tuple[str, str] = ("gated", "ungated"),
) -> Path | None:
    """Write :func:`ablation_figure` to ``path`` (PNG); None when skipped."""
    fig = ablation_figure(gated, ungated, averages, perturbed_level, names)
    return None if fig is None else _save(fig, path)


def _positions(ep: Mapping[str, Any]) -> np.ndarray | None:
    """(n_steps + 1, 3) end-effector path starting at the reset position, or None without data."""
    pts = [ep.get("eef_pos_initial"), *(ep.get("eef_pos") or [])]
    if len(pts) < 2 or any(p is None or len(p) != 3 for p in pts):
        return None
    return np.asarray(pts, dtype=np.float64)


def has_trajectory(ep: Mapping[str, Any]) -> bool:
    """Whether an episode record carries a complete end-effector path."""
    return _positions(ep) is not None


def plot_trajectory(
    episodes: Sequence[tuple[str, Mapping[str, Any]]], path: Path, title: str = ""
) -> Path | None:
    """End-effector paths (x-y and x-z) with the perturbation window and injected displacements (Fig. 4).

    The window's steps are drawn thicker; at each perturbed step a red dashed arrow from the
    position before the step shows ``(executed - policy)[:3] * 5 cm``, the displacement the
    perturbation injected into the controller's goal.

    Args:
        episodes: ``(label, record)`` pairs, e.g. one successful and one failed episode.
        path: PNG to write.
        title: Figure title.
    """
    usable = [(label, ep, pos) for label, ep in episodes if (pos := _positions(ep)) is not None]
    if not usable:
        logger.info("%s: no episode with end-effector positions; plot skipped.", path.name)
        return None
    fig = _figure(11, 4.8)
    axes = fig.subplots(1, 2)
    colours = ["tab:green", "tab:gray", "tab:blue", "tab:purple"]
    for (label, ep, pos), colour in zip(usable, colours, strict=False):
        perturbed = np.asarray(ep.get("perturbed") or [False] * (len(pos) - 1), dtype=bool)
        disp = (
            np.asarray(ep.get("executed_actions"), dtype=np.float64)[:, :3]
            - np.asarray(ep.get("policy_actions"), dtype=np.float64)[:, :3]
        )
        for ax, (i, j), names in zip(axes, [(0, 1), (0, 2)], [("x", "y"), ("x", "z")], strict=True):
            ax.plot(pos[:, i], pos[:, j], color=colour, lw=1.2, label=label)
            ax.plot(pos[0, i], pos[0, j], "o", color=colour, ms=5)
            ax.plot(pos[-1, i], pos[-1, j], "s", color=colour, ms=5)
            steps = np.flatnonzero(perturbed)
            if steps.size:
                # Segment from the position before to the position after each perturbed step.
                seg = pos[steps.min() : steps.max() + 2]
                ax.plot(seg[:, i], seg[:, j], color="orange", lw=4, alpha=0.5, zorder=1)
                tips = []
                for t in steps:
                    d = disp[t] * METRES_PER_ACTION_UNIT
                    if abs(d[i]) + abs(d[j]) < 1e-9:
                        continue
                    tip = (pos[t, i] + d[i], pos[t, j] + d[j])
                    tips.append(tip)
                    ax.annotate(
                        "",
                        xy=tip,
                        xytext=(pos[t, i], pos[t, j]),
                        annotation_clip=False,
                        arrowprops={"arrowstyle": "->", "color": "red", "linestyle": "--", "lw": 0.8},
                    )
                if tips:  # annotations do not take part in autoscaling: add the tips invisibly
                    ax.plot(*np.asarray(tips).T, alpha=0.0)
            ax.set_xlabel(f"{names[0]} (m)")
            ax.set_ylabel(f"{names[1]} (m)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
    axes[0].plot([], [], color="orange", lw=4, alpha=0.5, label="perturbation window")
    axes[0].plot([], [], color="red", ls="--", lw=0.8, label="injected displacement")
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
