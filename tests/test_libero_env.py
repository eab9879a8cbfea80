"""The ``libero_perturbed`` env on real LIBERO (MuJoCo, CPU rendering): one task per suite under
every level, vector envs, and LeRobot's own eval CLI with a built-in policy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lerobot_dsvla.envs import ActionPerturbationWrapper, PerturbationProtocol
from lerobot_dsvla.envs.configs import PAPER_HORIZONS, LiberoPerturbedEnvConfig, PerturbationConfigError
from lerobot_dsvla.envs.eef_target import delta_to_eef_target
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS, PERTURBATION_PRESETS

pytestmark = pytest.mark.libero

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
ACTION = np.array([0.1, 0.0, 0.05, 0.0, 0.0, 0.0, -1.0], dtype=np.float32)


def make_env(suite: str, level: str, **overrides):
    # Soft resets: with LIBERO's fixed initial states they skip rebuilding the scene.
    fields = {"observation_height": 64, "observation_width": 64, "hard_reset": False, **overrides}
    config = LiberoPerturbedEnvConfig(task=suite, task_ids=[0], perturb=level, **fields)
    return config, config.create_envs(n_envs=1, use_async_envs=False)[suite][0]


@pytest.mark.parametrize("suite", SUITES)
def test_one_task_per_suite_resets_and_steps_under_every_level(suite, libero_assets):
    config, vec_env = make_env(suite, "d1")
    try:
        assert vec_env.call("_max_episode_steps")[0] == PAPER_HORIZONS[suite]
        sub_env = vec_env.envs[0]
        inner = sub_env.get_wrapper_attr("env")  # below the perturbation wrapper
        for level in PERTURBATION_LEVELS:
            protocol = PerturbationProtocol.from_level(level)
            env = (
                ActionPerturbationWrapper(inner, protocol, horizon=PAPER_HORIZONS[suite])
                if level != "d1"
                else sub_env
            )
            obs, info = env.reset(seed=1000)
            assert set(obs["pixels"]) == {"image", "image2"} and obs["pixels"]["image"].shape == (64, 64, 3)
            # Into the window far enough to see overwrite, noise and the gripper rule act.
            steps = protocol.start + 3 if level != "none" else 3
            for step in range(steps):
                obs, _, terminated, truncated, info = env.step(ACTION)
                applied = info["perturbation"]
                assert bool(applied["active"]) == protocol.active(step), (level, step)
                executed = applied["executed_action"]
                assert np.all(np.abs(executed) <= 1.0) and np.all(np.isfinite(executed))
                if not protocol.active(step):
                    np.testing.assert_array_equal(executed, ACTION)
                elif protocol.gripper_mode == "close" and step - protocol.start < protocol.gripper_steps:
                    assert executed[6] == 1.0
                elif protocol.gripper_mode == "flip":
                    assert executed[6] == -ACTION[6]
                assert not truncated
                if terminated:
                    break
            assert np.all(np.isfinite(obs["robot_state"]["eef"]["pos"]))
    finally:
        vec_env.close()


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        (
            {"perturb": "d3", "episode_length": 30},
            "--env.perturb=d3 on libero_object: The perturbation window [10, 45)",
        ),
        (
            {"perturb": "d9"},
            "unknown perturbation level --env.perturb=d9; choose one of none, d1, d1_printed, d2, d3.",
        ),
        (
            {"perturb": "d2", "perturb_translation_std": float("nan")},
            "invalid perturbation settings (--env.perturb=d2 --env.perturb_translation_std=nan): "
            "PerturbationProtocol.translation_std is a standard deviation and must be finite",
        ),
    ],
)
def test_bad_perturbation_settings_fail_before_any_simulation(fields, message):
    with pytest.raises(PerturbationConfigError) as error:
        LiberoPerturbedEnvConfig(task="libero_object", **fields)
    assert message in str(error.value)


def test_bad_perturbation_setting_is_the_last_line_lerobot_eval_prints():
    """draccus wraps a config's ValueError in "Couldn't instantiate class ..."; ours passes through."""
    import draccus
    from lerobot.configs.eval import EvalPipelineConfig

    args = ["--env.type=libero_perturbed", "--env.perturb=d2", "--env.perturb_translation_std=nan"]
    with pytest.raises(draccus.utils.DecodingError) as error:
        draccus.parse(EvalPipelineConfig, args=args)
    assert (
        "--env.perturb_translation_std=nan): PerturbationProtocol.translation_std"
        in (str(error.value).splitlines()[-1])
    )
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", "--policy.path=unused/checkpoint",
               "--env.type=libero_perturbed", "--env.task=libero_object", "--env.perturb=d9"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=300)
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert "unknown perturbation level --env.perturb=d9; choose one of none, d1, d1_printed, d2, d3." in last


def test_eef_target_actions_move_the_arm_as_the_deltas_they_stand_for(libero_assets):
    """Same episode twice: LIBERO's deltas, then targets made of them; the arm moves the same."""
    paths = {}
    for space in ("delta", "eef_target"):
        _, vec_env = make_env("libero_object", "d2", action_space=space)
        try:
            obs, _ = vec_env.reset(seed=1000)
            path = []
            for _ in range(14):  # into d2's window (from step 10), so the perturbation acts on the deltas
                eef = obs["robot_state"]["eef"]["pos"][0]
                action = ACTION if space == "delta" else delta_to_eef_target(ACTION, eef)
                obs, _, _, _, info = vec_env.step(action[None])
                path.append(obs["robot_state"]["eef"]["pos"][0].copy())
                np.testing.assert_allclose(info["perturbation"]["policy_action"][0], ACTION, atol=1e-5)
            paths[space] = np.array(path)
        finally:
            vec_env.close()
    np.testing.assert_allclose(paths["eef_target"], paths["delta"], atol=1e-6)
    assert np.linalg.norm(paths["delta"][-1] - paths["delta"][0]) > 0.01  # the arm did move


def test_blank_cameras_keep_the_observation_layout_and_the_physics(libero_assets):
    """Same episode twice, rendering and with blank cameras: same states, black frames of the same shape."""
    from lerobot_dsvla.envs.rendering import blank_camera_images
    from lerobot_dsvla.experts import ScriptedExpert, raw_observation

    runs = {}
    for blank in (False, True):
        _, vec_env = make_env("libero_object", "d2")
        env = vec_env.envs[0]
        try:
            obs, _ = env.reset(seed=1000)
            if blank:
                assert blank_camera_images(env) == 2  # agentview and the wrist camera
                assert blank_camera_images(env) == 0  # already blank
            expert = ScriptedExpert.from_env(env)
            path = []
            for _ in range(25):  # through d2's window, the expert driving
                obs, _, _, _, _ = env.step(expert.act(raw_observation(env)))
                path.append(obs["robot_state"]["eef"]["pos"].copy())
            runs[blank] = (np.array(path), obs["pixels"])
        finally:
            vec_env.close()
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    for camera in ("image", "image2"):
        rendered, blank = runs[False][1][camera], runs[True][1][camera]
        assert blank.shape == rendered.shape == (64, 64, 3) and blank.dtype == rendered.dtype
        assert not blank.any() and rendered.any()


def test_async_vector_env_gives_paired_per_episode_perturbations(libero_assets):
    config = LiberoPerturbedEnvConfig(
        task="libero_object",
        task_ids=[0],
        perturb="d1",
        observation_height=64,
        observation_width=64,
        hard_reset=False,
    )
    vec_env = config.create_envs(n_envs=2, use_async_envs=True)["libero_object"][0]
    try:
        vec_env.reset(seed=[1000, 1001])
        executed = []
        for _ in range(12):
            _, _, _, _, info = vec_env.step(np.stack([ACTION, ACTION]))
            executed.append(info["perturbation"]["executed_action"])
        executed = np.stack(executed)  # [steps, envs, 7]
        assert executed.shape == (12, 2, 7)
        np.testing.assert_array_equal(executed[:10], np.broadcast_to(ACTION, (10, 2, 7)))
        assert not np.allclose(executed[10:, 0], executed[10:, 1])  # different episodes, different noise
        # The same episode seed gives the same perturbation in a fresh single env (pairing).
        _, single = make_env("libero_object", "d1")
        try:
            single.reset(seed=[1001])
            for step in range(12):
                _, _, _, _, info = single.step(ACTION[None])
                if step >= 10:
                    np.testing.assert_allclose(
                        info["perturbation"]["executed_action"][0], executed[step, 1], atol=1e-6
                    )
        finally:
            single.close()
    finally:
        vec_env.close()


@pytest.fixture(scope="module")
def random_act_checkpoint(tmp_path_factory):
    """A LeRobot built-in policy (ACT) with random weights and LIBERO features, saved as a checkpoint."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    folder = tmp_path_factory.mktemp("act_random")
    config = ACTConfig(
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        pretrained_backbone_weights=None,
        chunk_size=10,
        n_action_steps=10,
        dim_model=64,
        dim_feedforward=128,
        n_encoder_layers=1,
        n_decoder_layers=1,
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = ACTPolicy(config)
    stats = {
        "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
        "action": {"mean": torch.zeros(7), "std": torch.ones(7) * 0.3},
        "observation.images.image": {"mean": torch.zeros(3, 1, 1), "std": torch.ones(3, 1, 1)},
        "observation.images.image2": {"mean": torch.zeros(3, 1, 1), "std": torch.ones(3, 1, 1)},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def test_lerobot_eval_runs_a_builtin_policy_under_perturbation(
    random_act_checkpoint, tmp_path, libero_assets
):
    out = tmp_path / "eval"
    command = [
        sys.executable, "-m", "lerobot.scripts.lerobot_eval",
        f"--policy.path={random_act_checkpoint}", "--policy.device=cpu",
        "--env.type=libero_perturbed", "--env.task=libero_goal", "--env.task_ids=[0]", "--env.perturb=d2",
        "--env.episode_length=40", "--env.observation_height=64", "--env.observation_width=64",
        f"--env.record_dir={out}", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert list(out.glob("videos/*/*.mp4")), "lerobot-eval wrote no video"
    records = [json.loads(line) for f in out.glob("episodes-*.jsonl") for line in f.read_text().splitlines()]
    assert len(records) == 1 and records[0]["level"] == "d2"
    record = records[0]
    per_step = ("policy_actions", "executed_actions", "perturbed", "eef_pos", "loop_ms", "env_ms", "gap_ms",
                "inference_ms")  # fmt: skip
    documented = {"format_version", "suite", "task_id", "level", "env_index", "episode_key", "seeded", "success",
                  "success_step", "n_steps", "ended_by", "truncated", "eef_pos_initial", "protocol", *per_step}  # fmt: skip
    assert set(record) == documented
    assert record["n_steps"] == 40 and record["seeded"] and record["episode_key"] == 1000
    assert record["protocol"] == PERTURBATION_PRESETS["d2"].to_dict()
    for key in per_step:
        assert len(record[key]) == record["n_steps"], key
    assert all(len(a) == 7 for a in record["executed_actions"]) and all(
        len(p) == 3 for p in record["eef_pos"]
    )
    assert all(ms > 0 for ms in record["loop_ms"])
    perturbed = records[0]["perturbed"]
    assert perturbed[:10] == [False] * 10 and all(perturbed[10:35])
    assert all(a[6] == 1.0 for a in records[0]["executed_actions"][10:28])  # forced closed
