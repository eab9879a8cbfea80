"""``lerobot-dsvla-benchmark``: evaluate policies over LIBERO suites x perturbation levels.

Each cell (policy x level x suite [x shard]) is one ``lerobot-eval`` run on the
``libero_perturbed`` env, written to its own folder::

    <output-dir>/<policy>/<level>/<suite>/[shard-<K>-of-<N>/]
        eval_info.json  videos/  eval.log   (lerobot-eval's own outputs and its log)
        episodes-*.jsonl                    (per-episode records, see docs/records.md)
        cell.json                           (written last: marks the cell complete)

A run is resumable: complete cells are skipped, an interrupted cell is started again from scratch.
``--shard K/N`` splits every suite's tasks over N jobs (task ``t`` goes to shard ``t mod N``), so
a job array covers the full protocol; ``lerobot-dsvla-report`` merges the shards. ``--jobs N``
runs N cells at once on one machine (each is its own process; LIBERO renders on one core).

Policies are ``NAME=PATH`` pairs (a checkpoint folder or Hub id of any LeRobot policy), or
``NAME=expert`` for the scripted expert as a reference row.

Example:
    ```bash
    lerobot-dsvla-benchmark --policy dsvla=outputs/train/checkpoints/last/pretrained_model \\
        --suites libero_spatial,libero_object,libero_goal,libero_10 --levels none,d1,d2,d3 \\
        --n-episodes 50 --output-dir outputs/benchmark
    lerobot-dsvla-report outputs/benchmark --output-dir outputs/report
    ```
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_dsvla.benchmark.eval_launcher import CheckpointError, check_checkpoint
from lerobot_dsvla.envs.configs import DEFAULT_HORIZON, PAPER_HORIZONS, PROTOCOL_FLAGS
from lerobot_dsvla.envs.perturbation import (
    DEFAULT_LEVELS,
    PERTURBATION_LEVELS,
    PERTURBATION_PRESETS,
    PerturbationProtocol,
)

logger = logging.getLogger(__name__)

EXPERT = "expert"
LIBERO_SUITES = tuple(PAPER_HORIZONS)
TASKS_PER_SUITE = 10
INTERRUPTED_EXIT_CODE = 130  # 128 + SIGINT, what a shell reports for a Ctrl-C'd program
STOP_TIMEOUT_S = 10.0  # how long a stopped cell gets to exit after SIGTERM before SIGKILL

# lerobot-eval arguments the benchmark sets itself -> the benchmark option that sets them. Passing
# one through --eval-arg would make cell.json misstate what ran.
_OWN_EVAL_ARGS: dict[str, str] = {
    "--env.type": "(always libero_perturbed)",
    "--env.task": "--suites",
    "--env.task_ids": "--task-ids",
    "--env.perturb": "--levels",
    **{f"--env.{flag}": "--perturb-override" for flag in PROTOCOL_FLAGS.values()},
    "--env.observation_height": "--image-size",
    "--env.observation_width": "--image-size",
    "--env.episode_length": "--episode-length",
    "--env.record_dir": "--output-dir",
    "--env.assets_dir": "--assets-dir",
    "--eval.n_episodes": "--n-episodes",
    "--eval.batch_size": "--batch-size",
    "--seed": "--seed",
    "--output_dir": "--output-dir",
    "--policy.path": "--policy",
    "--policy.device": "--device",
}


class BenchmarkError(RuntimeError):
    """A cell failed or the arguments are inconsistent; the message says which and why."""


class BenchmarkInterruptedError(BenchmarkError):
    """The run was stopped by Ctrl-C (SIGINT); the message says what was kept and how to resume."""


@dataclass(frozen=True)
class PolicySpec:
    """A policy to evaluate: a display name and a checkpoint path, Hub id or ``expert``."""

    name: str
    path: str

    @classmethod
    def parse(cls, text: str) -> PolicySpec:
        name, sep, path = text.partition("=")
        if not sep or not name or not path:
            raise BenchmarkError(
                f"--policy expects NAME=PATH (e.g. dsvla=outputs/train/checkpoints/last/pretrained_model "
                f"or expert=expert), got {text!r}."
            )
        if "/" in name or name in (".", ".."):
            raise BenchmarkError(f"Policy name {name!r} is used as a folder name: no '/' allowed.")
        return cls(name=name, path=path)

    @property
    def is_expert(self) -> bool:
        return self.path == EXPERT

    @property
    def is_local(self) -> bool:
        """Whether the path names a folder on this machine (else it is taken as a Hub id)."""
        return not self.is_expert and Path(self.path).expanduser().exists()

    def check(self) -> None:
        """Check, before any cell starts, that the policy can be loaded as far as can be told offline.

        A local folder must be a complete LeRobot checkpoint; anything else must be a valid Hub id
        (whether it exists on the Hub is left to lerobot-eval).

        Raises:
            BenchmarkError: Naming the policy and what is wrong.
        """
        if self.is_expert:
            return
        path = Path(self.path).expanduser()
        if path.exists():
            if not path.is_dir():
                raise BenchmarkError(
                    f"--policy {self.name}={self.path}: not a folder (a checkpoint is a folder)."
                )
            try:
                check_checkpoint(path)
            except CheckpointError as err:
                raise BenchmarkError(f"--policy {self.name}={self.path}: {err}") from None
            return
        from huggingface_hub.utils import HFValidationError, validate_repo_id

        try:
            validate_repo_id(self.path)
        except HFValidationError:
            raise BenchmarkError(
                f"--policy {self.name}={self.path}: no such folder, and not a Hub id (namespace/name). "
                "Give a checkpoint folder (<train output_dir>/checkpoints/last/pretrained_model) or a Hub id."
            ) from None

    def identity(self) -> str | None:
        """sha256 over every file of a local checkpoint folder (config, weights, processors).

        None for the expert and for Hub ids (identified by their id alone).
        """
        if not self.is_local:
            return None
        folder = Path(self.path).expanduser()
        digest = hashlib.sha256()
        for file in sorted(p for p in folder.rglob("*") if p.is_file()):
            digest.update(file.relative_to(folder).as_posix().encode() + b"\0")
            with file.open("rb") as f:
                while chunk := f.read(1 << 23):
                    digest.update(chunk)
            digest.update(b"\0")
        return digest.hexdigest()

    def info(self) -> dict[str, Any]:
        """What the report needs to know about the policy (type, gating, head)."""
        if self.is_expert:
            return {"type": "scripted_expert", "use_inhibitory_gate": None, "head_type": None}
        config_file = Path(self.path) / "config.json"
        config: dict[str, Any] = {}
        if config_file.is_file():
            config = json.loads(config_file.read_text())
        return {
            "type": config.get("type"),
            "use_inhibitory_gate": config.get("use_inhibitory_gate"),
            "head_type": config.get("head_type"),
        }


def parse_override(text: str) -> tuple[str, Any]:
    """Parse one ``--perturb-override FIELD=VALUE`` into ``(field, value)``.

    The value is read as JSON where it parses (``0.05``, ``12``, ``[0.5,0,0]``), else as a string
    (``close``); :class:`PerturbationProtocol` validates it.

    Raises:
        BenchmarkError: If the text is not ``FIELD=VALUE`` or the field is unknown.
    """
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name or not raw.strip():
        raise BenchmarkError(
            f"--perturb-override expects FIELD=VALUE (e.g. translation_std=0.05), got {text!r}."
        )
    if name not in PROTOCOL_FLAGS:
        raise BenchmarkError(
            f"--perturb-override {text}: unknown field {name!r}; the protocol's fields are "
            f"{', '.join(PROTOCOL_FLAGS)}."
        )
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw.strip()
    if value is None:
        raise BenchmarkError(
            f"--perturb-override {text}: a field cannot be unset; to drop the translation overwrite "
            "use override_steps=0, to drop the gripper rule gripper_mode=none."
        )
    return name, value


def _flag_value(value: Any) -> str:
    """A protocol value as draccus reads it on lerobot-eval's command line."""
    if isinstance(value, list | tuple):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)


@dataclass
class BenchmarkConfig:
    """Everything one benchmark run needs.

    ``perturb_overrides`` (protocol field -> value) apply to every level except ``none``, the
    clean reference.
    """

    policies: list[PolicySpec]
    suites: list[str]
    levels: list[str]
    output_dir: Path
    n_episodes: int = 50
    task_ids: list[int] | None = None
    shard: tuple[int, int] = (0, 1)
    batch_size: int = 1
    image_size: int = 224
    episode_length: int | None = None
    device: str | None = None
    seed: int = 1000
    assets_dir: str | None = None
    record_dynamics: bool = False
    extra_eval_args: list[str] = field(default_factory=list)
    jobs: int = 1
    perturb_overrides: dict[str, Any] = field(default_factory=dict)
    force: bool = False

    def __post_init__(self) -> None:
        unknown = [lv for lv in self.levels if lv not in PERTURBATION_PRESETS]
        if unknown:
            raise BenchmarkError(f"Unknown level(s) {unknown}; choose from {', '.join(PERTURBATION_LEVELS)}.")
        k, n = self.shard
        if not 0 <= k < n:
            raise BenchmarkError(f"--shard K/N needs 0 <= K < N, got {k}/{n}.")
        if n > TASKS_PER_SUITE:
            raise BenchmarkError(
                f"--shard splits each suite's {TASKS_PER_SUITE} tasks, so N <= {TASKS_PER_SUITE} (got {n}); "
                "for more jobs, also split by --policy, --levels or --suites."
            )
        if self.n_episodes < 1:
            raise BenchmarkError(f"--n-episodes must be >= 1, got {self.n_episodes}.")
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise BenchmarkError(f"--jobs must be an integer >= 1 (cells run at once), got {self.jobs!r}.")
        if self.episode_length is not None and self.episode_length < 1:
            raise BenchmarkError(f"--episode-length must be >= 1 policy step, got {self.episode_length}.")
        names = [p.name for p in self.policies]
        if len(set(names)) != len(names):
            raise BenchmarkError(f"Policy names must be unique, got {names}.")
        for arg in self.extra_eval_args:
            key = arg.split("=", 1)[0]
            if key in _OWN_EVAL_ARGS:
                raise BenchmarkError(
                    f"--eval-arg={arg}: the benchmark sets {key} itself and records it in cell.json; "
                    f"use {_OWN_EVAL_ARGS[key]} instead."
                )
        unknown_fields = sorted(set(self.perturb_overrides) - set(PROTOCOL_FLAGS))
        if unknown_fields:
            raise BenchmarkError(
                f"Unknown protocol field(s) {unknown_fields}; the fields are {', '.join(PROTOCOL_FLAGS)}."
            )
        for level in self.levels:  # every protocol must build, and fit in every suite's horizon
            protocol = self.protocol(level)
            for suite in self.suites:
                try:
                    protocol.validate_horizon(self.horizon(suite))
                except ValueError as err:
                    raise BenchmarkError(
                        f"Level {level} on {suite}: {err} (--episode-length sets the horizon)."
                    ) from None

    def protocol(self, level: str) -> PerturbationProtocol:
        """The protocol a cell of ``level`` applies: the preset with ``perturb_overrides``.

        Raises:
            BenchmarkError: If an override makes an invalid protocol.
        """
        if level == "none" or not self.perturb_overrides:
            return PERTURBATION_PRESETS[level]
        try:
            return PerturbationProtocol.from_level(level, **self.perturb_overrides)
        except ValueError as err:
            overrides = " ".join(f"{k}={_flag_value(v)}" for k, v in self.perturb_overrides.items())
            raise BenchmarkError(f"--perturb-override {overrides} on level {level}: {err}") from None

    def horizon(self, suite: str) -> int:
        """Episode horizon of ``suite`` in policy steps (``--episode-length`` or the paper's)."""
        if self.episode_length is not None:
            return self.episode_length
        return PAPER_HORIZONS.get(suite, DEFAULT_HORIZON)

    def shard_tasks(self, suite: str) -> list[int]:
        """Task ids of ``suite`` that this shard evaluates."""
        k, n = self.shard
        tasks = self.task_ids if self.task_ids is not None else list(range(TASKS_PER_SUITE))
        return [t for i, t in enumerate(sorted(tasks)) if i % n == k]


@dataclass(frozen=True)
class Cell:
    """One lerobot-eval run."""

    policy: PolicySpec
    level: str
    suite: str
    task_ids: tuple[int, ...]
    folder: Path

    @property
    def label(self) -> str:
        return f"{self.policy.name}/{self.level}/{self.suite}"


def plan_cells(config: BenchmarkConfig) -> list[Cell]:
    """All cells of this shard, in run order (policy, level, suite)."""
    k, n = config.shard
    cells = []
    for policy in config.policies:
        for level in config.levels:
            for suite in config.suites:
                tasks = config.shard_tasks(suite)
                if not tasks:
                    continue
                folder = config.output_dir / policy.name / level / suite
                if n > 1:
                    folder = folder / f"shard-{k}-of-{n}"
                cells.append(Cell(policy, level, suite, tuple(tasks), folder))
    return cells


def read_cell(cell: Cell) -> dict[str, Any] | None:
    """The cell's ``cell.json`` if the cell is complete, else None."""
    marker = cell.folder / "cell.json"
    if not marker.is_file():
        return None
    try:
        meta = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return None
    return meta if isinstance(meta, dict) and meta.get("complete") else None


def is_complete(cell: Cell) -> bool:
    return read_cell(cell) is not None


def cell_settings(config: BenchmarkConfig, cell: Cell, identity: str | None) -> dict[str, Any]:
    """Every setting that changes a cell's result, as recorded in its ``cell.json``.

    Args:
        config: The run.
        cell: The cell.
        identity: The policy's :meth:`PolicySpec.identity` (computed once per run).
    """
    return {
        "policy_path": cell.policy.path,
        "checkpoint_sha256": identity,
        "task_ids": list(cell.task_ids),
        "n_episodes_per_task": config.n_episodes,
        "episode_length": config.horizon(cell.suite),
        "image_size": config.image_size,
        "seed": config.seed,
        "batch_size": config.batch_size,
        "protocol": config.protocol(cell.level).to_dict(),
        "extra_eval_args": list(config.extra_eval_args),
    }


def settings_differences(recorded: dict[str, Any] | None, wanted: dict[str, Any]) -> list[str]:
    """What differs between a complete cell's recorded settings and this run's, in words.

    A checkpoint with the same content hash is the same checkpoint wherever it lies, so a moved
    folder is no difference.
    """
    if not isinstance(recorded, dict):
        return ["cell.json records no settings (written by an older version)"]
    keys = list(wanted)
    if recorded.get("checkpoint_sha256") and wanted.get("checkpoint_sha256"):
        keys.remove("policy_path")
    diffs = []
    for key in keys:
        old, new = recorded.get(key, "<not recorded>"), wanted[key]
        if old == new:
            continue
        if key == "protocol" and isinstance(old, dict):
            fields = [f"{k} {old.get(k)} -> {new.get(k)}" for k in new if old.get(k) != new.get(k)]
            diffs.append("protocol " + ", ".join(fields))
        elif key == "checkpoint_sha256":
            diffs.append("checkpoint content (config, weights or processors changed)")
        else:
            diffs.append(f"{key} {old} -> {new}")
    return diffs


def eval_arguments(config: BenchmarkConfig, cell: Cell) -> list[str]:
    """lerobot-eval arguments of one cell."""
    args = [
        "--env.type=libero_perturbed",
        f"--env.task={cell.suite}",
        f"--env.task_ids=[{','.join(str(t) for t in cell.task_ids)}]",
        f"--env.perturb={cell.level}",
        f"--env.observation_height={config.image_size}",
        f"--env.observation_width={config.image_size}",
        f"--env.record_dir={cell.folder}",
        f"--eval.n_episodes={config.n_episodes}",
        f"--eval.batch_size={config.batch_size}",
        # Sync envs: the recorder shares the process with the policy and gets its forward times.
        "--eval.use_async_envs=false",
        f"--seed={config.seed}",
        f"--output_dir={cell.folder}",
    ]
    if cell.level != "none":
        args += [f"--env.{PROTOCOL_FLAGS[k]}={_flag_value(v)}" for k, v in config.perturb_overrides.items()]
    if config.episode_length is not None:
        args.append(f"--env.episode_length={config.episode_length}")
    if config.assets_dir is not None:
        args.append(f"--env.assets_dir={config.assets_dir}")
    if not cell.policy.is_expert:
        args.append(f"--policy.path={cell.policy.path}")
        if config.device is not None:
            args.append(f"--policy.device={config.device}")
        if config.record_dynamics and cell.policy.info().get("type") == "dsvla":
            args.append(f"--dsvla.dynamics_dir={cell.folder}")
    return [*args, *config.extra_eval_args]


def cell_command(config: BenchmarkConfig, cell: Cell) -> list[str]:
    """The command line that evaluates one cell (lerobot-eval through the timing launcher, or the expert)."""
    module = (
        "lerobot_dsvla.benchmark.expert_eval"
        if cell.policy.is_expert
        else "lerobot_dsvla.benchmark.eval_launcher"
    )
    return [sys.executable, "-m", module, *eval_arguments(config, cell)]


_EXCEPTION_LINE = re.compile(
    r"^(?:[A-Za-z_]\w*\.)*([A-Za-z_]\w*(?:Error|Exception|Exit|Interrupt))(?::\s?.*)?$"
)
_UNDERLYING = re.compile(r'^\s*Underlying error is "(.*)"\s*$')
_WRAPPERS = ("ParsingError", "DecodingError")  # draccus's: "Couldn't instantiate class ...", no cause


def root_cause(log: str) -> str | None:
    """The line of a failed run's log that names why it failed.

    That is the last exception line of the log (``module.SomeError: message``) that is not one of
    draccus's wrappers, or the underlying error draccus quotes when it reports a bad argument.

    Args:
        log: The run's combined stdout and stderr.

    Returns:
        The line, stripped, or None when the log holds no exception.
    """
    cause = None
    for line in log.splitlines():
        line = line.rstrip()
        match = _UNDERLYING.match(line)
        if match:
            cause = match.group(1)
            continue
        match = _EXCEPTION_LINE.match(line)
        if match and match.group(1) not in _WRAPPERS:
            cause = line.strip()
    return cause


class _CellProcesses:
    """The running cells' subprocesses, so that an interrupt can stop them all and start no more."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen[bytes]] = set()
        self.stopping = threading.Event()

    def run(self, command: list[str], log: Any) -> int | None:
        """Run ``command`` with its output to ``log``; None if the run was stopped or never started."""
        with self._lock:  # checked and started under the lock, so stop() cannot miss a process
            if self.stopping.is_set():
                return None
            proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            self._running.add(proc)
        try:
            code = proc.wait()
        finally:
            with self._lock:
                self._running.discard(proc)
        return None if self.stopping.is_set() else code

    def stop(self) -> int:
        """Start nothing more, and terminate what runs (SIGTERM, then SIGKILL after a grace time).

        Returns:
            The number of running cells that were stopped.
        """
        with self._lock:
            self.stopping.set()
            running = list(self._running)
        for proc in running:
            proc.terminate()
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for proc in running:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return len(running)


class _CellStoppedError(Exception):
    """A cell did not run to its end because the run was interrupted."""


def run_cell(
    config: BenchmarkConfig,
    cell: Cell,
    identity: str | None = None,
    processes: _CellProcesses | None = None,
) -> dict[str, Any]:
    """Run one cell in a subprocess and write its ``cell.json``.

    Args:
        config: The run.
        cell: The cell.
        identity: The policy's checkpoint identity (:meth:`PolicySpec.identity`), recorded.
        processes: Where the subprocess is registered, so that an interrupt can stop it.

    Raises:
        BenchmarkError: If the evaluation fails (its root cause and its log are named).
    """
    processes = processes or _CellProcesses()
    if processes.stopping.is_set():
        raise _CellStoppedError(cell.label)
    if cell.folder.exists():
        shutil.rmtree(cell.folder)  # An interrupted, failed or outdated run: start the cell again.
    cell.folder.mkdir(parents=True)
    command = cell_command(config, cell)
    log_path = cell.folder / "eval.log"
    start = time.perf_counter()
    with log_path.open("w") as log:
        log.write(" ".join(command) + "\n")
        log.flush()
        code = processes.run(command, log)
    wall_s = time.perf_counter() - start
    if code is None:
        raise _CellStoppedError(cell.label)
    if code != 0 or not (cell.folder / "eval_info.json").is_file():
        text = log_path.read_text(errors="replace")
        cause = root_cause(text)
        tail = "".join(text.splitlines(keepends=True)[-15:])
        raise BenchmarkError(
            f"Evaluation of {cell.policy.name} / {cell.level} / {cell.suite} failed (exit {code})"
            + (f": {cause}" if cause else "")
            + f"\nfull log: {log_path}\n--- last lines ---\n{tail}"
        )
    settings = cell_settings(config, cell, identity)
    meta = {
        "policy": cell.policy.name,
        "policy_path": cell.policy.path,
        "policy_info": cell.policy.info(),
        "level": cell.level,
        "suite": cell.suite,
        "task_ids": list(cell.task_ids),
        "n_episodes_per_task": config.n_episodes,
        "episode_length": settings["episode_length"],
        "shard": list(config.shard),
        "protocol": settings["protocol"],
        "seed": config.seed,
        "image_size": config.image_size,
        "device": config.device,
        "settings": settings,
        "complete": True,
        "wall_s": round(wall_s, 2),
    }
    tmp = cell.folder / "cell.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, cell.folder / "cell.json")
    return meta


def _cells_to_run(
    config: BenchmarkConfig, cells: list[Cell], identities: dict[str, str | None]
) -> list[Cell]:
    """The cells still to run; refuses complete cells run with other settings unless ``config.force``."""
    todo, stale = [], []
    for cell in cells:
        meta = read_cell(cell)
        if meta is None:
            todo.append(cell)
            continue
        diffs = settings_differences(
            meta.get("settings"), cell_settings(config, cell, identities[cell.policy.name])
        )
        if diffs:
            stale.append((cell, diffs))
            todo.append(cell)
    if stale and not config.force:
        shown = "\n".join(f"  {cell.label}: {'; '.join(diffs)}" for cell, diffs in stale[:10])
        more = f"\n  ... and {len(stale) - 10} more" if len(stale) > 10 else ""
        raise BenchmarkError(
            f"{len(stale)} complete cell(s) under {config.output_dir} were run with other settings:\n"
            f"{shown}{more}\nPass --force to rerun them (their results are replaced), or choose another "
            "--output-dir."
        )
    if stale:
        logger.info("Rerunning %d cell(s) run with other settings (--force).", len(stale))
    return todo


def run_benchmark(config: BenchmarkConfig, show_progress: bool = True) -> list[Cell]:
    """Run every cell of the shard that is not complete yet, ``config.jobs`` at a time.

    Before any cell starts, the policies are checked (:meth:`PolicySpec.check`) and complete cells
    are compared with this run's settings (:func:`cell_settings`). With several jobs, a failing
    cell does not stop the others already running; the first failure is raised once they are done
    (their results are kept, so a rerun resumes after them). Ctrl-C (SIGINT) starts no more cells,
    stops the running ones and raises :class:`BenchmarkInterruptedError`.

    Returns:
        The cells of this shard (all complete on return).

    Raises:
        BenchmarkError: If a policy or a complete cell does not fit, or a cell's evaluation failed.
        BenchmarkInterruptedError: On Ctrl-C.
    """
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from tqdm.auto import tqdm

    for policy in config.policies:
        policy.check()
    cells = plan_cells(config)
    identities = {p.name: p.identity() for p in config.policies}
    todo = _cells_to_run(config, cells, identities)
    skipped = len(cells) - len(todo)
    if skipped:
        logger.info("Skipping %d complete cell(s).", skipped)
    if not todo:
        return cells
    bar = tqdm(total=len(todo), desc="benchmark cells", unit="cell", disable=not show_progress)
    processes = _CellProcesses()
    # Threads suffice: every cell is a subprocess; the threads only wait on them.
    pool = ThreadPoolExecutor(max_workers=config.jobs)
    futures: dict[Any, Cell] = {}
    pending: set[Any] = set()
    failures: list[BaseException] = []
    try:
        for cell in todo:
            futures[pool.submit(run_cell, config, cell, identities[cell.policy.name], processes)] = cell
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                if future.cancelled():
                    continue
                cell = futures[future]
                error = future.exception()
                if error is None:
                    bar.update(1)
                    bar.write(f"done {cell.label} in {future.result()['wall_s']:.0f} s -> {cell.folder}")
                else:
                    failures.append(error)
            if failures:
                for future in pending:
                    future.cancel()  # not started yet; the running ones finish
    except KeyboardInterrupt:
        raise _interrupted(config, cells, processes, pool, pending) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
    if failures:
        raise failures[0]
    return cells


def _interrupted(
    config: BenchmarkConfig, cells: list[Cell], processes: _CellProcesses, pool: Any, pending: set[Any]
) -> BenchmarkInterruptedError:
    """Stop everything after a Ctrl-C and say, in one line, what was kept and how to resume."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None  # a 2nd Ctrl-C waits
    try:
        not_started = sum(1 for future in pending if future.cancel())
        n_stopped = processes.stop()
        pool.shutdown(wait=True, cancel_futures=True)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    n_complete = sum(1 for cell in cells if is_complete(cell))
    return BenchmarkInterruptedError(
        f"interrupted: {n_complete} complete cell(s) kept under {config.output_dir}, {n_stopped} running "
        f"cell(s) stopped (they restart from scratch), {not_started} not started. Rerun the same "
        "command to resume."
    )


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = text.split("/")
        return int(k), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard expects K/N, e.g. 0/4; got {text!r}") from None


def comma_list(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``: a comma-separated option's items, blanks dropped."""
    return [t.strip() for t in text.split(",") if t.strip()]


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" where X says something (not for None, False, [] or required options)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_text = action.help or ""
        if action.required or action.default in (None, False, []) or "default" in help_text:
            return help_text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-benchmark",
        description="Evaluate LeRobot policies on LIBERO suites under the action-perturbation levels "
        "(one lerobot-eval run per policy x level x suite), resumably and shardably.",
        formatter_class=_HelpFormatter,
    )
    parser.add_argument(
        "--policy",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="Policy to evaluate (repeatable): checkpoint folder or Hub id, or NAME=expert.",
    )
    parser.add_argument(
        "--suites", type=comma_list, default=",".join(LIBERO_SUITES), help="Comma-separated LIBERO suites."
    )
    parser.add_argument(
        "--levels",
        type=comma_list,
        default=",".join(DEFAULT_LEVELS),
        help=f"Comma-separated perturbation levels, from {', '.join(PERTURBATION_LEVELS)}.",
    )
    parser.add_argument(
        "--perturb-override",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="Override one protocol field on every level but none (repeatable), e.g. translation_std=0.05, "
        "start=20, translation_override=[0.5,0,0], gripper_mode=flip. Fields: "
        f"{', '.join(PROTOCOL_FLAGS)}. Passed to lerobot-eval as --env.perturb_<FIELD>; the protocol "
        "applied is written into each cell.json and the report.",
    )
    parser.add_argument("--output-dir", type=Path, required=True, help="Folder of the cell folders.")
    parser.add_argument("--n-episodes", type=int, default=50, help="Episodes per task (LIBERO: 50).")
    parser.add_argument(
        "--task-ids",
        type=lambda s: [int(t) for t in comma_list(s)],
        default=None,
        help="Restrict every suite to these comma-separated task ids (default: all 10).",
    )
    parser.add_argument(
        "--shard", type=_parse_shard, default="0/1", help="K/N: this job's share of the tasks."
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="Cells evaluated at once, each in its own process (up to the CPU cores).",
    )
    parser.add_argument(
        "--batch-size", type=int, default=1, help="Parallel envs per task (--eval.batch_size)."
    )
    parser.add_argument("--image-size", type=int, default=224, help="Camera resolution rendered by LIBERO.")
    parser.add_argument(
        "--episode-length",
        type=int,
        default=None,
        help="Horizon in policy steps for every suite (default: the paper's, "
        + ", ".join(f"{s} {h}" for s, h in PAPER_HORIZONS.items())
        + ").",
    )
    parser.add_argument(
        "--device", default=None, help="Policy device: cpu, cuda, ... (default: the checkpoint's)."
    )
    parser.add_argument("--seed", type=int, default=1000, help="Evaluation seed (episode i uses seed + i).")
    parser.add_argument("--assets-dir", default=None, help="Local LIBERO assets folder.")
    parser.add_argument(
        "--record-dynamics",
        action="store_true",
        help="DS-VLA policies also write per-step head dynamics (firing rates, gate, branch states).",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="Rerun complete cells whose recorded settings differ from this run's (else refused).",
    )
    parser.add_argument(
        "--report-dir",
        type=Path,
        default=None,
        help="Also write the report (lerobot-dsvla-report) of --output-dir there when the cells are done.",
    )
    parser.add_argument(
        "--eval-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="Extra lerobot-eval argument passed through (repeatable), e.g. --eval-arg=--policy.n_action_steps=8.",
    )
    return parser


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of each record (it may be replaced)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:  # StreamHandler.__init__ assigns it; always use sys.stderr
        pass


def _configure_logging() -> None:
    """Show the benchmark's INFO lines on stderr, plainly, whatever handlers imported libraries installed.

    (One of the libraries imported calls ``logging.basicConfig()``, which leaves the root logger at
    WARNING and makes a later ``basicConfig(level=INFO)`` a no-op.)
    """
    package = logging.getLogger("lerobot_dsvla.benchmark")
    if not any(isinstance(h, _StderrHandler) for h in package.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        package.addHandler(handler)
    package.setLevel(logging.INFO)
    package.propagate = False


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code (130 after Ctrl-C)."""
    _configure_logging()
    args = build_parser().parse_args(argv)
    try:
        config = BenchmarkConfig(
            policies=[PolicySpec.parse(p) for p in args.policy],
            suites=args.suites,
            levels=args.levels,
            output_dir=args.output_dir,
            n_episodes=args.n_episodes,
            task_ids=args.task_ids,
            shard=args.shard,
            batch_size=args.batch_size,
            image_size=args.image_size,
            episode_length=args.episode_length,
            device=args.device,
            seed=args.seed,
            assets_dir=args.assets_dir,
            record_dynamics=args.record_dynamics,
            extra_eval_args=args.eval_arg,
            jobs=args.jobs,
            perturb_overrides=dict(parse_override(o) for o in args.perturb_override),
            force=args.force,
        )
        cells = run_benchmark(config)
    except BenchmarkInterruptedError as err:
        print(f"lerobot-dsvla-benchmark: {err}", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except BenchmarkError as err:
        print(f"lerobot-dsvla-benchmark: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # before any cell started
        print("lerobot-dsvla-benchmark: interrupted before any cell started.", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    if args.report_dir is not None:
        from lerobot_dsvla.analysis.report import main as report_main

        return report_main([str(config.output_dir), "--output-dir", str(args.report_dir)])
    print(
        f"{len(cells)} cell(s) complete under {config.output_dir}. "
        f"Next: lerobot-dsvla-report {config.output_dir} --output-dir REPORT_DIR"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
