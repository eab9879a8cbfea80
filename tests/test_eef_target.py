"""End-effector target actions: the conversion both ways, the env wrapper and the config option."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig, PerturbationConfigError
from lerobot_dsvla.envs.eef_target import (
    EefTargetActionWrapper,
    check_action_space,
    delta_to_eef_target,
    eef_target_to_delta,
)
from lerobot_dsvla.envs.perturbation import METRES_PER_ACTION_UNIT


def test_a_delta_becomes_the_controller_goal_it_aims_at():
    delta = np.array([0.4, -1.0, 0.2, 0.1, 0.2, 0.3, -1.0], np.float32)
    eef = np.array([-0.1, 0.25, 0.9])
    target = delta_to_eef_target(delta, eef)
    # LIBERO's controller moves its goal 5 cm per translation unit: x -0.1 + 0.02, y 0.25 - 0.05, z 0.9 + 0.01.
    np.testing.assert_allclose(target[:3], [-0.08, 0.2, 0.91], atol=1e-6)
    np.testing.assert_array_equal(target[3:], delta[3:])  # rotation and gripper untouched
    assert target.dtype == np.float32
    assert METRES_PER_ACTION_UNIT == 0.05
    from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

    assert DSVLAConfig().eef_target_metres_per_unit == METRES_PER_ACTION_UNIT  # the policy's own copy


def test_target_to_delta_inverts_the_conversion_and_clips_like_the_controller():
    rng = np.random.default_rng(0)
    delta = rng.uniform(-1, 1, (5, 16, 7))
    eef = rng.uniform(-0.3, 0.3, (5, 16, 3))
    np.testing.assert_allclose(
        eef_target_to_delta(delta_to_eef_target(delta, eef), eef, max_delta=None), delta
    )
    # From 1 cm right of the target the command is -0.2 units; from 10 cm, the clipped -1.
    target = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    near = eef_target_to_delta(target, np.array([0.01, 0.0, 0.0]))
    far = eef_target_to_delta(target, np.array([0.10, -0.10, 0.0]))
    np.testing.assert_allclose(near[:3], [-0.2, 0.0, 0.0])
    np.testing.assert_allclose(far[:3], [-1.0, 1.0, 0.0])
    assert far[6] == 1.0


class _Arm(gym.Env):
    """A point end effector that moves by 5 cm per action unit and records what it was sent."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,))
    action_space = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)

    def __init__(self) -> None:
        self.pos = np.zeros(3)
        self.sent: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = np.array([0.1, -0.2, 0.05])
        return self.pos.copy(), {}

    def step(self, action):
        self.sent.append(np.asarray(action).copy())
        self.pos = self.pos + METRES_PER_ACTION_UNIT * np.asarray(action[:3], dtype=np.float64)
        return self.pos.copy(), 0.0, False, False, {}


def test_the_wrapper_servoes_to_a_fixed_target_from_any_start():
    arm = _Arm()
    env = EefTargetActionWrapper(arm, eef_position=lambda inner: inner.unwrapped.pos)
    assert np.isinf(env.action_space.low[:3]).all() and env.action_space.high[3] == 1.0
    env.reset(seed=0)
    target = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0], np.float32)
    for _ in range(6):
        env.step(target)
    # y starts 20 cm away: four clipped steps of 5 cm; the arm then sits on the target.
    np.testing.assert_allclose(arm.sent[0][:3], [-1.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(arm.pos, target[:3], atol=1e-6)
    np.testing.assert_allclose(arm.sent[-1][:3], 0.0, atol=1e-5)
    assert all(sent[6] == -1.0 for sent in arm.sent)


def test_the_wrapper_refuses_an_action_space_it_cannot_convert():
    class Wrong(_Arm):
        action_space = gym.spaces.Box(-1.0, 1.0, (6,), dtype=np.float32)

    with pytest.raises(ValueError, match="7-d Box"):
        EefTargetActionWrapper(Wrong())


def test_unknown_action_spaces_are_refused_with_the_choices():
    assert check_action_space("eef_target") == "eef_target"
    with pytest.raises(ValueError, match="delta, eef_target"):
        check_action_space("absolute")
    with pytest.raises(PerturbationConfigError, match=r"--env.action_space='joint'.*delta, eef_target"):
        LiberoPerturbedEnvConfig(task="libero_object", action_space="joint")


# ---- the policy side: config checks, the post-processor's conversion, lerobot-train end to end ----


def eef_target_config(backbone, **overrides):
    from tests.helpers import tiny_config

    return tiny_config(backbone, action_space="eef_target", **overrides)


def test_config_refuses_what_eef_targets_cannot_do(backbone):
    from tests.helpers import tiny_config

    with pytest.raises(ValueError, match="action_space must be one of"):
        tiny_config(backbone, action_space="joint")
    with pytest.raises(ValueError, match="use state_update='overwrite'"):
        tiny_config(backbone, action_space="eef_target", state_update="integrate")
    targets = ["target_x", "target_y", "target_z", "roll", "pitch", "yaw", "gripper"]
    deltas = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    config = tiny_config(backbone, action_space="delta")
    config.action_feature_names = targets
    with pytest.raises(ValueError, match=r"end-effector targets.*--policy.action_space=eef_target"):
        config.validate_features()
    config = eef_target_config(backbone)
    config.action_feature_names = deltas
    with pytest.raises(ValueError, match=r"not end-effector targets.*--policy.action_space=delta"):
        config.validate_features()
    # Unset, it follows the dataset's names (and a dataset without names means deltas).
    for names, resolved in ((targets, "eef_target"), (deltas, "delta"), (None, "delta")):
        config = tiny_config(backbone)
        config.action_feature_names = names
        config.validate_features()
        assert config.action_space == resolved
    config = tiny_config(backbone, state_update="integrate")
    config.action_feature_names = targets
    with pytest.raises(ValueError, match="use state_update='overwrite'"):
        config.validate_features()


def _stats() -> dict:
    import torch

    return {
        "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
        "action": {"min": torch.tensor([-0.3, -0.4, 0.0, -1, -1, -1, -1.0]),
                   "max": torch.tensor([0.1, 0.4, 1.2, 1, 1, 1, 1.0])},
    }  # fmt: skip


def test_post_processor_turns_targets_into_deltas_from_the_current_state(backbone, tmp_path):
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    config = eef_target_config(backbone)
    pre, post = make_pre_post_processors(config, dataset_stats=_stats())
    target = torch.tensor([[0.02, -0.23, 0.06, 0.0, 0.0, 0.0, 0.7]])
    normalised = (
        2 * (target - _stats()["action"]["min"]) / (_stats()["action"]["max"] - _stats()["action"]["min"]) - 1
    )
    with pytest.raises(RuntimeError, match="run the policy's pre-processor on the observation"):
        post(normalised)
    obs = {
        "observation.images.image": torch.rand(3, 64, 64),
        "observation.images.image2": torch.rand(3, 64, 64),
        "observation.state": torch.tensor([0.01, -0.20, 0.16, 0.5, 0.5, 0.5, 0.04, -0.04]),
        "task": "pick up the alphabet soup and place it in the basket",
    }
    batch = pre(dict(obs))
    torch.testing.assert_close(batch["observation.state"][0], obs["observation.state"])  # mean 0, std 1
    # 1 cm in x (+0.2 units), 3 cm back in y (-0.6), 10 cm down in z (-2, clipped to -1); gripper snapped.
    expected = torch.tensor([[0.2, -0.6, -1.0, 0.0, 0.0, 0.0, 1.0]])
    torch.testing.assert_close(post(normalised), expected, atol=1e-5, rtol=0)
    # Saved and loaded, LeRobot's factory pairs the two steps again.
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded_pre, loaded_post = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    loaded_pre(dict(obs))
    torch.testing.assert_close(loaded_post(normalised), expected, atol=1e-5, rtol=0)


def test_lerobot_train_on_target_data_writes_a_checkpoint_that_converts(backbone, tmp_path):
    import json

    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
    from tests.helpers import train_tiny, write_libero_like_dataset

    data = write_libero_like_dataset(tmp_path / "targets", n_episodes=2, length=20, action_space="eef_target")
    refused = train_tiny(
        backbone, data, "local/libero_like", tmp_path / "no", extra=["--policy.action_space=delta"]
    )
    assert refused.returncode != 0
    assert "--policy.action_space=eef_target, or leave it unset" in refused.stdout + refused.stderr

    out = tmp_path / "train"  # action_space unset: it follows the dataset's action names
    result = train_tiny(backbone, data, "local/libero_like", out)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["action_space"] == "eef_target" and saved["action_feature_names"][0] == "target_x"
    policy = DSVLAPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    assert [type(s).__name__ for s in post.steps][:2] == ["UnnormalizerProcessorStep", "EefTargetToDeltaStep"]
    obs = {
        "observation.images.image": torch.rand(3, 64, 64),
        "observation.images.image2": torch.rand(3, 64, 64),
        "observation.state": torch.zeros(8),
        "task": "put the black bowl on the plate",
    }
    raw = policy.select_action(pre(dict(obs)))
    action = post(raw.clone())
    assert action.shape == (1, 7) and action[0, 6].abs().item() == 1.0 and action[0, :3].abs().max() <= 1.0
    # The same prediction from 1 cm further in +x commands 0.2 units less in x (unclipped here).
    post.steps[1].max_delta = 1e6
    wide = post(raw.clone())
    pre({**obs, "observation.state": torch.tensor([0.01] + [0.0] * 7)})
    moved = post(raw.clone())
    torch.testing.assert_close(wide[0, 0] - moved[0, 0], torch.tensor(0.2), atol=1e-4, rtol=0)
    torch.testing.assert_close(wide[0, 1:], moved[0, 1:])
