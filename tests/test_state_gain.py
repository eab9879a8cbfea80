"""``lerobot-dsvla-state-gain``: finite-difference gains, the demonstrations' slopes, the CLI."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.processor.converters import create_transition
from lerobot.processor.normalize_processor import NormalizerProcessorStep

from lerobot_dsvla.analysis.state_gain import (
    StateGainError,
    action_scale,
    demonstration_slopes,
    main,
    policy_gains,
    select_frames,
)
from tests.helpers import train_tiny, write_libero_like_dataset


def test_demonstration_slopes_recover_a_proportional_controller():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(500, 8))
    goal = np.array([0.3, -0.2, 0.1])
    gain = np.diag([2.0, 3.0, 4.0])
    actions = np.zeros((500, 7))
    actions[:, :3] = (goal - states[:, :3]) @ gain.T + rng.normal(scale=1e-3, size=(500, 3))
    actions[:, 6] = 1.0  # constant: no variance to explain
    slopes, r2 = demonstration_slopes(states, actions, [0, 1, 2], [0, 1, 2, 6])
    np.testing.assert_allclose(slopes[:, :3], -gain, atol=1e-3)
    np.testing.assert_allclose(slopes[:, 3], 0.0, atol=1e-9)
    assert np.all(r2[:3] > 0.999) and np.isnan(r2[3])


def test_select_frames_keeps_the_region_and_says_why_when_it_is_empty():
    states = np.zeros((10, 8))
    states[:, 0] = np.arange(10) / 100.0  # x = 0.00 .. 0.09
    np.testing.assert_array_equal(select_frames(states, near=[0.05], radius=0.015), [4, 5, 6])
    drawn = select_frames(states, max_frames=4, seed=1)
    assert len(drawn) == 4 and len(set(drawn)) == 4 and list(drawn) == sorted(drawn)
    with pytest.raises(StateGainError, match=r"nearest is 0\.91 away"):
        select_frames(states, near=[1.0], radius=0.01)
    with pytest.raises(StateGainError, match="positive --radius"):
        select_frames(states, near=[0.0])
    with pytest.raises(StateGainError, match="9 coordinates but the state has 8"):
        select_frames(states, near=[0.0] * 9, radius=1.0)


@pytest.mark.parametrize("mode", [NormalizationMode.MIN_MAX, NormalizationMode.MEAN_STD])
def test_action_scale_inverts_lerobots_normaliser(mode):
    stats = {
        "action": {
            "min": torch.tensor([-1.0, 0.0, 2.0]),
            "max": torch.tensor([1.0, 4.0, 3.0]),
            "mean": torch.tensor([0.1, 2.0, 2.5]),
            "std": torch.tensor([0.5, 2.0, 0.25]),
        }
    }
    step = NormalizerProcessorStep(
        features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(3,))},
        norm_map={FeatureType.ACTION: mode},
        stats=stats,
    )
    raw = torch.tensor([[0.2, 1.0, 2.5], [0.7, 3.0, 2.6]])
    normalised = step(create_transition(action=raw))[TransitionKey.ACTION]
    scale = action_scale(mode.value, stats["action"], 3)
    np.testing.assert_allclose(
        (normalised[1] - normalised[0]).numpy() * scale, (raw[1] - raw[0]).numpy(), rtol=1e-5
    )
    with pytest.raises(StateGainError, match="not affine"):
        action_scale("SOMETHING", stats["action"], 3)


def test_policy_gains_of_a_known_linear_policy():
    # chunk[t, a] = sum_s W[t, s, a] * mean over history rows of state[s] + a nonlinearity in dim 5
    rng = np.random.default_rng(1)
    horizon, state_dim, action_dim = 4, 6, 3
    weights = torch.tensor(rng.normal(size=(horizon, state_dim, action_dim)))

    def predict(batch):
        state = batch["observation.state"].double()
        linear = torch.einsum("bs,tsa->bta", state.mean(dim=1), weights)
        return linear + torch.sin(state[:, -1, 5])[:, None, None]

    batches = [{"observation.state": torch.tensor(rng.normal(size=(5, 3, state_dim)))} for _ in range(2)]
    scale = np.array([2.0, 0.5, 1.0])
    first, executed = policy_gains(predict, batches, [0, 2], [0, 2], 0.01, scale, executed_steps=2)
    w = weights.numpy()
    np.testing.assert_allclose(first, w[0][[0, 2]][:, [0, 2]] * 0.01 * scale[[0, 2]], rtol=1e-9)
    np.testing.assert_allclose(executed, w[:2].mean(0)[[0, 2]][:, [0, 2]] * 0.01 * scale[[0, 2]], rtol=1e-9)
    with pytest.raises(StateGainError, match="delta must be positive"):
        policy_gains(predict, batches, [0], [0], 0.0, scale, 1)
    with pytest.raises(StateGainError, match="no 'observation.state'"):
        policy_gains(predict, [{"action": torch.zeros(1)}], [0], [0], 0.01, scale, 1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, backbone):
    root = tmp_path_factory.mktemp("gain")
    dataset = write_libero_like_dataset(root / "data", n_episodes=2, length=20)
    out = root / "train"
    result = train_tiny(backbone, dataset, "local/libero_like", out)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model", dataset


def test_cli_writes_the_table_for_a_trained_checkpoint(trained, tmp_path, capsys):
    checkpoint, dataset = trained
    output = tmp_path / "gain.md"
    code = main([
        "--policy", str(checkpoint), "--dataset-root", str(dataset), "--repo-id", "local/libero_like",
        "--episodes", "1", "--frames", "6", "--output", str(output),
    ])  # fmt: skip
    assert code == 0
    table = output.read_text()
    assert capsys.readouterr().out.endswith(table)
    assert "over 6 frames" in table and "first 8 steps" in table  # the preset executes whole chunks
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| state")]
    assert len(rows) == 9  # 3 state dims x 3 action dims
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        demo, first, executed = float(cells[2].split()[0]), float(cells[3]), float(cells[4])
        assert all(np.isfinite([demo, first, executed]))


def test_cli_errors_say_what_to_change(trained, tmp_path, capsys):
    checkpoint, dataset = trained
    base = ["--policy", str(checkpoint), "--dataset-root", str(dataset), "--repo-id", "local/libero_like"]
    cases = [
        (["--near", "100,100", "--radius", "0.01"], "No frame lies within 0.01"),
        (["--state-dims", "0,8"], r"--state-dims \[8\] out of range: the state has 8 dims"),
        (["--action-dims", "7"], r"--action-dims \[7\] out of range"),
        (["--frames", "0"], "--frames must be at least 1"),
    ]
    for extra, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            main(base + extra)
        assert exit_info.value.code == 2
        assert re.search(message, capsys.readouterr().err)
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", str(tmp_path), "--dataset-root", str(dataset)])
    assert exit_info.value.code == 2 and "has no config.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", str(checkpoint), "--dataset-root", str(tmp_path)])
    assert exit_info.value.code == 2 and "not a LeRobotDataset root" in capsys.readouterr().err


def test_target_gains_read_as_the_deltas_the_post_processor_executes():
    from lerobot_dsvla.analysis.state_gain import target_gains_to_delta_gains
    from lerobot_dsvla.envs.eef_target import delta_to_eef_target, eef_target_to_delta

    rng = np.random.default_rng(1)
    states, deltas = rng.normal(size=(50, 8)), rng.uniform(-1, 1, size=(50, 7))
    np.testing.assert_allclose(
        eef_target_to_delta(delta_to_eef_target(deltas, states[:, :3]), states[:, :3], 0.05, None), deltas
    )
    # A policy that always names one target (gain 0) servoes: -0.2 units per cm on the diagonal.
    # One that names "1 cm ahead of wherever the arm is" (gain 1 cm per cm) replays: no feedback.
    state_dims, action_dims = (0, 1, 2), (0, 1, 2, 6)
    fixed = np.zeros((3, 4))
    follows = np.zeros((3, 4))
    follows[[0, 1, 2], [0, 1, 2]] = 0.01
    follows[0, 3] = 0.3  # the gripper is no translation and keeps its gain
    np.testing.assert_allclose(
        target_gains_to_delta_gains(fixed, state_dims, action_dims, 0.01, 0.05), -0.2 * np.eye(3, 4)
    )
    converted = target_gains_to_delta_gains(follows, state_dims, action_dims, 0.01, 0.05)
    np.testing.assert_allclose(converted[:, :3], 0.0, atol=1e-12)
    assert converted[0, 3] == 0.3
