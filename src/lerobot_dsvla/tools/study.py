"""``lerobot-dsvla-study``: train policy variants alike on the same demonstrations, evaluate them alike.

The like-for-like experiment behind the paper's comparative claims, at a scale a CPU can run:

1. ``backbone/``   the tiny random Qwen2.5-VL (as in the quickstart);
2. ``data/``       scripted-expert demonstrations of the chosen tasks from initial states the
   evaluation does not use, with noise injected into the executed motion and, optionally, a share of
   episodes recorded under perturbation levels (``--demo-perturb d1,d2``: the expert's labels show
   the recovery);
3. ``train/<variant>-s<seed>/`` ``lerobot-train`` of every variant (e.g. the four heads) with every
   seed, on the same data, steps and backbone; ``--jobs`` runs trainings side by side;
4. ``benchmark/``  ``lerobot-dsvla-benchmark`` of every checkpoint on the same paired held-out
   episodes, clean and under each level;
5. ``report/``     ``lerobot-dsvla-report``: success with intervals and the paired comparisons.

Every stage is resumable (a finished stage or training run is skipped) and seeded.

Example (the head study)::

    lerobot-dsvla-study --output-dir outputs/head_study --task-ids 0 2 \\
        --variant gated= --variant ungated=use_inhibitory_gate=false \\
        --variant lif=head_type=lif --variant mlp=head_type=mlp --eval-episodes 20
"""

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_dsvla.envs.perturbation import DEFAULT_LEVELS
from lerobot_dsvla.tools.quickstart import (
    TINY_CPU_POLICY,
    cli_value,
    console_script,
    default_assets_dir,
    environment,
    fresh_folder,
    mark_stage_done,
    run_logged,
    stage_done,
    subprocess_env,
    tiny_train_arguments,
)
from lerobot_dsvla.tools.record import parse_field_values

logger = logging.getLogger(__name__)

INIT_STATES_PER_TASK = 50

HEAD_STUDY_VARIANTS: dict[str, dict[str, Any]] = {
    "gated": {},
    "ungated": {"use_inhibitory_gate": False},
    "lif": {"head_type": "lif"},
    "mlp": {"head_type": "mlp"},
}
"""The four heads of the paper's comparison, as overrides of the tiny preset."""


@dataclass
class StudyConfig:
    """One study: data, variants x seeds, evaluation.

    Attributes:
        output_dir: Folder of all stages.
        suite: LIBERO suite of the tasks.
        task_ids: Tasks to record and evaluate (expert-supported ones; see ``experts``).
        demos_per_task: Expert demonstrations per task and demonstration level.
        demo_noise: Std of the noise injected into the executed translation while recording.
        demo_noise_correlation: Step-to-step correlation of that noise (0: fresh every step).
        demo_perturb: Perturbation levels to record demonstrations under, besides clean ones.
        variants: Name -> overrides of the tiny policy preset.
        seeds: Training seeds; each variant is trained once per seed.
        train_steps: ``lerobot-train`` steps per run.
        batch_size: Training batch size.
        eval_episodes: Held-out episodes per task and level (initial states ``0..n-1``).
        levels: Perturbation levels of the evaluation.
        image_size: Camera resolution of recording and evaluation.
        episode_length: Horizon override of the evaluation (None: the suite's).
        jobs: Trainings, and benchmark cells, run at once.
        eval_seed: Seed of the evaluation (pairs the episodes of every policy).
        assets_dir: Local LIBERO assets folder.
        eval_overrides: Policy-field overrides at evaluation, e.g. ``n_action_steps=1``.
    """

    output_dir: Path
    suite: str = "libero_object"
    task_ids: list[int] = field(default_factory=lambda: [0])
    demos_per_task: int = 20
    demo_noise: float = 0.3
    demo_noise_correlation: float = 0.0
    demo_perturb: list[str] = field(default_factory=list)
    variants: dict[str, dict[str, Any]] = field(default_factory=lambda: dict(HEAD_STUDY_VARIANTS))
    seeds: list[int] = field(default_factory=lambda: [1000])
    train_steps: int = 2000
    batch_size: int = 16
    eval_episodes: int = 20
    levels: list[str] = field(default_factory=lambda: list(DEFAULT_LEVELS))
    image_size: int = 64
    episode_length: int | None = None
    jobs: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    eval_seed: int = 1000
    assets_dir: str | None = None
    eval_overrides: dict[str, Any] = field(default_factory=dict)
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if not self.variants:
            raise ValueError("A study needs at least one variant (--variant NAME=KEY=VALUE,...).")
        for name in self.variants:
            if not name or "/" in name or "-s" in name:
                raise ValueError(f"Variant name {name!r} must be non-empty, without '/' or '-s'.")
        if not self.seeds:
            raise ValueError("A study needs at least one training seed (--seeds).")
        if self.eval_episodes < 1 or self.demos_per_task < 1:
            raise ValueError("--eval-episodes and --demos-per-task must be >= 1.")
        if self.eval_episodes + self.demos_per_task > INIT_STATES_PER_TASK:
            raise ValueError(
                f"--eval-episodes {self.eval_episodes} + --demos-per-task {self.demos_per_task} exceeds the "
                f"{INIT_STATES_PER_TASK} fixed initial states of a LIBERO task: demonstrations must come from "
                "initial states the evaluation does not use."
            )

    def run_name(self, variant: str, seed: int) -> str:
        return f"{variant}-s{seed}"


def _record(config: StudyConfig, data_dir: Path) -> dict[str, Any]:
    """Record the demonstrations: a noise-injected set per task, plus one per ``demo_perturb`` level.

    Every set starts from the same initial states, those after the evaluation's (``eval_episodes``
    onwards), so no demonstration shares an initial state with a held-out episode."""
    from lerobot_dsvla.tools.record import merge_datasets_into, record_dataset

    levels = ["none", *[lv for lv in config.demo_perturb if lv != "none"]]
    saved, failed = 0, 0
    tmp = data_dir.with_name(data_dir.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    for index, level in enumerate(levels):
        summary = record_dataset(
            config.suite,
            config.task_ids,
            tmp if index == 0 else tmp.with_name(f"{tmp.name}-{level}"),
            episodes_per_task=config.demos_per_task,
            start_init_state=config.eval_episodes,
            image_size=config.image_size,
            repo_id="local/dsvla_study",
            assets_dir=config.assets_dir,
            seed=config.eval_seed + 10_000 + 1000 * index,
            perturb=level,
            action_noise=config.demo_noise,
            action_noise_correlation=config.demo_noise_correlation,
            hard_reset=False,
            progress=False,
        )
        saved += summary.n_saved
        failed += summary.n_failed
    if len(levels) > 1:
        merge_datasets_into(
            tmp, [tmp.with_name(f"{tmp.name}-{lv}") for lv in levels[1:]], repo_id="local/dsvla_study"
        )
    if data_dir.exists():
        shutil.rmtree(data_dir)
    tmp.rename(data_dir)
    return {"n_saved": saved, "n_failed": failed, "levels": levels}


def _train_one(
    config: StudyConfig, name: str, overrides: dict[str, Any], seed: int, env: dict[str, str]
) -> str:
    dirs = _dirs(config)
    run_dir = dirs["train"] / config.run_name(name, seed)
    if stage_done(run_dir):
        return f"{run_dir.name}: complete, skipped"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    args = tiny_train_arguments(
        {**TINY_CPU_POLICY, **overrides},
        backbone=dirs["backbone"],
        data=dirs["data"],
        repo_id="local/dsvla_study",
        output_dir=run_dir,
        steps=config.train_steps,
        batch_size=config.batch_size,
        seed=seed,
    )
    start = time.perf_counter()
    log = dirs["train"] / f"{run_dir.name}.log"
    run_logged([console_script("lerobot-train"), *args], log, env)
    wall = time.perf_counter() - start
    mark_stage_done(run_dir, wall_s=wall, variant=name, seed=seed, overrides=overrides)
    return f"{run_dir.name}: trained in {wall:.0f} s"


def _dirs(config: StudyConfig) -> dict[str, Path]:
    return {s: config.output_dir / s for s in ("backbone", "data", "train", "benchmark", "report")}


def run_study(config: StudyConfig) -> dict[str, float]:
    """Run (or resume) every stage; returns the wall time of each stage run now."""
    from lerobot_dsvla.benchmark.run import BenchmarkConfig, PolicySpec, run_benchmark
    from lerobot_dsvla.tools.tiny_backbone import write_tiny_backbone

    dirs = _dirs(config)
    config.output_dir.mkdir(parents=True, exist_ok=True)
    env = subprocess_env(config.torch_threads, config.assets_dir)
    os.environ.update({k: env[k] for k in ("MUJOCO_GL", "OMP_NUM_THREADS")})
    timings: dict[str, float] = {}

    if not stage_done(dirs["backbone"]):
        write_tiny_backbone(fresh_folder(dirs["backbone"]))
        mark_stage_done(dirs["backbone"])

    if not stage_done(dirs["data"]):
        print("[data] recording demonstrations ...", flush=True)
        start = time.perf_counter()
        info = _record(config, dirs["data"])
        timings["data"] = time.perf_counter() - start
        mark_stage_done(dirs["data"], wall_s=timings["data"], **info)
        print(
            f"[data] {info['n_saved']} demonstrations saved, {info['n_failed']} failed expert episodes dropped"
        )

    runs = [(name, overrides, seed) for name, overrides in config.variants.items() for seed in config.seeds]
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, config.jobs)) as pool:
        for message in pool.map(lambda run: _train_one(config, *run, env), runs):
            print(f"[train] {message}", flush=True)
    timings["train"] = time.perf_counter() - start

    if not stage_done(dirs["benchmark"]):
        start = time.perf_counter()
        policies = [
            PolicySpec(
                config.run_name(name, seed),
                str(
                    dirs["train"] / config.run_name(name, seed) / "checkpoints" / "last" / "pretrained_model"
                ),
            )
            for name, _, seed in runs
        ]
        extra = ["--env.hard_reset=false"]
        extra += [f"--policy.{k}={cli_value(v)}" for k, v in config.eval_overrides.items()]
        dirs["benchmark"].mkdir(parents=True, exist_ok=True)
        with environment(env):
            run_benchmark(
                BenchmarkConfig(
                    policies=policies,
                    suites=[config.suite],
                    levels=list(config.levels),
                    output_dir=dirs["benchmark"],
                    n_episodes=config.eval_episodes,
                    task_ids=list(config.task_ids),
                    image_size=config.image_size,
                    episode_length=config.episode_length,
                    device="cpu",
                    seed=config.eval_seed,
                    assets_dir=config.assets_dir,
                    extra_eval_args=extra,
                    jobs=config.jobs,
                )
            )
        timings["benchmark"] = time.perf_counter() - start
        mark_stage_done(dirs["benchmark"], wall_s=timings["benchmark"])

    from lerobot_dsvla.analysis.report import main as report_main

    fresh_folder(dirs["report"])
    code = report_main([str(dirs["benchmark"]), "--output-dir", str(dirs["report"])])
    if code not in (0, None):
        raise RuntimeError(f"lerobot-dsvla-report failed with exit code {code}")
    times = config.output_dir / "stage_times.json"
    previous_times = json.loads(times.read_text()) if times.is_file() else {}
    times.write_text(json.dumps({**previous_times, **timings}, indent=2) + "\n")
    return timings


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME=KEY=VALUE,KEY=VALUE`` (values as JSON where they parse) -> name and overrides.

    Raises:
        ValueError: If the text has no ``NAME=`` part or an override is not ``KEY=VALUE``.
    """
    name, sep, rest = text.partition("=")
    if not sep or not name:
        raise ValueError(
            f"--variant expects NAME=KEY=VALUE[,KEY=VALUE...] (or NAME= for the preset), got {text!r}."
        )
    items = [part.strip() for part in rest.split(",") if part.strip()]
    overrides = parse_field_values(items, f"--variant {name}")
    return name, overrides


def build_parser() -> argparse.ArgumentParser:
    defaults = StudyConfig(output_dir=Path("."))
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-study",
        description="Train policy variants (by default the four heads: gated, ungated, lif, mlp) on the "
        "same demonstrations with the same seeds and steps, benchmark them on the same paired episodes "
        "clean and under perturbation, and write the report with intervals and paired tests.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--output-dir", type=Path, required=True, help="Folder of all stages.")
    parser.add_argument("--suite", default=defaults.suite, help="LIBERO suite.")
    parser.add_argument("--task-ids", type=int, nargs="+", default=defaults.task_ids, help="Tasks.")
    parser.add_argument("--demos-per-task", type=int, default=defaults.demos_per_task)
    parser.add_argument("--demo-noise", type=float, default=defaults.demo_noise, help="Injected noise std.")
    parser.add_argument(
        "--demo-noise-correlation",
        type=float,
        default=defaults.demo_noise_correlation,
        help="Step-to-step correlation of the injected noise (AR(1); 0: fresh every step).",
    )
    parser.add_argument(
        "--demo-perturb",
        default="",
        help="Comma-separated levels to also record demonstrations under (e.g. d1,d2); empty: none.",
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=None,
        metavar="NAME=KEY=VALUE,...",
        help="A policy variant as overrides of the tiny preset (repeat; default: the four heads).",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=defaults.seeds, help="Training seeds.")
    parser.add_argument("--train-steps", type=int, default=defaults.train_steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument(
        "--eval-episodes", type=int, default=defaults.eval_episodes, help="Per task and level."
    )
    parser.add_argument("--levels", default=",".join(defaults.levels), help="Comma-separated levels.")
    parser.add_argument("--image-size", type=int, default=defaults.image_size)
    parser.add_argument("--episode-length", type=int, default=None, help="Override the suite's horizon.")
    parser.add_argument("--jobs", type=int, default=defaults.jobs, help="Runs and cells at once.")
    parser.add_argument("--eval-seed", type=int, default=defaults.eval_seed)
    parser.add_argument("--assets-dir", default=None, help="Local LIBERO assets folder.")
    parser.add_argument(
        "--eval-override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="Policy field overridden at evaluation (e.g. n_action_steps=1).",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    from lerobot_dsvla.benchmark.run import comma_list

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    try:
        variants = dict(parse_variant(v) for v in args.variant) if args.variant else dict(HEAD_STUDY_VARIANTS)
        eval_overrides = parse_variant("eval=" + ",".join(args.eval_override))[1]
        assets_dir = args.assets_dir or default_assets_dir()
        config = StudyConfig(
            output_dir=args.output_dir,
            suite=args.suite,
            task_ids=args.task_ids,
            demos_per_task=args.demos_per_task,
            demo_noise=args.demo_noise,
            demo_noise_correlation=args.demo_noise_correlation,
            demo_perturb=comma_list(args.demo_perturb),
            variants=variants,
            seeds=args.seeds,
            train_steps=args.train_steps,
            batch_size=args.batch_size,
            eval_episodes=args.eval_episodes,
            levels=comma_list(args.levels),
            image_size=args.image_size,
            episode_length=args.episode_length,
            jobs=args.jobs,
            eval_seed=args.eval_seed,
            assets_dir=assets_dir,
            eval_overrides=eval_overrides,
        )
    except ValueError as err:
        print(f"lerobot-dsvla-study: {err}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        timings = run_study(config)
    except (RuntimeError, subprocess.SubprocessError) as err:
        print(f"lerobot-dsvla-study: {err}", file=sys.stderr)
        return 1
    for name, seconds in timings.items():
        print(f"  {name:<10} {seconds:7.1f} s")
    print(f"Study finished in {time.perf_counter() - start:.0f} s.")
    print(f"Report: {config.output_dir / 'report' / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
