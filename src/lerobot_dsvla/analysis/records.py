"""Load benchmark cells: ``cell.json`` + LeRobot's ``eval_info.json`` + the episode records.

Layout written by the benchmark runner (one ``lerobot-eval`` run per cell)::

    <root>/<policy>/<level>/<suite>/[shard-<K>-of-<N>/]
        cell.json        the runner's description of the cell (``complete: true`` when done)
        eval_info.json   LeRobot's output; success counts are taken from here
        episodes*.jsonl  EpisodeRecorderWrapper records (see docs/records.md)

Shards of one (policy, level, suite) are merged into one :class:`Cell`.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

LEVELS: tuple[str, ...] = ("none", "d1", "d2", "d3")
"""Perturbation levels in order of difficulty."""

SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
"""LIBERO suites in the paper's usual order (others sort after these, alphabetically)."""

REQUIRED_CELL_KEYS: tuple[str, ...] = ("policy", "level", "suite", "complete")
"""Keys a ``cell.json`` must have."""

CELL_LAYOUT = "<root>/<policy>/<level>/<suite>/[shard-<K>-of-<N>/]cell.json"


class RecordsError(ValueError):
    """A benchmark folder or one of its files is missing or malformed (the message names it)."""


def level_order(level: str) -> tuple[int, str]:
    """Sort key putting none, d1, d2, d3 first, then other level names alphabetically."""
    return (LEVELS.index(level), "") if level in LEVELS else (len(LEVELS), level)


def suite_order(suite: str) -> tuple[int, str]:
    """Sort key putting the four LIBERO suites first in the paper's order."""
    return (SUITES.index(suite), "") if suite in SUITES else (len(SUITES), suite)


@dataclass
class Cell:
    """One (policy, level, suite) evaluation, its shards merged.

    Attributes:
        policy: Policy name (the runner's, not necessarily the policy type).
        level: Perturbation level.
        suite: LIBERO suite name.
        shards: ``(K, N)`` of every merged shard, sorted.
        n_episodes: Episodes evaluated, from ``eval_info.json``.
        n_successes: Successful episodes, from ``eval_info.json``.
        episodes: Episode records used for trajectory statistics (see :func:`select_episodes`).
        policy_info: ``cell.json``'s ``policy_info`` (type, use_inhibitory_gate, head_type).
        policy_path: Checkpoint path or hub id.
        task_ids: Task ids of all shards.
        folders: Cell folders merged into this cell.
        n_dropped_episodes: Records not used (unseeded autoresets, extra batch episodes).
    """

    policy: str
    level: str
    suite: str
    shards: list[tuple[int, int]]
    n_episodes: int
    n_successes: int
    episodes: list[dict[str, Any]] = field(default_factory=list)
    policy_info: dict[str, Any] = field(default_factory=dict)
    policy_path: str = ""
    task_ids: list[int] = field(default_factory=list)
    folders: list[Path] = field(default_factory=list)
    n_dropped_episodes: int = 0

    @property
    def key(self) -> tuple[str, str, str]:
        """``(policy, level, suite)``."""
        return (self.policy, self.level, self.suite)


def read_json(path: Path) -> Any:
    """Parse a JSON file, raising :class:`RecordsError` naming the file and line on failure."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise RecordsError(f"Cannot read {path}: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise RecordsError(
            f"Malformed JSON in {path} at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Parse a JSON-lines file (blank lines skipped); errors name the file and line."""
    out: list[dict[str, Any]] = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise RecordsError(f"Cannot read {path}: {e}") from None
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise RecordsError(
                f"Malformed JSON in {path} at line {lineno}, column {e.colno}: {e.msg}"
            ) from None
        if not isinstance(obj, dict):
            raise RecordsError(f"{path} line {lineno}: expected a JSON object, got {type(obj).__name__}.")
        out.append(obj)
    return out


def count_successes(eval_info: Any, suite: str, path: Path) -> tuple[int, int]:
    """``(n_successes, n_episodes)`` of ``suite`` in a LeRobot 0.6.1 ``eval_info.json``.

    Counts ``per_task[*].metrics.successes`` of the suite's tasks (LeRobot keeps exactly
    ``n_episodes`` per task there); falls back to ``per_group[suite]`` (``pc_success`` x
    ``n_episodes``) when ``per_task`` is absent.

    Raises:
        RecordsError: If the file has no results for ``suite``.
    """
    if not isinstance(eval_info, dict):
        raise RecordsError(f"{path}: expected a JSON object (LeRobot's eval_info.json).")
    per_task = eval_info.get("per_task")
    if isinstance(per_task, list) and per_task:
        n_succ = n_all = 0
        groups: set[str] = set()
        for entry in per_task:
            groups.add(str(entry.get("task_group")))
            if entry.get("task_group") != suite:
                continue
            successes = (entry.get("metrics") or {}).get("successes")
            if not isinstance(successes, list):
                raise RecordsError(
                    f"{path}: per_task entry for task {entry.get('task_id')} has no successes list."
                )
            n_succ += sum(bool(s) for s in successes)
            n_all += len(successes)
        if n_all:
            return n_succ, n_all
        raise RecordsError(f"{path}: no per_task results for suite {suite!r} (found {sorted(groups)}).")
    group = (eval_info.get("per_group") or {}).get(suite)
    if isinstance(group, dict) and "n_episodes" in group and "pc_success" in group:
        n_all = int(group["n_episodes"])
        pc = float(group["pc_success"])
        return (0 if math.isnan(pc) else round(pc * n_all / 100.0)), n_all
    raise RecordsError(
        f"{path}: no results for suite {suite!r}; expected per_task[*].metrics.successes or "
        f"per_group[{suite!r}] as written by lerobot-eval."
    )


def select_episodes(
    records: Iterable[dict[str, Any]], n_per_task: int | None
) -> tuple[list[dict[str, Any]], int]:
    """The records one cell folder contributes to trajectory statistics.

    Conventions: when any record is seeded, unseeded ones (Gymnasium autoresets the rollout
    discards) are dropped. When ``n_per_task`` is known, at most that many seeded episodes are
    kept per task, the lowest seeds: LeRobot seeds episode ``i`` with ``start_seed + i`` and
    discards the surplus episodes of the last batch, whose seeds are the highest.

    Returns:
        The kept records and the number dropped.
    """
    records = list(records)
    if not any(r.get("seeded") for r in records):
        return records, 0
    seeded = [r for r in records if r.get("seeded")]
    if n_per_task:
        by_task: dict[Any, list[dict[str, Any]]] = {}
        for r in seeded:
            by_task.setdefault(r.get("task_id"), []).append(r)
        seeded = []
        for task_records in by_task.values():
            task_records.sort(key=lambda r: (r.get("episode_key") is None, r.get("episode_key") or 0))
            seeded.extend(task_records[:n_per_task])
    return seeded, len(records) - len(seeded)


def _load_one(folder: Path, cell_json: Path, strict: bool) -> Cell | None:
    meta = read_json(cell_json)
    if not isinstance(meta, dict):
        raise RecordsError(f"{cell_json}: expected a JSON object.")
    missing = [k for k in REQUIRED_CELL_KEYS if k not in meta]
    if missing:
        raise RecordsError(f"{cell_json} lacks required key(s) {missing} (needs {list(REQUIRED_CELL_KEYS)}).")
    if not meta["complete"]:
        msg = f"{cell_json}: cell is incomplete (complete: false)"
        if strict:
            raise RecordsError(msg + "; rerun it or drop --strict to skip it.")
        logger.warning("%s; skipped.", msg)
        return None
    eval_path = folder / "eval_info.json"
    if not eval_path.is_file():
        raise RecordsError(
            f"{eval_path} is missing: {cell_json} says the cell is complete but LeRobot's output is absent."
        )
    suite = str(meta["suite"])
    n_succ, n_all = count_successes(read_json(eval_path), suite, eval_path)
    shard = meta.get("shard") or [0, 1]
    try:
        k, n = int(shard[0]), int(shard[1])
    except (TypeError, ValueError, IndexError):
        raise RecordsError(f"{cell_json}: 'shard' must be [K, N], got {shard!r}.") from None
    records: list[dict[str, Any]] = []
    for path in sorted(folder.glob("episodes*.jsonl")):
        records.extend(read_jsonl(path))
    n_per_task = meta.get("n_episodes_per_task")
    episodes, dropped = select_episodes(records, int(n_per_task) if n_per_task else None)
    return Cell(
        policy=str(meta["policy"]),
        level=str(meta["level"]),
        suite=suite,
        shards=[(k, n)],
        n_episodes=n_all,
        n_successes=n_succ,
        episodes=episodes,
        policy_info=dict(meta.get("policy_info") or {}),
        policy_path=str(meta.get("policy_path", "")),
        task_ids=[int(t) for t in meta.get("task_ids") or []],
        folders=[folder],
        n_dropped_episodes=dropped,
    )


def _merge(cells: Sequence[Cell]) -> Cell:
    first = cells[0]
    seen: dict[tuple[int, int], Path] = {}
    for c in cells:
        for s in c.shards:
            if s in seen:
                raise RecordsError(
                    f"Duplicate shard {s[0]}-of-{s[1]} for {first.key}: {seen[s]} and {c.folders[0]}."
                )
            seen[s] = c.folders[0]
    totals = {s[1] for s in seen}
    if len(totals) > 1:
        raise RecordsError(f"Shards of {first.key} disagree on the shard count: {sorted(seen)}.")
    total = totals.pop()
    if len(seen) != total:
        missing = sorted(set(range(total)) - {s[0] for s in seen})
        logger.warning(
            "%s: shard(s) %s of %d are missing; reporting the shards present.", first.key, missing, total
        )
    return Cell(
        policy=first.policy,
        level=first.level,
        suite=first.suite,
        shards=sorted(seen),
        n_episodes=sum(c.n_episodes for c in cells),
        n_successes=sum(c.n_successes for c in cells),
        episodes=[e for c in cells for e in c.episodes],
        policy_info=first.policy_info,
        policy_path=first.policy_path,
        task_ids=sorted({t for c in cells for t in c.task_ids}),
        folders=[f for c in cells for f in c.folders],
        n_dropped_episodes=sum(c.n_dropped_episodes for c in cells),
    )


def load_cells(roots: Sequence[Path | str], strict: bool = False) -> list[Cell]:
    """Find and load every ``cell.json`` under ``roots`` (recursively), shards merged.

    Args:
        roots: Folders to search.
        strict: Raise on incomplete cells instead of skipping them with a warning.

    Returns:
        Cells sorted by policy, level (none, d1, d2, d3) and suite.

    Raises:
        RecordsError: For a missing folder, a folder without cells, malformed or incomplete
            files, or duplicate shards; the message names the file.
    """
    groups: dict[tuple[str, str, str], list[Cell]] = {}
    seen: set[Path] = set()  # the same folder reached from two roots counts once
    for root in map(Path, roots):
        if not root.is_dir():
            raise RecordsError(f"{root} is not a folder; expected a benchmark output folder ({CELL_LAYOUT}).")
        cell_files = sorted(root.rglob("cell.json"))
        if not cell_files:
            raise RecordsError(
                f"No cell.json found under {root}; expected benchmark cells laid out as {CELL_LAYOUT}."
            )
        for cell_json in cell_files:
            if cell_json.resolve() in seen:
                continue
            seen.add(cell_json.resolve())
            cell = _load_one(cell_json.parent, cell_json, strict)
            if cell is not None:
                groups.setdefault(cell.key, []).append(cell)
    merged = [_merge(cells) for cells in groups.values()]
    merged.sort(key=lambda c: (c.policy, level_order(c.level), suite_order(c.suite)))
    return merged
