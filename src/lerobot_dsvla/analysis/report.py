"""``lerobot-dsvla-report``: the paper's tables and figures from benchmark folders.

Usage::

    lerobot-dsvla-report outputs/bench [more folders...] --output-dir outputs/report \\
        [--ablation GATED=UNGATED] [--ablation-level d1] [--strict]

Writes into ``--output-dir``: ``success.{md,csv}`` (Tables 1-2), ``robustness.{md,csv}``
(retention and degradation vs clean), ``trajectories.{md,csv}`` (Table 4), ``summary.json``, the
PNG figures and ``report.md``, an index of all of them. Metric conventions are in
:mod:`lerobot_dsvla.analysis.metrics`.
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
    TrajectoryStats,
    macro_average,
    robustness,
    success_table,
    trajectory_stats,
)
from lerobot_dsvla.analysis.records import Cell, RecordsError, level_order, load_cells, suite_order
from lerobot_dsvla.envs.perturbation import PERTURBATION_PRESETS

logger = logging.getLogger(__name__)

Rates = dict[str, dict[str, dict[str, float]]]  # policy -> level -> suite -> SR (%)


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


# -- tables ---------------------------------------------------------------------------------------


def write_success(rates: Rates, suites: Sequence[str], out: Path) -> str:
    """``success.csv`` / ``success.md``: policy x level rows, suite columns and the macro Average."""
    header = ["policy", "level", *suites, "average"]
    rows = []
    for policy in sorted(rates):
        for level in _levels(rates[policy]):
            r = rates[policy][level]
            rows.append([policy, level, *(r.get(s) for s in suites), macro_average(r.values())])
    _write_csv(out / "success.csv", header, rows)
    md = _md_table(
        ["Policy", "Level", *suites, "Average"],
        [[p, lv, *(_fmt(v, 1) for v in vals[:-1]), _fmt(vals[-1], 2)] for p, lv, *vals in rows],
    )
    (out / "success.md").write_text("# Success rate (%)\n\n" + md, encoding="utf-8")
    return md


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


def trajectory_table(cells: Sequence[Cell]) -> dict[tuple[str, str], TrajectoryStats]:
    """Table-4 statistics per (policy, level), successful episodes of all suites pooled."""
    pooled: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cells:
        pooled.setdefault((c.policy, c.level), []).extend(c.episodes)
    return {k: trajectory_stats(v) for k, v in pooled.items()}


def write_trajectories(stats: Mapping[tuple[str, str], TrajectoryStats], out: Path) -> str:
    """``trajectories.csv`` / ``.md``: Hor., Hz, Inf. ms, Loop ms, |A|, |J|, n successful episodes."""
    keys = sorted(stats, key=lambda k: (k[0], level_order(k[1])))
    rows = [
        [p, lv, s.horizon, s.hz, s.inference_ms, s.loop_ms, s.abs_a, s.abs_j, s.n_successful]
        for (p, lv), s in ((k, stats[k]) for k in keys)
    ]
    _write_csv(
        out / "trajectories.csv",
        ["policy", "level", "horizon", "hz", "inference_ms", "loop_ms", "abs_a", "abs_j", "n_successful"],
        rows,
    )
    md = _md_table(
        ["Policy", "Level", "Hor.", "Hz", "Inf. (ms)", "Loop (ms)", "abs A", "abs J", "n"],
        [
            [p, lv, _fmt(h, 1), _fmt(hz, 2), _fmt(inf, 1), _fmt(loop, 1), _fmt(a, 3), _fmt(j, 3), str(n)]
            for p, lv, h, hz, inf, loop, a, j, n in rows
        ],
    )
    note = (
        "Successful episodes only, all suites pooled. Hor. = policy steps to success; Hz = 1000 / mean "
        "loop ms; abs A / abs J = mean absolute first / second difference of the executed normalised "
        "actions.\n\n"
    )
    (out / "trajectories.md").write_text("# Successful trajectories\n\n" + note + md, encoding="utf-8")
    return note + md


def summary(cells: Sequence[Cell]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{policy: {level: {suite: {"success_rate", "n_episodes"}, ..., "average"}}}``."""
    table = success_table(cells)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for policy in sorted(table):
        out[policy] = {}
        for level in _levels(table[policy]):
            by_suite = table[policy][level]
            entry: dict[str, Any] = {
                s: {"success_rate": by_suite[s][0], "n_episodes": by_suite[s][1]}
                for s in sorted(by_suite, key=suite_order)
            }
            entry["average"] = macro_average(v[0] for v in by_suite.values())
            out[policy][level] = entry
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


def _ablation_md(rates: Rates, gated: str, ungated: str, level: str | None) -> str:
    rows = []
    for name in (gated, ungated):
        r = rates[name]
        rows.append(
            [name, _fmt(macro_average(r.get("none", {}).values()), 2)]
            + ([_fmt(macro_average(r.get(level, {}).values()), 2)] if level else [])
        )
    header = ["Policy", "clean avg SR"] + ([f"{level} avg SR"] if level else [])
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
        strict: Fail on incomplete cells instead of skipping them.

    Returns:
        The path of ``report.md``.

    Raises:
        RecordsError: On missing or malformed inputs (the message names the file).
    """
    cells = load_cells([Path(f) for f in folders], strict=strict)
    if not cells:
        raise RecordsError(f"No complete cells under {[str(f) for f in folders]}; nothing to report.")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    suites = _suites(cells)
    rates: Rates = {}
    for c in cells:
        rates.setdefault(c.policy, {}).setdefault(c.level, {})[c.suite] = 100.0 * c.n_successes / c.n_episodes

    success_md = write_success(rates, suites, out)
    robustness_md = write_robustness(rates, suites, out)
    traj = trajectory_table(cells)
    traj_md = write_trajectories(traj, out)
    (out / "summary.json").write_text(json.dumps(summary(cells), indent=2) + "\n", encoding="utf-8")

    figures: list[tuple[str, Path]] = []

    def add(title: str, path: Path | None) -> None:
        if path is not None:
            figures.append((title, path))

    averages = {p: {lv: macro_average(r.values()) for lv, r in by.items()} for p, by in rates.items()}
    add(
        "Average success vs perturbation difficulty",
        plots.plot_success_vs_difficulty(averages, out / "success_vs_difficulty.png"),
    )
    add("Success per suite", plots.plot_suite_bars(rates, out / "suite_bars.png"))

    pair = parse_ablation(ablation, rates) if ablation else detect_ablation(cells)
    ablation_md = ""
    if pair is not None:
        gated, ungated = pair
        common = [lv for lv in _levels(rates[gated]) if lv != "none" and lv in rates[ungated]]
        level = ablation_level or ("d1" if "d1" in common else (common[0] if common else None))
        if level is not None and level not in common:
            logger.info("ablation: level %s missing for %s or %s; showing clean only.", level, gated, ungated)
            level = None
        add(
            f"Inhibitory-gating ablation ({gated} vs {ungated})",
            plots.plot_ablation(
                rates[gated], rates[ungated], level or "none", out / "ablation.png", (gated, ungated)
            ),
        )
        ablation_md = _ablation_md(rates, gated, ungated, level)
    else:
        logger.info("ablation: no --ablation given and no gated/ungated dsvla pair found; plot skipped.")

    pooled: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cells:
        if c.level != "none":
            pooled.setdefault((c.policy, c.level), []).extend(c.episodes)
    for (policy, level), episodes in sorted(pooled.items(), key=lambda kv: (kv[0][0], level_order(kv[0][1]))):
        name = f"trajectory_{_safe(policy)}_{_safe(level)}.png"
        add(
            f"End-effector trajectories: {policy}, {level}",
            plots.plot_trajectory(pick_examples(episodes), out / name, title=f"{policy} - {level}"),
        )

    for c in cells:
        files = [f for folder in c.folders for f in sorted(Path(folder).glob("dynamics*.jsonl"))]
        if not files:
            continue
        records = [r for f in files for r in load_dynamics(f)]
        protocol = PERTURBATION_PRESETS.get(c.level)
        window = (protocol.start, protocol.end) if protocol is not None else (0, 0)
        add(
            f"Head dynamics: {c.policy}, {c.level}, {c.suite}",
            plot_dynamics(
                records, window, out / f"dynamics_{_safe(c.policy)}_{_safe(c.level)}_{_safe(c.suite)}.png"
            ),
        )

    parts = [
        "# DS-VLA benchmark report\n",
        f"Sources: {', '.join(str(f) for f in folders)}. {len(cells)} cells "
        f"({sum(c.n_episodes for c in cells)} episodes).\n",
        "## Success rate (%)\n",
        success_md,
        "## Robustness vs clean\n",
        robustness_md,
        "## Successful trajectories\n",
        traj_md,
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
        description="Tables (success, robustness, successful trajectories) and figures from benchmark folders.",
    )
    parser.add_argument(
        "folders", nargs="+", type=Path, help="benchmark output folders (searched recursively)"
    )
    parser.add_argument("--output-dir", required=True, type=Path, help="where to write the report")
    parser.add_argument("--ablation", metavar="GATED=UNGATED", help="policy names of the gating ablation")
    parser.add_argument("--ablation-level", help="perturbed level in the ablation figure (default d1)")
    parser.add_argument("--strict", action="store_true", help="fail on incomplete cells instead of skipping")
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
