"""Report, records and metrics on synthetic benchmark folders with known contents."""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import re
from pathlib import Path

import pytest

from lerobot_dsvla.analysis import report
from lerobot_dsvla.analysis.dynamics import dynamics_figure, load_dynamics, plot_dynamics
from lerobot_dsvla.analysis.metrics import action_variation, robustness, trajectory_stats
from lerobot_dsvla.analysis.records import RecordsError, level_order, load_cells, select_episodes
from lerobot_dsvla.envs.perturbation import PERTURBATION_PRESETS
from tests.helpers import cell_json, episode_record, eval_info_json, write_cell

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


def _vec(x0: float, rest: float = 0.0) -> list[float]:
    return [x0] + [rest] * 6


# Hand-written episodes of (dsvla, d1).
EP_A = episode_record("libero_goal", 0, 0, [_vec(0), _vec(1), _vec(3)], 3, [100, 200, 300], [50, None, 70])
EP_B = episode_record("libero_object", 0, 0, [[0.0] * 7, [0.7] * 7], 2, [100, 100], [None, None])
EP_C = episode_record(
    "libero_goal", 1, 5, [_vec(0), _vec(-1), _vec(1)], None, [1000, 1000, 1000], [900, 900, 900]
)
EP_UNSEEDED = episode_record("libero_goal", 0, None, [_vec(0), _vec(9)], 2, [9999, 9999], [9999, 9999])


def build_bench(root: Path) -> Path:
    """Two policies x 4 levels x 2 suites; (dsvla, d1, libero_goal) sharded 2 ways (one task each)."""
    for policy, by_level in SUCCESSES.items():
        for level, by_suite in by_level.items():
            for suite, n_succ in by_suite.items():
                folder = root / policy / level / suite
                flat = _successes(n_succ, 10)
                if (policy, level, suite) == ("dsvla", "d1", "libero_goal"):
                    for k, (tid, eps) in enumerate([(0, [EP_A, EP_UNSEEDED]), (1, [EP_C])]):
                        write_cell(
                            folder / f"shard-{k}-of-2",
                            cell_json(policy, level, suite, [tid], shard=(k, 2), gate=GATE[policy]),
                            eval_info_json(suite, {tid: flat[5 * k : 5 * k + 5]}),
                            eps,
                        )
                    continue
                episodes = [EP_B] if (policy, level, suite) == ("dsvla", "d1", "libero_object") else None
                write_cell(
                    folder,
                    cell_json(policy, level, suite, [0, 1], gate=GATE[policy]),
                    eval_info_json(suite, {0: flat[:5], 1: flat[5:]}),
                    episodes,
                )
    return root


def wilson_by_hand(k: int, n: int) -> list[float]:
    """Wilson 95% bounds in percent, written out from the textbook formula."""
    z = 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return [100 * max(0.0, centre - half), 100 * min(1.0, centre + half)]


def exact_average_quantiles(counts: list[tuple[int, int]]) -> tuple[float, float]:
    """2.5% / 97.5% quantiles (%) of the mean of independent Binomial(n, k/n)/n, by enumeration."""
    dist = {0.0: 1.0}
    for k, n in counts:
        p = k / n
        step = {i / n: math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(n + 1)}
        merged: dict[float, float] = {}
        for a, pa in dist.items():
            for b, pb in step.items():
                merged[round(a + b, 9)] = merged.get(round(a + b, 9), 0.0) + pa * pb
        dist = merged
    values = sorted(dist)
    cdf = list(itertools.accumulate(dist[v] for v in values))
    lo = next(v for v, c in zip(values, cdf, strict=True) if c >= 0.025)
    hi = next(v for v, c in zip(values, cdf, strict=True) if c >= 0.975 - 1e-12)
    return 100 * lo / len(counts), 100 * hi / len(counts)


def expected_summary() -> dict:
    """The summary's original fields plus the Wilson intervals (the averages' bootstrap is tested apart)."""
    out: dict = {}
    for policy, by_level in SUCCESSES.items():
        out[policy] = {}
        for level, by_suite in by_level.items():
            entry: dict = {
                s: {
                    "success_rate": 10.0 * n,
                    "n_episodes": 10,
                    "n_successes": n,
                    "ci95": wilson_by_hand(n, 10),
                }
                for s, n in by_suite.items()
            }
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
    summary = json.loads((built / "summary.json").read_text())
    averages_ci = {}
    for policy, by_level in summary.items():
        if policy in ("comparisons", "protocols"):
            continue
        for level, entry in by_level.items():
            averages_ci[(policy, level)] = entry.pop("average_ci95")
            for suite in SUITES:
                entry[suite]["ci95"] = pytest.approx(entry[suite]["ci95"], abs=1e-9)
    policies = {k: v for k, v in summary.items() if k not in ("comparisons", "protocols")}
    assert policies == expected_summary()
    # The stratified bootstrap of (8/10 + 9/10) / 2 against the exact quantiles of its resampling
    # distribution (Binomial(10, 0.8) / 10 + Binomial(10, 0.9) / 10) / 2, within one support step (5 points).
    lo, hi = averages_ci[("dsvla", "d1")]
    exact_lo, exact_hi = exact_average_quantiles([(8, 10), (9, 10)])
    assert abs(lo - exact_lo) <= 5 + 1e-9 and abs(hi - exact_hi) <= 5 + 1e-9
    rows = {(r["policy"], r["level"]): r for r in _csv(built / "success.csv")}
    assert len(rows) == 8
    assert float(rows[("dsvla", "d1")]["libero_goal"]) == 80.0
    assert float(rows[("dsvla", "d1")]["libero_goal_ci95_low"]) == pytest.approx(wilson_by_hand(8, 10)[0])
    assert float(rows[("dsvla", "d1")]["average"]) == 85.0
    assert float(rows[("dsvla", "d1")]["average_ci95_low"]) == pytest.approx(lo)
    assert float(rows[("dsvla_ungated", "d3")]["average"]) == 5.0
    assert list(rows[("dsvla", "none")])[:6] == [
        "policy", "level", "libero_object", "libero_object_ci95_low", "libero_object_ci95_high", "libero_object_n"
    ]  # fmt: skip
    md = (built / "success.md").read_text()
    w = wilson_by_hand(9, 10)
    assert f"| dsvla | none | 100.0 [72.2, 100.0] | 90.0 [{w[0]:.1f}, {w[1]:.1f}] | 95.00 [" in md
    assert "| dsvla_ungated | d2 | 30.0 [" in md


def test_average_interval_is_reproducible(bench, built, tmp_path):
    again = tmp_path / "again"
    report.build_report([bench], again)
    assert json.loads((again / "summary.json").read_text()) == json.loads(
        (built / "summary.json").read_text()
    )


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
    meta = {**cell_json("dsvla", "none", "libero_goal", [0]), **meta_changes}
    write_cell(folder, meta, eval_info_json("libero_goal", {0: [True, False]}))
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
    (folder / "eval_info.json").write_text(json.dumps(eval_info_json("libero_10", {0: [True]})))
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
        write_cell(
            tmp_path / sub,
            cell_json("dsvla", "none", "libero_goal", [0], shard=(0, 2)),
            eval_info_json("libero_goal", {0: [True]}),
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


# -- paired comparisons, protocol, folder hygiene ---------------------------------------------------


def _comparison(summary: dict, kind: str, a: tuple[str, str], b: tuple[str, str], suite: str) -> dict:
    (row,) = [
        r
        for r in summary["comparisons"]
        if r["kind"] == kind
        and (r["a"]["policy"], r["a"]["level"]) == a
        and (r["b"]["policy"], r["b"]["level"]) == b
        and r["suite"] == suite
    ]
    return row


def test_paired_comparisons_by_hand(built):
    summary = json.loads((built / "summary.json").read_text())
    # none / libero_goal: dsvla succeeds on episodes 0-8, dsvla_ungated on 0-6 (task 0 = episodes 0-4,
    # task 1 = 5-9): discordant pairs b = 2 (dsvla only), c = 0; exact McNemar p = 2 * C(2, 0) / 2^2.
    r = _comparison(summary, "policies", ("dsvla", "none"), ("dsvla_ungated", "none"), "libero_goal")
    assert r["paired"] and r["unpaired_reason"] is None and r["n_a"] == 10
    assert r["discordant"] == [2, 0] and r["mcnemar_p"] == pytest.approx(0.5)
    assert r["difference"] == pytest.approx(20.0)
    # A resample's difference is (resampled "dsvla only" pairs) / 10 ~ Binomial(10, 0.2) / 10, whose
    # 2.5% and 97.5% quantiles are 0 and 5 (cdf 0.107 at 0; 0.967 at 4, 0.994 at 5).
    assert r["difference_ci95"] == [0.0, 50.0]
    # 10 pairs: the test can detect a difference, but not a small one.
    assert 50.0 < r["mdd80"] < 100.0
    # dsvla clean (9/10) against d1 (8/10, sharded): one episode lost, none gained.
    c = _comparison(summary, "clean_vs_level", ("dsvla", "none"), ("dsvla", "d1"), "libero_goal")
    assert c["paired"] and c["discordant"] == [1, 0] and c["mcnemar_p"] == pytest.approx(1.0)
    assert c["difference"] == pytest.approx(10.0)
    assert c["retention"] == pytest.approx(100 * 8 / 9)
    assert c["retention_ci95"][0] <= c["retention"] <= c["retention_ci95"][1] <= 100.0
    avg = _comparison(summary, "clean_vs_level", ("dsvla", "none"), ("dsvla", "d1"), "average")
    assert avg["paired"] and avg["n_a"] == 20 and avg["discordant"] == [2, 0]
    assert avg["difference"] == pytest.approx(10.0)  # (95 - 85)
    # Every pair of policies per level (1 pair x 4 levels) and each policy's clean vs 3 levels,
    # each on 2 suites + the average.
    assert len(summary["comparisons"]) == (4 + 2 * 3) * 3
    rows = _csv(built / "comparisons.csv")
    assert len(rows) == len(summary["comparisons"])
    md = (built / "report.md").read_text()
    assert "## Paired comparisons" in md and "## How many episodes" in md and "MDD80" in md
    assert "| none | libero_goal | dsvla | dsvla_ungated | 10 | 90.0 | 70.0 | 20.0 [" in md


def test_report_states_the_applied_protocol(built, bench):
    summary = json.loads((built / "summary.json").read_text())
    d2 = summary["protocols"]["d2"]
    assert d2 == [
        {
            "protocol": PERTURBATION_PRESETS["d2"].to_dict(),
            "source": "cell",
            "policies": ["dsvla", "dsvla_ungated"],
            "differs_from_preset": {},
        }
    ]
    md = (built / "protocol.md").read_text()
    assert (
        "| d2 | dsvla, dsvla_ungated | 10-34 | 0.01 / 0.004 | [0.5, 0.0, 0.0] x 10 | close x 18 | 0 | cell | - |"
        in md
    )


def _override_bench(
    root: Path, std_b: float = 0.05, seed_b: int = 0, seed: int | None = 1000, batch_b: int = 1
) -> Path:
    """Two policies at d2 on one suite; policy b ran with --env.perturb_translation_std=std_b."""
    for policy, std in (("a", 0.05), ("b", std_b)):
        protocol = PERTURBATION_PRESETS["d2"].replace(
            translation_std=std, seed=seed_b if policy == "b" else 0
        )
        meta = {
            **cell_json("dsvla", "d2", "libero_goal", [0]),
            "policy": policy,
            "protocol": protocol.to_dict(),
        }
        if seed is None:
            del meta["seed"]
        if policy == "b":  # as the benchmark writes it: the run's settings hold the batch size
            del meta["batch_size"]
            meta["settings"] = {"batch_size": batch_b}
        write_cell(
            root / policy / "d2" / "libero_goal",
            meta,
            eval_info_json("libero_goal", {0: [True, False, True]}),
        )
    return root


def test_override_run_reports_its_std(tmp_path):
    out = tmp_path / "report"
    report.build_report([_override_bench(tmp_path / "bench")], out)
    summary = json.loads((out / "summary.json").read_text())
    (entry,) = summary["protocols"]["d2"]
    assert entry["protocol"]["translation_std"] == 0.05
    assert entry["differs_from_preset"] == {"translation_std": {"ran": 0.05, "preset": 0.01}}
    assert "| d2 | a, b | 10-34 | 0.05 / 0.004 |" in (out / "protocol.md").read_text()
    assert "translation_std 0.05 (preset 0.01)" in (out / "report.md").read_text()
    r = _comparison(summary, "policies", ("a", "d2"), ("b", "d2"), "libero_goal")
    assert r["paired"] and r["discordant"] == [0, 0] and r["mcnemar_p"] == 1.0
    assert r["mdd80"] is None  # 3 pairs: the exact test never reaches p <= 0.05


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"std_b": 0.01}, r"protocol differs \(translation_std: 0\.05 in a/d2, 0\.01 in b/d2\)"),
        ({"seed_b": 7}, r"perturbation_seed differs \(0 in a/d2, 7 in b/d2\)"),
        ({"seed": None}, r"reset_seed is not recorded for a/d2"),
        # Several envs per task: autoresets shift LIBERO's initial-state counter, so it is unknown.
        ({"batch_b": 2}, r"init_state is not recorded for b/d2"),
    ],
)
def test_unpaired_runs_are_reported_as_unpaired(tmp_path, changes, reason):
    out = tmp_path / "report"
    report.build_report([_override_bench(tmp_path / "bench", **changes)], out)
    summary = json.loads((out / "summary.json").read_text())
    for suite in ("libero_goal", "average"):
        r = _comparison(summary, "policies", ("a", "d2"), ("b", "d2"), suite)
        assert not r["paired"] and r["mcnemar_p"] is None and r["discordant"] is None and r["mdd80"] is None
        assert re.search(reason, r["unpaired_reason"]), r["unpaired_reason"]
        assert r["n_a"] == r["n_b"] == 3 and r["difference"] == 0.0
    assert "| no: episode" in (out / "comparisons.md").read_text()


def test_different_tasks_are_not_paired(tmp_path):
    for policy, tasks in (("a", {0: [True, True]}), ("b", {1: [True, False]})):
        meta = {**cell_json("dsvla", "none", "libero_goal", list(tasks)), "policy": policy}
        write_cell(tmp_path / policy / "none" / "libero_goal", meta, eval_info_json("libero_goal", tasks))
    summary = report.summary(load_cells([tmp_path]))
    r = _comparison(summary, "policies", ("a", "none"), ("b", "none"), "libero_goal")
    assert not r["paired"] and "different episodes: 2 only in a/none" in r["unpaired_reason"]


def test_protocol_from_records_then_preset_with_warning(tmp_path, caplog):
    folder = _one_cell(tmp_path, protocol=None)
    custom = PERTURBATION_PRESETS["d1"].replace(start=16, length=8, gripper_steps=8).to_dict()
    (folder / "episodes-x.jsonl").write_text(json.dumps({**EP_A, "protocol": custom}) + "\n")
    (cell,) = load_cells([tmp_path])
    assert (cell.protocol, cell.protocol_source, cell.window) == (custom, "records", (16, 24))
    (folder / "episodes-x.jsonl").unlink()
    with caplog.at_level(logging.WARNING):
        (cell,) = load_cells([tmp_path])
    assert cell.protocol_source == "preset" and cell.protocol == PERTURBATION_PRESETS["none"].to_dict()
    assert "carry no perturbation protocol" in caplog.text


def test_shards_with_different_protocols_are_refused(tmp_path):
    for k, std in enumerate((0.01, 0.05)):
        meta = cell_json("dsvla", "d2", "libero_goal", [k], shard=(k, 2))
        meta["protocol"] = PERTURBATION_PRESETS["d2"].replace(translation_std=std).to_dict()
        write_cell(tmp_path / f"s{k}", meta, eval_info_json("libero_goal", {k: [True]}))
    with pytest.raises(RecordsError, match="ran different perturbation protocols"):
        load_cells([tmp_path])


def test_suite_bars_one_suite_heights_and_intervals():
    from lerobot_dsvla.analysis.plots import Rate, suite_bars_figure

    def rate(k: int, n: int) -> Rate:
        lo, hi = wilson_by_hand(k, n)
        return Rate(100 * k / n, lo, hi)

    table = {"a": {"none": {"libero_object": rate(4, 5)}, "d1": {"libero_object": rate(0, 5)}},
             "b": {"none": {"libero_object": rate(5, 5)}}}  # fmt: skip
    ax = suite_bars_figure(table).axes[0]
    bars = [p for p in ax.patches if p.get_visible()]
    assert [round(p.get_height(), 9) for p in bars] == [80.0, 0.0, 100.0]  # a/none, a/d1, b/none
    assert all(p.get_width() > 0 for p in bars)
    assert ax.get_ylim()[0] == 0 and ax.get_ylim()[1] >= 100
    # Every bar is labelled, the 0% one included, and every bar has its Wilson error bar.
    assert sorted(t.get_text() for t in ax.texts) == ["0", "100", "80"]
    segments = [seg for coll in ax.collections for seg in coll.get_segments()]
    spans = sorted((round(s[0][1], 6), round(s[1][1], 6)) for s in segments)
    expected = sorted(
        (round(lo, 6), round(hi, 6))
        for lo, hi in (wilson_by_hand(4, 5), wilson_by_hand(0, 5), wilson_by_hand(5, 5))
    )
    assert spans == expected
    assert spans[0] == (0.0, pytest.approx(43.448246, abs=1e-6))  # 0/5: the interval still shows


def test_dynamics_plotted_against_recorded_steps_with_the_window():
    recs = [{"steps": [0, 8, 16, 24, 32], "firing_rate": [[0.1, 0.2]] * 5},
            {"steps": [0, 8, 16], "firing_rate": [[0.3, 0.4]] * 3}]  # fmt: skip
    fig = dynamics_figure(recs, (10, 35))
    (ax,) = fig.axes
    line = ax.lines[0]
    assert list(line.get_xdata()) == [0, 8, 16, 24, 32]
    assert list(line.get_ydata()) == pytest.approx([0.2, 0.2, 0.2, 0.1, 0.1])  # mean where both have data
    (span,) = ax.patches
    assert (span.get_x(), span.get_x() + span.get_width()) == (10, 35)
    with pytest.raises(RecordsError, match="5 steps but 4 firing_rate"):
        dynamics_figure([{"steps": [0, 8, 16, 24, 32], "firing_rate": [[0.1]] * 4}], (0, 0))


def test_report_dynamics_window_comes_from_the_cell(tmp_path):
    folder = _one_cell(tmp_path, level="d2", protocol=PERTURBATION_PRESETS["d2"].replace(start=16).to_dict())
    (folder / "dynamics-pid1.jsonl").write_text(
        json.dumps({"steps": [0, 8, 16, 24], "firing_rate": [[0.1]] * 4})
    )
    (cell,) = load_cells([tmp_path])
    assert cell.window == (16, 41)
    out = tmp_path / "report"
    report.build_report([tmp_path / "p"], out)
    assert (out / "dynamics_dsvla_d2_libero_goal.png").read_bytes().startswith(PNG)
    assert "steps 16-40" in (out / "report.md").read_text()


def test_cell_folder_without_cell_json_warns_or_fails_when_strict(tmp_path, caplog):
    _one_cell(tmp_path)
    orphan = tmp_path / "p" / "d1" / "libero_goal"
    orphan.mkdir(parents=True)
    (orphan / "eval.log").write_text("Traceback ...\n")
    with caplog.at_level(logging.WARNING):
        assert len(load_cells([tmp_path])) == 1
    assert f"{orphan} holds evaluation output (eval.log) but no cell.json" in caplog.text
    with pytest.raises(RecordsError, match="no cell.json"):
        load_cells([tmp_path], strict=True)
    with pytest.raises(SystemExit):
        report.main([str(tmp_path), "--output-dir", str(tmp_path / "out"), "--strict"])


def test_rerun_into_a_used_folder_removes_only_report_files(bench, tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text("old report")
    (out / "trajectory_gone_d9.png").write_bytes(PNG)
    (out / "dynamics_gone_d9_x.png").write_bytes(PNG)
    (out / "notes.txt").write_text("mine")
    report.build_report([bench], out)
    assert not (out / "trajectory_gone_d9.png").exists() and not (out / "dynamics_gone_d9_x.png").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "report.md").read_text() != "old report"
    # Without a report.md the folder is not known to be a report: patterned files stay.
    other = tmp_path / "other"
    other.mkdir()
    (other / "trajectory_keep.png").write_bytes(PNG)
    report.build_report([bench], other)
    assert (other / "trajectory_keep.png").exists()


def test_report_refuses_to_write_into_the_benchmark(bench):
    with pytest.raises(RecordsError, match="holds benchmark cells"):
        report.build_report([bench], bench)


def test_reserved_policy_name(tmp_path):
    meta = {**cell_json("dsvla", "none", "libero_goal", [0]), "policy": "comparisons"}
    write_cell(tmp_path / "c" / "none" / "libero_goal", meta, eval_info_json("libero_goal", {0: [True]}))
    with pytest.raises(RecordsError, match="'comparisons' is reserved"):
        report.build_report([tmp_path], tmp_path / "out")


def test_level_order_puts_variants_after_their_level():
    levels = ["d3", "d1_printed", "custom", "none", "d2", "d1"]
    assert sorted(levels, key=level_order) == ["none", "d1", "d1_printed", "d2", "d3", "custom"]


def forced_close_episode(open_at: int | None, success: bool = False, level: str = "d2", key: int = 0) -> dict:
    """A 100-step record under ``level`` whose policy commands close until ``open_at`` (None: never)."""
    gripper = [1.0 if open_at is None or t < open_at else -1.0 for t in range(100)]
    record = episode_record("libero_object", 0, key, [[0.0] * 7] * 100, 90 if success else None, [1.0] * 100,
                            [None] * 100)  # fmt: skip
    record |= {"level": level, "protocol": PERTURBATION_PRESETS[level].to_dict()}
    record["policy_actions"] = [[0.0] * 6 + [g] for g in gripper]
    return record


def test_gripper_release_counts_the_policys_own_open_command():
    from lerobot_dsvla.analysis.metrics import gripper_release, release_step

    end = PERTURBATION_PRESETS["d2"].start + PERTURBATION_PRESETS["d2"].gripper_steps  # 10 + 18
    assert end == 28
    assert release_step(forced_close_episode(end + 5)) == 5
    assert release_step(forced_close_episode(end)) == 0
    assert release_step(forced_close_episode(None)) is None
    assert release_step(forced_close_episode(end + 40)) is None  # beyond the 40-step look-ahead
    assert release_step(forced_close_episode(end + 40), within=41) == 40
    assert release_step(forced_close_episode(3, level="none")) is None  # nothing forced
    episodes = [
        forced_close_episode(end + 5),
        forced_close_episode(None),
        forced_close_episode(end, success=True),
        forced_close_episode(end + 40),
        forced_close_episode(3, level="none"),
    ]
    result = gripper_release(episodes)
    assert (result.n_episodes, result.n_released, result.n_successful) == (4, 2, 1)
    assert result.median_steps == pytest.approx(2.5)


def test_report_writes_the_gripper_release_table(tmp_path):
    end = 28
    opens = [end + 2, None, None, end + 4, None]
    episodes = [forced_close_episode(o, key=1000 + i) for i, o in enumerate(opens)]
    for level, eps in (("d2", episodes), ("none", None)):
        meta = cell_json("dsvla", level, "libero_object", [0])
        write_cell(tmp_path / "bench" / "dsvla" / level / "libero_object", meta,
                   eval_info_json("libero_object", {0: [False] * 5}), eps)  # fmt: skip
    out = tmp_path / "report"
    assert report.main([str(tmp_path / "bench"), "--output-dir", str(out)]) == 0
    rows = _csv(out / "gripper_release.csv")
    assert [(r["policy"], r["level"], r["n_episodes"], r["n_released"]) for r in rows] == [
        ("dsvla", "d2", "5", "2")
    ]
    assert float(rows[0]["median_steps_to_release"]) == pytest.approx(3.0)
    assert "| dsvla | d2 | 5 | 2 (40 %) | 3.0 | 0 |" in (out / "gripper_release.md").read_text()
    assert "## Gripper release after a forced close" in (out / "report.md").read_text()


def grasp_episode(
    close_from: int | None, level: str = "none", lift_by: float = 0.0, height: float = 0.2, n: int = 60
) -> dict:
    """A record whose policy commands close from ``close_from`` on (None: never), the end effector at
    ``height`` until then and rising by ``lift_by`` over the steps after it."""
    record = episode_record("libero_object", 0, 0, [[0.0] * 7] * n, None, [1.0] * n, [None] * n)
    record |= {"level": level, "protocol": PERTURBATION_PRESETS[level].to_dict()}
    closed = [close_from is not None and t >= close_from for t in range(n)]
    record["policy_actions"] = [[0.0] * 6 + [1.0 if c else -1.0] for c in closed]
    start = n if close_from is None else close_from
    record["eef_pos"] = [
        [0.0, 0.0, height + lift_by * max(0, t - start) / max(1, n - 1 - start)] for t in range(n)
    ]
    return record


def test_grasp_step_is_the_first_held_close_after_the_window():
    from lerobot_dsvla.analysis.metrics import grasp_step

    assert grasp_step(grasp_episode(30)) == 30
    assert grasp_step(grasp_episode(None)) is None
    assert grasp_step(grasp_episode(55)) is None  # only 5 closed steps before the end
    assert grasp_step(grasp_episode(50)) == 50  # exactly `hold` steps
    # A close that starts inside d2's window (10-35) counts only from the window's end on.
    assert PERTURBATION_PRESETS["d2"].end == 35
    assert grasp_step(grasp_episode(12, level="d2")) == 35
    # A short close (a flip-like blip) is no attempt; the next held close is.
    blip = grasp_episode(40)
    blip["policy_actions"][20:25] = [[0.0] * 6 + [1.0]] * 5
    assert grasp_step(blip) == 40
    assert grasp_step(blip, hold=5) == 20


def test_grasp_attempts_counts_heights_and_lifts():
    from lerobot_dsvla.analysis.metrics import grasp_attempts

    episodes = [
        grasp_episode(30, lift_by=0.1),
        grasp_episode(20, lift_by=0.02, height=0.05),
        grasp_episode(None),
    ]
    result = grasp_attempts(episodes)
    assert (result.n_episodes, result.n_attempts, result.n_lifted) == (3, 2, 1)
    assert result.median_step == pytest.approx(25.0)
    assert result.median_height == pytest.approx((0.2 + 0.05) / 2)
    assert grasp_attempts([]).median_height is None


def test_report_writes_the_grasp_table(tmp_path):
    episodes = [grasp_episode(30, lift_by=0.1), grasp_episode(None)]
    meta = cell_json("dsvla", "none", "libero_object", [0])
    write_cell(tmp_path / "bench" / "dsvla" / "none" / "libero_object", meta,
               eval_info_json("libero_object", {0: [False] * 2}), episodes)  # fmt: skip
    out = tmp_path / "report"
    assert report.main([str(tmp_path / "bench"), "--output-dir", str(out)]) == 0
    rows = _csv(out / "grasps.csv")
    assert [(r["policy"], r["level"], r["n_episodes"], r["n_attempts"], r["n_lifted"]) for r in rows] == [
        ("dsvla", "none", "2", "1", "1")
    ]
    assert float(rows[0]["median_height_m"]) == pytest.approx(0.2)
    assert "| dsvla | none | 2 | 1 | 30 | 0.200 | 1 |" in (out / "grasps.md").read_text()
    assert "## Grasp attempts" in (out / "report.md").read_text()
