"""Regenerate ``tests/artifacts/dsvla_tiny``: a tiny DS-VLA checkpoint with its processors and the
actions it produced, so a change of the checkpoint format or of the model's numerics is caught.

Run from the repository root: ``python tests/artifacts/make_dsvla_tiny.py`` (only when such a
change is intended; commit the result).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import torch

from lerobot_dsvla import make_dsvla_pre_post_processors
from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from lerobot_dsvla.tools.tiny_backbone import TinyBackboneSpec, write_tiny_backbone
from tests.helpers import random_batch, tiny_config

ARTIFACT = Path(__file__).parent / "dsvla_tiny"
STEPS = 3


def stats() -> dict[str, dict[str, torch.Tensor]]:
    return {
        "observation.state": {"mean": torch.linspace(-0.5, 0.5, 8), "std": torch.linspace(0.5, 1.5, 8)},
        "action": {"min": -torch.ones(7) * 0.8, "max": torch.ones(7) * 0.9},
    }


def observations() -> list[dict]:
    batch = random_batch(batch_size=1, seed=7)
    return [
        {
            "observation.images.image": batch["observation.images.image"][0],
            "observation.images.image2": batch["observation.images.image2"][0],
            "observation.state": batch["observation.state"][0, step],
            "task": batch["task"][0],
        }
        for step in range(STEPS)
    ]


def rollout(policy, preprocessor, postprocessor) -> list[list[float]]:
    policy.reset()
    actions = []
    for obs in observations():
        action = postprocessor(policy.select_action(preprocessor(obs)))
        actions.append([float(x) for x in action[0]])
    return actions


def main() -> None:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        backbone = write_tiny_backbone(Path(tmp) / "vlm", TinyBackboneSpec(text_hidden_size=32, vocab_size=400))
        policy = DSVLAPolicy(tiny_config(backbone, head_hidden_size=32))
        preprocessor, postprocessor = make_dsvla_pre_post_processors(policy.config, stats())
        if ARTIFACT.exists():
            shutil.rmtree(ARTIFACT)
        policy.save_pretrained(ARTIFACT)
        preprocessor.save_pretrained(ARTIFACT)
        postprocessor.save_pretrained(ARTIFACT)
    actions = rollout(policy, preprocessor, postprocessor)
    (ARTIFACT / "expected_actions.json").write_text(json.dumps({"steps": STEPS, "actions": actions}, indent=2) + "\n")
    print(f"wrote {ARTIFACT} ({sum(f.stat().st_size for f in ARTIFACT.rglob('*') if f.is_file()) / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
