"""The paper's metrics (DESIGN.md section 4) computed from loaded cells and episode records.

Conventions:

- Success rates are percentages (0-100). A suite's SR pools all its tasks' episodes; the average
  is the macro average over the suites present (each suite weighs the same).
- Retention = perturbed SR / clean SR x 100 (%; None when the clean SR is 0); degradation =
  clean SR - perturbed SR (percentage points). For averages both use the macro averages over the
  suites the clean and the perturbed run have in common.
- Trajectory statistics (Table 4) use successful episodes only and pool all suites of a
  (policy, level): horizon, |A| and |J| are means over episodes; Hz, loop and inference latency
  pool all steps of those episodes (Hz = 1000 / mean loop ms).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lerobot_dsvla.analysis.records import Cell


def success_rate(n_successes: int, n_episodes: int) -> float:
    """SR in percent; NaN for zero episodes."""
    return 100.0 * n_successes / n_episodes if n_episodes else float("nan")


def macro_average(rates: Iterable[float]) -> float:
    """Unweighted mean of per-suite success rates (NaN when empty)."""
    values = list(rates)
    return float(np.mean(values)) if values else float("nan")


def retention(perturbed: float, clean: float) -> float | None:
    """Perturbed SR as a percentage of the clean SR; None when the clean SR is 0."""
    return 100.0 * perturbed / clean if clean else None


def degradation(perturbed: float, clean: float) -> float:
    """Clean SR minus perturbed SR, in percentage points."""
    return clean - perturbed


def success_table(cells: Sequence[Cell]) -> dict[str, dict[str, dict[str, tuple[float, int]]]]:
    """``{policy: {level: {suite: (SR %, n_episodes)}}}`` from the cells."""
    table: dict[str, dict[str, dict[str, tuple[float, int]]]] = {}
    for c in cells:
        table.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = (
            success_rate(c.n_successes, c.n_episodes),
            c.n_episodes,
        )
    return table


def robustness(
    clean: Mapping[str, float], perturbed: Mapping[str, float]
) -> dict[str, tuple[float | None, float]]:
    """Per common suite and ``"average"``: ``(retention %, degradation points)``.

    Args:
        clean: Suite -> clean SR (%).
        perturbed: Suite -> perturbed SR (%).
    """
    common = [s for s in clean if s in perturbed]
    out: dict[str, tuple[float | None, float]] = {
        s: (retention(perturbed[s], clean[s]), degradation(perturbed[s], clean[s])) for s in common
    }
    if common:
        c_avg = macro_average(clean[s] for s in common)
        p_avg = macro_average(perturbed[s] for s in common)
        out["average"] = (retention(p_avg, c_avg), degradation(p_avg, c_avg))
    return out


def _diff_abs_mean(actions: Any, order: int) -> float | None:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] <= order:
        return None
    return float(np.abs(np.diff(a, n=order, axis=0)).mean())


def action_variation(executed_actions: Any) -> tuple[float | None, float | None]:
    """``(|A|, |J|)`` of one episode: mean absolute first / second difference of the executed actions.

    Means run over steps and all 7 dims of the normalised commands; None when the episode is too
    short (fewer than 2 resp. 3 steps).
    """
    return _diff_abs_mean(executed_actions, 1), _diff_abs_mean(executed_actions, 2)


@dataclass(frozen=True)
class TrajectoryStats:
    """Table-4 statistics of a set of successful episodes (None where there is no data)."""

    n_successful: int
    horizon: float | None
    hz: float | None
    inference_ms: float | None
    loop_ms: float | None
    abs_a: float | None
    abs_j: float | None


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def trajectory_stats(episodes: Iterable[Mapping[str, Any]]) -> TrajectoryStats:
    """Statistics over the successful ones of ``episodes`` (records as in docs/records.md).

    - horizon: mean ``success_step``;
    - loop_ms: mean of ``loop_ms`` over all steps of all successful episodes; hz = 1000 / loop_ms;
    - inference_ms: mean of the non-null ``inference_ms`` entries (steps with a forward);
    - abs_a / abs_j: per episode mean |first| / |second| difference of ``executed_actions`` over
      steps and dims, then the mean over episodes.
    """
    ok = [e for e in episodes if e.get("success")]
    loops = [float(v) for e in ok for v in e.get("loop_ms") or [] if v is not None]
    loop = float(np.mean(loops)) if loops else None
    variations = [action_variation(e.get("executed_actions") or []) for e in ok]
    return TrajectoryStats(
        n_successful=len(ok),
        horizon=_mean(e.get("success_step") for e in ok),
        hz=1000.0 / loop if loop else None,
        inference_ms=_mean(v for e in ok for v in e.get("inference_ms") or []),
        loop_ms=loop,
        abs_a=_mean(a for a, _ in variations),
        abs_j=_mean(j for _, j in variations),
    )
