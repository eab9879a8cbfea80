"""Write a randomly initialised Qwen2.5-VL backbone to a folder, with no download.

The folder holds a real ``transformers`` checkpoint (config, safetensors weights, tokenizer,
image and video processors, chat template), so ``--policy.vlm_model_name=<folder>`` loads it
through exactly the same ``AutoModelForImageTextToText`` / ``AutoProcessor`` path as a Hub id.
The weights are random, so it carries no pretrained knowledge, but every code path of the real
backbone runs. Two presets:

- ``tiny`` (default): a few hundred thousand parameters, for tests, CI and the offline quickstart;
- ``qwen2_5_vl_3b``: the exact architecture of ``Qwen/Qwen2.5-VL-3B-Instruct`` (3.75 B parameters,
  written in bfloat16: 7.5 GB) with a tokenizer whose special tokens carry Qwen's ids, a stand-in to
  exercise the paper-scale path (memory, speed, multi-process wrapping) without the download.

Example:
    ```bash
    lerobot-dsvla-tiny-backbone --output-dir outputs/tiny-qwen2_5_vl
    lerobot-dsvla-tiny-backbone --preset qwen2_5_vl_3b --output-dir outputs/qwen2_5_vl_3b-random
    lerobot-train --policy.type=dsvla --policy.vlm_model_name=outputs/tiny-qwen2_5_vl ...
    ```
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

MARKER_FILE = "tiny_backbone.json"
PRESETS = ("tiny", "qwen2_5_vl_3b")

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

# Qwen2.5-VL's special tokens in the order of their ids, from 151643 (`<|endoftext|>`) on.
QWEN_SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
QWEN_FIRST_SPECIAL_ID = 151643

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
        tie_word_embeddings: Share the output head's weight with the input embeddings (as
            Qwen2.5-VL-3B does); False gives a separate ``lm_head`` (as the 7B has).
    """

    text_hidden_size: int = 64
    text_layers: int = 2
    text_heads: int = 4
    vision_hidden_size: int = 32
    vision_depth: int = 2
    vocab_size: int = 512
    seed: int = 0
    tie_word_embeddings: bool = True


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


def _build_qwen_id_tokenizer(vocab_size: int):
    """A byte-level BPE whose special tokens have Qwen2.5-VL's ids (``<|image_pad|>`` = 151655, ...).

    The BPE is trained on the small corpus, then its vocabulary is padded with unreachable filler
    entries up to id 151642, so the special tokens added next land on Qwen's ids and a model
    configured with Qwen's token ids sees exactly the ids it expects.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    trained = Tokenizer(models.BPE())
    trained.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False
    )
    trained.train_from_iterator(_CORPUS, trainer=trainer)
    model = json.loads(trained.to_str())["model"]
    vocab: dict[str, int] = dict(model["vocab"])
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    for i in range(len(vocab), QWEN_FIRST_SPECIAL_ID):
        vocab[f"<|filler_{i}|>"] = i
    tokenizer = Tokenizer(models.BPE(vocab=vocab, merges=merges))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    tokenizer.add_special_tokens(QWEN_SPECIAL_TOKENS)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        bos_token="<|endoftext|>",
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=QWEN_SPECIAL_TOKENS[1:],
    )
    fast.chat_template = CHAT_TEMPLATE
    return fast


def _mrope_section(spec: TinyBackboneSpec) -> list[int]:
    """Split of the rotary frequencies over (time, height, width); it must sum to head_dim / 2."""
    half = spec.text_hidden_size // spec.text_heads // 2
    spatial = half * 3 // 8
    return [half - 2 * spatial, spatial, spatial]


def _prepare_folder(output_dir: Path, overwrite: bool) -> None:
    """Create ``output_dir``; refuse a non-empty one unless ``overwrite`` and it holds a backbone of ours."""
    if output_dir.exists() and not output_dir.is_dir():
        raise NotADirectoryError(f"--output-dir {output_dir} exists and is not a folder.")
    if output_dir.is_dir() and any(output_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"--output-dir {output_dir} is not empty. Choose an empty or new folder, or pass "
                "--overwrite to replace a backbone written there before by this command."
            )
        if not (output_dir / MARKER_FILE).is_file():
            raise FileExistsError(
                f"--output-dir {output_dir} is not empty and holds no {MARKER_FILE}, so it was not written "
                "by lerobot-dsvla-tiny-backbone; refusing to delete it even with --overwrite. Choose an "
                "empty or new folder."
            )
        shutil.rmtree(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)


def _save_processor(output_dir: Path, tokenizer: object, min_pixels: int, max_pixels: int) -> None:
    from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor, Qwen2VLVideoProcessor

    processor = Qwen2_5_VLProcessor(
        image_processor=Qwen2VLImageProcessor(min_pixels=min_pixels, max_pixels=max_pixels),
        tokenizer=tokenizer,
        video_processor=Qwen2VLVideoProcessor(),
        chat_template=CHAT_TEMPLATE,
    )
    processor.save_pretrained(output_dir)


def write_tiny_backbone(
    output_dir: str | Path, spec: TinyBackboneSpec | None = None, *, overwrite: bool = False
) -> Path:
    """Write a tiny random Qwen2.5-VL model and its processor to ``output_dir``.

    Args:
        output_dir: Folder to create; it must be empty unless ``overwrite``.
        spec: Dimensions; the defaults make a model of a few hundred thousand parameters.
        overwrite: Replace a backbone this tool wrote there before.

    Returns:
        The folder, ready for ``AutoModelForImageTextToText.from_pretrained``.

    Raises:
        FileExistsError: If the folder is not empty (and ``overwrite`` is off, or the folder holds
            something else than a backbone written by this tool).
    """
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    spec = spec or TinyBackboneSpec()
    output_dir = Path(output_dir)
    _prepare_folder(output_dir, overwrite)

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
            "tie_word_embeddings": spec.tie_word_embeddings,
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
        tie_word_embeddings=spec.tie_word_embeddings,
    )
    torch.manual_seed(spec.seed)
    model = Qwen2_5_VLForConditionalGeneration(config)
    model.save_pretrained(output_dir, safe_serialization=True)

    # 224x224 images stay 224x224 (a multiple of patch 14 x merge 2): 64 tokens per image.
    _save_processor(output_dir, tokenizer, min_pixels=28 * 28, max_pixels=224 * 224)
    (output_dir / MARKER_FILE).write_text(json.dumps({"preset": "tiny", **asdict(spec)}, indent=2) + "\n")
    return output_dir


def qwen2_5_vl_3b_config() -> object:
    """The architecture of ``Qwen/Qwen2.5-VL-3B-Instruct`` (its public ``config.json``) as a config."""
    from transformers import Qwen2_5_VLConfig

    special = {name: QWEN_FIRST_SPECIAL_ID + i for i, name in enumerate(QWEN_SPECIAL_TOKENS)}
    return Qwen2_5_VLConfig(
        text_config={
            "vocab_size": 151_936,
            "hidden_size": 2048,
            "intermediate_size": 11_008,
            "num_hidden_layers": 36,
            "num_attention_heads": 16,
            "num_key_value_heads": 2,
            "hidden_act": "silu",
            "max_position_embeddings": 128_000,
            "max_window_layers": 70,
            "rms_norm_eps": 1e-6,
            "rope_theta": 1_000_000.0,
            "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
            "sliding_window": 32_768,
            "use_sliding_window": False,
            "tie_word_embeddings": True,
            "bos_token_id": special["<|endoftext|>"],
            "eos_token_id": special["<|im_end|>"],
        },
        vision_config={
            "depth": 32,
            "hidden_size": 1280,
            "intermediate_size": 3420,
            "num_heads": 16,
            "hidden_act": "silu",
            "in_channels": 3,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 112,
            "fullatt_block_indexes": [7, 15, 23, 31],
            "out_hidden_size": 2048,
            "tokens_per_second": 2,
        },
        image_token_id=special["<|image_pad|>"],
        video_token_id=special["<|video_pad|>"],
        vision_start_token_id=special["<|vision_start|>"],
        vision_end_token_id=special["<|vision_end|>"],
        bos_token_id=special["<|endoftext|>"],
        eos_token_id=special["<|im_end|>"],
        tie_word_embeddings=True,
    )


def write_qwen2_5_vl_3b_standin(
    output_dir: str | Path, *, seed: int = 0, overwrite: bool = False, vocab_size: int = 512
) -> Path:
    """Write the full-size Qwen2.5-VL-3B-Instruct architecture with random weights (bfloat16).

    The model is built directly in bfloat16 (7.5 GB; no float32 copy is ever made, so peak memory
    stays near 8-10 GB) and saved in 2 GB shards. The tokenizer is a local byte-level BPE whose
    special tokens have Qwen's ids; the image processor has Qwen's settings.

    Args:
        output_dir: Folder to create; it must be empty unless ``overwrite``.
        seed: Seed of the random weights.
        overwrite: Replace a backbone this tool wrote there before.
        vocab_size: Size of the trained part of the BPE (the rest of the 151,643 ordinary ids are
            unreachable filler entries).

    Returns:
        The folder.
    """
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    output_dir = Path(output_dir)
    _prepare_folder(output_dir, overwrite)
    tokenizer = _build_qwen_id_tokenizer(vocab_size)
    config = qwen2_5_vl_3b_config()
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration._from_config(config, dtype=torch.bfloat16)
    model.save_pretrained(output_dir, safe_serialization=True, max_shard_size="2GB")
    n_params = sum(p.numel() for p in model.parameters())
    del model
    # Qwen2.5-VL's own preprocessor_config.json bounds (the policy sets both to image_size**2).
    _save_processor(output_dir, tokenizer, min_pixels=3136, max_pixels=12_845_056)
    marker = {"preset": "qwen2_5_vl_3b", "seed": seed, "dtype": "bfloat16", "parameters": n_params}
    (output_dir / MARKER_FILE).write_text(json.dumps(marker, indent=2) + "\n")
    return output_dir


def main(argv: list[str] | None = None) -> None:
    """CLI entry point of ``lerobot-dsvla-tiny-backbone``."""
    parser = argparse.ArgumentParser(
        description="Write a randomly initialised Qwen2.5-VL (with tokenizer and processor) to a folder, "
        "for offline tests, the quickstart, or (--preset qwen2_5_vl_3b) the full-size architecture. "
        "No download.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--output-dir", required=True, type=Path, help="Folder to write the checkpoint to.")
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default="tiny",
        help="tiny: a few hundred thousand parameters; qwen2_5_vl_3b: Qwen2.5-VL-3B-Instruct's exact "
        "architecture (3.75 B parameters, 7.5 GB of bfloat16 weights, about 10 GB of RAM to write).",
    )
    parser.add_argument(
        "--hidden-size", type=int, default=TinyBackboneSpec.text_hidden_size, help="tiny only"
    )
    parser.add_argument("--layers", type=int, default=TinyBackboneSpec.text_layers, help="tiny only")
    parser.add_argument("--seed", type=int, default=TinyBackboneSpec.seed)
    parser.add_argument(
        "--overwrite", action="store_true", help="Replace a backbone this command wrote to the folder before."
    )
    args = parser.parse_args(argv)
    try:
        if args.preset == "qwen2_5_vl_3b":
            path = write_qwen2_5_vl_3b_standin(args.output_dir, seed=args.seed, overwrite=args.overwrite)
        else:
            spec = TinyBackboneSpec(
                text_hidden_size=args.hidden_size, text_layers=args.layers, seed=args.seed
            )
            path = write_tiny_backbone(args.output_dir, spec, overwrite=args.overwrite)
    except (FileExistsError, NotADirectoryError) as err:
        parser.exit(2, f"lerobot-dsvla-tiny-backbone: error: {err}\n")
    print(f"Qwen2.5-VL backbone ({args.preset}, random weights) written to {path}")


if __name__ == "__main__":
    main()
