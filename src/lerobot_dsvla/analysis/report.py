"""``lerobot-dsvla-report``: the paper's tables and figures from benchmark folders.

Usage::

    lerobot-dsvla-report outputs/bench [more folders...] --output-dir outputs/report \\
        [--ablation GATED=UNGATED] [--ablation-level d1] [--strict]

Writes into ``--output-dir``: ``success.{md,csv}`` (Tables 1-2, with 95% intervals),
``robustness.{md,csv}`` (retention and degradation vs clean), ``comparisons.{md,csv}`` (paired
differences, McNemar tests, detectable differences), ``protocol.{md,csv}`` (the perturbation each
level actually ran), ``trajectories.{md,csv}`` (Table 4), ``gripper_release.{md,csv}`` (whether
policies open the gripper again after a forced close), ``grasps.{md,csv}`` (where and when
policies first close the gripper after the perturbation window), ``summary.json``, the PNG figures and
``report.md``, an index of all of them. Before writing, the report removes the files it owns
(:data:`REPORT_FILES`, and :data:`REPORT_FILE_PATTERNS` where a ``report.md`` shows the folder is a
report) and nothing else. Metric conventions are in :mod:`lerobot_dsvla.analysis.metrics`.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lerobot_dsvla.analysis import plots
from lerobot_dsvla.analysis.dynamics import load_dynamics, plot_dynamics
from lerobot_dsvla.analysis.metrics import (
    Comparison,
    GraspAttempts,
    GripperRelease,
    TrajectoryStats,
    average_interval,
    comparisons,
    grasp_attempts,
    gripper_release,
    macro_average,
    robustness,
    success_interval,
    trajectory_stats,
)
from lerobot_dsvla.analysis.plots import Rate
from lerobot_dsvla.analysis.records import (
    Cell,
    RecordsError,
    level_order,
    load_cells,
    protocol_summary,
    suite_order,
)
from lerobot_dsvla.analysis.stats import DEFAULT_N_BOOT, DEFAULT_SEED
from lerobot_dsvla.envs.perturbation import PERTURBATION_PRESETS

logger = logging.getLogger(__name__)

Rates = dict[str, dict[str, dict[str, float]]]  # policy -> level -> suite -> SR (%)
Counts = dict[str, dict[str, dict[str, tuple[int, int]]]]  # policy -> level -> suite -> (successes, n)

REPORT_FILES: tuple[str, ...] = (
    "report.md",
    "summary.json",
    *(
        f"{t}.{ext}"
        for t in (
            "success",
            "robustness",
            "comparisons",
            "protocol",
            "trajectories",
            "gripper_release",
            "grasps",
        )
        for ext in ("md", "csv")
    ),
    "success_vs_difficulty.png",
    "suite_bars.png",
    "ablation.png",
)
"""Files the report writes under fixed names; a rerun removes them first."""

REPORT_FILE_PATTERNS: tuple[str, ...] = ("trajectory_*.png", "dynamics_*.png")
"""Per-policy figures; removed on a rerun only where a ``report.md`` marks the folder as a report."""

RESERVED_SUMMARY_KEYS: tuple[str, ...] = ("comparisons", "protocols")
"""Top-level keys of ``summary.json`` besides the policies (so no policy may use these names)."""


def _fmt(x: float | None, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _csv_value(x: Any) -> Any:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return round(x, 6) if isinstance(x, float) else x


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] * len(header)) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[_csv_value(v) for v in r] for r in rows])


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _levels(rates: Mapping[str, Mapping[str, Any]]) -> list[str]:
    return sorted(rates, key=level_order)


def _suites(cells: Sequence[Cell]) -> list[str]:
    return sorted({c.suite for c in cells}, key=suite_order)


def _fmt_ci(ci: Sequence[float] | None, digits: int = 1) -> str:
    return "-" if ci is None else f"[{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def _rate_ci(k: int, n: int) -> Rate:
    low, high = success_interval(k, n)
    return Rate(100.0 * k / n, low, high)


def _average_rate(by_suite: Mapping[str, tuple[int, int]]) -> Rate:
    low, high = average_interval(by_suite.values())
    return Rate(macro_average(100.0 * k / n for k, n in by_suite.values()), low, high)


def clean_output_dir(out: Path) -> list[Path]:
    """Remove the files a previous report wrote into ``out``; leave everything else.

    Returns:
        The removed paths.
    """
    owned = [out / name for name in REPORT_FILES]
    if (out / "report.md").is_file():
        owned += [f for pattern in REPORT_FILE_PATTERNS for f in sorted(out.glob(pattern))]
    removed = [f for f in owned if f.is_file()]
    for f in removed:
        f.unlink()
    others = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if others:
        logger.info("%s: keeping %d file(s) the report does not own: %s", out, len(others), others[:5])
    return removed


# -- tables ---------------------------------------------------------------------------------------


def write_success(counts: Counts, suites: Sequence[str], out: Path) -> str:
    """``success.csv`` / ``success.md``: policy x level rows, suite columns and the macro Average,
    each with its 95% interval (Wilson per suite, stratified bootstrap for the average)."""
    header = ["policy", "level"]
    for col in [*suites, "average"]:
        header += [col, f"{col}_ci95_low", f"{col}_ci95_high", f"{col}_n"]
    rows, md_rows = [], []
    for policy in sorted(counts):
        for level in _levels(counts[policy]):
            by_suite = counts[policy][level]
            row: list[Any] = [policy, level]
            md: list[str] = [policy, level]
            for s in suites:
                if s in by_suite:
                    r = _rate_ci(*by_suite[s])
                    row += [r.value, r.low, r.high, by_suite[s][1]]
                    md.append(f"{_fmt(r.value, 1)} {_fmt_ci((r.low, r.high))}")
                else:
                    row += [None] * 4
                    md.append("-")
            avg = _average_rate(by_suite)
            row += [avg.value, avg.low, avg.high, sum(n for _, n in by_suite.values())]
            md.append(f"{_fmt(avg.value, 2)} {_fmt_ci((avg.low, avg.high))}")
            rows.append(row)
            md_rows.append(md)
    _write_csv(out / "success.csv", header, rows)
    note = (
        "Success rate (%) with its 95% interval: Wilson score interval per suite; for the macro "
        f"Average a stratified bootstrap ({DEFAULT_N_BOOT} resamples, seed {DEFAULT_SEED}, each suite "
        "resampled on its own).\n\n"
    )
    md_text = note + _md_table(["Policy", "Level", *suites, "Average"], md_rows)
    (out / "success.md").write_text("# Success rate (%)\n\n" + md_text, encoding="utf-8")
    return md_text


def write_robustness(rates: Rates, suites: Sequence[str], out: Path) -> str:
    """``robustness.csv`` / ``.md``: retention (%) and degradation (points) of each perturbed level vs clean."""
    csv_rows: list[list[Any]] = []
    ret_rows: list[list[str]] = []
    deg_rows: list[list[str]] = []
    for policy in sorted(rates):
        clean = rates[policy].get("none")
        if not clean:
            if len(rates[policy]) > 0:
                logger.info("robustness: %s has no clean (none) cells; skipped.", policy)
            continue
        for level in _levels(rates[policy]):
            if level == "none":
                continue
            pert = rates[policy][level]
            res = robustness(clean, pert)
            for s in [*[s for s in suites if s in res], "average"]:
                if s not in res:
                    continue
                c = clean[s] if s != "average" else macro_average(clean[x] for x in res if x != "average")
                p = pert[s] if s != "average" else macro_average(pert[x] for x in res if x != "average")
                csv_rows.append([policy, level, s, c, p, res[s][0], res[s][1]])
            cols = [*suites, "average"]
            ret_rows.append([policy, level, *(_fmt(res[s][0], 1) if s in res else "-" for s in cols)])
            deg_rows.append([policy, level, *(_fmt(res[s][1], 2) if s in res else "-" for s in cols)])
    _write_csv(
        out / "robustness.csv",
        ["policy", "level", "suite", "clean_sr", "perturbed_sr", "retention_pct", "degradation_pts"],
        csv_rows,
    )
    header = ["Policy", "Level", *suites, "Average"]
    md = (
        "Retention = perturbed SR / clean SR (%)\n\n"
        + _md_table(header, ret_rows)
        + "\nDegradation = clean SR - perturbed SR (points)\n\n"
        + _md_table(header, deg_rows)
    )
    (out / "robustness.md").write_text("# Robustness vs clean\n\n" + md, encoding="utf-8")
    return md


def protocols(cells: Sequence[Cell]) -> dict[str, list[dict[str, Any]]]:
    """``{level: [{"protocol", "source", "policies", "differs_from_preset"}, ...]}``: each distinct
    protocol that ran under a level name, with the policies that ran it."""
    found: dict[str, dict[str, dict[str, Any]]] = {}
    for c in cells:
        key = json.dumps(c.protocol, sort_keys=True)
        entry = found.setdefault(c.level, {}).setdefault(
            key, {"protocol": c.protocol, "source": c.protocol_source, "policies": set()}
        )
        entry["policies"].add(c.policy)
        if c.protocol_source in ("preset", "unknown"):
            entry["source"] = c.protocol_source
    out: dict[str, list[dict[str, Any]]] = {}
    for level in sorted(found, key=level_order):
        preset = PERTURBATION_PRESETS.get(level)
        preset_dict = preset.to_dict() if preset is not None else None
        out[level] = []
        for entry in found[level].values():
            p = entry["protocol"]
            differs = (
                {k: {"ran": p.get(k), "preset": v} for k, v in preset_dict.items() if p.get(k) != v}
                if p is not None and preset_dict is not None
                else {}
            )
            out[level].append(
                {
                    "protocol": p,
                    "source": entry["source"],
                    "policies": sorted(entry["policies"]),
                    "differs_from_preset": differs,
                }
            )
    return out


def write_protocols(table: Mapping[str, Sequence[Mapping[str, Any]]], out: Path) -> str:
    """``protocol.csv`` / ``protocol.md``: the perturbation each level ran, field by field."""
    fields = ["start", "length", "translation_std", "rotation_std", "translation_override",
              "override_steps", "gripper_mode", "gripper_steps", "seed"]  # fmt: skip
    csv_rows, md_rows = [], []
    for level, entries in table.items():
        for e in entries:
            p = e["protocol"] or {}
            csv_rows.append(
                [
                    level,
                    " ".join(e["policies"]),
                    *(json.dumps(p.get(f)) if p else "" for f in fields),
                    e["source"],
                ]
            )
            length = int(p.get("length") or 0)
            window = f"{p['start']}-{p['start'] + length - 1}" if length else "-"
            override = (
                f"{p.get('translation_override')} x {p.get('override_steps')}"
                if p.get("override_steps")
                else "-"
            )
            grip = f"{p.get('gripper_mode')} x {p.get('gripper_steps')}" if p.get("gripper_steps") else "-"
            differs = ", ".join(
                f"{k} {v['ran']} (preset {v['preset']})" for k, v in e["differs_from_preset"].items()
            )
            md_rows.append(
                [level, ", ".join(e["policies"]), window,
                 f"{p.get('translation_std', '-')} / {p.get('rotation_std', '-')}" if p else "-",
                 override, grip, str(p.get("seed", "-")), e["source"], differs or "-"]
            )  # fmt: skip
    _write_csv(out / "protocol.csv", ["level", "policies", *fields, "source"], csv_rows)
    note = (
        "The perturbation each level actually ran, read from cell.json (source `cell`) or the episode "
        "records (`records`); `preset` marks an old folder without either, where the level's preset is "
        "assumed.\n\n"
    )
    md = note + _md_table(
        ["Level", "Policies", "Window (steps)", "Noise std trans / rot", "Translation overwrite", "Gripper",
         "Seed", "Source", "Differs from preset"],
        md_rows,
    )  # fmt: skip
    (out / "protocol.md").write_text("# Perturbation protocol\n\n" + md, encoding="utf-8")
    return md


def _fmt_p(p: float | None) -> str:
    if p is None:
        return "-"
    return f"{p:.2g}" if p < 0.001 else f"{p:.3f}"


def write_comparisons(rows: Sequence[Comparison], out: Path) -> str:
    """``comparisons.csv`` / ``comparisons.md``: paired differences, McNemar p-values, detectable differences."""
    csv_header = ["kind", "policy_a", "level_a", "policy_b", "level_b", "suite", "paired", "n_a", "n_b",
                  "sr_a", "sr_b", "difference", "difference_ci95_low", "difference_ci95_high",
                  "discordant_a_only", "discordant_b_only", "mcnemar_p", "mdd80", "retention",
                  "retention_ci95_low", "retention_ci95_high", "unpaired_reason"]  # fmt: skip
    csv_rows = []
    for r in rows:
        disc = r.discordant or (None, None)
        ret = r.retention_ci95 or (None, None)
        csv_rows.append(
            [r.kind, r.a[0], r.a[1], r.b[0], r.b[1], r.suite, r.paired, r.n_a, r.n_b, r.sr_a, r.sr_b,
             r.difference, *r.difference_ci95, *disc, r.mcnemar_p, r.mdd80, r.retention, *ret,
             r.unpaired_reason or ""]
        )  # fmt: skip
    _write_csv(out / "comparisons.csv", csv_header, csv_rows)

    def n_text(r: Comparison) -> str:
        return str(r.n_a) if r.paired else f"{r.n_a} / {r.n_b}"

    def paired_text(r: Comparison) -> str:
        return "yes" if r.paired else f"no: {r.unpaired_reason}"

    def disc_text(r: Comparison) -> str:
        return "-" if r.discordant is None else f"{_fmt_p(r.mcnemar_p)} ({r.discordant[0]}/{r.discordant[1]})"

    policy_rows = [
        [r.a[1], r.suite, r.a[0], r.b[0], n_text(r), _fmt(r.sr_a, 1), _fmt(r.sr_b, 1),
         f"{_fmt(r.difference, 1)} {_fmt_ci(r.difference_ci95)}", disc_text(r), _fmt(r.mdd80, 1), paired_text(r)]
        for r in rows if r.kind == "policies"
    ]  # fmt: skip
    clean_rows = [
        [r.a[0], r.b[1], r.suite, n_text(r), _fmt(r.sr_a, 1), _fmt(r.sr_b, 1),
         f"{_fmt(r.difference, 1)} {_fmt_ci(r.difference_ci95)}",
         f"{_fmt(r.retention, 1)} {_fmt_ci(r.retention_ci95)}" if r.retention is not None else "-",
         disc_text(r), _fmt(r.mdd80, 1), paired_text(r)]
        for r in rows if r.kind == "clean_vs_level"
    ]  # fmt: skip
    note = (
        "Episodes are paired by suite, task and episode index and must share the reset seed and the "
        "initial state (and, between policies, the perturbation protocol and its seed); otherwise the "
        "row says why it is unpaired and gives an independent-samples interval and no test. "
        "Difference in points with a paired bootstrap 95% interval (pairs resampled within each suite, "
        f"{DEFAULT_N_BOOT} resamples, seed {DEFAULT_SEED}); p = exact two-sided McNemar test on the "
        "discordant pairs (only A succeeded / only B succeeded); MDD80 = smallest difference (points) "
        "the test detects with 80% power at this n and the observed discordance ('-': not reachable "
        "at this n, e.g. at most 5 pairs).\n\n"
    )
    md = note
    if policy_rows:
        md += "Policies at the same level (A - B)\n\n" + _md_table(
            ["Level", "Suite", "A", "B", "n", "SR A", "SR B", "A - B [95% CI]", "McNemar p (A/B only)",
             "MDD80", "Paired"],
            policy_rows,
        )  # fmt: skip
    if clean_rows:
        md += ("\n" if policy_rows else "") + "Clean against each level (degradation = clean - perturbed)\n\n"
        md += _md_table(
            ["Policy", "Level", "Suite", "n", "clean SR", "perturbed SR", "degradation [95% CI]",
             "retention % [95% CI]", "McNemar p (clean/perturbed only)", "MDD80", "Paired"],
            clean_rows,
        )  # fmt: skip
    if not policy_rows and not clean_rows:
        md += "No two runs share a suite; nothing to compare.\n"
    (out / "comparisons.md").write_text("# Paired comparisons\n\n" + md, encoding="utf-8")
    return md


def sample_size_note(rows: Sequence[Comparison]) -> str:
    """A paragraph on what the paired test can detect at these sample sizes (issue: how many episodes)."""
    paired = [r for r in rows if r.paired]
    if not paired:
        return "No paired comparison: the report cannot say what difference its episodes could detect.\n"
    sizes = sorted({r.n_a for r in paired})
    worst = max(paired, key=lambda r: (r.mdd80 is None, r.mdd80 or 0.0))
    best = min(paired, key=lambda r: (r.mdd80 is None, r.mdd80 or 0.0))

    def say(r: Comparison) -> str:
        what = "no difference is detectable" if r.mdd80 is None else f"{r.mdd80:.1f} points"
        return f"{what} ({r.a[0]}/{r.a[1]} vs {r.b[0]}/{r.b[1]}, {r.suite}, n = {r.n_a})"

    return (
        f"Paired sample sizes: {', '.join(map(str, sizes))} episodes. The smallest difference the exact "
        "McNemar test detects with 80% power at the observed discordance ranges from "
        f"{say(best)} to {say(worst)}. Differences smaller than a row's MDD80 cannot be told from "
        "chance at these sizes; the power grows roughly with the square root of the episodes, so "
        "quadrupling them about halves the MDD.\n"
    )


def episodes_by_policy_level(cells: Sequence[Cell]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Episode records per (policy, level), all suites pooled."""
    pooled: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cells:
        pooled.setdefault((c.policy, c.level), []).extend(c.episodes)
    return pooled


def trajectory_table(cells: Sequence[Cell]) -> dict[tuple[str, str], TrajectoryStats]:
    """Table-4 statistics per (policy, level), successful episodes of all suites pooled."""
    return {k: trajectory_stats(v) for k, v in episodes_by_policy_level(cells).items()}


def gripper_release_table(cells: Sequence[Cell]) -> dict[tuple[str, str], GripperRelease]:
    """Gripper release after a forced close or flip per (policy, level), all suites pooled; levels
    whose protocol forces no gripper steps are left out."""
    table = {k: gripper_release(v) for k, v in episodes_by_policy_level(cells).items()}
    return {k: r for k, r in table.items() if r.n_episodes}


def _by_policy_level(table: Mapping[tuple[str, str], Any]) -> list[tuple[str, str, Any]]:
    """``(policy, level, value)`` of a per-(policy, level) table, by policy, then level order."""
    keys = sorted(table, key=lambda k: (k[0], level_order(k[1])))
    return [(p, lv, table[(p, lv)]) for p, lv in keys]


def _write_table_files(
    out: Path,
    stem: str,
    title: str,
    csv_table: tuple[Sequence[str], Sequence[Sequence[Any]]],
    md_table: tuple[Sequence[str], Sequence[Sequence[str]]],
    note: str,
    empty: str | None = None,
) -> str:
    """Write ``<stem>.csv`` and ``<stem>.md`` (``title``, ``note``, then the Markdown table, or
    ``empty`` when there are no rows and it is given); returns the Markdown after the title."""
    _write_csv(out / f"{stem}.csv", *csv_table)
    md = empty if empty is not None and not md_table[1] else _md_table(*md_table)
    (out / f"{stem}.md").write_text(f"# {title}\n\n" + note + md, encoding="utf-8")
    return note + md


def write_gripper_release(table: Mapping[tuple[str, str], GripperRelease], out: Path) -> str:
    """``gripper_release.csv`` / ``.md``: per (policy, level), how often the policy opens the gripper
    after the forced steps, how soon, and how often the episode still succeeds."""
    rows = _by_policy_level(table)
    within = rows[0][2].within if rows else 40
    note = (
        "Episodes whose protocol forces the gripper closed (or flips it). Released = the policy's own "
        f"gripper command is open within {within} steps after the forced steps end; a policy that never "
        "releases cannot grasp again. Steps are counted from the first step after the forced ones.\n\n"
    )
    return _write_table_files(
        out,
        "gripper_release",
        "Gripper release",
        (
            [
                "policy",
                "level",
                "n_episodes",
                "n_released",
                "median_steps_to_release",
                "n_successful",
                "within",
            ],
            [
                [p, lv, r.n_episodes, r.n_released, r.median_steps, r.n_successful, r.within]
                for p, lv, r in rows
            ],
        ),
        (
            ["Policy", "Level", "n", "Released", "Median steps to release", "Successful"],
            [
                [
                    p,
                    lv,
                    str(r.n_episodes),
                    f"{r.n_released} ({100.0 * r.n_released / r.n_episodes:.0f} %)",
                    _fmt(r.median_steps, 1),
                    str(r.n_successful),
                ]
                for p, lv, r in rows
            ],
        ),
        note,
        empty="No level here forces the gripper.\n",
    )


def grasp_table(cells: Sequence[Cell]) -> dict[tuple[str, str], GraspAttempts]:
    """Grasp attempts after the perturbation window per (policy, level), all suites pooled."""
    return {k: grasp_attempts(v) for k, v in episodes_by_policy_level(cells).items()}


def write_grasps(table: Mapping[tuple[str, str], GraspAttempts], out: Path) -> str:
    """``grasps.csv`` / ``.md``: per (policy, level), how many episodes try a grasp after the
    perturbation window, when, at what end-effector height, and how many lift after it."""
    rows = _by_policy_level(table)
    hold, lift = (rows[0][2].hold, rows[0][2].lift) if rows else (10, 0.05)
    note = (
        "Episodes with recorded actions. A grasp attempt is the first step, from the end of the "
        f"perturbation window on (step 0 when clean), after which the policy's own gripper command stays "
        f"closed for {hold} steps; its end-effector height (world z) shows whether the fingers closed "
        f"at the object or above it. Lifted after = the end effector then rose at least {100 * lift:.0f} "
        "cm, carrying or not.\n\n"
    )
    return _write_table_files(
        out,
        "grasps",
        "Grasp attempts",
        (
            ["policy", "level", "n_episodes", "n_attempts", "median_step", "median_height_m", "n_lifted",
             "hold", "lift_m"],
            [[p, lv, g.n_episodes, g.n_attempts, g.median_step, g.median_height, g.n_lifted, g.hold, g.lift]
             for p, lv, g in rows],
        ),
        (
            ["Policy", "Level", "n", "Grasp attempts", "Median step", "Median eef height (m)", "Lifted after"],
            [[p, lv, str(g.n_episodes), str(g.n_attempts), _fmt(g.median_step, 0), _fmt(g.median_height, 3),
              str(g.n_lifted)] for p, lv, g in rows],
        ),
        note,
        empty="No episode records.\n",
    )  # fmt: skip


def write_trajectories(stats: Mapping[tuple[str, str], TrajectoryStats], out: Path) -> str:
    """``trajectories.csv`` / ``.md``: Hor., Hz, Inf. ms, Loop ms, |A|, |J|, n successful episodes."""
    rows = [
        [p, lv, s.horizon, s.hz, s.inference_ms, s.loop_ms, s.abs_a, s.abs_j, s.n_successful]
        for p, lv, s in _by_policy_level(stats)
    ]
    note = (
        "Successful episodes only, all suites pooled. Hor. = policy steps to success; Hz = 1000 / mean "
        "loop ms, executed actions per second of control loop (the paper's Table 4 prints 6.56 Hz beside "
        "151.2 ms, which is not 1000 / 151.2 = 6.61); abs A / abs J = mean absolute first / second "
        "difference of the executed normalised actions.\n\n"
    )
    return _write_table_files(
        out,
        "trajectories",
        "Successful trajectories",
        (
            ["policy", "level", "horizon", "hz", "inference_ms", "loop_ms", "abs_a", "abs_j", "n_successful"],
            rows,
        ),
        (
            ["Policy", "Level", "Hor.", "Hz", "Inf. (ms)", "Loop (ms)", "abs A", "abs J", "n"],
            [
                [p, lv, _fmt(h, 1), _fmt(hz, 2), _fmt(inf, 1), _fmt(loop, 1), _fmt(a, 3), _fmt(j, 3), str(n)]
                for p, lv, h, hz, inf, loop, a, j, n in rows
            ],
        ),
        note,
    )


def summary(cells: Sequence[Cell], comparison_rows: Sequence[Comparison] | None = None) -> dict[str, Any]:
    """The report's numbers as JSON.

    ``{policy: {level: {suite: {"success_rate", "n_episodes", "n_successes", "ci95"}, ...,
    "average", "average_ci95"}}, "comparisons": [...], "protocols": {level: [...]}}``; rates and
    intervals in percent, ``ci95 = [low, high]`` (Wilson; the average's by stratified bootstrap).

    Raises:
        RecordsError: If a policy is named like a reserved top-level key.
    """
    out: dict[str, Any] = {}
    by: Counts = {}
    for c in cells:
        if c.policy in RESERVED_SUMMARY_KEYS:
            raise RecordsError(
                f"Policy name {c.policy!r} is reserved in summary.json ({list(RESERVED_SUMMARY_KEYS)}); "
                "rename the policy's folder."
            )
        by.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = (c.n_successes, c.n_episodes)
    for policy in sorted(by):
        out[policy] = {}
        for level in _levels(by[policy]):
            by_suite = by[policy][level]
            entry: dict[str, Any] = {}
            for s in sorted(by_suite, key=suite_order):
                k, n = by_suite[s]
                r = _rate_ci(k, n)
                entry[s] = {
                    "success_rate": r.value,
                    "n_episodes": n,
                    "n_successes": k,
                    "ci95": [r.low, r.high],
                }
            avg = _average_rate(by_suite)
            entry["average"] = avg.value
            entry["average_ci95"] = [avg.low, avg.high]
            out[policy][level] = entry
    out["comparisons"] = [
        r.to_dict() for r in (comparisons(cells) if comparison_rows is None else comparison_rows)
    ]
    out["protocols"] = protocols(cells)
    return out


# -- ablation -------------------------------------------------------------------------------------


def detect_ablation(cells: Sequence[Cell]) -> tuple[str, str] | None:
    """``(gated, ungated)`` when exactly one spiking-head dsvla policy has the gate on and one has it
    off (an MLP-head dsvla policy has no inhibitory gate, whatever its config field says)."""
    info = {c.policy: c.policy_info for c in cells}
    spiking = {p: i for p, i in info.items() if i.get("type") == "dsvla" and i.get("head_type") != "mlp"}
    gated = [p for p, i in spiking.items() if i.get("use_inhibitory_gate") is True]
    ungated = [p for p, i in spiking.items() if i.get("use_inhibitory_gate") is False]
    return (gated[0], ungated[0]) if len(gated) == 1 and len(ungated) == 1 else None


def parse_ablation(spec: str, rates: Rates) -> tuple[str, str]:
    """Parse ``GATED=UNGATED`` and check both policies were loaded."""
    gated, sep, ungated = spec.partition("=")
    if not sep or not gated or not ungated:
        raise RecordsError(f"--ablation expects GATED=UNGATED (two policy names), got {spec!r}.")
    for name in (gated, ungated):
        if name not in rates:
            raise RecordsError(
                f"--ablation names policy {name!r}, which has no cells; policies: {sorted(rates)}."
            )
    return gated, ungated


def _ablation_md(counts: Counts, gated: str, ungated: str, level: str | None) -> str:
    rows = []
    for name in (gated, ungated):
        r = counts[name]
        row = [name]
        for lv in ["none", *([level] if level else [])]:
            avg = _average_rate(r.get(lv, {})) if r.get(lv) else None
            row.append("-" if avg is None else f"{_fmt(avg.value, 2)} {_fmt_ci((avg.low, avg.high))}")
        rows.append(row)
    header = ["Policy", "clean avg SR [95% CI]"] + ([f"{level} avg SR [95% CI]"] if level else [])
    return _md_table(header, rows)


# -- trajectory examples --------------------------------------------------------------------------


def pick_examples(episodes: Sequence[Mapping[str, Any]]) -> list[tuple[str, Mapping[str, Any]]]:
    """One successful and one failed episode with end-effector paths, preferably of the same task."""
    usable = sorted(
        (e for e in episodes if plots.has_trajectory(e)),
        key=lambda e: (suite_order(str(e.get("suite"))), e.get("task_id") or 0, e.get("episode_key") or 0),
    )
    by_task: dict[tuple[Any, Any], dict[bool, Mapping[str, Any]]] = {}
    for e in usable:
        by_task.setdefault((e.get("suite"), e.get("task_id")), {}).setdefault(bool(e.get("success")), e)
    chosen = next((d for d in by_task.values() if len(d) == 2), None)
    if chosen is None:
        chosen = {}
        for d in by_task.values():
            for ok, e in d.items():
                chosen.setdefault(ok, e)
    out = []
    for ok, label in ((True, "success"), (False, "failure")):
        if ok in chosen:
            e = chosen[ok]
            out.append(
                (f"{label} ({e.get('suite')} task {e.get('task_id')}, seed {e.get('episode_key')})", e)
            )
    return out


# -- driver ---------------------------------------------------------------------------------------


def build_report(
    folders: Sequence[Path | str],
    output_dir: Path | str,
    ablation: str | None = None,
    ablation_level: str | None = None,
    strict: bool = False,
) -> Path:
    """Load the cells under ``folders`` and write every table and plot into ``output_dir``.

    Args:
        folders: Benchmark output folders.
        output_dir: Where the report goes (created).
        ablation: ``"GATED=UNGATED"`` policy names; auto-detected from ``policy_info`` when None.
        ablation_level: Perturbed level of the ablation figure (default d1, else the first common one).
        strict: Fail on incomplete cells and on cell folders without ``cell.json`` instead of
            skipping them with a warning.

    Returns:
        The path of ``report.md``.

    Raises:
        RecordsError: On missing or malformed inputs (the message names the file).
    """
    cells = load_cells([Path(f) for f in folders], strict=strict)
    if not cells:
        raise RecordsError(f"No complete cells under {[str(f) for f in folders]}; nothing to report.")
    out = Path(output_dir)
    inside = [f for c in cells for f in c.folders if out.resolve() in (f.resolve(), *f.resolve().parents)]
    if inside:
        raise RecordsError(
            f"--output-dir {out} holds benchmark cells (e.g. {inside[0]}); write the report into a folder "
            "of its own."
        )
    out.mkdir(parents=True, exist_ok=True)
    clean_output_dir(out)
    suites = _suites(cells)
    rates: Rates = {}
    counts: Counts = {}
    for c in cells:
        rates.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = 100.0 * c.n_successes / c.n_episodes
        counts.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = (c.n_successes, c.n_episodes)
    ci: dict[str, dict[str, dict[str, Rate]]] = {
        p: {lv: {s: _rate_ci(*kn) for s, kn in by_suite.items()} for lv, by_suite in by.items()}
        for p, by in counts.items()
    }

    comparison_rows = comparisons(cells)
    protocol_table = protocols(cells)
    success_md = write_success(counts, suites, out)
    robustness_md = write_robustness(rates, suites, out)
    comparisons_md = write_comparisons(comparison_rows, out)
    protocol_md = write_protocols(protocol_table, out)
    traj = trajectory_table(cells)
    traj_md = write_trajectories(traj, out)
    release_md = write_gripper_release(gripper_release_table(cells), out)
    grasps_md = write_grasps(grasp_table(cells), out)
    (out / "summary.json").write_text(
        json.dumps(summary(cells, comparison_rows), indent=2) + "\n", encoding="utf-8"
    )

    figures: list[tuple[str, Path]] = []

    def add(title: str, path: Path | None) -> None:
        if path is not None:
            figures.append((title, path))

    averages = {p: {lv: _average_rate(by_suite) for lv, by_suite in by.items()} for p, by in counts.items()}
    add(
        "Average success vs perturbation difficulty (95% intervals)",
        plots.plot_success_vs_difficulty(averages, out / "success_vs_difficulty.png"),
    )
    add("Success per suite (95% Wilson intervals)", plots.plot_suite_bars(ci, out / "suite_bars.png"))

    pair = parse_ablation(ablation, rates) if ablation else detect_ablation(cells)
    ablation_md = ""
    if pair is not None:
        gated, ungated = pair
        common = [lv for lv in _levels(rates[gated]) if lv != "none" and lv in rates[ungated]]
        level = ablation_level or ("d1" if "d1" in common else (common[0] if common else None))
        if level is not None and level not in common:
            logger.info("ablation: level %s missing for %s or %s; showing clean only.", level, gated, ungated)
            level = None

        def common_average(policy: str, other: str) -> dict[str, Rate]:
            return {
                lv: _average_rate({s: kn for s, kn in by_suite.items() if s in counts[other].get(lv, {})})
                for lv, by_suite in counts[policy].items()
                if any(s in counts[other].get(lv, {}) for s in by_suite)
            }

        add(
            f"Inhibitory-gating ablation ({gated} vs {ungated})",
            plots.plot_ablation(
                ci[gated],
                ci[ungated],
                (common_average(gated, ungated), common_average(ungated, gated)),
                level or "none",
                out / "ablation.png",
                (gated, ungated),
            ),
        )
        ablation_md = _ablation_md(counts, gated, ungated, level)
    else:
        logger.info("ablation: no --ablation given and no gated/ungated dsvla pair found; plot skipped.")

    pooled: dict[tuple[str, str], list[dict[str, Any]]] = {}
    pooled_protocols: dict[tuple[str, str], set[str]] = {}
    for c in cells:
        if c.level != "none":
            pooled.setdefault((c.policy, c.level), []).extend(c.episodes)
            pooled_protocols.setdefault((c.policy, c.level), set()).add(protocol_summary(c.protocol))
    for (policy, level), episodes in sorted(pooled.items(), key=lambda kv: (kv[0][0], level_order(kv[0][1]))):
        name = f"trajectory_{_safe(policy)}_{_safe(level)}.png"
        ran = "; ".join(sorted(pooled_protocols[(policy, level)]))
        add(
            f"End-effector trajectories: {policy}, {level} ({ran})",
            plots.plot_trajectory(pick_examples(episodes), out / name, title=f"{policy} - {level}: {ran}"),
        )

    for c in cells:
        files = [f for folder in c.folders for f in sorted(Path(folder).glob("dynamics*.jsonl"))]
        if not files:
            continue
        records = [r for f in files for r in load_dynamics(f)]
        ran = protocol_summary(c.protocol)
        add(
            f"Head dynamics: {c.policy}, {c.level}, {c.suite} ({ran})",
            plot_dynamics(
                records,
                c.window,
                out / f"dynamics_{_safe(c.policy)}_{_safe(c.level)}_{_safe(c.suite)}.png",
                title=f"{c.policy} - {c.level} - {c.suite}: {ran}",
            ),
        )

    parts = [
        "# DS-VLA benchmark report\n",
        f"Sources: {', '.join(str(f) for f in folders)}. {len(cells)} cells "
        f"({sum(c.n_episodes for c in cells)} episodes).\n",
        "## Perturbation protocol\n",
        protocol_md,
        "## Success rate (%)\n",
        success_md,
        "## Robustness vs clean\n",
        robustness_md,
        "## Paired comparisons\n",
        comparisons_md,
        "## How many episodes\n",
        sample_size_note(comparison_rows),
        "## Successful trajectories\n",
        traj_md,
        "## Gripper release after a forced close\n",
        release_md,
        "## Grasp attempts\n",
        grasps_md,
    ]
    if ablation_md:
        parts += ["## Inhibitory-gating ablation\n", ablation_md]
    parts.append("## Figures\n")
    parts += [f"### {title}\n\n![{title}]({path.name})\n" for title, path in figures]
    report = out / "report.md"
    report.write_text("\n".join(parts), encoding="utf-8")
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``lerobot-dsvla-report``)."""
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-report",
        description="Tables (success with 95%% intervals, robustness, paired comparisons, protocol, "
        "successful trajectories) and figures from benchmark folders.",
    )
    parser.add_argument(
        "folders", nargs="+", type=Path, help="benchmark output folders (searched recursively)"
    )
    parser.add_argument("--output-dir", required=True, type=Path, help="where to write the report")
    parser.add_argument("--ablation", metavar="GATED=UNGATED", help="policy names of the gating ablation")
    parser.add_argument("--ablation-level", help="perturbed level in the ablation figure (default d1)")
    parser.add_argument(
        "--strict",
        action="store_true",
        help="fail on incomplete cells and on cell folders without cell.json instead of skipping them",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        report = build_report(args.folders, args.output_dir, args.ablation, args.ablation_level, args.strict)
    except RecordsError as e:
        parser.exit(1, f"lerobot-dsvla-report: error: {e}\n")
    print(f"Report written to {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
