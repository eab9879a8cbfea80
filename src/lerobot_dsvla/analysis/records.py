"""Load benchmark cells: ``cell.json`` + LeRobot's ``eval_info.json`` + the episode records.

Layout written by the benchmark runner (one ``lerobot-eval`` run per cell)::

    <root>/<policy>/<level>/<suite>/[shard-<K>-of-<N>/]
        cell.json        the runner's description of the cell (``complete: true`` when done)
        eval_info.json   LeRobot's output; success counts are taken from here
        episodes*.jsonl  EpisodeRecorderWrapper records (see docs/records.md)

Shards of one (policy, level, suite) are merged into one :class:`Cell`.

The perturbation protocol of a cell is the one that ran: ``cell.json``'s ``protocol``, else the
``protocol`` of its episode records; only folders written before either existed fall back to the
level's preset (:data:`~lerobot_dsvla.envs.perturbation.PERTURBATION_PRESETS`), with a warning.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_dsvla.analysis.stats import EpisodeOutcome
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS, PERTURBATION_PRESETS, PerturbationProtocol

logger = logging.getLogger(__name__)

LEVELS: tuple[str, ...] = PERTURBATION_LEVELS
"""Perturbation levels in order of difficulty (the env's own list)."""

CELL_OUTPUT_FILES: tuple[str, ...] = ("eval_info.json", "eval.log", "episodes*.jsonl", "dynamics*.jsonl")
"""Files of a benchmark cell; a folder holding any of them but no ``cell.json`` is reported."""

SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
"""LIBERO suites in the paper's usual order (others sort after these, alphabetically)."""

REQUIRED_CELL_KEYS: tuple[str, ...] = ("policy", "level", "suite", "complete")
"""Keys a ``cell.json`` must have."""

CELL_LAYOUT = "<root>/<policy>/<level>/<suite>/[shard-<K>-of-<N>/]cell.json"


class RecordsError(ValueError):
    """A benchmark folder or one of its files is missing or malformed (the message names it)."""


def level_order(level: str) -> tuple[int, int, str]:
    """Sort key: the env's levels in their order (none, d1, d2, d3, ...), a variant named
    ``<level>_<suffix>`` (e.g. ``d1_printed``) right after its level, other names alphabetically last."""
    if level in LEVELS:
        return (LEVELS.index(level), 0, "")
    base = next((lv for lv in sorted(LEVELS, key=len, reverse=True) if level.startswith(lv + "_")), None)
    if base is not None:
        return (LEVELS.index(base), 1, level)
    return (len(LEVELS), 0, level)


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
        protocol: The perturbation protocol that ran (``PerturbationProtocol.to_dict()``), or None
            when unknown (an old folder of a level without preset).
        protocol_source: Where ``protocol`` came from: ``"cell"`` (cell.json), ``"records"``
            (episode records), ``"preset"`` (fallback for old folders) or ``"unknown"``.
        outcomes: Per-episode results from ``eval_info.json`` with their identity (reset seed,
            initial state, perturbation seed) for paired comparisons (:func:`episode_outcomes`).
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
    protocol: dict[str, Any] | None = None
    protocol_source: str = "unknown"
    outcomes: list[EpisodeOutcome] = field(default_factory=list)

    @property
    def key(self) -> tuple[str, str, str]:
        """``(policy, level, suite)``."""
        return (self.policy, self.level, self.suite)

    @property
    def window(self) -> tuple[int, int]:
        """``(start, end)`` policy steps of the applied perturbation window; ``(0, 0)`` for none."""
        return protocol_window(self.protocol)


def protocol_window(protocol: Mapping[str, Any] | None) -> tuple[int, int]:
    """``(start, end)`` policy steps of a protocol dict's window; ``(0, 0)`` for none or an empty one."""
    p = protocol or {}
    length = int(p.get("length") or 0)
    return (int(p.get("start") or 0), int(p.get("start") or 0) + length) if length else (0, 0)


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


def task_successes(eval_info: Any, suite: str, path: Path) -> dict[int, list[bool]] | None:
    """Per task of ``suite``, the success of each episode in evaluation order, from a LeRobot 0.6.1
    ``eval_info.json`` (``per_task[*].metrics.successes``); None when the file has only
    ``per_group`` aggregates.

    Raises:
        RecordsError: If the file is not an object, or ``per_task`` lacks the suite or a list.
    """
    if not isinstance(eval_info, dict):
        raise RecordsError(f"{path}: expected a JSON object (LeRobot's eval_info.json).")
    per_task = eval_info.get("per_task")
    if not (isinstance(per_task, list) and per_task):
        return None
    out: dict[int, list[bool]] = {}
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
        out.setdefault(int(entry.get("task_id") or 0), []).extend(bool(s) for s in successes)
    if not any(out.values()):
        raise RecordsError(f"{path}: no per_task results for suite {suite!r} (found {sorted(groups)}).")
    return out


def count_successes(eval_info: Any, suite: str, path: Path) -> tuple[int, int]:
    """``(n_successes, n_episodes)`` of ``suite`` in a LeRobot 0.6.1 ``eval_info.json``.

    Counts ``per_task[*].metrics.successes`` of the suite's tasks (LeRobot keeps exactly
    ``n_episodes`` per task there); falls back to ``per_group[suite]`` (``pc_success`` x
    ``n_episodes``) when ``per_task`` is absent.

    Raises:
        RecordsError: If the file has no results for ``suite``.
    """
    per_task = task_successes(eval_info, suite, path)
    if per_task is not None:
        flat = [s for succ in per_task.values() for s in succ]
        return sum(flat), len(flat)
    group = (eval_info.get("per_group") or {}).get(suite)
    if isinstance(group, dict) and "n_episodes" in group and "pc_success" in group:
        n_all = int(group["n_episodes"])
        pc = float(group["pc_success"])
        return (0 if math.isnan(pc) else round(pc * n_all / 100.0)), n_all
    raise RecordsError(
        f"{path}: no results for suite {suite!r}; expected per_task[*].metrics.successes or "
        f"per_group[{suite!r}] as written by lerobot-eval."
    )


def _protocol_dict(data: Any, where: str) -> dict[str, Any]:
    """Validate a recorded protocol through :class:`PerturbationProtocol` and return its dict."""
    try:
        return PerturbationProtocol.from_dict(data).to_dict()
    except (TypeError, ValueError) as e:
        raise RecordsError(f"{where}: invalid perturbation protocol {data!r}: {e}") from None


def resolve_protocol(
    meta: dict[str, Any], records: Sequence[dict[str, Any]], level: str, where: Path
) -> tuple[dict[str, Any] | None, str]:
    """The protocol a cell ran and where it was found: ``cell.json``, else its episode records,
    else (old folders, with a warning) the level's preset.

    Returns:
        ``(protocol dict or None, source)`` with source ``"cell"``, ``"records"``, ``"preset"`` or
        ``"unknown"``.

    Raises:
        RecordsError: If a protocol is malformed, or the records disagree among themselves.
    """
    from_records = {}
    for r in records:
        if r.get("protocol"):
            p = _protocol_dict(r["protocol"], f"{where.parent} episode record")
            from_records[json.dumps(p, sort_keys=True)] = p
    if len(from_records) > 1:
        raise RecordsError(
            f"Episode records under {where.parent} carry {len(from_records)} different protocols; "
            "a cell folder must hold one evaluation."
        )
    record_protocol = next(iter(from_records.values()), None)
    if meta.get("protocol"):
        protocol = _protocol_dict(meta["protocol"], str(where))
        if record_protocol is not None and record_protocol != protocol:
            logger.warning(
                "%s: protocol differs from its episode records' (%s vs %s); using cell.json's.",
                where,
                protocol,
                record_protocol,
            )
        return protocol, "cell"
    if record_protocol is not None:
        return record_protocol, "records"
    preset = PERTURBATION_PRESETS.get(level)
    if preset is not None:  # load_cells warns once for all such cells
        return preset.to_dict(), "preset"
    logger.warning("%s: no protocol recorded and no preset named %r; window unknown.", where, level)
    return None, "unknown"


def protocol_summary(protocol: Mapping[str, Any] | None) -> str:
    """One line stating a protocol's window, noise, overwrite and gripper rule (``"unknown"`` for None)."""
    if protocol is None:
        return "unknown"
    length = int(protocol.get("length") or 0)
    if not length:
        return "no perturbation"
    start = int(protocol.get("start") or 0)
    parts = [
        f"steps {start}-{start + length - 1}",
        f"noise std {protocol.get('translation_std')} / {protocol.get('rotation_std')}",
    ]
    if protocol.get("override_steps"):
        parts.append(
            f"translation {list(protocol.get('translation_override') or [])} x {protocol['override_steps']}"
        )
    if protocol.get("gripper_mode", "none") != "none" and protocol.get("gripper_steps"):
        parts.append(f"gripper {protocol['gripper_mode']} x {protocol['gripper_steps']}")
    parts.append(f"seed {protocol.get('seed')}")
    return ", ".join(parts)


def episode_outcomes(
    suite: str,
    per_task: Mapping[int, Sequence[bool]] | None,
    meta: Mapping[str, Any],
    records: Sequence[Mapping[str, Any]],
    protocol: Mapping[str, Any] | None,
) -> list[EpisodeOutcome]:
    """Per-episode outcomes of a cell with the identity a paired comparison checks.

    Episode ``i`` of a task (``eval_info.json``'s order) was reset with seed ``seed + i``
    (``cell.json``'s ``seed``, LeRobot's ``start_seed``). Its LIBERO initial state is index ``i``
    when the cell ran one env per task (``batch_size`` 1, at the top level of ``cell.json`` or in
    its ``settings``, or records that all come from sub-env 0 and are all seeded):
    LeRobot's LIBERO env steps its initial-state index once per reset, and with several sub-envs
    Gymnasium's autoresets make that count depend on the policy. A record's own
    ``init_state_id``, when present, is used instead. The perturbation draw depends on the reset
    seed and the protocol (its ``seed`` included). Unknown values are None, which a pairing refuses.
    """
    if not per_task:
        return []
    settings = meta.get("settings") if isinstance(meta.get("settings"), Mapping) else {}
    seed = meta.get("seed", settings.get("seed"))
    batch = meta.get("batch_size", settings.get("batch_size"))
    by_seed = {r.get("episode_key"): r for r in records if r.get("seeded")}
    single_env = batch == 1 or (
        batch is None
        and bool(records)
        and all(int(r.get("env_index") or 0) == 0 for r in records)
        and all(r.get("seeded") for r in records)
    )
    protocol_key = (
        None
        if protocol is None
        else tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in protocol.items()))
    )
    out = []
    for task_id, successes in sorted(per_task.items()):
        for i, ok in enumerate(successes):
            reset_seed = int(seed) + i if seed is not None else None
            record = by_seed.get(reset_seed) if reset_seed is not None else None
            init_state = record.get("init_state_id") if record is not None else None
            if init_state is None and single_env:
                init_state = i
            identity = {
                "reset_seed": reset_seed,
                "init_state": init_state,
                "perturbation_seed": None if protocol is None else protocol.get("seed"),
                "protocol": protocol_key,
            }
            out.append(EpisodeOutcome(key=(suite, int(task_id), i), identity=identity, success=bool(ok)))
    return out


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
    eval_info = read_json(eval_path)
    n_succ, n_all = count_successes(eval_info, suite, eval_path)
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
    protocol, source = resolve_protocol(meta, records, str(meta["level"]), cell_json)
    outcomes = episode_outcomes(suite, task_successes(eval_info, suite, eval_path), meta, records, protocol)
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
        protocol=protocol,
        protocol_source=source,
        outcomes=outcomes,
    )


_SOURCES = ("unknown", "preset", "records", "cell")  # weakest first: a merged cell shows the weakest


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
    protocols = {json.dumps(c.protocol, sort_keys=True): c.folders[0] for c in cells}
    if len(protocols) > 1:
        raise RecordsError(
            f"Shards of {first.key} ran different perturbation protocols: "
            + "; ".join(f"{folder}: {p}" for p, folder in protocols.items())
        )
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
        protocol=first.protocol,
        protocol_source=min((c.protocol_source for c in cells), key=_SOURCES.index),
        outcomes=[o for c in cells for o in c.outcomes],
    )


def load_cells(roots: Sequence[Path | str], strict: bool = False) -> list[Cell]:
    """Find and load every ``cell.json`` under ``roots`` (recursively), shards merged.

    Args:
        roots: Folders to search.
        strict: Raise on incomplete cells and on cell folders without ``cell.json`` (evaluation
            output but no cell description: an interrupted or failed cell) instead of skipping
            them with a warning.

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
        orphans = sorted(
            {f.parent for pattern in CELL_OUTPUT_FILES for f in root.rglob(pattern)}
            - {c.parent for c in cell_files}
        )
        for folder in orphans:
            msg = (
                f"{folder} holds evaluation output ({', '.join(sorted(p.name for p in folder.iterdir()))}) "
                "but no cell.json: the cell was interrupted or failed"
            )
            if strict:
                raise RecordsError(msg + "; rerun the benchmark to complete it, or drop --strict to skip it.")
            logger.warning("%s; skipped.", msg)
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
    assumed = [c for c in merged if c.protocol_source == "preset"]
    if assumed:
        logger.warning(
            "%d cell(s) (e.g. %s) carry no perturbation protocol in cell.json or their episode records "
            "(written by an older version); assuming their level's preset, which may not be what ran.",
            len(assumed),
            assumed[0].folders[0],
        )
    merged.sort(key=lambda c: (c.policy, level_order(c.level), suite_order(c.suite)))
    return merged
