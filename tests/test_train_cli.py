"""``lerobot-train --policy.type=dsvla`` end to end on a local LIBERO-shaped dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from lerobot_dsvla.tools.quickstart import TINY_CPU_POLICY
from tests.helpers import lerobot_train, train_tiny, write_libero_like_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_libero_like_dataset(tmp_path_factory.mktemp("data") / "libero_like", n_episodes=2, length=20)


def test_tiny_cpu_preset_is_one_file_shipped_with_the_package():
    from lerobot_dsvla.presets import load_preset

    checkout = REPO / "configs/policy/dsvla_tiny_cpu.json"
    assert checkout.resolve() == (REPO / "src/lerobot_dsvla/presets/dsvla_tiny_cpu.json").resolve()
    assert load_preset() == json.loads(checkout.read_text())
    assert "vlm_model_name" not in TINY_CPU_POLICY and TINY_CPU_POLICY["type"] == "dsvla"
    with pytest.raises(FileNotFoundError, match="available:.*dsvla_tiny_cpu.json"):
        load_preset("nope.json")


def test_train_writes_a_checkpoint_that_loads(dataset, backbone, tmp_path):
    out = tmp_path / "train"
    result = train_tiny(backbone, dataset, "local/libero_like", out)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    log = result.stdout + result.stderr
    assert "l1_round0" in log and "l1_round1" in log  # the policy's loss terms reach LeRobot's logs
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
                 "train_config.json", "vlm/config.json"):  # fmt: skip
        assert (checkpoint / name).is_file(), name
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "dsvla" and config["head_hidden_size"] == 32
    policy = DSVLAPolicy.from_pretrained(checkpoint)
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    obs = {
        "observation.images.image": torch.rand(3, 64, 64),
        "observation.images.image2": torch.rand(3, 64, 64),
        "observation.state": torch.zeros(8),
        "task": "put the black bowl on the plate",
    }
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 7) and action[0, 6].abs().item() == 1.0


def test_train_rejects_a_dataset_without_the_state(tmp_path, backbone):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "no_state"
    ds = LeRobotDataset.create(
        repo_id="local/no_state", fps=20, root=root, use_videos=False,
        features={
            "observation.images.image": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channel"]},
            "action": {"dtype": "float32", "shape": (7,), "names": None},
        },
    )  # fmt: skip
    for _ in range(10):
        ds.add_frame({"observation.images.image": torch.zeros(32, 32, 3, dtype=torch.uint8).numpy(),
                      "action": torch.zeros(7).numpy(), "task": "t"})  # fmt: skip
    ds.save_episode()
    ds.finalize()
    result = lerobot_train([
        "--policy.type=dsvla", f"--policy.vlm_model_name={backbone}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--dataset.repo_id=local/no_state", f"--dataset.root={root}",
        "--steps=1", "--batch_size=2", f"--output_dir={tmp_path / 'out'}", "--wandb.enable=false",
    ])  # fmt: skip
    assert result.returncode != 0
    assert "needs the robot state 'observation.state'" in result.stdout + result.stderr
