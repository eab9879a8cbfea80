"""Benchmark runner: cell planning, sharding, resumption, settings, arguments, errors and Ctrl-C.

Cells run a cheap stand-in for lerobot-eval (a Python script written by the test, run as a real
subprocess with the cell's real lerobot-eval arguments), except the LIBERO test at the end.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import lerobot_dsvla.benchmark.run as run_module
from lerobot_dsvla.benchmark.run import (
    BenchmarkConfig,
    BenchmarkError,
    PolicySpec,
    build_parser,
    eval_arguments,
    is_complete,
    main,
    parse_override,
    plan_cells,
    root_cause,
    run_benchmark,
)
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS, PERTURBATION_PRESETS

REPO = Path(__file__).resolve().parents[1]

# A stand-in for lerobot-eval: reads the cell's arguments and, by perturbation level, writes an
# eval_info.json with the given successes, sleeps (writing its pid first), or fails the way
# lerobot-eval does on a bad policy path (an HFValidationError under draccus's wrapper).
FAKE_EVAL = """
import json, os, pathlib, sys, time
args = dict(a[2:].split("=", 1) for a in sys.argv[1:])
out = pathlib.Path(args["output_dir"])
action = ACTIONS.get(args["env.perturb"], ACTIONS.get("*"))
if action == "sleep":
    (out / "child.pid").write_text(str(os.getpid()))
    time.sleep(120)
elif action == "fail":
    import dataclasses, draccus
    from huggingface_hub.utils import validate_repo_id

    @dataclasses.dataclass
    class EvalPipelineConfig:
        path: str = "/no/such/checkpoint"

        def __post_init__(self):
            validate_repo_id(self.path)

    draccus.parse(EvalPipelineConfig, args=[])
else:
    tasks = json.loads(args["env.task_ids"])
    per_task = [{"task_group": args["env.task"], "task_id": t, "metrics": {"successes": action}} for t in tasks]
    (out / "eval_info.json").write_text(json.dumps({"per_task": per_task}))
"""


def write_fake_eval(folder: Path, actions: dict[str, object]) -> Path:
    script = folder / "fake_eval.py"
    script.write_text(f"ACTIONS = {actions!r}\n{FAKE_EVAL}")
    return script


def use_fake_eval(monkeypatch: pytest.MonkeyPatch, folder: Path, actions: dict[str, object]) -> None:
    script = write_fake_eval(folder, actions)
    monkeypatch.setattr(
        run_module,
        "cell_command",
        lambda cfg, cell: [sys.executable, str(script), *eval_arguments(cfg, cell)],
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


def one_cell_config(tmp_path: Path, **overrides) -> BenchmarkConfig:
    fields = {"policies": [PolicySpec("a", "ckpt/a")], "suites": ["libero_object"], "levels": ["none"],
              "task_ids": [0], "output_dir": tmp_path / "bench"}  # fmt: skip
    return config(tmp_path, **{**fields, **overrides})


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
        ({"levels": ["d4"]}, "Unknown level.*d1_printed"),
        ({"shard": (3, 3)}, "0 <= K < N"),
        ({"shard": (0, 11)}, "N <= 10"),
        ({"n_episodes": 0}, "n-episodes"),
        ({"policies": [PolicySpec("a", "x"), PolicySpec("a", "y")]}, "unique"),
        ({"jobs": 0}, "--jobs must be an integer >= 1"),
        ({"levels": ["d2"], "episode_length": 20}, r"Level d2 on libero_object: .*\[10, 35\).*horizon of 20"),
        ({"levels": ["d1"], "perturb_overrides": {"start": 300}}, r"Level d1 on libero_object: .*310"),
        (
            {"perturb_overrides": {"translation_std": float("nan")}},
            "translation_std=nan on level d1: .*finite",
        ),
        (
            {"perturb_overrides": {"gripper_steps": 40}},
            "gripper_steps=40 on level d1: .*longer than the window",
        ),
        ({"perturb_overrides": {"noise": 1}}, "Unknown protocol field.*translation_std"),
        ({"extra_eval_args": ["--env.perturb_translation_std=0.1"]}, "use --perturb-override"),
        ({"extra_eval_args": ["--eval.n_episodes=5"]}, "use --n-episodes"),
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


def test_override_parsing():
    assert parse_override("translation_std=0.05") == ("translation_std", 0.05)
    assert parse_override("start=20") == ("start", 20)
    assert parse_override("translation_override=[0.5,0,0]") == ("translation_override", [0.5, 0, 0])
    assert parse_override("gripper_mode=flip") == ("gripper_mode", "flip")
    with pytest.raises(BenchmarkError, match="FIELD=VALUE"):
        parse_override("translation_std")
    with pytest.raises(BenchmarkError, match="unknown field 'std'"):
        parse_override("std=0.1")
    with pytest.raises(BenchmarkError, match="override_steps=0"):
        parse_override("translation_override=null")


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
        "--env.episode_length=100", f"--dsvla.dynamics_dir={cell.folder}", "--env.hard_reset=false",
    ):  # fmt: skip
        assert expected in args, expected
    expert_cell = [c for c in plan_cells(cfg) if c.policy.is_expert][0]
    assert not any(a.startswith("--policy.") for a in eval_arguments(cfg, expert_cell))


def test_overrides_reach_the_env_as_the_protocol_recorded(tmp_path):
    """The env lerobot-eval builds from a cell's arguments applies exactly the protocol in cell.json."""
    import draccus

    from lerobot_dsvla.benchmark.expert_eval import _split_arguments
    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig

    overrides = {"translation_std": 0.05, "translation_override": [0.2, -0.1, 0.0], "gripper_mode": "flip"}
    cfg = config(tmp_path, levels=["none", "d2"], perturb_overrides=overrides)
    for cell in plan_cells(cfg):
        env_args, _ = _split_arguments(eval_arguments(cfg, cell))
        env = draccus.parse(config_class=LiberoPerturbedEnvConfig, args=env_args)
        assert env.protocol == cfg.protocol(cell.level), cell.level
    assert cfg.protocol("none") == PERTURBATION_PRESETS["none"]  # the clean reference stays clean
    d2 = cfg.protocol("d2")
    assert (d2.translation_std, d2.translation_override, d2.gripper_mode) == (0.05, (0.2, -0.1, 0.0), "flip")
    assert d2.rotation_std == PERTURBATION_PRESETS["d2"].rotation_std


def test_complete_cells_are_skipped_and_broken_markers_rerun(tmp_path, monkeypatch, capsys):
    use_fake_eval(monkeypatch, tmp_path, {"*": [True, False, True]})
    cfg = one_cell_config(tmp_path)
    (cell,) = plan_cells(cfg)
    assert not is_complete(cell)
    cell.folder.mkdir(parents=True)
    (cell.folder / "cell.json").write_text("{not json")
    assert not is_complete(cell)
    run_benchmark(cfg, show_progress=False)
    meta = json.loads((cell.folder / "cell.json").read_text())
    assert meta["complete"] and meta["protocol"] == PERTURBATION_PRESETS["none"].to_dict()
    assert meta["episode_length"] == 280 and meta["settings"]["n_episodes_per_task"] == 3
    first = (cell.folder / "cell.json").stat().st_mtime_ns
    argv = ["--policy", "a=ckpt/a", "--suites", "libero_object", "--levels", "none", "--task-ids", "0",
            "--n-episodes", "3", "--output-dir", str(cfg.output_dir)]  # fmt: skip
    assert main(argv) == 0
    assert "Skipping 1 complete cell(s)." in capsys.readouterr().err
    assert (cell.folder / "cell.json").stat().st_mtime_ns == first  # not run again


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"n_episodes": 5}, "n_episodes_per_task 3 -> 5"),
        ({"episode_length": 100}, "episode_length 280 -> 100"),
        ({"image_size": 64}, "image_size 224 -> 64"),
        ({"seed": 7}, "seed 1000 -> 7"),
        (
            {"levels": ["d1"], "perturb_overrides": {"translation_std": 0.05}},
            "protocol translation_std 0.005 -> 0.05",
        ),
    ],
)
def test_cells_run_with_other_settings_are_refused_unless_forced(tmp_path, monkeypatch, changes, named):
    use_fake_eval(monkeypatch, tmp_path, {"*": [True, False, True]})
    levels = changes.get("levels", ["none"])
    run_benchmark(one_cell_config(tmp_path, levels=levels), show_progress=False)
    (cell,) = plan_cells(one_cell_config(tmp_path, levels=levels))
    before = (cell.folder / "cell.json").read_text()
    with pytest.raises(
        BenchmarkError, match=rf"(?s)1 complete cell\(s\).*a/{levels[0]}/libero_object: .*{named}.*--force"
    ):
        run_benchmark(one_cell_config(tmp_path, **changes), show_progress=False)
    assert (cell.folder / "cell.json").read_text() == before  # refused before anything ran
    run_benchmark(one_cell_config(tmp_path, force=True, **changes), show_progress=False)
    meta = json.loads((cell.folder / "cell.json").read_text())
    new = one_cell_config(tmp_path, **changes)
    assert meta["settings"] == run_module.cell_settings(new, cell, None)


def test_checkpoint_identity_follows_content_not_location(tmp_path, monkeypatch):
    import torch
    from safetensors.torch import save_file

    use_fake_eval(monkeypatch, tmp_path, {"*": [True]})
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "act"}))
    save_file({"w": torch.zeros(4)}, str(ckpt / "model.safetensors"))
    run_benchmark(one_cell_config(tmp_path, policies=[PolicySpec("a", str(ckpt))]), show_progress=False)
    moved = tmp_path / "moved"
    ckpt.rename(moved)
    run_benchmark(one_cell_config(tmp_path, policies=[PolicySpec("a", str(moved))]), show_progress=False)
    save_file({"w": torch.ones(4)}, str(moved / "model.safetensors"))  # retrained: same shapes, new weights
    with pytest.raises(BenchmarkError, match="checkpoint content"):
        run_benchmark(one_cell_config(tmp_path, policies=[PolicySpec("a", str(moved))]), show_progress=False)


def test_policies_are_checked_before_any_cell_starts(tmp_path):
    def refused(path: str, match: str) -> None:
        cfg = one_cell_config(tmp_path, policies=[PolicySpec("ok", "expert"), PolicySpec("a", path)])
        with pytest.raises(BenchmarkError, match=match):
            run_benchmark(cfg, show_progress=False)
        assert not cfg.output_dir.exists()

    refused(str(tmp_path / "outputs" / "train" / "missing"), "--policy a=.*no such folder, and not a Hub id")
    empty = tmp_path / "empty"
    empty.mkdir()
    refused(str(empty), "has no config.json")
    (empty / "config.json").write_text(json.dumps({"type": "act"}))
    refused(str(empty), "has no model.safetensors")
    import torch
    from safetensors.torch import save_file

    weights = empty / "model.safetensors"
    save_file({"w": torch.zeros(1000)}, str(weights))
    weights.write_bytes(weights.read_bytes()[:2000])  # an interrupted copy
    refused(str(empty), rf"{weights} is truncated: 2000 bytes")


def test_root_cause_is_the_last_exception_that_is_not_a_wrapper(tmp_path):
    script = write_fake_eval(tmp_path, {"*": "fail"})
    out = tmp_path / "out"
    out.mkdir()
    args = ["--env.perturb=none", f"--output_dir={out}"]
    result = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, check=False)
    log = result.stdout + result.stderr
    assert log.rstrip().splitlines()[-1].startswith("draccus.utils.ParsingError: Couldn't instantiate")
    assert root_cause(log).startswith("huggingface_hub.errors.HFValidationError: Repo id must be")
    draccus_usage = (
        'usage: x\nerror: `env`: Failed when parsing\n\tUnderlying error is "PerturbationConfigError: bad"\n'
    )
    assert root_cause(draccus_usage) == "PerturbationConfigError: bad"
    assert root_cause("INFO all good\n") is None


def test_failed_cell_quotes_its_root_cause_and_names_its_log(tmp_path, monkeypatch):
    use_fake_eval(monkeypatch, tmp_path, {"*": "fail"})
    cfg = one_cell_config(tmp_path)
    with pytest.raises(
        BenchmarkError,
        match=r"(?s)a / none / libero_object failed \(exit 1\): huggingface_hub\.errors\.HFValidationError: "
        r"Repo id must be.*eval\.log",
    ):
        run_benchmark(cfg, show_progress=False)
    (cell,) = plan_cells(cfg)
    assert not is_complete(cell)


def test_jobs_run_cells_concurrently_each_once(tmp_path, monkeypatch):
    import threading

    cfg = config(tmp_path, jobs=2)  # 8 cells
    lock = threading.Lock()
    both_running = threading.Barrier(2, timeout=30)  # raises if two cells never overlap
    running, peak, seen = [0], [0], []

    def fake_run_cell(config, cell, *args):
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


def test_parallel_failures_are_raised_after_the_running_cells(tmp_path, monkeypatch):
    use_fake_eval(monkeypatch, tmp_path, {"*": "fail"})
    cfg = one_cell_config(tmp_path, policies=[PolicySpec("a", "ckpt/a"), PolicySpec("b", "ckpt/b")], jobs=2)
    with pytest.raises(
        BenchmarkError, match=r"(?s)/ none / libero_object failed.*HFValidationError.*eval\.log"
    ):
        run_benchmark(cfg, show_progress=False)
    cells = plan_cells(cfg)
    assert all((c.folder / "eval.log").is_file() and not is_complete(c) for c in cells)


def test_ctrl_c_stops_running_cells_starts_no_more_and_says_how_to_resume(tmp_path, monkeypatch, capsys):
    """A real SIGINT to a real benchmark process running --jobs 2 (cells: a cheap stand-in)."""
    out = tmp_path / "bench"
    script = write_fake_eval(tmp_path, {"none": [True], "d1": "sleep"})
    argv = ["--policy", "a=expert", "--policy", "b=expert", "--policy", "c=expert", "--suites", "libero_object",
            "--levels", "none,d1", "--task-ids", "0", "--n-episodes", "1", "--jobs", "2", "--output-dir", str(out)]  # fmt: skip
    # A shell starts background jobs with SIGINT ignored, and Python then installs no Ctrl-C handler:
    # restore the interactive one, which a terminal's Ctrl-C meets.
    program = (
        "import signal, sys\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "import lerobot_dsvla.benchmark.run as run\n"
        f"run.cell_command = lambda cfg, cell: [sys.executable, {str(script)!r}, *run.eval_arguments(cfg, cell)]\n"
        f"sys.exit(run.main({argv!r}))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", program], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    # Order of the 6 cells: a/none a/d1 b/none b/d1 c/none c/d1. With 2 slots, a/d1 and b/d1 end up
    # sleeping while c's cells wait in the queue.
    sleepers = [out / p / "d1" / "libero_object" / "child.pid" for p in ("a", "b")]
    deadline = time.monotonic() + 120
    while not all(p.is_file() and p.read_text() for p in sleepers):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    assert stderr.strip().splitlines()[-1] == (
        f"lerobot-dsvla-benchmark: interrupted: 2 complete cell(s) kept under {out}, 2 running cell(s) "
        "stopped (they restart from scratch), 2 not started. Rerun the same command to resume."
    )
    for pid_file in sleepers:
        with pytest.raises(ProcessLookupError):
            os.kill(int(pid_file.read_text()), 0)
    assert not (out / "c").exists()
    # Resuming (here in-process) skips the two complete cells, reruns the stopped ones, runs the rest.
    use_fake_eval(monkeypatch, tmp_path, {"*": [True]})
    assert main(argv) == 0
    assert "Skipping 2 complete cell(s)." in capsys.readouterr().err
    assert sum(1 for _ in out.glob("*/*/libero_object/cell.json")) == 6


def test_cli_reports_errors_without_traceback(tmp_path, capsys):
    assert main(["--policy", "bad", "--output-dir", str(tmp_path)]) == 1
    assert "NAME=PATH" in capsys.readouterr().err
    assert main(["--policy", "a=expert", "--perturb-override", "std=1", "--output-dir", str(tmp_path)]) == 1
    assert "unknown field 'std'" in capsys.readouterr().err


def test_help_shows_defaults_and_every_level():
    text = " ".join(build_parser().format_help().split())
    assert "(default: 50)" in text and "(default: 1000)" in text and "(default: 224)" in text
    assert "(default: none,d1,d2,d3)" in text
    assert ", ".join(PERTURBATION_LEVELS) in text
    assert "--perturb-override FIELD=VALUE" in text and "translation_std=0.05" in text


def test_report_dir_turns_complete_cells_into_the_report(tmp_path, monkeypatch):
    use_fake_eval(monkeypatch, tmp_path, {"none": [True, False, True], "d1": [False, False, True]})
    args = ["--policy", "a=ckpt/a", "--suites", "libero_object", "--levels", "none,d1", "--n-episodes", "3",
            "--task-ids", "0", "--output-dir", str(tmp_path / "bench"), "--report-dir", str(tmp_path / "report")]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["a"]["none"]["libero_object"]["success_rate"] == pytest.approx(200 / 3)
    assert summary["a"]["d1"]["average"] == pytest.approx(100 / 3)


@pytest.mark.libero
def test_override_run_states_the_applied_protocol_in_cells_records_and_report(tmp_path, libero_assets):
    """d2 with translation std 0.05 (issue: the protocol travels as data): the scripted expert, one
    short episode, through the real env, recorder and report."""
    from lerobot_dsvla.analysis.report import main as report_main

    out, report = tmp_path / "bench", tmp_path / "report"
    argv = ["--policy", "expert=expert", "--suites", "libero_object", "--levels", "d2", "--task-ids", "0",
            "--n-episodes", "1", "--episode-length", "40", "--image-size", "32",
            "--perturb-override", "translation_std=0.05", "--output-dir", str(out)]  # fmt: skip
    assert main(argv) == 0
    cell = json.loads((out / "expert" / "d2" / "libero_object" / "cell.json").read_text())
    expected = PERTURBATION_PRESETS["d2"].replace(translation_std=0.05).to_dict()
    assert cell["protocol"] == expected and cell["protocol"]["translation_std"] == 0.05
    records = [json.loads(line) for f in (out / "expert" / "d2" / "libero_object").glob("episodes-*.jsonl")
               for line in f.read_text().splitlines()]  # fmt: skip
    assert records and all(r["protocol"] == expected for r in records)
    assert report_main([str(out), "--output-dir", str(report)]) == 0
    tables = {p.name: p.read_text() for p in report.iterdir() if p.suffix in (".md", ".csv")}
    stating = [name for name, text in tables.items() if "0.05" in text and name != "report.md"]
    assert stating, f"no table of the report states the applied translation std 0.05: {sorted(tables)}"


def test_launcher_names_a_truncated_weights_file_before_lerobot_builds_anything(tmp_path):
    import torch
    from safetensors.torch import save_file

    from lerobot_dsvla.benchmark import eval_launcher

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "act"}))
    weights = ckpt / "model.safetensors"
    save_file({"a": torch.zeros(64), "b": torch.ones(64)}, str(weights))
    eval_launcher.check_checkpoint(ckpt)  # complete: accepted
    full = weights.read_bytes()
    weights.write_bytes(full[:-10])
    args = [f"--policy.path={ckpt}", "--env.type=libero_perturbed", "--env.task=libero_object"]
    with pytest.raises(
        SystemExit, match=rf"{weights} is truncated: {len(full) - 10} bytes, its header describes {len(full)}"
    ):
        eval_launcher.main(args)
    weights.write_bytes(full[:20])
    with pytest.raises(SystemExit, match=rf"{weights} is truncated: its header alone needs"):
        eval_launcher.main(args)
