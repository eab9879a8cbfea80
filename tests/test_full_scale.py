"""The paper-scale path on a CPU: the Qwen2.5-VL-3B stand-in's architecture and tokenizer, the
backbone writer's folder rules, precision that trains, and training from a video-encoded dataset."""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_dsvla import DSVLAConfig
from lerobot_dsvla.policies.dsvla.action_heads import build_action_head_from_config
from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from lerobot_dsvla.tools.tiny_backbone import (
    MARKER_FILE,
    _build_qwen_id_tokenizer,
    qwen2_5_vl_3b_config,
    write_tiny_backbone,
)
from tests.helpers import libero_policy_features, random_batch, tiny_config, train_tiny

REPO = Path(__file__).resolve().parents[1]


def load_benchmark(name: str):
    """A script of benchmarks/ as a module, with that folder importable as when the script runs."""
    if str(REPO / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tiny_backbone_cli(*args: str) -> subprocess.CompletedProcess:
    """``lerobot-dsvla-tiny-backbone ARGS`` in this process (its ``main``), with its exit code and output.

    An exception other than the CLI's own exit propagates and fails the test, as a traceback would.
    """
    from lerobot_dsvla.tools.tiny_backbone import main

    stdout, stderr = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            main(list(args))
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else 1
    return subprocess.CompletedProcess(
        ["lerobot-dsvla-tiny-backbone", *args], code, stdout.getvalue(), stderr.getvalue()
    )


# ---- the backbone writer ---------------------------------------------------------------------------


def test_tiny_backbone_refuses_a_non_empty_folder_unless_overwrite(tmp_path):
    folder = tmp_path / "vlm"
    assert tiny_backbone_cli("--output-dir", str(folder)).returncode == 0
    first = (folder / "model.safetensors").read_bytes()
    refused = tiny_backbone_cli("--output-dir", str(folder), "--seed", "1")
    assert refused.returncode == 2 and "is not empty" in refused.stderr and "--overwrite" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert (folder / "model.safetensors").read_bytes() == first  # untouched
    replaced = tiny_backbone_cli("--output-dir", str(folder), "--seed", "1", "--overwrite")
    assert replaced.returncode == 0, replaced.stderr
    assert (folder / "model.safetensors").read_bytes() != first
    assert json.loads((folder / MARKER_FILE).read_text())["seed"] == 1


def test_overwrite_never_deletes_a_folder_the_tool_did_not_write(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    refused = tiny_backbone_cli("--output-dir", str(folder), "--overwrite")
    assert refused.returncode == 2 and "refusing to delete" in refused.stderr
    assert (folder / "notes.txt").read_text() == "keep me"


# ---- the Qwen2.5-VL-3B stand-in ----------------------------------------------------------------------


def qwen2_5_vl_3b_parameter_count() -> int:
    """Qwen2.5-VL-3B-Instruct's parameters counted from its published dimensions, layer by layer."""
    vocab, h, inter, layers, heads, kv_heads = 151_936, 2048, 11_008, 36, 16, 2
    kv = h // heads * kv_heads
    attention = (h * h + h) + 2 * (h * kv + kv) + h * h  # q, k, v with biases; o without
    text = vocab * h + layers * (attention + 3 * h * inter + 2 * h) + h  # tied lm_head adds nothing
    vh, vinter, depth = 1280, 3420, 32
    block = 2 * vh + (vh * 3 * vh + 3 * vh) + (vh * vh + vh) + 2 * (vh * vinter + vinter) + (vinter * vh + vh)
    patch_embed = 3 * 2 * 14 * 14 * vh  # Conv3d without bias
    merged = vh * 4
    merger = vh + (merged * merged + merged) + (merged * 2048 + 2048)
    return text + patch_embed + depth * block + merger


def test_stand_in_has_qwen2_5_vl_3b_architecture():
    from transformers import Qwen2_5_VLForConditionalGeneration

    config = qwen2_5_vl_3b_config()
    text, vision = config.text_config, config.vision_config
    assert (text.hidden_size, text.intermediate_size, text.num_hidden_layers) == (2048, 11_008, 36)
    assert (text.num_attention_heads, text.num_key_value_heads, text.vocab_size) == (16, 2, 151_936)
    assert text.rope_parameters["rope_theta"] == 1e6 and text.rope_parameters["mrope_section"] == [16, 24, 24]
    assert (vision.depth, vision.hidden_size, vision.intermediate_size, vision.num_heads) == (
        32,
        1280,
        3420,
        16,
    )
    assert vision.fullatt_block_indexes == [7, 15, 23, 31] and vision.out_hidden_size == 2048
    assert (vision.window_size, vision.tokens_per_second, vision.temporal_patch_size) == (112, 2, 2)
    with torch.device("meta"):
        model = Qwen2_5_VLForConditionalGeneration(config)
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == qwen2_5_vl_3b_parameter_count()
    assert abs(n_params - 3.75e9) / 3.75e9 < 0.01
    assert model.lm_head.weight is model.get_input_embeddings().weight  # tied, as the 3B


def test_stand_in_tokenizer_uses_qwen_token_ids():
    config = qwen2_5_vl_3b_config()
    tokenizer = _build_qwen_id_tokenizer(512)
    ids = {
        "<|endoftext|>": 151_643,
        "<|im_end|>": 151_645,
        "<|vision_start|>": config.vision_start_token_id,
        "<|vision_end|>": config.vision_end_token_id,
        "<|image_pad|>": config.image_token_id,
        "<|video_pad|>": config.video_token_id,
    }
    assert {t: tokenizer.convert_tokens_to_ids(t) for t in ids} == ids
    assert (config.image_token_id, config.vision_start_token_id) == (151_655, 151_652)
    turn = tokenizer.apply_chat_template(
        [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "put the bowl"}]}],
        tokenize=False,
    )
    encoded = tokenizer(turn).input_ids
    assert 151_655 in encoded and 151_652 in encoded and max(encoded) < config.text_config.vocab_size
    assert tokenizer.decode([i for i in encoded if i < 151_643]).endswith("put the bowl\n")


def test_paper_preset_head_has_the_papers_parameter_count():
    preset = dict(json.loads((REPO / "configs/policy/dsvla_paper.json").read_text())["policy"])
    preset.pop("type")
    inputs, outputs = libero_policy_features(224)
    config = DSVLAConfig(**preset, input_features=inputs, output_features=outputs)
    assert config.dtype == "bfloat16" and config.vlm_torch_dtype == "bfloat16"
    head = build_action_head_from_config(config)
    assert sum(p.numel() for p in head.parameters()) == 17_737_738


def test_memory_model_splits_state_across_gpus():
    bench = load_benchmark("bench_full_scale")
    params = {"total": 3_800_000_000}
    model = bench.memory_model(params, text_tokens=160, image_patches=256)
    ddp, fsdp, zero2 = model["ddp"], model["fsdp_full_shard"], model["zero2"]
    gib = 1024**3
    assert ddp["optimizer_gb"] == round(8 * 3.8e9 / gib, 2)  # two fp32 AdamW moments, replicated
    assert fsdp["optimizer_gb"] == round(8 * 3.8e9 / 8 / gib, 2)  # split 8 ways
    assert fsdp["total_gb"] < zero2["total_gb"] < ddp["total_gb"]
    assert 80 not in ddp["fits_gb"] and 24 in fsdp["fits_gb"]


# ---- precision ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    return write_tiny_backbone(tmp_path_factory.mktemp("vlm"))


def changed_fraction(policy: DSVLAPolicy, lr_steps: int = 1) -> float:
    """Fraction of the trainable VLM elements with a non-zero gradient that one AdamW step changed."""
    params = [p for p in policy.model.vlm.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    with torch.autocast("cpu", dtype=torch.bfloat16):  # what lerobot-train's accelerator opens for bf16
        loss, _ = policy.forward(random_batch(batch_size=2))
    loss.backward()
    touched = [p.grad != 0 for p in params]
    optimizer.step()
    changed = sum(int(((p.detach() != b) & t).sum()) for p, b, t in zip(params, before, touched, strict=True))
    return changed / sum(int(t.sum()) for t in touched)


def test_paper_precision_applies_updates_that_pure_bf16_rounds_away(backbone):
    fields = {"vlm_torch_dtype": "bfloat16", "dtype": "bfloat16", "optimizer_lr_vlm": 1e-5}
    torch.manual_seed(0)
    master = DSVLAPolicy(tiny_config(backbone, **fields))
    assert all(p.dtype == torch.float32 for p in master.parameters() if p.requires_grad)
    assert changed_fraction(master) >= 0.99
    torch.manual_seed(0)
    pure = DSVLAPolicy(tiny_config(backbone, **fields))
    for p in pure.model.vlm.parameters():
        if p.requires_grad:
            p.data = p.data.bfloat16()  # the old behaviour: AdamW on bf16 storage
    assert changed_fraction(pure) < 0.5


def test_head_computes_in_float32_under_bf16_autocast(backbone):
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, dtype="bfloat16"))
    seen: list[torch.dtype] = []
    hook = policy.model.action_head.register_forward_hook(lambda m, i, o: seen.append(o.actions.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = policy.forward(random_batch(batch_size=2))
    hook.remove()
    assert seen and set(seen) == {torch.float32}
    assert loss.dtype == torch.float32


def test_dtype_must_be_a_supported_precision(backbone):
    with pytest.raises(ValueError, match="dtype must be one of"):
        tiny_config(backbone, dtype="float16")


# ---- the public dataset's format ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    bench = load_benchmark("bench_video_loading")
    return bench.write_libero_video_dataset(
        tmp_path_factory.mktemp("video") / "libero_video", n_episodes=2, length=20, image_size=64
    )


def test_video_dataset_loads_the_state_history_and_one_camera_frame(video_dataset, backbone):
    from lerobot.datasets import factory
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/libero_video", root=video_dataset)
    assert meta.video_keys == ["observation.images.image", "observation.images.image2"]
    config = tiny_config(backbone)
    dataset = LeRobotDataset(
        "local/libero_video",
        root=video_dataset,
        delta_timestamps=factory.resolve_delta_timestamps(config, meta),
    )
    item = dataset[35]  # episode 1 (frames 20-39), its 16th frame
    assert item["observation.state"].shape == (16, 8)
    assert item["observation.images.image"].shape == (3, 64, 64)
    assert item["action"].shape == (8, 7)
    # The state history is the dataset's own rows, oldest first; at an episode start the first row repeats.
    plain = LeRobotDataset("local/libero_video", root=video_dataset)
    torch.testing.assert_close(item["observation.state"][-1], plain[35]["observation.state"])
    torch.testing.assert_close(item["observation.state"][0], plain[20]["observation.state"])
    early = dataset[22]["observation.state"]
    torch.testing.assert_close(early[:14], plain[20]["observation.state"].expand(14, 8))
    torch.testing.assert_close(early[-1], plain[22]["observation.state"])


def test_train_from_a_video_dataset(video_dataset, backbone, tmp_path):
    out = tmp_path / "train"
    result = train_tiny(backbone, video_dataset, "local/libero_video", out, batch_size=2)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_image_loading_benchmark_compares_the_three_queries_on_equal_items(tmp_path, capsys):
    bench = load_benchmark("bench_image_loading")
    args = argparse.Namespace(
        episodes=2, length=30, image_size=32, samples=12, seed=0, root=tmp_path / "images", json=False
    )
    result = bench.run(args)
    assert result["identical"] is True
    assert result["frames"] == 60 and result["samples"] == 12
    assert set(result["ms_per_sample"]) == {"lerobot", "view per query", "cached views"}
    assert all(ms > 0 for ms in result["ms_per_sample"].values())
    out = capsys.readouterr().out
    assert "| cached views |" in out and "every item identical to LeRobot's: True" in out
    # The plugin's hook is back in place after the run.
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_dsvla.data import _query_hf_dataset_by_column

    assert DatasetReader._query_hf_dataset is _query_hf_dataset_by_column
