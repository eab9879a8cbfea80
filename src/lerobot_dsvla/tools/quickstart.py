"""``lerobot-dsvla-quickstart``: from nothing to a robustness report, offline, on a CPU.

Stages, each in its own folder under ``--output-dir`` and skipped when already complete:

1. ``backbone/``  a tiny random Qwen2.5-VL with a locally built tokenizer (no download);
2. ``data/``      scripted-expert demonstrations on one LIBERO task, recorded from initial
   states the evaluation does not use, into a LeRobotDataset v3, with noise injected into the
   executed motion and a third of them each under d1 and d2 (the labels stay the expert's
   commands, as the end-effector positions they aim at) so the policy learns to recover; the
   expert descends inside a cone over the object, aims 2 cm through its grasp and release
   points and comes down inside a funnel over the target, so the labels line the fingers up
   before the object's top, drive through, and say "down, then open" wherever over the target the
   policy arrives; a quarter of them begin with a deliberate miss onto the object's top, so they
   also show the way back up from there;
3. ``train/``     DS-VLA trained on them with ``lerobot-train``, executing each step as the temporal
   ensemble of its chunks; the expert's benchmark cells run beside it on the core it leaves free;
4. ``benchmark/`` ``lerobot-dsvla-benchmark``: the trained policy and the expert, clean and under
   d1-d3, through ``lerobot-eval`` on the ``libero_perturbed`` env;
5. ``report/``    ``lerobot-dsvla-report``: tables, ``summary.json`` and plots.

A small model trained and evaluated on a single task exercises every real code path of the
full-scale recipe (same CLIs, same env, same report); its numbers show the pipeline working, not
the paper's result.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lerobot_dsvla.envs.eef_target import ACTION_SPACES
from lerobot_dsvla.envs.perturbation import DEFAULT_LEVELS, PERTURBATION_LEVELS
from lerobot_dsvla.experts.pick_place import ExpertParams
from lerobot_dsvla.presets import tiny_cpu_policy

logger = logging.getLogger(__name__)

# The tiny CPU setting, shipped once as package data (its departures from the paper are listed in
# `lerobot_dsvla.presets`).
TINY_CPU_POLICY: dict[str, Any] = tiny_cpu_policy()

DONE_MARKER = ".complete.json"
# Every LIBERO task ships 50 initial states (its `.pruned_init` file).
LIBERO_INIT_STATES = 50
# Two pieces of each part keep two recording workers busy to the end (see demo_pieces).
PIECES_PER_PART = 2

# How a policy trained on end-effector targets executes them: every step, the temporal ensemble of
# the chunks that cover it (LeRobot ACT's coefficient).
EEF_TARGET_EXECUTION: dict[str, Any] = {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}


@dataclass
class QuickstartConfig:
    """Sizes and recipe of the quickstart; the defaults take about 27 minutes on 2 CPU cores."""

    output_dir: Path
    suite: str = "libero_object"
    task_id: int = 0
    demos: int = 40
    demo_noise: float = 0.3
    demo_noise_correlation: float = 0.0
    demo_perturb: list[str] = field(default_factory=lambda: ["d1", "d2"])
    demo_grasp_lead: float = 0.02
    demo_release_lead: float = 0.02
    demo_descent_cone: float = 9.0
    demo_place_funnel: float = 1.5
    demo_release_radius: float = 0.025
    demo_miss_share: float = 0.25
    demo_miss_distance: float = 0.03
    image_size: int = 64
    train_steps: int = 2000
    batch_size: int = 16
    train_workers: int = 0
    eval_episodes: int = 10
    expert_episodes: int = 5
    levels: list[str] = field(default_factory=lambda: list(DEFAULT_LEVELS))
    episode_length: int | None = None
    include_expert: bool = True
    torch_threads: int = 1
    eval_jobs: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    assets_dir: str | None = None
    seed: int = 1000
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    action_space: str = "eef_target"

    @property
    def stage_dirs(self) -> dict[str, Path]:
        return {s: self.output_dir / s for s in ("backbone", "data", "train", "benchmark", "report")}


@dataclass(frozen=True)
class DemoPart:
    """One share of the demonstrations: ``count`` episodes recorded under ``level``, from the
    initial states ``first_state ..`` (offset from the first state after the evaluation's)."""

    level: str
    first_state: int
    count: int


def demo_parts(demos: int, perturb_levels: Sequence[str]) -> list[DemoPart]:
    """Split ``demos`` between unperturbed recording and each perturbation level, as evenly as possible.

    Every part starts from its own initial states (consecutive, disjoint), so the dataset covers as
    many initial states as an unperturbed recording of the same size (``--demo-noise`` applies to
    every part). Parts come unperturbed (``none``) first, then in the order given; the first
    ``demos % parts`` of them get one demonstration more.

    Args:
        demos: Demonstrations in all.
        perturb_levels: Levels (``d1``, ``d2``, ...) some demonstrations are recorded under.

    Returns:
        The parts in recording order, ``none`` first.

    Raises:
        ValueError: An unknown, repeated or ``none`` level, or fewer demos than parts.
    """
    levels = list(perturb_levels)
    allowed = [lv for lv in PERTURBATION_LEVELS if lv != "none"]
    if any(lv not in allowed for lv in levels) or len(set(levels)) != len(levels):
        raise ValueError(
            f"--demo-perturb takes distinct comma-separated levels from {', '.join(allowed)}, "
            f"got {','.join(levels)!r}."
        )
    n_parts = 1 + len(levels)
    if demos < n_parts:
        raise ValueError(
            f"--demos {demos} cannot be split between unperturbed recording and {len(levels)} "
            f"perturbation level(s): give at least {n_parts}."
        )
    base, extra = divmod(demos, n_parts)
    parts, first = [], 0
    for index, level in enumerate(["none", *levels]):
        count = base + (1 if index < extra else 0)
        parts.append(DemoPart(level, first, count))
        first += count
    return parts


@dataclass(frozen=True)
class DemoPiece:
    """A run of consecutive episodes of one part, ``count`` of them from its ``offset``-th on, that
    one worker records."""

    part: DemoPart
    offset: int
    count: int


def demo_pieces(parts: Sequence[DemoPart], pieces_per_part: int = PIECES_PER_PART) -> list[DemoPiece]:
    """Cut every part into ``pieces_per_part`` consecutive pieces, as even as possible.

    Three parts on two workers would otherwise leave one core idle while the third part records.
    A piece continues its part's reset seeds (``record_dataset``'s ``first_episode``) in an env of
    its own. The cut is fixed, not set by the number of workers: a soft reset after a whole episode
    does not quite restore a fresh env (the first frame can differ by 0.2 mm), so only a fixed cut
    keeps the demonstrations the same on every number of cores.

    Args:
        parts: The parts (:func:`demo_parts`).
        pieces_per_part: Pieces of each part (a part of fewer episodes gets one per episode).

    Returns:
        The pieces in recording order: by part, then by episode.
    """
    pieces = []
    for part in parts:
        n_pieces = max(1, min(pieces_per_part, part.count))
        base, extra = divmod(part.count, n_pieces)
        offset = 0
        for index in range(n_pieces):
            count = base + (1 if index < extra else 0)
            pieces.append(DemoPiece(part, offset, count))
            offset += count
    return pieces


def check_initial_states(demos: int, eval_episodes: int, available: int = LIBERO_INIT_STATES) -> None:
    """Fail unless the held-out episodes and the demonstrations fit the task's initial states apart.

    The evaluation takes the first ``eval_episodes`` initial states and the demonstrations the
    ``demos`` after them; past the last state the recorder would wrap around to the held-out ones.

    Raises:
        ValueError: ``demos + eval_episodes`` exceeds ``available``.
    """
    if demos + eval_episodes > available:
        raise ValueError(
            f"--demos {demos} and --eval-episodes {eval_episodes} need {demos + eval_episodes} initial "
            f"states, but a LIBERO task has {available}: the demonstrations would reuse held-out ones. "
            f"Lower --demos or --eval-episodes so that they add up to at most {available}."
        )


def stage_done(folder: Path) -> bool:
    """Whether a stage (or training run) folder was marked complete."""
    return (folder / DONE_MARKER).is_file()


def mark_stage_done(folder: Path, **info: Any) -> None:
    """Mark a stage folder complete, with what it measured."""
    (folder / DONE_MARKER).write_text(json.dumps(info, indent=2) + "\n")


def fresh_folder(folder: Path) -> Path:
    """An interrupted stage starts again from an empty folder."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def subprocess_env(torch_threads: int = 1, assets_dir: str | None = None) -> dict[str, str]:
    """Environment of the stage subprocesses.

    One torch thread: on a 2-core machine the simulator's software renderer and torch's OpenMP
    threads contend, and small ops then run 10-20x slower with two threads than with one.
    """
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("HF_HUB_OFFLINE", "1")  # every stage reads local files only
    env["OMP_NUM_THREADS"] = str(torch_threads)
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    if assets_dir is not None:
        env["LEROBOT_DSVLA_LIBERO_ASSETS"] = str(assets_dir)
    return env


def train_arguments(config: QuickstartConfig, backbone: Path, data: Path, train_dir: Path) -> list[str]:
    """``lerobot-train`` arguments of the quickstart's training stage."""
    # The policy's action space follows the demonstrations' (its post-processor converts targets).
    policy: dict[str, Any] = {**TINY_CPU_POLICY, "action_space": config.action_space}
    if config.action_space == "eef_target":
        # Consecutive chunks name slightly different waypoints, a jerk of the arm; ACT's temporal
        # ensemble averages them (RESULTS.md: 0 of 3 episodes without it, 55-80 % with it).
        policy.update(EEF_TARGET_EXECUTION)
    return tiny_train_arguments(
        {**policy, **config.policy_overrides},
        backbone=backbone,
        data=data,
        repo_id="local/dsvla_quickstart",
        output_dir=train_dir,
        steps=config.train_steps,
        batch_size=config.batch_size,
        seed=config.seed,
        num_workers=config.train_workers,
    )


def tiny_train_arguments(
    policy: dict[str, Any],
    *,
    backbone: Path,
    data: Path,
    repo_id: str,
    output_dir: Path,
    steps: int,
    batch_size: int,
    seed: int,
    num_workers: int = 0,
) -> list[str]:
    """``lerobot-train`` arguments for a policy config on a local dataset, on the CPU, offline.

    Args:
        policy: Policy fields (``type`` included), e.g. the tiny preset with overrides.
        backbone: Folder of the VLM.
        data: Root of the local LeRobotDataset.
        repo_id: The dataset's repo id.
        output_dir: Training output folder (LeRobot requires it not to exist).
        steps: Training steps; one checkpoint is saved at the end.
        batch_size: Batch size.
        seed: Training seed.
        num_workers: Data-loading processes beside the training process (LeRobot's
            ``--num_workers``; 0 loads in the training process).
    """
    return [
        *[f"--policy.{key}={cli_value(value)}" for key, value in policy.items()],
        f"--policy.vlm_model_name={backbone}",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={data}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // 20)}",
        f"--num_workers={num_workers}",
        "--wandb.enable=false",
        f"--seed={seed}",
    ]


@contextmanager
def environment(env: dict[str, str]) -> Iterator[None]:
    """Run the block with ``os.environ`` updated by ``env`` (the benchmark's subprocesses inherit it),
    then restore every changed variable."""
    previous = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for key, value in previous.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def cli_value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(cli_value(v) for v in value) + "]"
    return str(value)


def run_logged(command: list[str], log_path: Path, env: dict[str, str]) -> None:
    with log_path.open("w") as log:
        log.write(" ".join(command) + "\n")
        log.flush()
        result = subprocess.run(
            command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
    if result.returncode != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-20:])
        raise RuntimeError(
            f"{Path(command[0]).name} failed (exit {result.returncode}); log: {log_path}\n{tail}"
        )


def console_script(name: str) -> str:
    """A console script of this environment (next to its Python)."""
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


def _record_part(request: dict[str, Any], torch_threads: int) -> Any:
    """Record one piece of the demonstrations (runs in a worker process when pieces run at once)."""
    import torch

    from lerobot_dsvla.tools.record import record_dataset

    torch.set_num_threads(torch_threads)
    summary = record_dataset(**request)
    print(
        f"[data] {request.get('perturb', 'none')}, initial states {request.get('start_init_state', 0)}+: "
        f"{summary.n_saved} saved, {summary.n_failed} failed "
        f"({summary.wall_time_s:.0f} s)",
        flush=True,
    )
    return summary


def record_parts(requests: Sequence[dict[str, Any]], jobs: int, torch_threads: int) -> list[Any]:
    """Record the demonstration pieces, ``jobs`` at once, and return their summaries in order.

    Each piece has its own initial states and seeds, so the data are the same however many run at
    once; on a CPU the simulator's rendering is the cost, and one process keeps one core busy.

    Args:
        requests: ``record_dataset`` keyword arguments, one dict per piece.
        jobs: Pieces recorded at once (1: in this process, in order).
        torch_threads: Torch threads of each worker.

    Returns:
        One ``RecordSummary`` per request, in the order given.
    """
    if jobs <= 1 or len(requests) <= 1:
        return [_record_part(request, torch_threads) for request in requests]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the parent may hold MuJoCo/EGL state that a forked child must not share.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_record_part, request, torch_threads) for request in requests]
        return [future.result() for future in futures]


class LevelsInBackground:
    """Run ``run_level(level)`` for each level in turn in a thread, until asked to stop.

    The quickstart evaluates the scripted expert this way while ``lerobot-train`` runs: training
    keeps one core busy and the expert needs no checkpoint, so on two cores its reference cells
    cost about a minute of wall time instead of four. :meth:`stop` lets the running level finish
    and starts no other; the levels left over (and any that failed, with :attr:`error` set) are run
    again later, where the benchmark's complete cells are skipped.
    """

    def __init__(self, run_level: Callable[[str], Any], levels: Sequence[str]) -> None:
        self._run_level = run_level
        self._levels = list(levels)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="quickstart-expert", daemon=True)
        self.done: list[str] = []
        self.error: BaseException | None = None

    def _run(self) -> None:
        for level in self._levels:
            if self._stop.is_set():
                return
            try:
                self._run_level(level)
            except BaseException as err:  # noqa: BLE001  (reported by the caller, cells rerun later)
                self.error = err
                return
            self.done.append(level)

    def start(self) -> LevelsInBackground:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Start no further level (the running one finishes)."""
        self._stop.set()

    def join(self) -> None:
        """Wait for the running level, if any."""
        self._thread.join()


def run_quickstart(config: QuickstartConfig) -> dict[str, float]:
    """Run (or resume) every stage.

    Returns:
        Wall time in seconds of each stage run now (skipped stages are absent).
    """
    from lerobot_dsvla.benchmark.run import BenchmarkConfig, PolicySpec, run_benchmark
    from lerobot_dsvla.tools.record import check_miss_options, merge_datasets_into
    from lerobot_dsvla.tools.tiny_backbone import write_tiny_backbone

    dirs = config.stage_dirs
    parts = demo_parts(config.demos, config.demo_perturb)  # checked before any stage runs
    check_initial_states(config.demos, config.eval_episodes)
    check_miss_options(config.demo_miss_share, config.demo_miss_distance)
    expert_params = ExpertParams(
        grasp_lead=config.demo_grasp_lead,
        release_lead=config.demo_release_lead,
        descent_cone=config.demo_descent_cone,
        place_funnel=config.demo_place_funnel,
        release_radius=config.demo_release_radius,
    )
    config.output_dir.mkdir(parents=True, exist_ok=True)
    env = subprocess_env(config.torch_threads, config.assets_dir)
    os.environ.update({k: env[k] for k in ("MUJOCO_GL", "OMP_NUM_THREADS")})
    import torch

    torch.set_num_threads(config.torch_threads)
    timings: dict[str, float] = {}

    def stage(name: str) -> bool:
        if stage_done(dirs[name]):
            print(f"[{name}] complete, skipped ({dirs[name]})")
            return False
        print(f"[{name}] running ...", flush=True)
        return True

    if stage("backbone"):
        start = time.perf_counter()
        write_tiny_backbone(fresh_folder(dirs["backbone"]))
        timings["backbone"] = time.perf_counter() - start
        mark_stage_done(dirs["backbone"], wall_s=timings["backbone"])

    if stage("data"):
        start = time.perf_counter()
        data = dirs["data"]
        for folder in [data, *data.parent.glob(f"{data.name}.piece-*")]:
            if folder.exists():
                shutil.rmtree(folder)
        pieces = demo_pieces(parts)
        jobs = max(1, min(config.eval_jobs, len(pieces)))
        piece_dirs = [data.with_name(f"{data.name}.piece-{index}") for index in range(len(pieces))]
        requests = [
            # Demonstrations come from initial states after the ones the evaluation uses (0..n-1);
            # episode i of the whole recording resets with seed + 10_000 + i whatever its part or piece.
            {
                "suite": config.suite,
                "task_ids": [config.task_id],
                "output_dir": folder,
                "episodes_per_task": piece.count,
                "start_init_state": config.eval_episodes + piece.part.first_state + piece.offset,
                "first_episode": piece.offset,
                "image_size": config.image_size,
                "repo_id": "local/dsvla_quickstart",
                "assets_dir": config.assets_dir,
                "seed": config.seed + 10_000 + piece.part.first_state,
                "perturb": piece.part.level,
                "action_noise": config.demo_noise,
                "action_noise_correlation": config.demo_noise_correlation,
                # A soft reset skips rebuilding the scene (nearly a fresh env: see demo_pieces).
                "hard_reset": False,
                "action_space": config.action_space,
                "expert_params": expert_params,
                "miss_share": config.demo_miss_share,
                "miss_distance": config.demo_miss_distance,
                "progress": jobs == 1,
            }
            for piece, folder in zip(pieces, piece_dirs, strict=True)
        ]
        summaries = record_parts(requests, jobs, config.torch_threads)
        for part in parts:
            of_part = [sm for pc, sm in zip(pieces, summaries, strict=True) if pc.part == part]
            if sum(sm.n_saved for sm in of_part) == 0:
                raise RuntimeError(
                    f"no {part.level} demonstration succeeded ({sum(sm.n_failed for sm in of_part)} expert "
                    "episodes failed); the expert cannot record this part, so leave its level out of "
                    "--demo-perturb."
                )
        saved = sum(sm.n_saved for sm in summaries)
        failed = sum(sm.n_failed for sm in summaries)
        missed = sum(sm.n_missed for sm in summaries)
        # A piece without a successful episode leaves no dataset; the rest merge in recording order.
        recorded = [folder for folder, sm in zip(piece_dirs, summaries, strict=True) if sm.n_saved > 0]
        recorded[0].rename(data)
        if len(recorded) > 1:
            merge_datasets_into(data, recorded[1:], repo_id="local/dsvla_quickstart")
        timings["data"] = time.perf_counter() - start
        mark_stage_done(
            data,
            wall_s=timings["data"],
            n_saved=saved,
            n_failed=failed,
            action_noise=config.demo_noise,
            action_noise_correlation=config.demo_noise_correlation,
            parts=[asdict(p) for p in parts],
            expert_params=asdict(expert_params),
            miss_share=config.demo_miss_share,
            miss_distance=config.demo_miss_distance,
            n_missed=missed,
        )
        print(
            f"[data] {saved} demonstrations saved ({missed} of them after a missed approach), {failed} "
            "failed expert episodes dropped"
        )

    checkpoint = dirs["train"] / "checkpoints" / "last" / "pretrained_model"

    def benchmark(policy: PolicySpec, n_episodes: int, levels: Sequence[str], jobs: int) -> None:
        run_benchmark(
            BenchmarkConfig(
                policies=[policy],
                suites=[config.suite],
                levels=list(levels),
                output_dir=dirs["benchmark"],
                n_episodes=n_episodes,
                task_ids=[config.task_id],
                image_size=config.image_size,
                episode_length=config.episode_length,
                device="cpu",
                seed=config.seed,
                assets_dir=config.assets_dir,
                record_dynamics=True,
                extra_eval_args=["--env.hard_reset=false"],
                jobs=jobs,
            )
        )

    # The policy on every held-out episode; the scripted expert, a reference that re-plans from
    # privileged state, on the first `expert_episodes` of them (the same ones: paired).
    expert = PolicySpec("scripted_expert", "expert")
    expert_episodes = min(config.expert_episodes, config.eval_episodes)
    expert_ahead: LevelsInBackground | None = None
    with environment(env):  # the benchmark's cells inherit it
        train_dir = dirs["train"]
        if stage("train"):
            start = time.perf_counter()
            if train_dir.exists():
                shutil.rmtree(train_dir)
            train_dir.parent.mkdir(parents=True, exist_ok=True)
            if config.include_expert and config.eval_jobs >= 2 and not stage_done(dirs["benchmark"]):
                dirs["benchmark"].mkdir(parents=True, exist_ok=True)
                expert_ahead = LevelsInBackground(
                    lambda level: benchmark(expert, expert_episodes, [level], jobs=1), config.levels
                ).start()
                print("[train] the scripted expert's benchmark cells run beside it", flush=True)
            log = config.output_dir / "train.log"
            try:
                run_logged(
                    [
                        console_script("lerobot-train"),
                        *train_arguments(config, dirs["backbone"], dirs["data"], train_dir),
                    ],
                    log,
                    env,
                )
            except BaseException:
                if expert_ahead is not None:  # leave no cell running behind a failed quickstart
                    expert_ahead.stop()
                    expert_ahead.join()
                raise
            if expert_ahead is not None:
                expert_ahead.stop()  # what is left runs with the policy's cells
            timings["train"] = time.perf_counter() - start
            mark_stage_done(train_dir, wall_s=timings["train"], log=str(log))

        if stage("benchmark"):
            start = time.perf_counter()
            dirs["benchmark"].mkdir(parents=True, exist_ok=True)
            try:
                benchmark(
                    PolicySpec("dsvla_tiny", str(checkpoint)),
                    config.eval_episodes,
                    config.levels,
                    config.eval_jobs,
                )
            finally:
                if expert_ahead is not None:
                    expert_ahead.join()
            if expert_ahead is not None and expert_ahead.error is not None:
                logger.warning(
                    "The expert's cells beside training failed (%s); they run again now.", expert_ahead.error
                )
            if config.include_expert:  # what ran beside training is complete and skipped
                benchmark(expert, expert_episodes, config.levels, config.eval_jobs)
            timings["benchmark"] = time.perf_counter() - start
            mark_stage_done(dirs["benchmark"], wall_s=timings["benchmark"])

    if stage("report"):
        from lerobot_dsvla.analysis.report import main as report_main

        start = time.perf_counter()
        fresh_folder(dirs["report"])
        code = report_main([str(dirs["benchmark"]), "--output-dir", str(dirs["report"])])
        if code not in (0, None):
            raise RuntimeError(f"lerobot-dsvla-report failed with exit code {code}")
        timings["report"] = time.perf_counter() - start
        mark_stage_done(dirs["report"], wall_s=timings["report"])

    times = config.output_dir / "stage_times.json"
    previous_times = json.loads(times.read_text()) if times.is_file() else {}
    times.write_text(json.dumps({**previous_times, **timings}, indent=2) + "\n")
    return timings


# An offline checkout keeps the LIBERO assets in a `shared/` folder beside the repository.
SIBLING_ASSETS = Path("..") / "shared" / "libero-assets"


def default_assets_dir() -> str | None:
    """Assets folder when none is given: ``$LEROBOT_DSVLA_LIBERO_ASSETS`` (read by the env itself),
    else ``../shared/libero-assets`` if it holds the LIBERO asset folders, else None (hf-libero's
    own download)."""
    from lerobot_dsvla.envs.libero_setup import ASSETS_ENV_VAR, REQUIRED_ASSET_SUBDIRS

    if os.environ.get(ASSETS_ENV_VAR):
        return None
    if all((SIBLING_ASSETS / name).is_dir() for name in REQUIRED_ASSET_SUBDIRS):
        return str(SIBLING_ASSETS.resolve())
    return None


def build_parser() -> argparse.ArgumentParser:
    defaults = QuickstartConfig(output_dir=Path("."))
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-quickstart",
        description="Record LIBERO demonstrations, train DS-VLA with lerobot-train, benchmark it with "
        "lerobot-eval clean and under d1-d3, and write the report. Offline, on a CPU; resumable.",
    )
    parser.add_argument("--output-dir", type=Path, required=True, help="Folder of all stages.")
    parser.add_argument("--suite", default=defaults.suite)
    parser.add_argument("--task-id", type=int, default=defaults.task_id)
    parser.add_argument("--demos", type=int, default=defaults.demos, help="Expert episodes to record.")
    parser.add_argument(
        "--demo-noise",
        type=float,
        default=defaults.demo_noise,
        help=(
            "Std of the noise injected into the expert's executed translation while recording "
            f"(lerobot-dsvla-record --action-noise; default {defaults.demo_noise}, 0 for clean demos)."
        ),
    )
    parser.add_argument(
        "--demo-noise-correlation",
        type=float,
        default=defaults.demo_noise_correlation,
        help=(
            "Step-to-step correlation of that noise (lerobot-dsvla-record --action-noise-correlation; "
            f"default {defaults.demo_noise_correlation}; 0 draws it afresh every step)."
        ),
    )
    parser.add_argument(
        "--demo-perturb",
        default=",".join(defaults.demo_perturb),
        help=(
            "Comma-separated perturbation levels (d1, d2, ...) some demonstrations are recorded under: "
            "--demos is split evenly between unperturbed recording and each level, from disjoint initial "
            "states, and the labels stay the expert's commands, so the data shows recoveries "
            f"(default {','.join(defaults.demo_perturb) or 'none: no demonstration perturbed'})."
        ),
    )
    parser.add_argument(
        "--demo-release-lead",
        type=float,
        default=defaults.demo_release_lead,
        help=(
            "Metres the expert aims below its release point, opening as it passes it "
            f"(lerobot-dsvla-record --expert-release-lead; default {defaults.demo_release_lead})."
        ),
    )
    parser.add_argument(
        "--demo-grasp-lead",
        type=float,
        default=defaults.demo_grasp_lead,
        help=(
            "The same below the grasp point, closing as it passes it "
            f"(lerobot-dsvla-record --expert-grasp-lead; default {defaults.demo_grasp_lead})."
        ),
    )
    tol_fine_mm, tol_coarse_mm = 1000 * ExpertParams.tol_fine, 1000 * ExpertParams.tol_coarse
    parser.add_argument(
        "--demo-descent-cone",
        type=float,
        default=defaults.demo_descent_cone,
        help=(
            f"Metres the expert's descent goal is raised per metre it is more than {tol_fine_mm:.0f} mm off "
            "the grasp point's vertical (lerobot-dsvla-record --expert-descent-cone; default "
            f"{defaults.demo_descent_cone})."
        ),
    )
    parser.add_argument(
        "--demo-place-funnel",
        type=float,
        default=defaults.demo_place_funnel,
        help=(
            "Metres the expert's carry goal sits above the lowered goal per metre it is more than "
            f"{tol_coarse_mm:.0f} mm off the place point horizontally (lerobot-dsvla-record "
            f"--expert-place-funnel; default {defaults.demo_place_funnel})."
        ),
    )
    parser.add_argument(
        "--demo-release-radius",
        type=float,
        default=defaults.demo_release_radius,
        help=(
            "Metres off the place point within which the expert opens at the release height "
            f"(lerobot-dsvla-record --expert-release-radius; default {defaults.demo_release_radius})."
        ),
    )
    parser.add_argument(
        "--demo-miss-share",
        type=float,
        default=defaults.demo_miss_share,
        help=(
            "Share of the demonstrations whose first approach misses on purpose, down onto the object's "
            "top, so they show the expert's recovery (lerobot-dsvla-record --miss-share; default "
            f"{defaults.demo_miss_share})."
        ),
    )
    parser.add_argument(
        "--demo-miss-distance",
        type=float,
        default=defaults.demo_miss_distance,
        help=(
            "Metres past the grasp point such a miss aims at most (lerobot-dsvla-record --miss-distance; "
            f"default {defaults.demo_miss_distance})."
        ),
    )
    parser.add_argument(
        "--action-space",
        default=defaults.action_space,
        choices=list(ACTION_SPACES),
        help=(
            "What the policy's actions are: LIBERO's translation deltas, or end-effector position targets "
            "converted to deltas at every step and executed as the temporal ensemble of the chunks "
            f"(lerobot-dsvla-record --action-space; default {defaults.action_space})."
        ),
    )
    parser.add_argument("--image-size", type=int, default=defaults.image_size, help="Camera resolution.")
    parser.add_argument("--train-steps", type=int, default=defaults.train_steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument(
        "--train-workers",
        type=int,
        default=defaults.train_workers,
        help=f"Data-loading processes of lerobot-train (--num_workers; default {defaults.train_workers}).",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=defaults.eval_episodes, help="Held-out episodes per level."
    )
    parser.add_argument(
        "--expert-episodes",
        type=int,
        default=defaults.expert_episodes,
        help="Episodes per level of the scripted expert's reference row (the first of the held-out ones).",
    )
    parser.add_argument("--levels", default=",".join(defaults.levels), help="Comma-separated levels.")
    parser.add_argument("--episode-length", type=int, default=None, help="Override the suite's horizon.")
    parser.add_argument("--no-expert", action="store_true", help="Leave the expert's reference row out.")
    parser.add_argument("--torch-threads", type=int, default=defaults.torch_threads)
    parser.add_argument(
        "--eval-jobs",
        type=int,
        default=defaults.eval_jobs,
        help=(
            f"Demonstration pieces recorded, and benchmark cells evaluated, at once (default "
            f"{defaults.eval_jobs}: up to 2 CPU cores); the demonstrations do not depend on it."
        ),
    )
    parser.add_argument("--assets-dir", default=None, help="Local LIBERO assets folder.")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument(
        "--policy-override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="Override a field of the tiny policy preset (JSON value), e.g. use_inhibitory_gate=false.",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    from lerobot_dsvla.benchmark.run import comma_list

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    overrides = {}
    for item in args.policy_override:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"--policy-override expects KEY=VALUE, got {item!r}", file=sys.stderr)
            return 2
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    assets_dir = args.assets_dir or default_assets_dir()
    if assets_dir is not None and args.assets_dir is None:
        print(f"Using the LIBERO assets in {assets_dir}")
    config = QuickstartConfig(
        output_dir=args.output_dir,
        suite=args.suite,
        task_id=args.task_id,
        demos=args.demos,
        demo_noise=args.demo_noise,
        demo_noise_correlation=args.demo_noise_correlation,
        demo_perturb=comma_list(args.demo_perturb),
        demo_grasp_lead=args.demo_grasp_lead,
        demo_release_lead=args.demo_release_lead,
        demo_descent_cone=args.demo_descent_cone,
        demo_place_funnel=args.demo_place_funnel,
        demo_release_radius=args.demo_release_radius,
        demo_miss_share=args.demo_miss_share,
        demo_miss_distance=args.demo_miss_distance,
        image_size=args.image_size,
        train_steps=args.train_steps,
        batch_size=args.batch_size,
        train_workers=args.train_workers,
        eval_episodes=args.eval_episodes,
        expert_episodes=args.expert_episodes,
        levels=comma_list(args.levels),
        episode_length=args.episode_length,
        include_expert=not args.no_expert,
        torch_threads=args.torch_threads,
        eval_jobs=args.eval_jobs,
        assets_dir=assets_dir,
        seed=args.seed,
        policy_overrides=overrides,
        action_space=args.action_space,
    )
    start = time.perf_counter()
    try:
        timings = run_quickstart(config)
    except ValueError as err:
        print(f"lerobot-dsvla-quickstart: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        print(f"lerobot-dsvla-quickstart: {err}", file=sys.stderr)
        return 1
    for name, seconds in timings.items():
        print(f"  {name:<10} {seconds:7.1f} s")
    print(f"Quickstart finished in {time.perf_counter() - start:.0f} s.")
    print(f"Report: {config.stage_dirs['report'] / 'report.md'}")
    print(f"Summary: {config.stage_dirs['report'] / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
