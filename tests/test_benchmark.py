"""Benchmark runner: cell planning, sharding, resumption, arguments and errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_dsvla.benchmark.run import (
    BenchmarkConfig,
    BenchmarkError,
    PolicySpec,
    eval_arguments,
    is_complete,
    main,
    plan_cells,
    run_benchmark,
)


def config(tmp_path: Path, **overrides) -> BenchmarkConfig:
    fields = {
        "policies": [PolicySpec("a", "ckpt/a"), PolicySpec("ref", "expert")],
        "suites": ["libero_object", "libero_goal"],
        "levels": ["none", "d1"],
        "output_dir": tmp_path,
        "n_episodes": 3,
    }
    fields.update(overrides)
    return BenchmarkConfig(**fields)


def test_plan_covers_policy_level_suite_grid(tmp_path):
    cells = plan_cells(config(tmp_path))
    assert len(cells) == 2 * 2 * 2
    assert cells[0].folder == tmp_path / "a" / "none" / "libero_object"
    assert all(c.task_ids == tuple(range(10)) for c in cells)


def test_shards_partition_the_tasks_of_every_suite(tmp_path):
    shards = [plan_cells(config(tmp_path, shard=(k, 3))) for k in range(3)]
    for cells in shards:
        assert all("shard-" in c.folder.name for c in cells)
    tasks = sorted(t for cells in shards for c in cells if c.policy.name == "a" and c.level == "none"
                   and c.suite == "libero_goal" for t in c.task_ids)  # fmt: skip
    assert tasks == list(range(10))
    assert plan_cells(config(tmp_path, shard=(1, 3)))[0].task_ids == (1, 4, 7)


def test_more_shards_than_tasks_skips_empty_cells(tmp_path):
    cells = plan_cells(config(tmp_path, task_ids=[0, 1], shard=(2, 3)))
    assert cells == []


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"levels": ["d4"]}, "Unknown level"),
        ({"shard": (3, 3)}, "0 <= K < N"),
        ({"shard": (0, 11)}, "N <= 10"),
        ({"n_episodes": 0}, "n-episodes"),
        ({"policies": [PolicySpec("a", "x"), PolicySpec("a", "y")]}, "unique"),
        ({"jobs": 0}, "--jobs must be an integer >= 1"),
    ],
)
def test_bad_configurations_are_refused(tmp_path, overrides, match):
    with pytest.raises(BenchmarkError, match=match):
        config(tmp_path, **overrides)


def test_policy_spec_parsing():
    assert PolicySpec.parse("dsvla=outputs/x") == PolicySpec("dsvla", "outputs/x")
    assert PolicySpec.parse("ref=expert").is_expert
    with pytest.raises(BenchmarkError, match="NAME=PATH"):
        PolicySpec.parse("just-a-path")
    with pytest.raises(BenchmarkError, match="no '/'"):
        PolicySpec.parse("a/b=path")


def test_eval_arguments_drive_libero_perturbed(tmp_path):
    cfg = config(tmp_path, task_ids=[2, 5], image_size=128, device="cpu", episode_length=100,
                 record_dynamics=True, extra_eval_args=["--env.hard_reset=false"])  # fmt: skip
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "dsvla", "use_inhibitory_gate": True}))
    cfg.policies[0] = PolicySpec("a", str(ckpt))
    cell = plan_cells(cfg)[1]  # policy a, level none, libero_goal
    args = eval_arguments(cfg, cell)
    for expected in (
        "--env.type=libero_perturbed", "--env.task=libero_goal", "--env.task_ids=[2,5]", "--env.perturb=none",
        "--env.observation_height=128", f"--env.record_dir={cell.folder}", "--eval.n_episodes=3",
        "--eval.use_async_envs=false", f"--policy.path={ckpt}", "--policy.device=cpu",
        "--env.episode_length=100", f"--policy.record_dynamics_dir={cell.folder}", "--env.hard_reset=false",
    ):  # fmt: skip
        assert expected in args, expected
    expert_cell = [c for c in plan_cells(cfg) if c.policy.is_expert][0]
    assert not any(a.startswith("--policy.") for a in eval_arguments(cfg, expert_cell))


def test_complete_cells_are_skipped_and_broken_markers_rerun(tmp_path):
    cfg = config(tmp_path, policies=[PolicySpec("a", "ckpt/a")], suites=["libero_object"], levels=["none"])
    (cell,) = plan_cells(cfg)
    assert not is_complete(cell)
    cell.folder.mkdir(parents=True)
    (cell.folder / "cell.json").write_text("{not json")
    assert not is_complete(cell)
    (cell.folder / "cell.json").write_text(json.dumps({"complete": True}))
    assert is_complete(cell)
    assert run_benchmark(cfg, show_progress=False) == [cell]  # nothing left to run: no subprocess


def test_failed_cell_names_its_log(tmp_path):
    cfg = config(tmp_path, policies=[PolicySpec("a", str(tmp_path / "no-such-checkpoint"))],
                 suites=["libero_object"], levels=["none"], n_episodes=1)  # fmt: skip
    with pytest.raises(BenchmarkError, match=r"(?s)a / none / libero_object failed.*eval\.log"):
        run_benchmark(cfg, show_progress=False)
    (cell,) = plan_cells(cfg)
    assert not is_complete(cell)


def test_jobs_run_cells_concurrently_each_once(tmp_path, monkeypatch):
    import threading

    import lerobot_dsvla.benchmark.run as run_module

    cfg = config(tmp_path, jobs=2)  # 8 cells
    lock = threading.Lock()
    both_running = threading.Barrier(2, timeout=30)  # raises if two cells never overlap
    running, peak, seen = [0], [0], []

    def fake_run_cell(config, cell):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            seen.append(cell.folder)
        if len(seen) <= 2:
            both_running.wait()
        with lock:
            running[0] -= 1
        return {"wall_s": 0.0}

    monkeypatch.setattr(run_module, "run_cell", fake_run_cell)
    cells = run_benchmark(cfg, show_progress=False)
    assert sorted(seen) == sorted(c.folder for c in cells) and len(seen) == 8
    assert peak[0] == 2


def test_parallel_failures_are_raised_after_the_running_cells(tmp_path):
    cfg = config(tmp_path, policies=[PolicySpec("a", str(tmp_path / "none-a")), PolicySpec("b", str(tmp_path / "none-b"))],
                 suites=["libero_object"], levels=["none"], n_episodes=1, jobs=2)  # fmt: skip
    with pytest.raises(BenchmarkError, match=r"(?s)/ none / libero_object failed.*eval\.log"):
        run_benchmark(cfg, show_progress=False)
    cells = plan_cells(cfg)
    assert all((c.folder / "eval.log").is_file() and not is_complete(c) for c in cells)


def test_cli_reports_errors_without_traceback(tmp_path, capsys):
    assert main(["--policy", "bad", "--output-dir", str(tmp_path)]) == 1
    assert "NAME=PATH" in capsys.readouterr().err


def test_report_dir_turns_complete_cells_into_the_report(tmp_path):
    cfg = config(tmp_path / "bench", policies=[PolicySpec("a", "ckpt/a")], suites=["libero_object"])
    for cell in plan_cells(cfg):
        cell.folder.mkdir(parents=True)
        successes = [True, False, True] if cell.level == "none" else [False, False, True]
        info = {"per_task": [{"task_group": cell.suite, "task_id": 0, "metrics": {"successes": successes}}]}
        (cell.folder / "eval_info.json").write_text(json.dumps(info))
        meta = {
            "policy": "a",
            "level": cell.level,
            "suite": cell.suite,
            "complete": True,
            "n_episodes_per_task": 3,
        }
        (cell.folder / "cell.json").write_text(json.dumps(meta))
    args = ["--policy", "a=ckpt/a", "--suites", "libero_object", "--levels", "none,d1", "--n-episodes", "3",
            "--output-dir", str(tmp_path / "bench"), "--report-dir", str(tmp_path / "report")]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["a"]["none"]["libero_object"]["success_rate"] == pytest.approx(200 / 3)
    assert summary["a"]["d1"]["average"] == pytest.approx(100 / 3)
