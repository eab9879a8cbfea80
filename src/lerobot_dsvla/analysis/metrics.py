"""The paper's metrics (README, "What the report looks like") computed from loaded cells and episode records.

Conventions:

- Success rates are percentages (0-100). A suite's SR pools all its tasks' episodes; the average
  is the macro average over the suites present (each suite weighs the same).
- Retention = perturbed SR / clean SR x 100 (%; None when the clean SR is 0); degradation =
  clean SR - perturbed SR (percentage points). For averages both use the macro averages over the
  suites the clean and the perturbed run have in common.
- Trajectory statistics (Table 4) use successful episodes only and pool all suites of a
  (policy, level): horizon, |A| and |J| are means over episodes; Hz, loop and inference latency
  pool all steps of those episodes.
- Action frequency: Hz = 1000 / (mean loop ms over all steps), i.e. executed actions per second
  of control-loop time (one action is executed per loop). The paper's Table 4 prints 6.56 Hz beside
  a 151.2 ms loop, but 1000 / 151.2 = 6.61 Hz; the mean of per-step rates 1000 / loop_ms cannot
  explain it either (by Jensen's inequality it is >= 6.61). 6.56 Hz corresponds to 152.4 ms per
  action, i.e. time outside the measured loop was counted as well. We report 1000 / mean loop ms.
- Intervals (:mod:`lerobot_dsvla.analysis.stats`): every success rate has a Wilson 95% interval;
  a macro average has a stratified-bootstrap 95% interval (seed
  :data:`~lerobot_dsvla.analysis.stats.DEFAULT_SEED`, reproducible).
- Comparisons (:func:`comparisons`): for two runs on the same episodes, the difference of success
  rates with a paired bootstrap interval, the exact McNemar p-value and the smallest difference the
  test detects with 80% power at the observed discordance; for clean against a level also the
  retention with its interval. Runs whose episodes cannot be shown to be the same are reported as
  unpaired (independent-samples interval, no test), with the reason.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lerobot_dsvla.analysis import stats
from lerobot_dsvla.analysis.records import Cell, level_order, protocol_window, suite_order

POLICY_PAIR_CHECKS: tuple[str, ...] = ("reset_seed", "init_state", "perturbation_seed", "protocol")
"""Episode identity two policies must share at one level: same reset, initial state and perturbation."""

CLEAN_PAIR_CHECKS: tuple[str, ...] = ("reset_seed", "init_state")
"""Episode identity a clean and a perturbed run of one policy must share: same reset and initial state."""


def success_rate(n_successes: int, n_episodes: int) -> float:
    """SR in percent; NaN for zero episodes."""
    return 100.0 * n_successes / n_episodes if n_episodes else float("nan")


def success_interval(n_successes: int, n_episodes: int) -> tuple[float, float]:
    """Wilson 95% interval of a success rate, in percent (NaN for zero episodes)."""
    low, high = stats.wilson_interval(n_successes, n_episodes)
    return (100.0 * low, 100.0 * high)


def average_interval(counts: Iterable[tuple[int, int]]) -> tuple[float, float]:
    """95% interval of the macro average over suites (stratified bootstrap), in percent.

    Args:
        counts: ``(n_successes, n_episodes)`` per suite.
    """
    low, high = stats.macro_average_interval(list(counts))
    return (100.0 * low, 100.0 * high)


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


@dataclass(frozen=True)
class GripperRelease:
    """Whether policies let go of the gripper once a forced close (or flip) has ended.

    Attributes:
        n_episodes: Episodes whose protocol forces the gripper (``gripper_mode`` "close" or "flip").
        n_released: Of those, episodes where the policy's own command opens the gripper within
            ``within`` steps after the forced steps end.
        n_successful: Of those, successful episodes.
        median_steps: Median steps from the end of the forced steps to that first open command, over
            the released episodes (None if none).
        within: The look-ahead, policy steps.
    """

    n_episodes: int
    n_released: int
    n_successful: int
    median_steps: float | None
    within: int


FORCED_GRIPPER_MODES: tuple[str, ...] = ("close", "flip")
"""Gripper rules after which a policy has to open the gripper itself to grasp again."""


def forces_gripper(episode: Mapping[str, Any]) -> bool:
    """Whether the episode's protocol forces the gripper (a close or flip rule lasting some steps)."""
    protocol = episode.get("protocol") or {}
    return protocol.get("gripper_mode") in FORCED_GRIPPER_MODES and bool(protocol.get("gripper_steps"))


def release_step(episode: Mapping[str, Any], within: int = 40) -> int | None:
    """Steps after the forced gripper steps end until the policy's own gripper command is open (< 0).

    Args:
        episode: An episode record with ``protocol`` and ``policy_actions`` (docs/records.md).
        within: How many steps after the forced ones to look.

    Returns:
        The offset (0 = the first step after the forced ones), or None when the policy keeps the
        gripper closed for all ``within`` steps, or the episode has no forced gripper steps.
    """
    if not forces_gripper(episode):
        return None
    protocol = episode["protocol"]
    end = int(protocol["start"]) + int(protocol["gripper_steps"])
    actions = episode.get("policy_actions") or []
    for offset, action in enumerate(actions[end : end + within]):
        if action is not None and float(action[6]) < 0:
            return offset
    return None


def gripper_release(episodes: Iterable[Mapping[str, Any]], within: int = 40) -> GripperRelease:
    """How often and how soon policies open the gripper after a forced close or flip (see
    :func:`release_step`); episodes without forced gripper steps are left out."""
    forced = [e for e in episodes if forces_gripper(e)]
    steps = [s for s in (release_step(e, within) for e in forced) if s is not None]
    return GripperRelease(
        n_episodes=len(forced),
        n_released=len(steps),
        n_successful=sum(bool(e.get("success")) for e in forced),
        median_steps=float(np.median(steps)) if steps else None,
        within=within,
    )


@dataclass(frozen=True)
class GraspAttempts:
    """Where and when policies first try to grasp after the perturbation window.

    A grasp attempt is the first step, at or after the end of the episode's perturbation window (step
    0 for a clean episode), from which the policy's own gripper command stays closed (> 0) for
    ``hold`` steps in a row; the forced steps of a gripper rule lie inside the window and never count.

    Attributes:
        n_episodes: Episodes considered.
        n_attempts: Of those, episodes with a grasp attempt.
        n_lifted: Of the attempts, episodes whose end effector later rises at least ``lift`` metres
            above its height at the attempt (the arm carries, whether or not it holds the object).
        median_step: Median policy step of the attempt (None without attempts).
        median_height: Median end-effector height (world z, metres) at the attempt (None without any).
        hold: Closed steps in a row that make an attempt.
        lift: Rise that counts as lifting, metres.
    """

    n_episodes: int
    n_attempts: int
    n_lifted: int
    median_step: float | None
    median_height: float | None
    hold: int
    lift: float


def grasp_step(episode: Mapping[str, Any], hold: int = 10) -> int | None:
    """Policy step of the episode's grasp attempt (see :class:`GraspAttempts`), or None.

    Args:
        episode: An episode record with ``policy_actions`` and, if perturbed, ``protocol``.
        hold: Closed steps in a row that make an attempt.
    """
    first = protocol_window(episode.get("protocol"))[1]
    closed = [a is not None and float(a[6]) > 0 for a in episode.get("policy_actions") or []]
    run = 0
    for step in range(first, len(closed)):
        run = run + 1 if closed[step] else 0
        if run == hold:
            return step - hold + 1
    return None


def grasp_attempts(
    episodes: Iterable[Mapping[str, Any]], hold: int = 10, lift: float = 0.05
) -> GraspAttempts:
    """Grasp attempts of ``episodes``: how many, when, at what height, and how many lift after it."""
    episodes = list(episodes)
    steps, heights, lifted = [], [], 0
    for episode in episodes:
        step = grasp_step(episode, hold)
        if step is None:
            continue
        steps.append(step)
        z = [p[2] for p in (episode.get("eef_pos") or [])[step:] if p is not None]
        if z:
            heights.append(float(z[0]))
            lifted += max(z) - z[0] >= lift
    return GraspAttempts(
        n_episodes=len(episodes),
        n_attempts=len(steps),
        n_lifted=lifted,
        median_step=float(np.median(steps)) if steps else None,
        median_height=float(np.median(heights)) if heights else None,
        hold=hold,
        lift=lift,
    )


# -- paired comparisons ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Comparison:
    """Run A against run B on one suite (or the macro ``"average"`` over their common suites).

    Rates and differences are in percent / percentage points; ``difference = sr_a - sr_b``.

    Attributes:
        kind: ``"policies"`` (two policies, one level) or ``"clean_vs_level"`` (one policy, A clean,
            B perturbed, so the difference is the degradation).
        a: ``(policy, level)`` of run A.
        b: ``(policy, level)`` of run B.
        suite: Suite name or ``"average"``.
        paired: Whether every episode was matched; if not, ``unpaired_reason`` says why, the interval
            treats the runs as independent and there is no test.
        unpaired_reason: Why the episodes could not be paired, or None.
        n_a: Episodes of A (the paired episodes when paired).
        n_b: Episodes of B.
        sr_a: Success rate of A (macro average for ``"average"``).
        sr_b: Success rate of B.
        difference: ``sr_a - sr_b``.
        difference_ci95: Paired (or, unpaired, independent) bootstrap 95% interval of the difference.
        discordant: ``(only A succeeded, only B succeeded)`` pairs; None when unpaired.
        mcnemar_p: Exact McNemar p-value; None when unpaired.
        mdd80: Smallest difference (points) the paired test detects with 80% power at these
            sample sizes and the observed discordance; None when unpaired or not reachable.
        retention: ``sr_b / sr_a`` (%) for ``"clean_vs_level"``; None otherwise or when sr_a is 0.
        retention_ci95: Its paired bootstrap 95% interval; None likewise.
    """

    kind: str
    a: tuple[str, str]
    b: tuple[str, str]
    suite: str
    paired: bool
    unpaired_reason: str | None
    n_a: int
    n_b: int
    sr_a: float
    sr_b: float
    difference: float
    difference_ci95: tuple[float, float]
    discordant: tuple[int, int] | None
    mcnemar_p: float | None
    mdd80: float | None
    retention: float | None
    retention_ci95: tuple[float, float] | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        return {
            "kind": self.kind,
            "a": {"policy": self.a[0], "level": self.a[1]},
            "b": {"policy": self.b[0], "level": self.b[1]},
            "suite": self.suite,
            "paired": self.paired,
            "unpaired_reason": self.unpaired_reason,
            "n_a": self.n_a,
            "n_b": self.n_b,
            "success_rate_a": self.sr_a,
            "success_rate_b": self.sr_b,
            "difference": self.difference,
            "difference_ci95": list(self.difference_ci95),
            "discordant": None if self.discordant is None else list(self.discordant),
            "mcnemar_p": self.mcnemar_p,
            "mdd80": self.mdd80,
            "retention": self.retention,
            "retention_ci95": None if self.retention_ci95 is None else list(self.retention_ci95),
        }


def _pct(x: tuple[float, float] | None) -> tuple[float, float] | None:
    return None if x is None else (100.0 * x[0], 100.0 * x[1])


def _compare(
    kind: str, cells_a: Mapping[str, Cell], cells_b: Mapping[str, Cell], checks: Sequence[str]
) -> list[Comparison]:
    """Per common suite and on average: A (``cells_a``, by suite) against B."""
    suites = sorted(set(cells_a) & set(cells_b), key=suite_order)
    if not suites:
        return []
    first_a, first_b = cells_a[suites[0]], cells_b[suites[0]]
    names = (f"{first_a.policy}/{first_a.level}", f"{first_b.policy}/{first_b.level}")
    paired: dict[str, list[tuple[bool, bool]]] = {}
    reasons: dict[str, str] = {}
    for s in suites:
        try:
            joined = stats.pair_outcomes(cells_a[s].outcomes, cells_b[s].outcomes, checks, names)
        except stats.PairingError as e:
            reasons[s] = str(e)
            continue
        paired[s] = [(ok_a, ok_b) for _, ok_a, ok_b in joined]
    out = []
    for label, group in [*((s, [s]) for s in suites), ("average", suites)]:
        counts_a = [(cells_a[s].n_successes, cells_a[s].n_episodes) for s in group]
        counts_b = [(cells_b[s].n_successes, cells_b[s].n_episodes) for s in group]
        bad = [s for s in group if s in reasons]
        reason = (
            None if not bad else (reasons[bad[0]] if label != "average" else f"{bad[0]}: {reasons[bad[0]]}")
        )
        if reason is None:
            res = stats.paired_bootstrap([paired[s] for s in group])
            b, c = res.discordant
            mdd = stats.min_detectable_difference(res.n_pairs, (b + c) / res.n_pairs)
            out.append(
                Comparison(
                    kind=kind, a=(first_a.policy, first_a.level), b=(first_b.policy, first_b.level),
                    suite=label, paired=True, unpaired_reason=None, n_a=res.n_pairs, n_b=res.n_pairs,
                    sr_a=100.0 * res.rate_a, sr_b=100.0 * res.rate_b, difference=100.0 * res.difference,
                    difference_ci95=_pct(res.difference_ci), discordant=res.discordant,
                    mcnemar_p=res.p_value, mdd80=None if mdd is None else 100.0 * mdd,
                    retention=None if kind != "clean_vs_level" or res.ratio is None else 100.0 * res.ratio,
                    retention_ci95=_pct(res.ratio_ci) if kind == "clean_vs_level" else None,
                )
            )  # fmt: skip
            continue
        sr_a = macro_average(100.0 * k / n for k, n in counts_a)
        sr_b = macro_average(100.0 * k / n for k, n in counts_b)
        out.append(
            Comparison(
                kind=kind, a=(first_a.policy, first_a.level), b=(first_b.policy, first_b.level),
                suite=label, paired=False, unpaired_reason=reason, n_a=sum(n for _, n in counts_a),
                n_b=sum(n for _, n in counts_b), sr_a=sr_a, sr_b=sr_b, difference=sr_a - sr_b,
                difference_ci95=_pct(stats.unpaired_difference_interval(counts_a, counts_b)),
                discordant=None, mcnemar_p=None, mdd80=None,
                retention=retention(sr_b, sr_a) if kind == "clean_vs_level" else None, retention_ci95=None,
            )
        )  # fmt: skip
    return out


def comparisons(cells: Sequence[Cell]) -> list[Comparison]:
    """Every pair of policies at each level they share, and each policy's clean run against each
    of its perturbed levels; per common suite and on the macro average (see :class:`Comparison`).

    Episodes are paired on ``(suite, task_id, episode index)`` and must agree on the identity
    fields (:data:`POLICY_PAIR_CHECKS` between policies, :data:`CLEAN_PAIR_CHECKS` clean against
    perturbed); otherwise the comparison is reported as unpaired with the reason.
    """
    by: dict[str, dict[str, dict[str, Cell]]] = {}
    for c in cells:
        by.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = c
    out: list[Comparison] = []
    levels = sorted({c.level for c in cells}, key=level_order)
    for level in levels:
        policies = sorted(p for p in by if level in by[p])
        for pa, pb in itertools.combinations(policies, 2):
            out += _compare("policies", by[pa][level], by[pb][level], POLICY_PAIR_CHECKS)
    for policy in sorted(by):
        if "none" not in by[policy]:
            continue
        for level in sorted(by[policy], key=level_order):
            if level != "none":
                out += _compare("clean_vs_level", by[policy]["none"], by[policy][level], CLEAN_PAIR_CHECKS)
    return out
