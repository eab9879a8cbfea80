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
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_dsvla.envs.configs import PAPER_HORIZONS
from lerobot_dsvla.envs.perturbation import PERTURBATION_PRESETS, PerturbationProtocol

logger = logging.getLogger(__name__)

EXPERT = "expert"
LIBERO_SUITES = tuple(PAPER_HORIZONS)
TASKS_PER_SUITE = 10


class BenchmarkError(RuntimeError):
    """A cell failed or the arguments are inconsistent; the message says which and why."""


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


@dataclass
class BenchmarkConfig:
    """Everything one benchmark run needs."""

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

    def __post_init__(self) -> None:
        unknown = [lv for lv in self.levels if lv not in PERTURBATION_PRESETS]
        if unknown:
            raise BenchmarkError(f"Unknown level(s) {unknown}; choose from {sorted(PERTURBATION_PRESETS)}.")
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
        names = [p.name for p in self.policies]
        if len(set(names)) != len(names):
            raise BenchmarkError(f"Policy names must be unique, got {names}.")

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


def is_complete(cell: Cell) -> bool:
    marker = cell.folder / "cell.json"
    if not marker.is_file():
        return False
    try:
        return bool(json.loads(marker.read_text()).get("complete"))
    except json.JSONDecodeError:
        return False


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
    if config.episode_length is not None:
        args.append(f"--env.episode_length={config.episode_length}")
    if config.assets_dir is not None:
        args.append(f"--env.assets_dir={config.assets_dir}")
    if not cell.policy.is_expert:
        args.append(f"--policy.path={cell.policy.path}")
        if config.device is not None:
            args.append(f"--policy.device={config.device}")
        if config.record_dynamics and cell.policy.info().get("type") == "dsvla":
            args.append(f"--policy.record_dynamics_dir={cell.folder}")
    return [*args, *config.extra_eval_args]


def run_cell(config: BenchmarkConfig, cell: Cell) -> dict[str, Any]:
    """Run one cell in a subprocess and write its ``cell.json``.

    Raises:
        BenchmarkError: If the evaluation fails (its log is named in the message).
    """
    if cell.folder.exists():
        shutil.rmtree(cell.folder)  # An interrupted run: start the cell again.
    cell.folder.mkdir(parents=True)
    module = (
        "lerobot_dsvla.benchmark.expert_eval"
        if cell.policy.is_expert
        else "lerobot_dsvla.benchmark.eval_launcher"
    )
    command = [sys.executable, "-m", module, *eval_arguments(config, cell)]
    log_path = cell.folder / "eval.log"
    start = time.perf_counter()
    with log_path.open("w") as log:
        log.write(" ".join(command) + "\n")
        log.flush()
        result = subprocess.run(
            command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, check=False
        )
    wall_s = time.perf_counter() - start
    if result.returncode != 0 or not (cell.folder / "eval_info.json").is_file():
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-15:])
        raise BenchmarkError(
            f"Evaluation of {cell.policy.name} / {cell.level} / {cell.suite} failed (exit {result.returncode}); "
            f"full log: {log_path}\n--- last lines ---\n{tail}"
        )
    protocol: PerturbationProtocol = PERTURBATION_PRESETS[cell.level]
    meta = {
        "policy": cell.policy.name,
        "policy_path": cell.policy.path,
        "policy_info": cell.policy.info(),
        "level": cell.level,
        "suite": cell.suite,
        "task_ids": list(cell.task_ids),
        "n_episodes_per_task": config.n_episodes,
        "shard": list(config.shard),
        "protocol": protocol.to_dict(),
        "seed": config.seed,
        "image_size": config.image_size,
        "complete": True,
        "wall_s": round(wall_s, 2),
    }
    tmp = cell.folder / "cell.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, cell.folder / "cell.json")
    return meta


def run_benchmark(config: BenchmarkConfig, show_progress: bool = True) -> list[Cell]:
    """Run every cell of the shard that is not complete yet, ``config.jobs`` at a time.

    With several jobs, a failing cell does not stop the others already running; the first failure
    is raised once they are done (their results are kept, so a rerun resumes after them).

    Returns:
        The cells of this shard (all complete on return).

    Raises:
        BenchmarkError: If a cell's evaluation failed.
    """
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from tqdm.auto import tqdm

    cells = plan_cells(config)
    todo = [c for c in cells if not is_complete(c)]
    skipped = len(cells) - len(todo)
    if skipped:
        logger.info("Skipping %d complete cell(s).", skipped)
    bar = tqdm(total=len(todo), desc="benchmark cells", unit="cell", disable=not show_progress)

    def finished(cell: Cell, meta: dict[str, Any]) -> None:
        bar.update(1)
        bar.write(
            f"done {cell.policy.name}/{cell.level}/{cell.suite} in {meta['wall_s']:.0f} s -> {cell.folder}"
        )

    try:
        if config.jobs == 1:
            for cell in todo:
                bar.set_postfix_str(f"{cell.policy.name}/{cell.level}/{cell.suite}")
                finished(cell, run_cell(config, cell))
            return cells
        # Threads suffice: every cell is a subprocess; the threads only wait on them.
        with ThreadPoolExecutor(max_workers=config.jobs) as pool:
            futures = {pool.submit(run_cell, config, cell): cell for cell in todo}
            pending, failures = set(futures), []
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    if future.cancelled():
                        continue
                    if future.exception() is None:
                        finished(futures[future], future.result())
                    else:
                        failures.append(future.exception())
                if failures:
                    for future in pending:
                        future.cancel()  # not started yet; the running ones finish
            if failures:
                raise failures[0]
        return cells
    finally:
        bar.close()


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = text.split("/")
        return int(k), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard expects K/N, e.g. 0/4; got {text!r}") from None


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-benchmark",
        description="Evaluate LeRobot policies on LIBERO suites under the action-perturbation levels "
        "(one lerobot-eval run per policy x level x suite), resumably and shardably.",
    )
    parser.add_argument(
        "--policy",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="Policy to evaluate (repeatable): checkpoint folder or Hub id, or NAME=expert.",
    )
    parser.add_argument("--suites", type=_csv, default=list(LIBERO_SUITES), help="Comma-separated suites.")
    parser.add_argument(
        "--levels", type=_csv, default=["none", "d1", "d2", "d3"], help="Comma-separated levels."
    )
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--n-episodes", type=int, default=50, help="Episodes per task (LIBERO: 50).")
    parser.add_argument(
        "--task-ids",
        type=lambda s: [int(t) for t in _csv(s)],
        default=None,
        help="Restrict every suite to these task ids (default: all 10).",
    )
    parser.add_argument(
        "--shard", type=_parse_shard, default=(0, 1), help="K/N: this job's share of the tasks."
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="Cells evaluated at once, each in its own process (default 1; up to the CPU cores).",
    )
    parser.add_argument(
        "--batch-size", type=int, default=1, help="Parallel envs per task (--eval.batch_size)."
    )
    parser.add_argument("--image-size", type=int, default=224, help="Camera resolution rendered by LIBERO.")
    parser.add_argument(
        "--episode-length",
        type=int,
        default=None,
        help="Override the paper's per-suite horizons (policy steps).",
    )
    parser.add_argument("--device", default=None, help="Policy device (cpu, cuda, ...).")
    parser.add_argument("--seed", type=int, default=1000, help="Evaluation seed (episode i uses seed + i).")
    parser.add_argument("--assets-dir", default=None, help="Local LIBERO assets folder.")
    parser.add_argument(
        "--record-dynamics",
        action="store_true",
        help="DS-VLA policies also write per-step head dynamics (firing rates, gate, branch states).",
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


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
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
        )
        cells = run_benchmark(config)
    except BenchmarkError as err:
        print(f"lerobot-dsvla-benchmark: {err}", file=sys.stderr)
        return 1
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
