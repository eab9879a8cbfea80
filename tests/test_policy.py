"""DS-VLA policy: shapes, rounds, state history, loss, checkpoints and errors, on a tiny backbone."""

from __future__ import annotations

import json

import pytest
import torch

from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig
from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy, update_state_history
from lerobot_dsvla.policies.dsvla.vlm_backbone import VLMLoadError
from lerobot_dsvla.tools.tiny_backbone import write_tiny_backbone
from tests.helpers import libero_policy_features, random_batch, tiny_config


@pytest.fixture(scope="module")
def policy(backbone):
    torch.manual_seed(0)
    return DSVLAPolicy(tiny_config(backbone))


def observation(batch: dict, step: int = -1) -> dict:
    obs = {k: v for k, v in batch.items() if k.startswith("observation.images") or k == "task"}
    obs["observation.state"] = batch["observation.state"][:, step]
    return obs


def test_plugin_discovery_registers_policy_and_env():
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    assert PreTrainedConfig.get_choice_class("dsvla") is DSVLAConfig
    assert "libero_perturbed" in EnvConfig.get_known_choices()


def test_forward_loss_is_l1_of_both_rounds(policy):
    batch = random_batch()
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(info) == {"l1_round0", "l1_round1"}
    assert loss.item() == pytest.approx(info["l1_round0"] + info["l1_round1"], rel=1e-5)
    # Independent reference: the same rounds through the inner model, L1 averaged by hand.
    chunks, _ = policy.model(policy._encode(batch), policy._state_history(batch))
    assert len(chunks) == 2 and chunks[0].shape == (2, 8, 7)
    expected = sum((c - batch["action"]).abs().mean() for c in chunks)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_padded_actions_do_not_count(policy):
    batch = random_batch()
    batch["action_is_pad"][:, 4:] = True
    loss, _ = policy.forward(batch)
    changed = dict(batch, action=batch["action"].clone())
    changed["action"][:, 4:] = 100.0  # Padding targets: must not move the loss.
    loss_changed, _ = policy.forward(changed)
    assert loss.item() == pytest.approx(loss_changed.item(), rel=1e-6)


def test_final_round_only_weights(backbone):
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, round_loss_weights=[0.0, 1.0]))
    loss, info = policy.forward(random_batch())
    assert loss.item() == pytest.approx(info["l1_round1"], rel=1e-6)


def test_gradients_reach_head_queries_and_vlm(policy):
    policy.zero_grad()
    loss, _ = policy.forward(random_batch())
    loss.backward()
    head = policy.model.action_head
    assert head.readout.weight.grad is not None and head.readout.weight.grad.abs().sum() > 0
    assert policy.model.queries.queries.grad.abs().sum() > 0
    vlm_grads = [p.grad for p in policy.model.vlm.parameters() if p.grad is not None]
    assert vlm_grads and any(g.abs().sum() > 0 for g in vlm_grads)
    policy.zero_grad()


def test_overwrite_state_update_matches_neurovla():
    states = torch.randn(2, 16, 8)
    actions = torch.randn(2, 8, 7)
    new = update_state_history(actions, states, "overwrite")
    # NeuroVLA: predicted_states = zeros; predicted_states[:, :8, :7] = actions;
    # predicted_states[:, :, 7] = states[:, :, 7] (all 16 rows).
    expected = torch.zeros(2, 16, 8)
    expected[:, :8, :7] = actions
    expected[:, :, 7] = states[:, :, 7]
    assert torch.equal(new, expected)
    assert torch.equal(new[:, 8:, 7], states[:, 8:, 7])
    assert torch.equal(new[:, 8:, :7], torch.zeros(2, 8, 7))


def test_integrate_state_update_appends_integrated_states():
    states = torch.randn(1, 16, 8)
    actions = torch.randn(1, 8, 7)
    new = update_state_history(actions, states, "integrate", gain=0.5)
    assert torch.equal(new[:, :8], states[:, 8:])
    expected_last = states[:, -1, :6] + 0.5 * actions[:, :, :6].sum(dim=1)
    torch.testing.assert_close(new[:, -1, :6], expected_last)
    assert torch.equal(new[:, -1, 6:], states[:, -1, 6:])


def test_select_action_pads_history_with_first_state_and_replans_every_step(policy):
    batch = random_batch(batch_size=1)
    policy.reset()
    first = policy.select_action(observation(batch, 0))
    assert first.shape == (1, 7)
    history = torch.stack(list(policy._queues["observation.state"]), dim=1)
    assert history.shape == (1, 16, 8)
    assert torch.equal(history, batch["observation.state"][:, :1].expand(1, 16, 8))
    # n_action_steps=1: the next call re-plans from an updated history.
    policy.select_action(observation(batch, 1))
    assert torch.equal(policy._queues["observation.state"][-1], batch["observation.state"][:, 1])
    # The first action equals the final-round chunk's first action on the padded history.
    padded = dict(observation(batch, 0), **{"observation.state": history})
    policy.reset()
    assert torch.equal(first, policy.predict_action_chunk(padded)[:, 0])


def test_action_queue_executes_chunks(backbone):
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, n_action_steps=4))
    batch = random_batch(batch_size=1)
    policy.reset()
    obs = observation(batch, 0)
    chunk = policy.predict_action_chunk(
        dict(obs, **{"observation.state": batch["observation.state"][:, :1].expand(1, 16, 8)})
    )
    actions = [policy.select_action(obs) for _ in range(4)]
    torch.testing.assert_close(torch.cat(actions), chunk[0, :4])
    assert len(policy._queues["action"]) == 0
    policy.reset()
    assert len(policy._queues["observation.state"]) == 0


def test_save_load_round_trip_gives_identical_actions(policy, tmp_path):
    policy.save_pretrained(tmp_path)
    assert (tmp_path / "vlm" / "config.json").is_file()
    loaded = DSVLAPolicy.from_pretrained(tmp_path)
    for name, tensor in policy.state_dict().items():
        assert torch.equal(tensor, loaded.state_dict()[name]), name
    batch = random_batch(batch_size=1, seed=3)
    policy.reset()
    loaded.reset()
    for step in range(3):
        assert torch.equal(
            policy.select_action(observation(batch, step)), loaded.select_action(observation(batch, step))
        )


def test_checkpoint_does_not_need_the_original_backbone(policy, tmp_path, backbone):
    # A copied checkpoint must rebuild its VLM from the bundled files, not from the original folder.
    policy.save_pretrained(tmp_path / "ckpt")
    import json

    config_path = tmp_path / "ckpt" / "config.json"
    config = json.loads(config_path.read_text())
    config["vlm_model_name"] = str(tmp_path / "moved-away")
    config_path.write_text(json.dumps(config))
    loaded = DSVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(loaded.model.action_head.readout.weight, policy.model.action_head.readout.weight)


@pytest.mark.parametrize("head_type", ["lif", "mlp"])
def test_head_variants_share_backbone_and_train(backbone, head_type):
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, head_type=head_type, head_num_branches=1))
    loss, _ = policy.forward(random_batch())
    loss.backward()
    assert torch.isfinite(loss)


def test_ungated_head_has_no_gate(backbone):
    policy = DSVLAPolicy(tiny_config(backbone, use_inhibitory_gate=False))
    assert all(layer.gate is None for layer in policy.model.action_head.layers)


def test_separate_vlm_learning_rate(policy):
    groups = policy.get_optim_params()
    assert len(groups) == 2
    assert groups[1]["lr"] == policy.config.optimizer_lr_vlm
    vlm_ids = {id(p) for p in policy.model.vlm.parameters()}
    assert {id(p) for p in groups[1]["params"]} == vlm_ids
    assert not vlm_ids & {id(p) for p in groups[0]["params"]}


def test_freeze_vision_tower_and_vlm(backbone):
    policy = DSVLAPolicy(tiny_config(backbone, freeze_vision_tower=True))
    visual = policy.model.vlm.model.model.visual
    assert not any(p.requires_grad for p in visual.parameters())
    assert any(p.requires_grad for p in policy.model.vlm.model.model.language_model.parameters())
    frozen = DSVLAPolicy(tiny_config(backbone, freeze_vlm=True))
    assert len(frozen.get_optim_params()) == 1


def test_selected_vlm_layers_build_one_block_each(backbone):
    policy = DSVLAPolicy(tiny_config(backbone, vlm_layers=[1, -1]))
    assert len(policy.model.queries.blocks) == 2
    loss, _ = policy.forward(random_batch())
    assert torch.isfinite(loss)


# ---- bad input --------------------------------------------------------------------------------


def test_missing_camera_is_a_clear_error(policy):
    batch = random_batch()
    del batch["observation.images.image2"]
    with pytest.raises(KeyError, match=r"observation\.images\.image2.*--rename_map"):
        policy.forward(batch)


def test_missing_state_and_wrong_dims_are_clear_errors(policy):
    batch = random_batch()
    del batch["observation.state"]
    with pytest.raises(KeyError, match="observation.state"):
        policy.forward(batch)
    batch = random_batch()
    batch["observation.state"] = torch.randn(2, 16, 9)
    with pytest.raises(ValueError, match="9 dims but the policy was built for 8"):
        policy.forward(batch)
    batch = random_batch()
    batch["action"] = torch.randn(2, 8, 6)
    with pytest.raises(ValueError, match="6 dims but the policy was built for 7"):
        policy.forward(batch)


def test_config_feature_validation(backbone):
    inputs, outputs = libero_policy_features()
    no_camera = {k: v for k, v in inputs.items() if "images" not in k}
    with pytest.raises(ValueError, match="at least one camera"):
        DSVLAPolicy(tiny_config(backbone, input_features=no_camera))
    no_state = {k: v for k, v in inputs.items() if k != "observation.state"}
    with pytest.raises(ValueError, match="needs the robot state"):
        DSVLAPolicy(tiny_config(backbone, input_features=no_state))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"head_type": "transformer"}, "head_type must be one of"),
        ({"state_update": "magic"}, "state_update must be one of"),
        ({"round_loss_weights": [1.0]}, "one weight per round"),
        ({"n_action_steps": 9}, r"n_action_steps must be between 1 and 8 \(.*chunk_size=8\)"),
        ({"round_targets": "overlap"}, "round_targets must be one of"),
        ({"image_size": 100}, "multiple of 28"),
    ],
)
def test_config_rejects_bad_values(overrides, match):
    with pytest.raises(ValueError, match=match):
        DSVLAConfig(**overrides)


def test_unknown_vlm_offline_names_the_id_and_the_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    missing = "nobody/no-such-vlm-anywhere"
    with pytest.raises(
        VLMLoadError, match=r"(?s)nobody/no-such-vlm-anywhere.*HF_HUB_OFFLINE.*vlm_model_name=/path"
    ):
        DSVLAPolicy(tiny_config(tmp_path, vlm_model_name=missing))


def test_remote_code_is_off_by_default():
    assert DSVLAConfig().trust_remote_code is False


# ---- fidelity to the paper and NeuroVLA --------------------------------------------------------


def test_default_layers_are_the_five_before_the_last():
    assert DSVLAConfig().vlm_layers == [-6, -5, -4, -3, -2]


def test_five_selected_layers_share_one_projection(tmp_path):
    from lerobot_dsvla.tools.tiny_backbone import TinyBackboneSpec

    deep = write_tiny_backbone(tmp_path / "deep", TinyBackboneSpec(text_layers=6))
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(deep, vlm_layers=[-6, -5, -4, -3, -2]))
    queries = policy.model.queries
    assert len(queries.blocks) == 5
    projections = [name for name, _ in queries.named_parameters() if "kv_proj" in name]
    assert projections == ["kv_proj.weight", "kv_proj.bias"]
    # Independent reference: the five blocks by hand, each on the same projection of its layer.
    batch = random_batch()
    hidden, mask = policy.model.vlm(
        [batch["observation.images.image"], batch["observation.images.image2"]], batch["task"]
    )
    assert len(hidden) == 5
    q = queries.queries.unsqueeze(0).expand(2, -1, -1)
    for block, h in zip(queries.blocks, hidden, strict=True):
        keys = h.float() @ queries.kv_proj.weight.T + queries.kv_proj.bias
        q = block(q, keys, ~mask)
    torch.testing.assert_close(queries(hidden, mask), q)


def test_old_checkpoint_with_per_block_projections(policy, tmp_path):
    state = policy.model.queries.state_dict()
    old = {k: v for k, v in state.items() if not k.startswith("kv_proj.")}
    old.update(
        {f"blocks.0.kv_proj.{k.split('.')[-1]}": v for k, v in state.items() if k.startswith("kv_proj.")}
    )
    restored = type(policy.model.queries)(8, 32, 64, 1, 4, 4)
    restored.load_state_dict(old)  # One block: its projection is the shared one.
    torch.testing.assert_close(restored.kv_proj.weight, policy.model.queries.kv_proj.weight)
    two = type(policy.model.queries)(8, 32, 64, 2, 4, 4)
    two_old = {k: v for k, v in two.state_dict().items() if not k.startswith("kv_proj.")}
    for block in (0, 1):
        two_old[f"blocks.{block}.kv_proj.weight"] = torch.zeros(32, 64)
        two_old[f"blocks.{block}.kv_proj.bias"] = torch.zeros(32)
    with pytest.raises(RuntimeError, match="separate key/value projection in each of its 2"):
        two.load_state_dict(two_old)


def test_consecutive_round_targets_train_on_16_labels_and_serve_16_actions(backbone):
    torch.manual_seed(0)
    config = tiny_config(backbone, round_targets="consecutive", n_action_steps=16)
    assert config.action_delta_indices == list(range(16))
    policy = DSVLAPolicy(config)
    batch = random_batch(chunk=16)
    loss, info = policy.forward(batch)
    chunks, _ = policy.model(policy._encode(batch), policy._state_history(batch))
    expected = [(chunks[r] - batch["action"][:, 8 * r : 8 * r + 8]).abs().mean() for r in (0, 1)]
    assert info["l1_round0"] == pytest.approx(expected[0].item(), rel=1e-5)
    assert info["l1_round1"] == pytest.approx(expected[1].item(), rel=1e-5)
    assert loss.item() == pytest.approx(sum(e.item() for e in expected), rel=1e-5)
    with pytest.raises(ValueError, match="Expected action labels of 16 steps"):
        policy.forward(random_batch(chunk=8))

    policy.reset()
    obs = observation(batch, 0)
    history = dict(obs, **{"observation.state": batch["observation.state"][:, :1].expand(2, 16, 8)})
    served = torch.stack([policy.select_action(obs) for _ in range(16)], dim=1)
    predicted = policy.predict_action_chunk(history)
    assert predicted.shape == (2, 16, 7)
    torch.testing.assert_close(served, predicted)
    with pytest.raises(ValueError, match="n_action_steps must be between 1 and 8"):
        tiny_config(backbone, n_action_steps=16)


def test_per_sample_loss_for_sample_weighting(policy):
    batch = random_batch(batch_size=3)
    batch["action_is_pad"][1, 5:] = True
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (3,)
    for i in range(3):
        single = {k: (v[i : i + 1] if torch.is_tensor(v) else v[i : i + 1]) for k, v in batch.items()}
        alone, _ = policy.forward(single)
        assert per_sample[i].item() == pytest.approx(alone.item(), rel=1e-4)
    with pytest.raises(ValueError, match="reduction must be"):
        policy.forward(batch, reduction="sum")


def test_temporal_ensembling_blends_overlapping_predictions(backbone):
    torch.manual_seed(0)
    coeff = 0.5
    policy = DSVLAPolicy(tiny_config(backbone, temporal_ensemble_coeff=coeff))
    batch = random_batch(batch_size=1)
    policy.reset()
    served, chunks = [], []
    for step in range(3):
        obs = observation(batch, step)
        states = [batch["observation.state"][:, 0]] * (16 - step) + [
            batch["observation.state"][:, s] for s in range(1, step + 1)
        ]
        chunks.append(policy.predict_action_chunk(dict(obs, **{"observation.state": torch.stack(states, 1)})))
        served.append(policy.select_action(obs))
    # Step 2 is predicted by chunk 0 (position 2), chunk 1 (position 1) and chunk 2 (position 0);
    # weight exp(-coeff * i) with i = 0 the oldest prediction.
    weights = torch.exp(-coeff * torch.arange(3.0))
    candidates = torch.stack([chunks[0][:, 2], chunks[1][:, 1], chunks[2][:, 0]])
    expected = (weights.view(3, 1, 1) * candidates).sum(0) / weights.sum()
    torch.testing.assert_close(served[2], expected)
    with pytest.raises(ValueError, match="temporal_ensemble_coeff needs n_action_steps=1"):
        tiny_config(backbone, temporal_ensemble_coeff=0.01, n_action_steps=8)


def test_missing_relative_backbone_points_to_the_tiny_backbone_tool(tmp_path, monkeypatch):
    """The tiny CPU preset's relative backbone path, not written yet (run from an empty folder)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(VLMLoadError) as error:
        DSVLAPolicy(tiny_config(tmp_path, vlm_model_name="outputs/tiny-qwen2_5_vl"))
    message = str(error.value)
    assert "there is no folder of that name" in message
    assert "`lerobot-dsvla-tiny-backbone --output-dir outputs/tiny-qwen2_5_vl`" in message
    assert "--policy.vlm_model_name=" in message


def test_one_camera_is_one_warning_line(tmp_path, caplog):
    import logging

    config = tiny_config(tmp_path)
    with caplog.at_level(logging.WARNING):
        config.validate_features()
    assert not caplog.records  # both LIBERO cameras: nothing to say
    config.input_features.pop("observation.images.image2")
    with caplog.at_level(logging.WARNING):
        config.validate_features()
    (record,) = caplog.records
    assert record.levelno == logging.WARNING and "\n" not in record.getMessage()
    assert (
        "DS-VLA gets one camera (observation.images.image); the paper's setting uses two"
        in record.getMessage()
    )


# ---- any LeRobot dataset, not only LIBERO ------------------------------------------------------


def write_so100_like_dataset(root, n_episodes: int = 2, length: int = 20):
    """An SO-100-shaped dataset: 6 joint positions as state and action, one 32x32 camera."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    joints = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    dataset = LeRobotDataset.create(
        repo_id="local/so100_like", fps=30, root=root, robot_type="so100", use_videos=False,
        features={
            "observation.images.front": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": (6,), "names": joints},
            "action": {"dtype": "float32", "shape": (6,), "names": joints},
        },
    )  # fmt: skip
    rng = np.random.default_rng(0)
    for _ in range(n_episodes):
        state = rng.normal(size=6).astype(np.float32)
        for _ in range(length):
            action = (state + rng.normal(scale=0.1, size=6)).astype(np.float32)
            dataset.add_frame(
                {
                    "observation.images.front": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                    "observation.state": state,
                    "action": action,
                    "task": "pick up the cube",
                }
            )
            state = action
        dataset.save_episode()
    dataset.finalize()
    return root


def test_so100_shaped_dataset_trains_saves_loads_and_acts(backbone, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    root = write_so100_like_dataset(tmp_path / "so100")
    meta = LeRobotDatasetMetadata("local/so100_like", root=root)
    config = DSVLAConfig(
        vlm_model_name=str(backbone), vlm_layers=[-1], device="cpu", push_to_hub=False, image_size=56,
        query_dim=32, query_num_heads=4, gru_hidden_size=16, film_proj_dim=16, head_hidden_size=48,
    )  # fmt: skip
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta)
    assert policy.config.action_dim == 6 and policy.config.state_dim == 6
    assert policy.config.resolved_gripper_dim is None  # 6 joint positions: no binary gripper
    pre, post = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    assert not any(type(s).__name__ == "BinarizeGripperStep" for s in post.steps)

    delta = {"observation.state": [i / 30 for i in range(-15, 1)], "action": [i / 30 for i in range(8)]}
    dataset = LeRobotDataset("local/so100_like", root=root, delta_timestamps=delta)
    batch = pre(torch.utils.data.default_collate([dataset[5], dataset[30]]))
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)

    policy.save_pretrained(tmp_path / "ckpt")
    loaded = DSVLAPolicy.from_pretrained(tmp_path / "ckpt")
    obs = {"observation.images.front": torch.rand(3, 32, 32), "observation.state": torch.zeros(6),
           "task": "pick up the cube"}  # fmt: skip
    policy.reset()
    loaded.reset()
    action = post(loaded.select_action(pre(dict(obs))))
    assert action.shape == (1, 6)
    torch.testing.assert_close(action, post(policy.select_action(pre(dict(obs)))))


def test_explicit_gripper_dim_outside_the_action_is_a_clear_error(backbone):
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = tiny_config(backbone, gripper_dim=6)
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    with pytest.raises(ValueError, match=r"gripper_dim=6 is outside the action's 6 dims.*leave it unset"):
        config.validate_features()


def test_integrate_update_leaves_the_gripper_out_and_fits_any_dims():
    states = torch.randn(1, 4, 6)
    actions = torch.randn(1, 2, 6)
    new = update_state_history(actions, states, "integrate", gain=1.0, gripper_dim=None)
    torch.testing.assert_close(new[:, -1], states[:, -1] + actions.sum(dim=1))
    short = update_state_history(torch.randn(1, 2, 7), torch.randn(1, 4, 3), "overwrite")
    assert short.shape == (1, 4, 3)


def test_policy_package_exports_lerobot_names():
    from lerobot_dsvla.policies import dsvla

    assert {"DSVLAConfig", "DSVLAPolicy", "make_dsvla_pre_post_processors"} <= set(dsvla.__all__)
    assert dsvla.DSVLAPolicy is DSVLAPolicy
    assert callable(dsvla.make_dsvla_pre_post_processors)


def test_dynamics_hook_receives_each_prediction_and_the_recorder_writes_it(backbone, tmp_path):
    from lerobot_dsvla.benchmark.dynamics_recorder import DynamicsRecorder

    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, n_action_steps=2))
    assert not policy.record_dynamics

    class Collect:
        def __init__(self):
            self.episodes, self.steps = 0, []

        def start_episode(self):
            self.episodes += 1

        def add(self, step, dynamics):
            self.steps.append((step, sorted(dynamics)))

    collect = Collect()
    handle = policy.register_dynamics_hook(collect)
    recorder = DynamicsRecorder(tmp_path)
    policy.register_dynamics_hook(recorder)
    assert policy.record_dynamics
    batch = random_batch(batch_size=1)
    policy.reset()
    for step in range(4):
        policy.select_action(observation(batch, step))
    policy.reset()  # ends the episode: the recorder writes it
    assert collect.episodes == 2
    assert [s for s, _ in collect.steps] == [0, 2]  # one prediction per 2 executed actions
    assert collect.steps[0][1] == ["dendrite_abs_mean", "firing_rate", "gate_mean", "membrane_abs_mean"]
    rows = [json.loads(line) for line in next(tmp_path.glob("dynamics-pid*.jsonl")).read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["steps"] == [0, 2] and rows[0]["episode"] == 0
    assert len(rows[0]["firing_rate"]) == 2 and len(rows[0]["firing_rate"][0]) == 3  # steps x layers
    handle.remove()
    recorder_handle_count = len(policy._dynamics_hooks)
    assert recorder_handle_count == 1


def test_record_dynamics_dir_points_to_the_hook():
    with pytest.raises(ValueError, match="register_dynamics_hook"):
        DSVLAConfig(record_dynamics_dir="somewhere")


def test_truncated_weights_name_the_file(policy, tmp_path):
    from lerobot_dsvla.policies.dsvla.checkpoint_files import CheckpointError

    policy.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=rf"{weights}.*truncated"):
        DSVLAPolicy.from_pretrained(tmp_path)
