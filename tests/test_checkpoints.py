"""Checkpoint format: the committed tiny checkpoint still loads and acts as recorded; Hub pushes
carry everything a load needs."""

from __future__ import annotations

import fnmatch
import json
import shutil
from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from tests.artifacts.make_dsvla_tiny import ARTIFACT, rollout

HUB_ALLOW = ["*.safetensors", "*.json", "*.yaml", "*.md"]  # PreTrainedPolicy.push_model_to_hub's patterns


def load(path: Path):
    policy = DSVLAPolicy.from_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def test_committed_checkpoint_reproduces_its_recorded_actions():
    expected = json.loads((ARTIFACT / "expected_actions.json").read_text())["actions"]
    # The VLM id in config.json points nowhere: the backbone must come from the bundled vlm/.
    assert not Path(json.loads((ARTIFACT / "config.json").read_text())["vlm_model_name"]).exists()
    actions = rollout(*load(ARTIFACT))
    torch.testing.assert_close(torch.tensor(actions), torch.tensor(expected), rtol=1e-4, atol=1e-5)
    # Post-processing snapped the gripper to LIBERO's -1 / +1.
    assert all(a[6] in (-1.0, 1.0) for a in actions)


def test_hub_upload_patterns_keep_a_loadable_checkpoint(tmp_path):
    # Only what LeRobot's push uploads reaches the Hub: copy exactly that and load it.
    hub = tmp_path / "hub_copy"
    for file in ARTIFACT.rglob("*"):
        if file.is_file() and any(fnmatch.fnmatch(file.name, p) for p in HUB_ALLOW):
            target = hub / file.relative_to(ARTIFACT)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(file, target)
    assert not any(f.suffix == ".jinja" for f in (hub / "vlm").iterdir())
    expected = json.loads((ARTIFACT / "expected_actions.json").read_text())["actions"]
    torch.testing.assert_close(
        torch.tensor(rollout(*load(hub))), torch.tensor(expected), rtol=1e-4, atol=1e-5
    )


def test_push_to_hub_uploads_weights_vlm_files_and_card(tmp_path, monkeypatch):
    """The real push code up to the network: HfApi's two calls are replaced by a local record."""
    import huggingface_hub
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies import pretrained

    policy = DSVLAPolicy.from_pretrained(ARTIFACT)
    policy.config.repo_id = "someone/dsvla-tiny"
    uploaded: dict[str, object] = {}

    class RecordingApi:
        def create_repo(self, repo_id, private=None, exist_ok=False):
            return type("Repo", (), {"repo_id": repo_id})()

        def upload_folder(
            self, repo_id, repo_type, folder_path, commit_message, allow_patterns, ignore_patterns
        ):
            files = [
                p.relative_to(folder_path).as_posix()
                for p in Path(folder_path).rglob("*")
                if p.is_file() and any(fnmatch.fnmatch(p.name, pat) for pat in allow_patterns)
            ]
            uploaded["files"] = sorted(files)
            uploaded["card"] = (Path(folder_path) / "README.md").read_text()
            url = type("Url", (), {"url": f"https://huggingface.co/{repo_id}"})()
            return type("Commit", (), {"repo_url": url})()

    monkeypatch.setattr(pretrained, "HfApi", RecordingApi)
    monkeypatch.setattr(huggingface_hub.ModelCard, "validate", lambda self, *a, **k: None)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/libero_like"), policy=policy.config)
    policy.push_model_to_hub(cfg)
    files = uploaded["files"]
    for required in (
        "config.json",
        "model.safetensors",
        "vlm/config.json",
        "vlm/tokenizer.json",
        "vlm/chat_template.json",
    ):
        assert required in files, (required, files)
    card = uploaded["card"]
    assert "DS-VLA" in card and "dendritic" in card
    assert "local/libero_like" in card  # training data named
    assert "Backbone (VLM)" in card


def test_missing_checkpoint_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="folder does not exist"):
        DSVLAPolicy.from_pretrained(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="lacks config.json, model.safetensors"):
        DSVLAPolicy.from_pretrained(tmp_path / "empty")
