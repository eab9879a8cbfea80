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


@pytest.mark.libero
def test_record_two_episodes(libero_assets: Path, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    summary = record_dataset(
        "libero_object",
        [0],
        root,
        episodes_per_task=2,
        image_size=IMAGE_SIZE,
        repo_id=REPO_ID,
        hard_reset=False,
        progress=False,
    )
    assert (summary.n_saved, summary.n_failed) == (2, 0)
    assert summary.root == root.resolve()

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
    argv = ["--suite", "libero_object", "--task-ids", "0", "--output-dir", str(root)]
    argv += ["--image-size", "32", "--max-steps", "3", "--soft-reset", "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "no expert episode succeeded" in err
    assert not root.exists()


def test_action_noise_perturbs_only_the_executed_translation() -> None:
    from tests.test_perturbation import RecordingEnv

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
