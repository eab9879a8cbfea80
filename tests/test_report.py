"""Report, records and metrics on synthetic benchmark folders with known contents."""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path
from typing import Any

import pytest

from lerobot_dsvla.analysis import report
from lerobot_dsvla.analysis.dynamics import load_dynamics, plot_dynamics
from lerobot_dsvla.analysis.metrics import action_variation, robustness, trajectory_stats
from lerobot_dsvla.analysis.records import RecordsError, load_cells, select_episodes

PNG = b"\x89PNG\r\n\x1a\n"
SUITES = ("libero_goal", "libero_object")
# policy -> level -> suite -> successes out of 10 (2 tasks x 5 episodes)
SUCCESSES = {
    "dsvla": {
        "none": {"libero_goal": 9, "libero_object": 10},
        "d1": {"libero_goal": 8, "libero_object": 9},
        "d2": {"libero_goal": 6, "libero_object": 7},
        "d3": {"libero_goal": 3, "libero_object": 5},
    },
    "dsvla_ungated": {
        "none": {"libero_goal": 7, "libero_object": 8},
        "d1": {"libero_goal": 4, "libero_object": 6},
        "d2": {"libero_goal": 2, "libero_object": 3},
        "d3": {"libero_goal": 1, "libero_object": 0},
    },
}
GATE = {"dsvla": True, "dsvla_ungated": False}


def _successes(n_succ: int, n: int) -> list[bool]:
    return [i < n_succ for i in range(n)]


def _eval_info(suite: str, per_task: dict[int, list[bool]]) -> dict[str, Any]:
    """eval_info.json as lerobot 0.6.1's eval_main writes it (eval_policy_all's return value)."""
    tasks = [
        {
            "task_group": suite,
            "task_id": tid,
            "metrics": {
                "sum_rewards": [float(s) for s in succ],
                "max_rewards": [float(s) for s in succ],
                "successes": succ,
                "video_paths": [],
                "predicted_video_paths": [],
            },
        }
        for tid, succ in per_task.items()
    ]
    flat = [s for succ in per_task.values() for s in succ]
    agg = {"avg_sum_reward": 0.0, "avg_max_reward": 0.0, "pc_success": 100.0 * sum(flat) / len(flat)}
    return {
        "per_task": tasks,
        "per_group": {
            suite: {**agg, "n_episodes": len(flat), "video_paths": [], "predicted_video_paths": []}
        },
        "overall": {**agg, "n_episodes": len(flat), "eval_s": 1.0, "eval_ep_s": 0.1, "video_paths": []},
    }


def _cell_json(policy: str, level: str, suite: str, task_ids: list[int], shard=(0, 1), complete=True) -> dict:
    return {
        "policy": policy,
        "policy_path": f"/ckpt/{policy}",
        "policy_info": {"type": "dsvla", "use_inhibitory_gate": GATE[policy], "head_type": "dendritic"},
        "level": level,
        "suite": suite,
        "task_ids": task_ids,
        "n_episodes_per_task": 5,
        "shard": list(shard),
        "protocol": {},
        "complete": complete,
        "wall_s": 1.0,
    }


def _write_cell(folder: Path, meta: dict, eval_info: dict, episodes: list[dict] | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cell.json").write_text(json.dumps(meta))
    (folder / "eval_info.json").write_text(json.dumps(eval_info))
    if episodes:
        (folder / "episodes-task0-env0-pid1.jsonl").write_text(
            "".join(json.dumps(e) + "\n" for e in episodes)
        )


def _episode(
    suite: str, task_id: int, seed: int | None, executed: list[list[float]], success_step, loop, inf
):
    n = len(executed)
    return {
        "format_version": 1,
        "suite": suite,
        "task_id": task_id,
        "level": "d1",
        "env_index": 0,
        "episode_key": seed,
        "seeded": seed is not None,
        "success": success_step is not None,
        "success_step": success_step,
        "n_steps": n,
        "ended_by": "terminated",
        "truncated": False,
        "eef_pos_initial": [0.0, 0.0, 0.0],
        "policy_actions": [[0.0] * 7 for _ in range(n)],
        "executed_actions": executed,
        "perturbed": [i == 1 for i in range(n)],
        "eef_pos": [[0.01 * (i + 1), 0.005 * i, 0.002 * i] for i in range(n)],
        "loop_ms": loop,
        "env_ms": [x / 2 for x in loop],
        "gap_ms": [x / 2 for x in loop],
        "inference_ms": inf,
    }


def _vec(x0: float, rest: float = 0.0) -> list[float]:
    return [x0] + [rest] * 6


# Hand-written episodes of (dsvla, d1).
EP_A = _episode("libero_goal", 0, 0, [_vec(0), _vec(1), _vec(3)], 3, [100, 200, 300], [50, None, 70])
EP_B = _episode("libero_object", 0, 0, [[0.0] * 7, [0.7] * 7], 2, [100, 100], [None, None])
EP_C = _episode("libero_goal", 1, 5, [_vec(0), _vec(-1), _vec(1)], None, [1000, 1000, 1000], [900, 900, 900])
EP_UNSEEDED = _episode("libero_goal", 0, None, [_vec(0), _vec(9)], 2, [9999, 9999], [9999, 9999])


def build_bench(root: Path) -> Path:
    """Two policies x 4 levels x 2 suites; (dsvla, d1, libero_goal) sharded 2 ways (one task each)."""
    for policy, by_level in SUCCESSES.items():
        for level, by_suite in by_level.items():
            for suite, n_succ in by_suite.items():
                folder = root / policy / level / suite
                flat = _successes(n_succ, 10)
                if (policy, level, suite) == ("dsvla", "d1", "libero_goal"):
                    for k, (tid, eps) in enumerate([(0, [EP_A, EP_UNSEEDED]), (1, [EP_C])]):
                        _write_cell(
                            folder / f"shard-{k}-of-2",
                            _cell_json(policy, level, suite, [tid], shard=(k, 2)),
                            _eval_info(suite, {tid: flat[5 * k : 5 * k + 5]}),
                            eps,
                        )
                    continue
                episodes = [EP_B] if (policy, level, suite) == ("dsvla", "d1", "libero_object") else None
                _write_cell(
                    folder,
                    _cell_json(policy, level, suite, [0, 1]),
                    _eval_info(suite, {0: flat[:5], 1: flat[5:]}),
                    episodes,
                )
    return root


def expected_summary() -> dict:
    out: dict = {}
    for policy, by_level in SUCCESSES.items():
        out[policy] = {}
        for level, by_suite in by_level.items():
            entry: dict = {s: {"success_rate": 10.0 * n, "n_episodes": 10} for s, n in by_suite.items()}
            entry["average"] = sum(10.0 * n for n in by_suite.values()) / 2
            out[policy][level] = entry
    return out


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    return build_bench(tmp_path_factory.mktemp("bench"))


@pytest.fixture(scope="module")
def built(bench: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    assert report.main([str(bench), "--output-dir", str(out)]) == 0
    return out


def test_load_cells_merges_shards_and_filters_episodes(bench):
    cells = {c.key: c for c in load_cells([bench])}
    assert len(cells) == 16
    goal = cells[("dsvla", "d1", "libero_goal")]
    assert goal.shards == [(0, 2), (1, 2)]
    assert (goal.n_successes, goal.n_episodes) == (8, 10)
    assert goal.task_ids == [0, 1]
    # The unseeded autoreset episode is dropped because the folder has seeded ones.
    assert sorted(e["episode_key"] for e in goal.episodes) == [0, 5]
    assert goal.n_dropped_episodes == 1
    assert cells[("dsvla_ungated", "d3", "libero_object")].n_successes == 0


def test_success_table_and_summary(built, capsys):
    assert json.loads((built / "summary.json").read_text()) == expected_summary()
    rows = {(r["policy"], r["level"]): r for r in _csv(built / "success.csv")}
    assert len(rows) == 8
    assert float(rows[("dsvla", "d1")]["libero_goal"]) == 80.0
    assert float(rows[("dsvla", "d1")]["average"]) == 85.0
    assert float(rows[("dsvla_ungated", "d3")]["average"]) == 5.0
    assert list(rows[("dsvla", "none")]) == ["policy", "level", "libero_object", "libero_goal", "average"]
    md = (built / "success.md").read_text()
    assert "| dsvla | none | 100.0 | 90.0 | 95.00 |" in md
    assert "| dsvla_ungated | d2 | 30.0 | 20.0 | 25.00 |" in md


def test_robustness_numbers(built):
    rows = {(r["policy"], r["level"], r["suite"]): r for r in _csv(built / "robustness.csv")}
    assert len(rows) == 2 * 3 * 3
    r = rows[("dsvla", "d1", "libero_goal")]
    assert float(r["retention_pct"]) == pytest.approx(100 * 80 / 90, abs=1e-5)
    assert float(r["degradation_pts"]) == pytest.approx(10.0)
    avg = rows[("dsvla", "d1", "average")]
    assert (float(avg["clean_sr"]), float(avg["perturbed_sr"])) == (95.0, 85.0)
    assert float(avg["retention_pct"]) == pytest.approx(100 * 85 / 95, abs=1e-5)
    assert float(avg["degradation_pts"]) == pytest.approx(10.0)
    u = rows[("dsvla_ungated", "d3", "libero_object")]
    assert (float(u["retention_pct"]), float(u["degradation_pts"])) == (0.0, 80.0)
    assert float(rows[("dsvla_ungated", "d3", "average")]["retention_pct"]) == pytest.approx(
        100 * 5 / 75, abs=1e-5
    )
    md = (built / "robustness.md").read_text()
    assert "| dsvla | d1 | 90.0 | 88.9 | 89.5 |" in md
    assert "| dsvla_ungated | d3 | 80.00 | 60.00 | 70.00 |" in md


def test_trajectory_stats_by_hand(built):
    rows = {(r["policy"], r["level"]): r for r in _csv(built / "trajectories.csv")}
    r = rows[("dsvla", "d1")]
    # A: |A| = (1 + 2) / (2 steps x 7 dims), |J| = 1 / 7; B: |A| = 0.7, |J| undefined (2 steps).
    assert int(r["n_successful"]) == 2
    assert float(r["horizon"]) == pytest.approx(2.5)
    assert float(r["loop_ms"]) == pytest.approx(160.0)  # (100 + 200 + 300 + 100 + 100) / 5
    assert float(r["hz"]) == pytest.approx(6.25)
    assert float(r["inference_ms"]) == pytest.approx(60.0)
    assert float(r["abs_a"]) == pytest.approx((3 / 14 + 0.7) / 2, abs=1e-6)
    assert float(r["abs_j"]) == pytest.approx(1 / 7, abs=1e-6)
    # Cells without episode records: empty statistics, no crash.
    assert rows[("dsvla", "none")]["horizon"] == "" and rows[("dsvla", "none")]["n_successful"] == "0"
    assert (
        "| dsvla | d1 | 2.5 | 6.25 | 60.0 | 160.0 | 0.457 | 0.143 | 2 |"
        in (built / "trajectories.md").read_text()
    )


def test_plots_and_index(built, capsys):
    names = ["success_vs_difficulty.png", "suite_bars.png", "ablation.png", "trajectory_dsvla_d1.png"]
    for name in names:
        data = (built / name).read_bytes()
        assert len(data) > 1000 and data.startswith(PNG), name
    # Perturbed cells without eef data: plot skipped, not crashed.
    assert not (built / "trajectory_dsvla_d2.png").exists()
    index = (built / "report.md").read_text()
    for name in names:
        assert f"]({name})" in index
    for table in ("| Policy | Level |", "Retention", "Hor."):
        assert table in index


def test_cli_prints_location_and_explicit_ablation(bench, tmp_path, capsys):
    out = tmp_path / "r"
    assert report.main([str(bench), "--output-dir", str(out), "--ablation", "dsvla=dsvla_ungated"]) == 0
    assert f"Report written to {out / 'report.md'}" in capsys.readouterr().out
    assert (out / "ablation.png").read_bytes().startswith(PNG)
    with pytest.raises(RecordsError, match="names policy 'nope'"):
        report.build_report([bench], tmp_path / "r2", ablation="dsvla=nope")


def test_metric_helpers():
    assert robustness({"a": 50.0, "b": 0.0}, {"a": 25.0, "b": 0.0}) == {
        "a": (50.0, 25.0),
        "b": (None, 0.0),
        "average": (50.0, 12.5),
    }
    assert action_variation([[0.0] * 7]) == (None, None)
    stats = trajectory_stats([EP_C])
    assert stats.n_successful == 0 and stats.hz is None and stats.abs_a is None


def test_select_episodes_keeps_lowest_seeds_per_task():
    recs = [{"task_id": 0, "seeded": True, "episode_key": k} for k in (3, 1, 2, 0)]
    recs.append({"task_id": 0, "seeded": False, "episode_key": None})
    kept, dropped = select_episodes(recs, 2)
    assert sorted(r["episode_key"] for r in kept) == [0, 1] and dropped == 3
    unseeded = [{"task_id": 0, "seeded": False, "episode_key": None}] * 2
    assert select_episodes(unseeded, 1) == (unseeded, 0)


# -- errors ---------------------------------------------------------------------------------------


def _one_cell(root: Path, **meta_changes) -> Path:
    folder = root / "p" / "none" / "libero_goal"
    meta = {**_cell_json("dsvla", "none", "libero_goal", [0]), **meta_changes}
    _write_cell(folder, meta, _eval_info("libero_goal", {0: [True, False]}))
    return folder


def test_missing_eval_info(tmp_path):
    folder = _one_cell(tmp_path)
    (folder / "eval_info.json").unlink()
    with pytest.raises(RecordsError, match=r"libero_goal/eval_info\.json is missing"):
        load_cells([tmp_path])


def test_malformed_cell_json_names_file_and_line(tmp_path):
    folder = _one_cell(tmp_path)
    (folder / "cell.json").write_text('{\n  "policy": "p",\n  oops\n}')
    with pytest.raises(RecordsError, match=r"Malformed JSON in .*cell\.json at line 3"):
        load_cells([tmp_path])


def test_malformed_episode_line(tmp_path):
    folder = _one_cell(tmp_path)
    (folder / "episodes-x.jsonl").write_text(json.dumps(EP_A) + "\n{broken\n")
    with pytest.raises(RecordsError, match=r"episodes-x\.jsonl at line 2"):
        load_cells([tmp_path])


def test_cell_json_missing_keys(tmp_path):
    folder = _one_cell(tmp_path)
    (folder / "cell.json").write_text(json.dumps({"policy": "p", "level": "none"}))
    with pytest.raises(RecordsError, match=r"cell\.json lacks required key\(s\) \['suite', 'complete'\]"):
        load_cells([tmp_path])


def test_eval_info_without_the_suite(tmp_path):
    folder = _one_cell(tmp_path)
    (folder / "eval_info.json").write_text(json.dumps(_eval_info("libero_10", {0: [True]})))
    with pytest.raises(RecordsError, match=r"eval_info\.json: no per_task results for suite 'libero_goal'"):
        load_cells([tmp_path])


def test_folder_without_cells(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordsError, match=r"No cell\.json found under .*empty"):
        load_cells([tmp_path / "empty"])
    with pytest.raises(SystemExit):
        report.main([str(tmp_path / "empty"), "--output-dir", str(tmp_path / "out")])


def test_incomplete_cell_warns_or_fails_when_strict(tmp_path, caplog):
    _one_cell(tmp_path, complete=False)
    with caplog.at_level(logging.WARNING):
        assert load_cells([tmp_path]) == []
    assert "incomplete" in caplog.text
    with pytest.raises(RecordsError, match=r"cell\.json: cell is incomplete"):
        load_cells([tmp_path], strict=True)


def test_duplicate_shard(tmp_path):
    for sub in ("a", "b"):
        _write_cell(
            tmp_path / sub,
            _cell_json("dsvla", "none", "libero_goal", [0], shard=(0, 2)),
            _eval_info("libero_goal", {0: [True]}),
        )
    with pytest.raises(RecordsError, match=r"Duplicate shard 0-of-2"):
        load_cells([tmp_path])


# -- dynamics -------------------------------------------------------------------------------------


def test_dynamics_load_and_plot(tmp_path):
    recs = [
        {
            "firing_rate": [[0.1, 0.05, 0.02]] * 30,
            "gate_mean": [[0.5, 0.4, 0.3]] * 30,
            "dendrite_abs_mean": [[1, 2, 3]] * 30,
        },
        {
            "firing_rate": [[0.2, 0.1, 0.04]] * 20,
            "dendrite_abs_mean": [[1, 1, 1]] * 20,
        },  # ungated: no gate_mean
    ]
    (tmp_path / "dynamics-0.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    loaded = load_dynamics(tmp_path)
    assert loaded == recs
    path = plot_dynamics(loaded, (10, 20), tmp_path / "dyn.png")
    assert path is not None and path.read_bytes().startswith(PNG)
    assert plot_dynamics([{}], (0, 0), tmp_path / "none.png") is None
    (tmp_path / "sub").mkdir()
    with pytest.raises(RecordsError, match="No dynamics"):
        load_dynamics(tmp_path / "sub")
    with pytest.raises(RecordsError, match="does not exist"):
        load_dynamics(tmp_path / "missing")


def test_ablation_pair_ignores_mlp_head_policies():
    from lerobot_dsvla.analysis.records import Cell
    from lerobot_dsvla.analysis.report import detect_ablation

    def cell(policy: str, gate: bool, head: str) -> Cell:
        info = {"type": "dsvla", "use_inhibitory_gate": gate, "head_type": head}
        return Cell(policy=policy, level="none", suite="libero_object", shards=[(0, 1)], n_episodes=1,
                    n_successes=0, episodes=[], policy_info=info, policy_path="", task_ids=[0], folders=[])  # fmt: skip

    cells = [cell("gated", True, "dendritic"), cell("ungated", False, "dendritic"), cell("mlp", True, "mlp")]
    assert detect_ablation(cells) == ("gated", "ungated")
    assert detect_ablation(cells[:1] + cells[2:]) is None
