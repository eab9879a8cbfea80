"""Write a small, randomly initialised Qwen2.5-VL backbone to a folder, with no download.

The folder holds a real ``transformers`` checkpoint (config, safetensors weights, tokenizer,
image and video processors, chat template), so ``--policy.vlm_model_name=<folder>`` loads it
through exactly the same ``AutoModelForImageTextToText`` / ``AutoProcessor`` path as a Hub id.
It is meant for tests, CI and the offline quickstart: the weights are random, so it carries no
pretrained knowledge, but every code path of the real backbone runs.

Example:
    ```bash
    lerobot-dsvla-tiny-backbone --output-dir outputs/tiny-qwen2_5_vl
    lerobot-train --policy.type=dsvla --policy.vlm_model_name=outputs/tiny-qwen2_5_vl ...
    ```
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

# Qwen's chat template reduced to what the policy uses: user turns made of images and text.
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]

# A small corpus is enough for a byte-level BPE: every byte is in the base alphabet, so any
# instruction tokenises; the merges only shorten common robot-instruction words.
_CORPUS = [
    "pick up the alphabet soup and place it in the basket",
    "put the black bowl on the plate",
    "open the top drawer and put the bowl inside",
    "turn on the stove and put the moka pot on it",
    "pick up the ketchup, the cream cheese, the tomato sauce and the butter",
    "push the plate to the front of the stove",
    "put the wine bottle on top of the cabinet",
    "In: What action should the robot take to complete the task?",
]


@dataclass(frozen=True)
class TinyBackboneSpec:
    """Dimensions of the tiny backbone.

    Attributes:
        text_hidden_size: Width of the language model (and of the hidden states the policy reads).
        text_layers: Number of decoder layers.
        text_heads: Attention heads of the decoder.
        vision_hidden_size: Width of the vision transformer.
        vision_depth: Number of vision blocks.
        vocab_size: Target vocabulary size of the byte-level BPE (special tokens included).
        seed: Seed of the random weights, so two writes give the same checkpoint.
    """

    text_hidden_size: int = 64
    text_layers: int = 2
    text_heads: int = 4
    vision_hidden_size: int = 32
    vision_depth: int = 2
    vocab_size: int = 512
    seed: int = 0


def _build_tokenizer(vocab_size: int):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(_CORPUS, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=SPECIAL_TOKENS[1:],
    )
    fast.chat_template = CHAT_TEMPLATE
    return fast


def _mrope_section(spec: TinyBackboneSpec) -> list[int]:
    """Split of the rotary frequencies over (time, height, width); it must sum to head_dim / 2."""
    half = spec.text_hidden_size // spec.text_heads // 2
    spatial = half * 3 // 8
    return [half - 2 * spatial, spatial, spatial]


def write_tiny_backbone(output_dir: str | Path, spec: TinyBackboneSpec | None = None) -> Path:
    """Write a tiny random Qwen2.5-VL model and its processor to ``output_dir``.

    Args:
        output_dir: Folder to create (or overwrite) with the checkpoint.
        spec: Dimensions; the defaults make a model of a few hundred thousand parameters.

    Returns:
        The folder, ready for ``AutoModelForImageTextToText.from_pretrained``.
    """
    import torch
    from transformers import (
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2_5_VLProcessor,
        Qwen2VLImageProcessor,
        Qwen2VLVideoProcessor,
    )

    spec = spec or TinyBackboneSpec()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)

    tokenizer = _build_tokenizer(spec.vocab_size)
    token_id = tokenizer.convert_tokens_to_ids
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": spec.text_hidden_size,
            "intermediate_size": spec.text_hidden_size * 2,
            "num_hidden_layers": spec.text_layers,
            "num_attention_heads": spec.text_heads,
            "num_key_value_heads": spec.text_heads,
            "max_position_embeddings": 4096,
            "rope_scaling": {"type": "mrope", "mrope_section": _mrope_section(spec)},
            "tie_word_embeddings": True,
        },
        vision_config={
            "depth": spec.vision_depth,
            "hidden_size": spec.vision_hidden_size,
            "intermediate_size": spec.vision_hidden_size * 2,
            "num_heads": 2,
            "out_hidden_size": spec.text_hidden_size,
            "fullatt_block_indexes": [spec.vision_depth - 1],
            "window_size": 112,
        },
        image_token_id=token_id("<|image_pad|>"),
        video_token_id=token_id("<|video_pad|>"),
        vision_start_token_id=token_id("<|vision_start|>"),
        vision_end_token_id=token_id("<|vision_end|>"),
        eos_token_id=token_id("<|im_end|>"),
        pad_token_id=token_id("<|endoftext|>"),
    )
    torch.manual_seed(spec.seed)
    model = Qwen2_5_VLForConditionalGeneration(config)
    model.save_pretrained(output_dir, safe_serialization=True)

    # 224x224 images stay 224x224 (a multiple of patch 14 x merge 2): 64 tokens per image.
    pixels = 224 * 224
    image_processor = Qwen2VLImageProcessor(min_pixels=28 * 28, max_pixels=pixels)
    video_processor = Qwen2VLVideoProcessor()
    processor = Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )
    processor.save_pretrained(output_dir)
    (output_dir / "tiny_backbone.json").write_text(json.dumps(spec.__dict__, indent=2) + "\n")
    return output_dir


def main(argv: list[str] | None = None) -> None:
    """CLI entry point of ``lerobot-dsvla-tiny-backbone``."""
    parser = argparse.ArgumentParser(
        description="Write a tiny randomly initialised Qwen2.5-VL (with tokenizer and processor) "
        "to a folder, for offline tests and the quickstart. No download."
    )
    parser.add_argument("--output-dir", required=True, type=Path, help="Folder to write the checkpoint to.")
    parser.add_argument("--hidden-size", type=int, default=TinyBackboneSpec.text_hidden_size)
    parser.add_argument("--layers", type=int, default=TinyBackboneSpec.text_layers)
    parser.add_argument("--seed", type=int, default=TinyBackboneSpec.seed)
    args = parser.parse_args(argv)
    spec = TinyBackboneSpec(text_hidden_size=args.hidden_size, text_layers=args.layers, seed=args.seed)
    path = write_tiny_backbone(args.output_dir, spec)
    print(f"Tiny Qwen2.5-VL backbone written to {path}")


if __name__ == "__main__":
    main()
