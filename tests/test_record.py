"""lerobot-dsvla-record: expert episodes into a LeRobotDataset v3 with the LIBERO datasets' features."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_dsvla.tools.record import (
    ACTION_NAMES,
    FPS,
    STATE_NAMES,
    build_parser,
    dataset_features,
    main,
    perturb_executed_actions,
    record_dataset,
)

IMAGE_SIZE = 64
REPO_ID = "local/test_expert"
BASE_ARGS = ["--suite", "libero_object", "--task-ids", "0", "--no-progress"]


def old_dataset(root: Path) -> dict[str, bytes]:
    """A folder with a LeRobot dataset's marker and some data; returns its files' contents."""
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text('{"codebase_version": "v3.0"}')
    (root / "data").mkdir()
    (root / "data" / "file-000.parquet").write_bytes(b"old episodes")
    return contents(root)


def contents(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def siblings(root: Path) -> list[str]:
    """Hidden staging or replaced folders left beside ``root``."""
    return sorted(p.name for p in root.parent.iterdir() if p.name.startswith(f".{root.name}."))


def test_features_and_parser() -> None:
    features = dataset_features(128)
    assert set(features) == {
        "observation.images.image",
        "observation.images.image2",
        "observation.state",
        "action",
    }
    assert features["observation.images.image"]["shape"] == (128, 128, 3)
    assert features["observation.state"]["names"] == STATE_NAMES and len(STATE_NAMES) == 8
    assert features["action"]["names"] == ACTION_NAMES and len(ACTION_NAMES) == 7
    assert dataset_features(64, use_videos=True)["observation.images.image2"]["dtype"] == "video"
    args = build_parser().parse_args(
        ["--suite", "libero_object", "--task-ids", "0", "1", "--output-dir", "x"]
    )
    assert args.task_ids == [0, 1] and args.image_size == 128 and args.perturb == "none"
    assert (
        build_parser().parse_args([*BASE_ARGS, "--output-dir", "x", "--perturb", "d1_printed"]).perturb
        == "d1_printed"
    )


def test_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "ds"
    root.mkdir()
    (root / "keep.txt").write_text("data")
    with pytest.raises(FileExistsError, match="--overwrite"):
        record_dataset("libero_object", [0], root)
    code = main(["--suite", "libero_object", "--task-ids", "0", "--output-dir", str(root), "--no-progress"])
    assert code == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (root / "keep.txt").read_text() == "data"


def test_overwrite_never_deletes_a_folder_that_is_not_a_dataset(tmp_path, capsys) -> None:
    root = tmp_path / "notes"
    root.mkdir()
    (root / "keep.txt").write_text("data")
    assert main([*BASE_ARGS, "--output-dir", str(root), "--overwrite"]) == 2
    assert "is not a LeRobot dataset (it has no meta/info.json)" in capsys.readouterr().err
    assert contents(root) == {"keep.txt": b"data"}


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--max-steps", "0"], "max_steps must be >= 1"),
        (["--episodes-per-task", "0"], "episodes_per_task must be >= 1"),
        (["--action-noise", "-1"], "action_noise must be a finite std"),
        (["--image-size", "4"], "image_size must be >= 8"),
    ],
)
def test_overwrite_validates_before_touching_the_old_dataset(tmp_path, capsys, extra, message) -> None:
    root = tmp_path / "ds"
    before = old_dataset(root)
    assert main([*BASE_ARGS, "--output-dir", str(root), "--overwrite", *extra]) == 2
    assert message in capsys.readouterr().err
    assert contents(root) == before and siblings(root) == []


@pytest.mark.libero
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--suite", "libero_nope", "--task-ids", "0"], "Unknown LIBERO suite 'libero_nope'"),
        (["--suite", "libero_object", "--task-ids", "12"], "task_id 12 out of range [0, 9]"),
    ],
)
def test_unknown_suite_or_task_leaves_the_old_dataset(libero_assets, tmp_path, capsys, argv, message) -> None:
    root = tmp_path / "ds"
    before = old_dataset(root)
    assert main([*argv, "--output-dir", str(root), "--overwrite", "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert contents(root) == before and siblings(root) == []


@pytest.mark.libero
def test_record_two_episodes(libero_assets: Path, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    old_dataset(root)  # replaced at the end (overwrite=True)
    summary = record_dataset(
        "libero_object",
        [0],
        root,
        episodes_per_task=2,
        image_size=IMAGE_SIZE,
        repo_id=REPO_ID,
        hard_reset=False,
        progress=False,
        overwrite=True,
    )
    assert (summary.n_saved, summary.n_failed) == (2, 0)
    assert summary.root == root.resolve()
    assert not (root / "data" / "file-000.parquet").exists() and siblings(root) == []

    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.fps == FPS == 20
    assert ds.num_episodes == 2
    assert ds.num_frames == sum(summary.episode_lengths)
    assert ds.meta.robot_type == "panda"
    feats = ds.features
    for key in ("observation.images.image", "observation.images.image2"):
        assert feats[key]["dtype"] == "image"
        assert tuple(feats[key]["shape"]) == (IMAGE_SIZE, IMAGE_SIZE, 3)
    assert feats["observation.state"]["dtype"] == "float32" and tuple(
        feats["observation.state"]["shape"]
    ) == (8,)
    assert feats["action"]["dtype"] == "float32" and tuple(feats["action"]["shape"]) == (7,)

    item = ds[0]
    assert item["task"] == "pick up the alphabet soup and place it in the basket"
    assert item["observation.images.image"].shape == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert item["observation.images.image"].dtype == torch.float32
    assert item["observation.state"].shape == (8,) and item["observation.state"].dtype == torch.float32
    actions = torch.stack([ds.hf_dataset[i]["action"] for i in range(len(ds.hf_dataset))]).numpy()
    assert actions.shape == (ds.num_frames, 7) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    assert actions[0, 6] == -1.0 and actions[:, 6].max() == 1.0  # gripper opens, then closes on the object


@pytest.mark.libero
def test_all_failed_writes_nothing(
    libero_assets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "ds"
    argv = [*BASE_ARGS, "--image-size", "32", "--max-steps", "3", "--soft-reset"]
    assert main([*argv, "--output-dir", str(root)]) == 1
    err = capsys.readouterr().err
    assert "no expert episode succeeded" in err
    assert not root.exists() and siblings(root) == []
    before = old_dataset(root)  # with --overwrite, a run that saves nothing keeps the old dataset
    assert main([*argv, "--output-dir", str(root), "--overwrite"]) == 1
    assert contents(root) == before and siblings(root) == []


@pytest.mark.libero
def test_eef_target_labels_are_the_goals_of_the_same_episodes_deltas(
    libero_assets: Path, tmp_path: Path
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    recorded = {}
    for space in ("delta", "eef_target"):
        root = tmp_path / space
        # keep_failed: 20 steps do not finish the task, and the two recordings must be the same episode.
        record_dataset(
            "libero_object", [0], root, image_size=32, max_steps=20, hard_reset=False, progress=False,
            action_noise=0.3, keep_failed=True, action_space=space, repo_id=REPO_ID,
        )  # fmt: skip
        ds = LeRobotDataset(REPO_ID, root=root)
        frames = [ds.hf_dataset[i] for i in range(len(ds.hf_dataset))]
        recorded[space] = (
            torch.stack([f["observation.state"] for f in frames]).numpy(),
            torch.stack([f["action"] for f in frames]).numpy(),
            ds.features["action"]["names"],
        )
    (state, delta, delta_names), (target_state, target, target_names) = (
        recorded["delta"],
        recorded["eef_target"],
    )
    assert delta_names == ACTION_NAMES and target_names[:3] == ["target_x", "target_y", "target_z"]
    np.testing.assert_array_equal(target_state, state)  # the same episode, frame for frame
    np.testing.assert_allclose(target[:, :3], state[:, :3] + 0.05 * delta[:, :3], atol=1e-6)
    np.testing.assert_array_equal(target[:, 3:], delta[:, 3:])
    args = build_parser().parse_args([*BASE_ARGS, "--output-dir", "x", "--action-space", "eef_target"])
    assert args.action_space == "eef_target"


@pytest.mark.libero
def test_a_missed_approach_is_executed_while_the_expert_labels(libero_assets: Path, tmp_path: Path) -> None:
    """With miss_share=1 the first approach lands on the can's top past it and the labels there are the
    expert's way up; without it the same episode descends in line and the labels never say so."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.experts import ExpertParams

    recorded, summaries = {}, {}
    for share in (0.0, 1.0):
        root = tmp_path / f"share{share}"
        summaries[share] = record_dataset(
            "libero_object", [0], root, image_size=32, max_steps=45, hard_reset=False, progress=False,
            keep_failed=True, action_space="eef_target", repo_id=REPO_ID,
            expert_params=ExpertParams(grasp_lead=0.02, descent_cone=9.0), miss_share=share,
        )  # fmt: skip
        data = LeRobotDataset(REPO_ID, root=root).hf_dataset
        recorded[share] = tuple(
            np.stack([np.asarray(row[key]) for row in data]) for key in ("observation.state", "action")
        )
    assert (summaries[0.0].n_missed, summaries[1.0].n_missed) == (0, 1)
    (state, label), (missed_state, missed_label) = recorded[0.0], recorded[1.0]
    np.testing.assert_array_equal(missed_state[0], state[0])  # the same episode's first frame
    np.testing.assert_allclose(missed_label[0], label[0], atol=1e-6)  # labelled by the same expert
    assert np.abs(missed_state[:, :3] - state[:, :3]).max() > 0.01  # but a different path executed

    def up_from_the_can_top(states: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Frames at the can's top height (7-9 cm) whose label aims over 1 cm higher."""
        z = states[:, 2]
        return (z > 0.07) & (z < 0.09) & (labels[:, 2] > z + 0.01)

    assert up_from_the_can_top(missed_state, missed_label).any()
    assert not up_from_the_can_top(state, label).any()
    args = build_parser().parse_args([*BASE_ARGS, "--output-dir", "x", "--miss-share", "0.25"])
    assert (args.miss_share, args.miss_distance) == (0.25, 0.03)


def test_action_noise_perturbs_only_the_executed_translation() -> None:
    from tests.helpers import RecordingEnv

    horizon = 4000
    inner = RecordingEnv(max_episode_steps=horizon)
    env = perturb_executed_actions(inner, "none", 0.3, horizon, seed=5)
    env.reset(seed=1)
    command = np.array([0.2, -0.4, 0.1, 0.01, 0.0, -0.02, -1.0], dtype=np.float32)
    for _ in range(horizon):
        env.step(command.copy())
    executed = np.stack(inner.actions)
    deviation = executed[:, :3] - command[:3]
    # Clipping to [-1, 1] barely touches these commands at std 0.3.
    assert np.allclose(deviation.std(axis=0), 0.3, atol=0.02)
    assert np.allclose(deviation.mean(axis=0), 0.0, atol=0.03)
    assert np.array_equal(executed[:, 3:], np.broadcast_to(command[3:], (horizon, 4)))
    assert perturb_executed_actions(inner, "none", 0.0, horizon, seed=5) is inner


def test_action_noise_must_be_a_non_negative_std(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="action_noise must be a finite std >= 0"):
        record_dataset("libero_object", [0], tmp_path / "ds", action_noise=-0.1)
    argv = ["--suite", "libero_object", "--task-ids", "0", "--output-dir", str(tmp_path / "ds")]
    assert main([*argv, "--action-noise", "nan", "--no-progress"]) == 2
    assert "action_noise" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_correlated_noise_keeps_its_std_and_has_the_asked_correlation() -> None:
    from tests.helpers import RecordingEnv

    horizon = 20000
    inner = RecordingEnv(max_episode_steps=horizon)
    env = perturb_executed_actions(inner, "none", 0.2, horizon, seed=5, correlation=0.9)
    env.reset(seed=1)
    command = np.array([0.1, -0.2, 0.0, 0.01, 0.0, -0.02, 1.0], dtype=np.float32)
    for _ in range(horizon):
        env.step(command.copy())
    executed = np.stack(inner.actions)
    noise = executed[:, :3] - command[:3]
    assert np.allclose(noise.std(axis=0), 0.2, atol=0.02)
    lag1 = [np.corrcoef(noise[:-1, d], noise[1:, d])[0, 1] for d in range(3)]
    lag5 = [np.corrcoef(noise[:-5, d], noise[5:, d])[0, 1] for d in range(3)]
    assert np.allclose(lag1, 0.9, atol=0.02)
    assert np.allclose(lag5, 0.9**5, atol=0.05)  # AR(1): correlation rho**k at lag k
    assert np.array_equal(executed[:, 3:], np.broadcast_to(command[3:], (horizon, 4)))


def test_correlated_noise_is_reproducible_per_reset_seed_and_clipped() -> None:
    from lerobot_dsvla.envs.action_noise import CorrelatedTranslationNoise
    from tests.helpers import RecordingEnv

    def executed(reset_seed: int, base_seed: int = 3) -> np.ndarray:
        inner = RecordingEnv(max_episode_steps=50)
        env = CorrelatedTranslationNoise(inner, std=0.5, rho=0.8, seed=base_seed)
        env.reset(seed=reset_seed)
        for _ in range(50):
            env.step(np.array([0.9, -0.9, 0.0, 0, 0, 0, -1.0], dtype=np.float32))
        return np.stack(inner.actions)

    first = executed(7)
    assert np.array_equal(first, executed(7))
    assert not np.array_equal(first, executed(8))
    assert not np.array_equal(first, executed(7, base_seed=4))
    assert first[:, :3].max() <= 1.0 and first[:, :3].min() >= -1.0
    assert (first[:, 0] == 1.0).any() and (first[:, 1] == -1.0).any()  # 0.9 + noise does get clipped


@pytest.mark.parametrize(
    ("std", "rho", "message"),
    [
        (0.0, 0.5, "std must be a positive"),
        (0.3, 1.0, r"rho must be in \[0, 1\)"),
        (0.3, -0.1, "rho must be"),
    ],
)
def test_correlated_noise_rejects_bad_settings(std: float, rho: float, message: str) -> None:
    from lerobot_dsvla.envs.action_noise import CorrelatedTranslationNoise
    from tests.helpers import RecordingEnv

    with pytest.raises(ValueError, match=message):
        CorrelatedTranslationNoise(RecordingEnv(), std=std, rho=rho)
    with pytest.raises(ValueError, match="7-d Box action space"):
        CorrelatedTranslationNoise(RecordingEnv(action_dim=6), std=0.3, rho=0.5)


def test_noise_correlation_must_be_below_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "--suite",
        "libero_object",
        "--task-ids",
        "0",
        "--output-dir",
        str(tmp_path / "ds"),
        "--no-progress",
    ]
    assert main([*argv, "--action-noise", "0.3", "--action-noise-correlation", "1"]) == 2
    assert "action_noise_correlation must be in [0, 1)" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
    assert main([*argv, "--expert-release-lead", "0.2"]) == 2
    assert "the expert's release_lead must be in [0, 0.05] metres, got 0.2" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
    assert main([*argv, "--expert-descent-cone", "-2"]) == 2
    assert "the expert's descent_cone must be a finite slope >= 0" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
    assert main([*argv, "--expert-place-funnel", "-1"]) == 2
    assert "the expert's place_funnel must be a finite slope >= 0" in capsys.readouterr().err
    assert main([*argv, "--expert-release-radius", "0.1"]) == 2
    assert "the expert's release_radius must be in [0, 0.05] metres" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
    assert main([*argv, "--miss-share", "2"]) == 2
    assert "miss_share must be a probability in [0, 1], got 2.0" in capsys.readouterr().err
    assert main([*argv, "--miss-share", "0.3", "--miss-distance", "0.1"]) == 2
    assert (
        "miss_distance must be in (0, 0.05] metres past the grasp point, got 0.1" in capsys.readouterr().err
    )
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"expert_share": 1.5, "policy_path": "x"}, "expert_share must be a probability in [0, 1]"),
        ({"expert_share": 0.5}, "apply only when a policy drives: pass policy_path"),
        ({"policy_overrides": {"n_action_steps": 1}}, "apply only when a policy drives"),
        ({"first_episode": -1}, "first_episode must be >= 0, got -1"),
        ({"miss_share": -0.1}, "miss_share must be a probability in [0, 1], got -0.1"),
        ({"miss_share": 0.5, "miss_distance": 0.0}, "0.05] metres past the grasp point, got"),
        ({"miss_share": 0.5, "miss_distance": 0.08}, "0.05] metres past the grasp point, got"),
        ({"miss_share": 0.5, "policy_path": "x"}, "miss_share applies only when the expert drives"),
    ],
)
def test_bad_options_are_refused_before_recording(tmp_path: Path, kwargs, message) -> None:
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        record_dataset("libero_object", [0], tmp_path / "ds", **kwargs)
    assert not (tmp_path / "ds").exists()


def test_policy_must_be_a_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "not_a_checkpoint").mkdir()
    argv = [*BASE_ARGS, "--output-dir", str(tmp_path / "ds"), "--policy", str(tmp_path / "not_a_checkpoint")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "is not a policy checkpoint (no config.json)" in err and "pretrained_model" in err
    assert not (tmp_path / "ds").exists()
    assert main([*argv[:-2], "--policy-override", "n_action_steps"]) == 2
    assert "--policy-override: 'n_action_steps' is not KEY=VALUE" in capsys.readouterr().err


def with_batch_axis(tree):
    """A one-env vector env's observation: a leading axis on every array of the nested dict."""
    return (
        {k: with_batch_axis(v) for k, v in tree.items()} if isinstance(tree, dict) else np.asarray(tree)[None]
    )


def independent_policy_rollout(steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States the committed tiny checkpoint visits when it drives ``libero_object`` task 0 from
    initial state 0, and the scripted expert's command at each: LeRobot's eval steps, written out."""
    from lerobot.envs.libero import _get_suite
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig
    from lerobot_dsvla.experts import ScriptedExpert, raw_observation
    from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
    from tests.artifacts.make_dsvla_tiny import ARTIFACT

    cfg = LiberoPerturbedEnvConfig(
        task="libero_object", observation_height=IMAGE_SIZE, observation_width=IMAGE_SIZE, hard_reset=False
    )
    env_pre, _ = cfg.get_env_processors()
    policy = DSVLAPolicy.from_pretrained(ARTIFACT).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ARTIFACT))
    (make_env,) = cfg.base_env_fns(_get_suite("libero_object"), "libero_object", 0, n_envs=1)
    env = make_env()
    env.init_state_id = 0
    obs, _ = env.reset(seed=seed)
    policy.reset()
    expert = ScriptedExpert.from_env(env)
    states, labels = [], []
    try:
        for _ in range(steps):
            labels.append(expert.act(raw_observation(env)))
            batch = preprocess_observation(with_batch_axis(obs))
            batch["task"] = [env.task_description]
            batch = env_pre(batch)
            states.append(batch["observation.state"][0].numpy())
            with torch.inference_mode():
                action = post(policy.select_action(pre(batch)))
            obs, *_ = env.step(action[0].numpy())
    finally:
        env.close()
    return np.stack(states), np.stack(labels)


@pytest.mark.libero
def test_policy_drives_while_the_expert_labels(libero_assets: Path, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tests.artifacts.make_dsvla_tiny import ARTIFACT

    steps, common = 6, {"episodes_per_task": 1, "image_size": IMAGE_SIZE, "max_steps": 6}
    common |= {"repo_id": REPO_ID, "hard_reset": False, "progress": False, "seed": 0}

    def recorded(root: Path) -> tuple[np.ndarray, np.ndarray]:
        data = LeRobotDataset(REPO_ID, root=root).hf_dataset
        return tuple(
            np.stack([np.asarray(row[key]) for row in data]) for key in ("observation.state", "action")
        )

    summary = record_dataset("libero_object", [0], tmp_path / "policy", policy_path=ARTIFACT, **common)
    # Six steps cannot finish the task: the episode failed and is kept, as policy-driven ones are.
    assert (summary.n_saved, summary.n_failed, summary.kept_failed) == (1, 1, True)
    assert summary.episode_lengths == [steps]
    states, labels = recorded(tmp_path / "policy")
    expected_states, expected_labels = independent_policy_rollout(steps, seed=0)
    np.testing.assert_allclose(states, expected_states, atol=1e-5)  # the policy moved the arm
    np.testing.assert_allclose(labels, expected_labels, atol=1e-6)  # the expert labelled each state

    # With expert_share=1 the policy is asked but never executed: the expert's own episode.
    record_dataset(
        "libero_object", [0], tmp_path / "share1", policy_path=ARTIFACT, expert_share=1.0, **common
    )
    record_dataset("libero_object", [0], tmp_path / "expert", keep_failed=True, **common)
    share1, expert = recorded(tmp_path / "share1"), recorded(tmp_path / "expert")
    np.testing.assert_array_equal(share1[0], expert[0])
    np.testing.assert_array_equal(share1[1], expert[1])
    assert not np.allclose(states[-1], expert[0][-1], atol=1e-4)  # and the policy's path differs


def test_merge_datasets_into_appends_episodes_in_order_and_removes_the_parts(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.tools.record import merge_datasets_into
    from tests.helpers import write_libero_like_dataset

    repo = "local/parts"
    first = write_libero_like_dataset(tmp_path / "data", repo_id=repo, n_episodes=2, length=6)
    second = write_libero_like_dataset(tmp_path / "data.part-d1", repo_id=repo, n_episodes=1, length=9)
    expected = [LeRobotDataset(repo, root=p).hf_dataset["action"] for p in (first, second)]
    merge_datasets_into(first, [second], repo_id=repo)

    merged = LeRobotDataset(repo, root=first)
    assert merged.meta.total_episodes == 3 and merged.num_frames == 2 * 6 + 9
    assert not second.exists() and not (tmp_path / "data-merged").exists()
    # The first dataset's frames come first, then the appended one's, unchanged.
    actions = np.stack([np.asarray(a) for a in merged.hf_dataset["action"]])
    want = np.concatenate([np.stack([np.asarray(a) for a in e]) for e in expected])
    np.testing.assert_array_equal(actions, want)
    assert list(merged.hf_dataset["episode_index"][-9:]) == [2] * 9
