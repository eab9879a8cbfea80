"""The README's main command in a shrunken form: demos -> lerobot-train -> benchmark -> report."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from lerobot_dsvla.tools.quickstart import main

LEVELS = ["none", "d1", "d2", "d3"]


def short_recording(libero_assets: Path, **fields) -> dict:
    """``record_dataset`` arguments for a few 24-step, 32 px, noise-injected episodes of
    ``libero_object`` task 0 on soft resets, kept even if they fail; ``fields`` add or replace."""
    return {
        "suite": "libero_object",
        "task_ids": [0],
        "image_size": 32,
        "assets_dir": str(libero_assets),
        "max_steps": 24,
        "keep_failed": True,
        "hard_reset": False,
        "action_noise": 0.3,
        "progress": False,
        **fields,
    }


@pytest.mark.libero
def test_quickstart_runs_end_to_end_and_resumes(tmp_path, libero_assets, capsys):
    out = tmp_path / "quickstart"
    args = [
        "--output-dir", str(out), "--demos", "2", "--demo-perturb", "d1", "--train-steps", "4",
        "--batch-size", "4", "--eval-episodes", "1", "--episode-length", "48",
        "--assets-dir", str(libero_assets), "--eval-jobs", "2", "--demo-miss-share", "1",
    ]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    # With two jobs the expert's cells start beside lerobot-train (those left when it ends run after).
    assert "[train] the scripted expert's benchmark cells run beside it" in printed
    assert str(out / "report" / "report.md") in printed
    for stage in ("backbone", "data", "train", "benchmark", "report"):
        assert (out / stage / ".complete.json").is_file(), stage
    data_marker = json.loads((out / "data" / ".complete.json").read_text())
    assert data_marker["action_noise"] == 0.3 and data_marker["n_saved"] == 2
    # Both began with a missed approach; the marker says which expert recorded them.
    assert data_marker["n_missed"] == 2 and data_marker["miss_share"] == 1.0
    assert data_marker["expert_params"]["descent_cone"] == 9.0
    assert "2 demonstrations saved (2 of them after a missed approach)" in printed
    # One unperturbed and one d1 demonstration, merged by LeRobot's own tool into data/.
    assert [part["level"] for part in data_marker["parts"]] == ["none", "d1"]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = LeRobotDataset("local/dsvla_quickstart", root=out / "data").meta
    assert meta.total_episodes == 2 and meta.features["action"]["names"][:3] == [
        "target_x",
        "target_y",
        "target_z",
    ]
    checkpoint = out / "train" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["action_space"] == "eef_target"
    assert "dsvla_eef_target_to_delta" in (checkpoint / "policy_postprocessor.json").read_text()
    assert not list(out.glob("data.piece-*"))
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert set(summary) == {"dsvla_tiny", "scripted_expert", "comparisons", "protocols"}
    for policy in (summary["dsvla_tiny"], summary["scripted_expert"]):
        assert set(policy) == set(LEVELS)
        for level in LEVELS:
            cell = policy[level]["libero_object"]
            assert cell["n_episodes"] == 1 and 0.0 <= cell["success_rate"] <= 100.0
            assert policy[level]["average"] == cell["success_rate"]
    for figure in ("success_vs_difficulty.png", "suite_bars.png"):
        assert (out / "report" / figure).stat().st_size > 0
    assert list((out / "report").glob("dynamics_dsvla_tiny_*.png")), "no head-dynamics plot"
    times = json.loads((out / "stage_times.json").read_text())
    assert set(times) == {"backbone", "data", "train", "benchmark", "report"}

    # A second run finds every stage complete and redoes nothing.
    assert main(args) == 0
    assert printed.count("running") == 5
    assert capsys.readouterr().out.count("complete, skipped") == 5


def test_assets_default_to_a_sibling_shared_folder(tmp_path, monkeypatch):
    from lerobot_dsvla.envs.libero_setup import ASSETS_ENV_VAR, REQUIRED_ASSET_SUBDIRS
    from lerobot_dsvla.tools.quickstart import default_assets_dir

    repo = tmp_path / "repo"
    repo.mkdir()
    monkeypatch.chdir(repo)
    monkeypatch.delenv(ASSETS_ENV_VAR, raising=False)
    assert default_assets_dir() is None
    for name in REQUIRED_ASSET_SUBDIRS:
        (tmp_path / "shared" / "libero-assets" / name).mkdir(parents=True)
    assert default_assets_dir() == str((tmp_path / "shared" / "libero-assets").resolve())
    monkeypatch.setenv(ASSETS_ENV_VAR, "/somewhere/else")
    assert default_assets_dir() is None  # the env reads the variable itself


def test_noise_correlation_and_train_workers_reach_their_stages(tmp_path, monkeypatch):
    """--demo-noise-correlation reaches the recorder, --train-workers lerobot-train's --num_workers."""
    import lerobot_dsvla.tools.record as record
    from lerobot_dsvla.tools.quickstart import QuickstartConfig, train_arguments

    class RecorderCalledError(Exception):
        pass

    seen: dict = {}

    def fake_record(*args, **kwargs):
        seen.update(kwargs)
        raise RecorderCalledError

    monkeypatch.setattr(record, "record_dataset", fake_record)
    argv = ["--output-dir", str(tmp_path / "qs"), "--demo-noise", "0.2", "--demo-noise-correlation", "0.9"]
    argv += ["--eval-jobs", "1"]  # parts recorded in this process, where the fake recorder is
    with pytest.raises(RecorderCalledError):
        main(argv)
    assert seen["action_noise"] == 0.2 and seen["action_noise_correlation"] == 0.9
    # The defaults: end-effector targets, and an expert that aims 2 cm below its grasp and release
    # points, descends inside a cone of slope 9 around the grasp point's vertical, lowers inside a
    # funnel of slope 1.5 over the place point and opens within 2.5 cm of it; a quarter of the
    # demonstrations begin with a miss up to 3 cm past the can.
    assert seen["action_space"] == "eef_target"
    assert seen["expert_params"].release_lead == 0.02 and seen["expert_params"].grasp_lead == 0.02
    assert seen["expert_params"].descent_cone == 9.0
    assert seen["expert_params"].place_funnel == 1.5 and seen["expert_params"].release_radius == 0.025
    assert seen["miss_share"] == 0.25 and seen["miss_distance"] == 0.03
    with pytest.raises(RecorderCalledError):
        main(
            [*argv, "--action-space", "delta", "--demo-release-lead", "0", "--demo-grasp-lead", "0.01"]
            + ["--demo-descent-cone", "0", "--demo-place-funnel", "2", "--demo-release-radius", "0.03"]
            + ["--demo-miss-share", "0.5", "--demo-miss-distance", "0.02"]
        )
    assert seen["action_space"] == "delta"
    assert seen["expert_params"].release_lead == 0.0 and seen["expert_params"].grasp_lead == 0.01
    assert seen["expert_params"].descent_cone == 0.0
    assert seen["expert_params"].place_funnel == 2.0 and seen["expert_params"].release_radius == 0.03
    assert seen["miss_share"] == 0.5 and seen["miss_distance"] == 0.02
    config = QuickstartConfig(output_dir=tmp_path, train_workers=1)
    arguments = train_arguments(config, tmp_path / "backbone", tmp_path / "data", tmp_path / "train")
    assert "--num_workers=1" in arguments and "--num_workers=0" not in arguments
    targets = train_arguments(QuickstartConfig(output_dir=tmp_path), tmp_path, tmp_path, tmp_path / "t")
    assert "--num_workers=0" in targets
    assert (
        "--policy.action_space=eef_target" in targets and "--policy.temporal_ensemble_coeff=0.01" in targets
    )
    assert "--policy.n_action_steps=1" in targets and "--policy.n_action_steps=8" not in targets
    deltas = train_arguments(
        QuickstartConfig(output_dir=tmp_path, action_space="delta"), tmp_path, tmp_path, tmp_path / "t"
    )
    assert "--policy.action_space=delta" in deltas
    assert "--policy.n_action_steps=8" in deltas and not any("temporal_ensemble" in a for a in deltas)


def test_demo_parts_split_the_demos_over_disjoint_initial_states():
    from lerobot_dsvla.tools.quickstart import DemoPart, QuickstartConfig, demo_parts

    # The quickstart's default: a third of the demonstrations each under d1 and d2.
    assert QuickstartConfig(output_dir=Path(".")).demo_perturb == ["d1", "d2"]

    assert demo_parts(20, []) == [DemoPart("none", 0, 20)]
    parts = demo_parts(20, ["d1", "d2"])
    assert parts == [DemoPart("none", 0, 7), DemoPart("d1", 7, 7), DemoPart("d2", 14, 6)]
    # Consecutive and disjoint: each part starts where the previous one ended.
    assert all(a.first_state + a.count == b.first_state for a, b in itertools.pairwise(parts))
    assert sum(p.count for p in parts) == 20


@pytest.mark.parametrize(
    ("demos", "levels", "message"),
    [
        (20, ["d4"], "distinct comma-separated levels from d1"),
        (20, ["none"], "distinct comma-separated levels"),
        (20, ["d1", "d1"], "distinct comma-separated levels"),
        (2, ["d1", "d2"], "give at least 3"),
    ],
)
def test_demo_parts_reject_bad_levels_and_too_few_demos(demos, levels, message):
    from lerobot_dsvla.tools.quickstart import demo_parts

    with pytest.raises(ValueError, match=message):
        demo_parts(demos, levels)


def test_levels_in_background_stop_after_the_running_level_and_keep_the_error():
    import threading

    from lerobot_dsvla.tools.quickstart import LevelsInBackground

    started, release, ran = threading.Event(), threading.Event(), []

    def slow_level(level: str) -> None:
        ran.append(level)
        started.set()
        assert release.wait(10)

    background = LevelsInBackground(slow_level, ["none", "d1", "d2"]).start()
    assert started.wait(10)
    background.stop()  # while "none" runs: it finishes, nothing else starts
    release.set()
    background.join()
    assert ran == ["none"] and background.done == ["none"] and background.error is None

    def failing_level(level: str) -> None:
        if level == "d1":
            raise RuntimeError("cell d1 failed")

    background = LevelsInBackground(failing_level, ["none", "d1", "d2"]).start()
    background.join()
    assert background.done == ["none"] and str(background.error) == "cell d1 failed"


def test_demo_pieces_cut_every_part_in_two_whatever_the_workers():
    from lerobot_dsvla.tools.quickstart import PIECES_PER_PART, DemoPiece, demo_parts, demo_pieces

    parts = demo_parts(40, ["d1", "d2"])  # the default: 14, 13 and 13
    none, d1, d2 = parts
    assert PIECES_PER_PART == 2
    assert demo_pieces(parts) == [
        DemoPiece(none, 0, 7),
        DemoPiece(none, 7, 7),
        DemoPiece(d1, 0, 7),
        DemoPiece(d1, 7, 6),
        DemoPiece(d2, 0, 7),
        DemoPiece(d2, 7, 6),
    ]
    assert demo_pieces(parts, 1) == [DemoPiece(p, 0, p.count) for p in parts]
    # A part of fewer episodes than pieces gets one piece per episode; nothing is lost or repeated.
    small = demo_parts(4, ["d1"])
    assert [(p.part.level, p.offset, p.count) for p in demo_pieces(small, 3)] == [
        ("none", 0, 1),
        ("none", 1, 1),
        ("d1", 0, 1),
        ("d1", 1, 1),
    ]
    for pieces_per_part in (1, 2, 3, 5):
        for part in parts:
            of_part = [p for p in demo_pieces(parts, pieces_per_part) if p.part == part]
            counts = [p.count for p in of_part]
            assert [p.offset for p in of_part] == list(itertools.accumulate([0, *counts[:-1]]))
            assert sum(counts) == part.count and max(counts) - min(counts) <= 1


def test_demonstrations_may_not_reuse_held_out_initial_states(tmp_path, capsys):
    from lerobot_dsvla.tools.quickstart import QuickstartConfig, check_initial_states

    defaults = QuickstartConfig(output_dir=tmp_path)
    check_initial_states(defaults.demos, defaults.eval_episodes)  # the default uses all 50, no more
    assert defaults.demos + defaults.eval_episodes == 50
    with pytest.raises(ValueError, match="need 51 initial states, but a LIBERO task has 50"):
        check_initial_states(41, 10)

    # The command line refuses before any stage runs or any folder is made.
    out = tmp_path / "quickstart"
    assert main(["--output-dir", str(out), "--eval-episodes", "20"]) == 2
    assert "--demos 40 and --eval-episodes 20 need 60 initial states" in capsys.readouterr().err
    assert not out.exists()


def test_demo_perturb_records_one_part_per_level_and_merges_them(tmp_path, monkeypatch, capsys):
    """--demo-perturb reaches the recorder part by part (level, initial states, seeds), the parts are
    merged into data/, and a bad level stops the run before any stage."""
    import lerobot_dsvla.tools.record as record
    import lerobot_dsvla.tools.tiny_backbone as tiny_backbone
    from lerobot_dsvla.tools.record import RecordSummary

    calls: list[dict] = []
    merged: list = []

    class StopAfterMergeError(Exception):
        pass

    def fake_record(suite, task_ids, output_dir, **kwargs):
        calls.append({"dir": output_dir, **kwargs})
        Path(output_dir).mkdir(parents=True)
        return RecordSummary(
            n_saved=kwargs["episodes_per_task"], n_failed=0, root=output_dir, repo_id="r", wall_time_s=0.0
        )

    def fake_merge(target, others, repo_id):
        merged.append((target, list(others), repo_id))
        raise StopAfterMergeError

    monkeypatch.setattr(record, "record_dataset", fake_record)
    monkeypatch.setattr(record, "merge_datasets_into", fake_merge)
    monkeypatch.setattr(tiny_backbone, "write_tiny_backbone", lambda folder: None)
    out = tmp_path / "qs"
    argv = ["--output-dir", str(out), "--demos", "5", "--eval-episodes", "3", "--demo-perturb", "d2,d1"]
    argv += ["--eval-jobs", "1"]  # pieces recorded in this process, where the fake recorder is
    with pytest.raises(StopAfterMergeError):
        main(argv)
    # Parts none (2), d2 (2) and d1 (1), each in pieces of one episode here, from disjoint states.
    assert [(c["perturb"], c["start_init_state"], c["episodes_per_task"]) for c in calls] == [
        ("none", 3, 1),
        ("none", 4, 1),
        ("d2", 5, 1),
        ("d2", 6, 1),
        ("d1", 7, 1),
    ]
    # A piece keeps its part's seed and continues its episode count: episode i resets with 11_000 + i.
    assert [c["seed"] for c in calls] == [11_000, 11_000, 11_002, 11_002, 11_004]
    assert [c["first_episode"] for c in calls] == [0, 1, 0, 1, 0]
    assert all(c["action_noise"] == 0.3 for c in calls)
    # Each piece records into its own folder; the first becomes data/ and the others merge into it.
    assert [c["dir"] for c in calls] == [out / f"data.piece-{i}" for i in range(5)]
    target, others, _ = merged[0]
    assert target == out / "data" and others == [out / f"data.piece-{i}" for i in range(1, 5)]

    assert main(["--output-dir", str(tmp_path / "bad"), "--demo-perturb", "d9"]) == 2
    assert "--demo-perturb takes distinct" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main(["--output-dir", str(tmp_path / "bad"), "--demo-miss-share", "1.5"]) == 2
    assert "miss_share must be a probability in [0, 1], got 1.5" in capsys.readouterr().err
    assert main(["--output-dir", str(tmp_path / "bad"), "--demo-miss-distance", "0.2"]) == 2
    assert (
        "miss_distance must be in (0, 0.05] metres past the grasp point, got 0.2" in capsys.readouterr().err
    )
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
@pytest.mark.libero
def test_the_default_recipe_succeeds_clean(tmp_path, libero_assets):
    """The README's recipe at full size (40 demonstrations, 2000 steps, 10 held-out episodes), clean
    only and without the expert's row: the tiny DS-VLA must succeed in at least 6 of the 10 episodes,
    what the recipe reaches on every seed measured (the README states the range). About 22 min on
    2 CPU cores."""
    out = tmp_path / "quickstart"
    args = ["--output-dir", str(out), "--levels", "none", "--no-expert", "--assets-dir", str(libero_assets)]
    assert main(args) == 0
    cell = json.loads((out / "report" / "summary.json").read_text())["dsvla_tiny"]["none"]["libero_object"]
    assert cell["n_episodes"] == 10
    assert cell["success_rate"] >= 60.0, (
        f"the tiny DS-VLA succeeded in {cell['success_rate']:.0f} % of the default recipe's clean episodes"
    )


@pytest.mark.libero
def test_parts_recorded_at_once_equal_parts_recorded_in_turn(tmp_path, libero_assets):
    """Two worker processes record exactly the frames one process records, and keep the order."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.tools.quickstart import record_parts

    def requests(folder: Path) -> list[dict]:
        return [
            short_recording(
                libero_assets, output_dir=folder / "a", episodes_per_task=1, start_init_state=3, seed=5
            ),
            short_recording(
                libero_assets,
                output_dir=folder / "b",
                episodes_per_task=1,
                start_init_state=4,
                seed=6,
                perturb="d1",
            ),
        ]

    in_turn = record_parts(requests(tmp_path / "one"), jobs=1, torch_threads=1)
    at_once = record_parts(requests(tmp_path / "two"), jobs=2, torch_threads=1)
    assert [s.root for s in at_once] == [tmp_path / "two" / "a", tmp_path / "two" / "b"]
    for first, second in zip(in_turn, at_once, strict=True):
        assert first.n_saved == second.n_saved == 1
        one = LeRobotDataset("local/dsvla_libero_expert", root=first.root)
        two = LeRobotDataset("local/dsvla_libero_expert", root=second.root)
        assert len(one) == len(two) == 24
        for key in ("action", "observation.state", "observation.images.image"):
            np.testing.assert_array_equal(
                np.stack([one[i][key].numpy() for i in range(len(one))]),
                np.stack([two[i][key].numpy() for i in range(len(two))]),
            )


@pytest.mark.libero
def test_a_part_recorded_in_pieces_equals_the_part_recorded_whole(tmp_path, libero_assets):
    """Pieces that continue the whole part's episode count (``first_episode``) from their own initial
    states reset with its seeds: with episodes short enough to leave the scene as it was, they record
    its frames exactly. (After a whole pick-and-place a soft reset leaves the next first frame up to
    0.2 mm off a fresh env's, which is why the quickstart's cut is fixed.)"""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.tools.quickstart import record_parts

    common = short_recording(libero_assets, perturb="d1", seed=11)
    whole = {**common, "output_dir": tmp_path / "whole", "episodes_per_task": 3, "start_init_state": 5}
    pieces = [
        {**common, "output_dir": tmp_path / "p0", "episodes_per_task": 2, "start_init_state": 5},
        {**common, "output_dir": tmp_path / "p1", "episodes_per_task": 1, "start_init_state": 7,
         "first_episode": 2},
    ]  # fmt: skip
    (whole_summary,) = record_parts([whole], jobs=1, torch_threads=1)
    piece_summaries = record_parts(pieces, jobs=1, torch_threads=1)

    def frames(root: Path, key: str) -> np.ndarray:
        dataset = LeRobotDataset("local/dsvla_libero_expert", root=root)
        return np.stack([dataset[i][key].numpy() for i in range(len(dataset))])

    assert whole_summary.n_saved == 3 and [s.n_saved for s in piece_summaries] == [2, 1]
    for key in ("action", "observation.state", "observation.images.image"):
        in_pieces = np.concatenate([frames(s.root, key) for s in piece_summaries])
        np.testing.assert_array_equal(frames(whole_summary.root, key), in_pieces)
    # The third episode differs from the second (the seeds do move on), so the test can fail.
    states = frames(whole_summary.root, "observation.state")
    assert not np.array_equal(states[24:48], states[48:72])
