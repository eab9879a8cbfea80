"""The shipped config files parse into the classes they configure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from lerobot.configs.default import EvalConfig

from lerobot_dsvla import DSVLAConfig
from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("level", PERTURBATION_LEVELS)
def test_env_presets(level):
    data = json.loads((REPO / f"configs/env/libero_perturbed_{level}.json").read_text())
    env = dict(data["env"])
    assert env.pop("type") == "libero_perturbed"
    config = LiberoPerturbedEnvConfig(**env)
    assert config.perturb == level
    assert config.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert [config.horizon_for(s) for s in config.suites] == [220, 280, 300, 520]
    assert EvalConfig(**data["eval"]).n_episodes == 50


@pytest.mark.parametrize("name", ["dsvla_paper", "dsvla_tiny_cpu"])
def test_policy_presets(name):
    policy = dict(json.loads((REPO / f"configs/policy/{name}.json").read_text())["policy"])
    assert policy.pop("type") == "dsvla"
    config = DSVLAConfig(**policy)
    assert config.chunk_size == 8 and config.state_history == 16 and config.n_rounds == 2


def test_paper_preset_is_the_paper_setting():
    policy = json.loads((REPO / "configs/policy/dsvla_paper.json").read_text())["policy"]
    assert policy["vlm_model_name"] == "Qwen/Qwen2.5-VL-3B-Instruct"
    assert (policy["query_dim"], policy["head_hidden_size"], policy["head_num_layers"]) == (768, 1536, 3)
    assert policy["tbptt_steps"] == 8 and policy["surrogate_slope"] == 25.0 and policy["use_inhibitory_gate"]
