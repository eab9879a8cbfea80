"""VLM inputs prepared with torch on the images' device equal the Hugging Face processor's; the
backbone trains only what reaches the policy, in float32."""

from __future__ import annotations

import pytest
import torch

from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from lerobot_dsvla.policies.dsvla.vlm_backbone import VLMBackbone, load_vlm, qwen_vl_pixel_values
from lerobot_dsvla.tools.tiny_backbone import TinyBackboneSpec, write_tiny_backbone
from tests.helpers import random_batch, tiny_config

INSTRUCTIONS = ["put the bowl on the plate", "pick up the alphabet soup and place it in the basket"]


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    return write_tiny_backbone(tmp_path_factory.mktemp("vlm_inputs"))


@pytest.fixture(scope="module")
def untied_backbone(tmp_path_factory):
    spec = TinyBackboneSpec(tie_word_embeddings=False, text_layers=3)
    return write_tiny_backbone(tmp_path_factory.mktemp("vlm_untied"), spec)


def camera_images(batch: int, size: int, seed: int) -> list[torch.Tensor]:
    """Two cameras of float pixels in [0, 1] (not on the 8-bit grid, as after a resize)."""
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(batch, 3, size, size, generator=gen) for _ in range(2)]


@pytest.mark.parametrize("image_backend", ["pil", "torchvision"])
def test_device_inputs_equal_the_processor(backbone, image_backend):
    model, processor = load_vlm(str(backbone), image_backend=image_backend)
    vlm = VLMBackbone(model, processor, [-1], image_size=56)
    assert vlm.pixels_on_device
    images = camera_images(batch=2, size=56, seed=0)
    ours = vlm.build_inputs(images, INSTRUCTIONS)
    reference = vlm.processor_inputs(images, INSTRUCTIONS)  # the HF processor on the CPU
    assert sorted(ours) == sorted(reference)
    for key in ("input_ids", "attention_mask", "mm_token_type_ids", "image_grid_thw"):
        assert torch.equal(ours[key], reference[key]), key
    assert reference["attention_mask"][0].sum() < reference["attention_mask"][1].sum()  # padding ran
    torch.testing.assert_close(ours["pixel_values"], reference["pixel_values"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("image_backend", ["pil", "torchvision"])
def test_resized_cameras_match_the_processor(backbone, image_backend):
    """64x64 cameras resized to 56 in torch, then the processor's pixels (the PIL one's 8-bit rounding too)."""
    model, processor = load_vlm(str(backbone), image_backend=image_backend)
    vlm = VLMBackbone(model, processor, [-1], image_size=56)
    gen = torch.Generator().manual_seed(1)
    images = [torch.rand(2, 3, 64, 64, generator=gen) for _ in range(2)]
    ours = vlm.build_inputs(images, INSTRUCTIONS)
    reference = vlm.processor_inputs(vlm.resize(images), INSTRUCTIONS)
    torch.testing.assert_close(ours["pixel_values"], reference["pixel_values"], rtol=0, atol=1e-6)
    assert torch.equal(ours["input_ids"], reference["input_ids"])


def test_pixel_layout_against_a_hand_computed_patch(backbone):
    """Row 0 of pixel_values is the top-left 14x14 patch, channel-major, each frame twice."""
    _, processor = load_vlm(str(backbone), image_backend="torchvision")  # no 8-bit rounding
    ip = processor.image_processor
    image = torch.rand(1, 3, 56, 56, generator=torch.Generator().manual_seed(2))
    pixels, grid = qwen_vl_pixel_values(image, ip)
    assert pixels.shape == (16, 3 * 2 * 14 * 14) and grid.tolist() == [[1, 4, 4]]
    mean = torch.tensor(ip.image_mean).view(3, 1, 1)
    std = torch.tensor(ip.image_std).view(3, 1, 1)
    patch = (image[0, :, :14, :14] - mean) / std  # [3, 14, 14]
    expected = torch.stack([patch, patch], dim=1).flatten()  # channel, then temporal, then rows, cols
    torch.testing.assert_close(pixels[0], expected)
    # Row 1 is the patch to its right inside the same 2x2 merge window.
    right = (image[0, :, :14, 14:28] - mean) / std
    torch.testing.assert_close(pixels[1], torch.stack([right, right], dim=1).flatten())


def test_prompt_is_tokenised_once_per_instruction(backbone):
    model, processor = load_vlm(str(backbone))
    vlm = VLMBackbone(model, processor, [-1], image_size=56)
    images = camera_images(batch=2, size=56, seed=3)
    vlm.build_inputs(images, [INSTRUCTIONS[0], INSTRUCTIONS[0]])
    assert len(vlm._prompt_cache) == 1
    cached = vlm._prompt_cache[(INSTRUCTIONS[0], 2)]["input_ids"]
    vlm.build_inputs(images, [INSTRUCTIONS[0], INSTRUCTIONS[1]])
    assert len(vlm._prompt_cache) == 2
    assert vlm._prompt_cache[(INSTRUCTIONS[0], 2)]["input_ids"] is cached  # reused, not recomputed


def test_forward_gives_the_same_hidden_states_as_the_processor_path(backbone):
    model, processor = load_vlm(str(backbone))
    vlm = VLMBackbone(model, processor, [-1, 1], image_size=56).eval()
    images = camera_images(batch=2, size=56, seed=4)
    with torch.no_grad():
        hidden, mask = vlm(images, INSTRUCTIONS)
        reference = vlm.model.model(**vlm.processor_inputs(images, INSTRUCTIONS), output_hidden_states=True)
    torch.testing.assert_close(hidden[0], reference.hidden_states[-1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(hidden[1], reference.hidden_states[1], rtol=1e-5, atol=1e-5)
    assert mask.dtype == torch.bool and mask.shape == hidden[0].shape[:2]


def test_every_trainable_vlm_parameter_gets_a_gradient(untied_backbone):
    """An untied lm_head and the layers after the deepest selected hidden state are frozen."""
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(untied_backbone, vlm_layers=[-3, -2]))
    vlm = policy.model.vlm
    decoder = vlm.model.model.language_model
    assert not vlm.model.lm_head.weight.requires_grad
    assert not any(p.requires_grad for p in decoder.layers[2].parameters())
    assert not decoder.norm.weight.requires_grad
    assert all(p.requires_grad for p in decoder.layers[1].parameters())
    loss, _ = policy.forward(random_batch(batch_size=2))
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    groups = policy.get_optim_params()
    optimized = {id(p) for g in groups for p in g["params"]}
    assert id(vlm.model.lm_head.weight) not in optimized


def test_trainable_weights_are_float32_frozen_ones_keep_bf16(backbone):
    torch.manual_seed(0)
    policy = DSVLAPolicy(tiny_config(backbone, vlm_torch_dtype="bfloat16", freeze_vision_tower=True))
    model = policy.model.vlm.model
    assert {p.dtype for p in model.model.visual.parameters()} == {torch.bfloat16}
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert trainable and {p.dtype for p in trainable} == {torch.float32}
    loss, _ = policy.forward(random_batch(batch_size=2))
    loss.backward()
    assert torch.isfinite(loss)
