"""The vision-language backbone of DS-VLA, on Hugging Face ``transformers``.

Any image-text-to-text model that ``AutoModelForImageTextToText`` and ``AutoProcessor`` load works
(Qwen2.5-VL and Qwen3-VL among them): the cameras and the instruction go in as one user turn of
the model's chat template, and the selected hidden states come out. Loading uses safetensors only
and never runs code shipped with a model unless ``trust_remote_code`` is set.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

# What `PreTrainedPolicy.push_model_to_hub` uploads (its allow_patterns).
HUB_UPLOADED_SUFFIXES = (".json", ".safetensors", ".yaml", ".md")

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


class VLMLoadError(RuntimeError):
    """The VLM could not be loaded (unknown id, not cached while offline, unsupported model)."""


def _torch_dtype(name: str) -> torch.dtype | str:
    if name == "auto":
        return "auto"
    if name not in _DTYPES:
        raise ValueError(f"vlm_torch_dtype must be 'auto' or one of {sorted(_DTYPES)}, got {name!r}.")
    return _DTYPES[name]


def _load_error(model_name: str, err: Exception) -> VLMLoadError:
    offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False")
    where = (
        "it is not a local folder and, with HF_HUB_OFFLINE set, only the local Hugging Face cache is searched"
        if offline
        else "it is not a local folder and could not be fetched from the Hugging Face Hub"
    )
    return VLMLoadError(
        f"Could not load the VLM {model_name!r}: {where} ({type(err).__name__}: {err}). "
        "Check the id (e.g. 'Qwen/Qwen2.5-VL-3B-Instruct'), or provide the model locally: download it "
        f"on a connected machine with `huggingface-cli download {model_name}` and copy the cache "
        "(HF_HOME), or pass a folder with --policy.vlm_model_name=/path/to/model. For an offline smoke "
        "test, `lerobot-dsvla-tiny-backbone --output-dir DIR` writes a tiny random backbone."
    )


def load_vlm(
    model_name: str,
    *,
    revision: str | None = None,
    torch_dtype: str = "auto",
    trust_remote_code: bool = False,
    weights: bool = True,
    image_backend: str = "pil",
) -> tuple[nn.Module, object]:
    """Load an image-text-to-text model and its processor.

    Args:
        model_name: Hub id or local folder.
        revision: Optional Hub revision.
        torch_dtype: "auto" or a dtype name.
        trust_remote_code: Allow code shipped with the model to run.
        weights: Load pretrained weights; False builds the architecture from its config only (used
            when a DS-VLA checkpoint already holds the weights).
        image_backend: Image-processor backend: "pil" (measured here about 15x faster than
            "torchvision" for two small images on a CPU) or "torchvision"; "auto" keeps the
            processor's default.

    Returns:
        The model and its processor.

    Raises:
        VLMLoadError: If the model or processor cannot be found or loaded.
    """
    from transformers import AutoConfig, AutoModelForImageTextToText, AutoProcessor

    dtype = _torch_dtype(torch_dtype)
    common = {"revision": revision, "trust_remote_code": trust_remote_code}
    try:
        if weights:
            model = AutoModelForImageTextToText.from_pretrained(
                model_name, dtype=dtype, use_safetensors=True, **common
            )
        else:
            config = AutoConfig.from_pretrained(model_name, **common)
            model = AutoModelForImageTextToText.from_config(
                config, dtype=None if dtype == "auto" else dtype, trust_remote_code=trust_remote_code
            )
        processor = AutoProcessor.from_pretrained(model_name, **common)
        if image_backend != "auto" and hasattr(processor, "image_processor"):
            from transformers import AutoImageProcessor

            processor.image_processor = AutoImageProcessor.from_pretrained(
                model_name, backend=image_backend, **common
            )
    except (OSError, ValueError, KeyError) as err:
        raise _load_error(model_name, err) from err
    if not hasattr(processor, "apply_chat_template") or not hasattr(processor, "image_processor"):
        raise VLMLoadError(
            f"{model_name!r} loaded a {type(processor).__name__}, which is not an image-text processor. "
            "DS-VLA needs an image-text-to-text model such as Qwen/Qwen2.5-VL-3B-Instruct."
        )
    return model, processor


def text_hidden_size(model: nn.Module) -> int:
    """Width of the language model's hidden states."""
    config = model.config
    text_config = getattr(config, "text_config", None) or config
    return int(text_config.hidden_size)


class VLMBackbone(nn.Module):
    """Encode camera images and an instruction into the VLM's selected hidden states.

    Args:
        model: An image-text-to-text model (e.g. ``Qwen2_5_VLForConditionalGeneration``).
        processor: Its processor (tokenizer, chat template, image processor).
        layers: Indices into the tuple of hidden states (embeddings first, ``-1`` = last layer).
        image_size: Images are resized to ``image_size`` x ``image_size`` before the processor.
    """

    def __init__(self, model: nn.Module, processor: object, layers: list[int], image_size: int) -> None:
        super().__init__()
        self.model = model
        self.processor = processor
        self.layers = list(layers)
        self.image_size = image_size
        _patch_convs_as_matmul(model)
        num_states = int((getattr(model.config, "text_config", None) or model.config).num_hidden_layers)
        for layer in self.layers:
            if not -(num_states + 1) <= layer <= num_states:
                raise ValueError(
                    f"vlm_layers entry {layer} is out of range: the VLM has {num_states} layers, so hidden "
                    f"states are indexed {-(num_states + 1)}..{num_states} (0 = embeddings, -1 = last)."
                )
        # The processor must not resize again, nor cap 224x224 images below their size.
        image_processor = processor.image_processor
        pixels = image_size * image_size
        for attr in ("min_pixels", "max_pixels"):
            if hasattr(image_processor, attr):
                setattr(image_processor, attr, pixels)
        if isinstance(getattr(image_processor, "size", None), dict):
            image_processor.size = {"shortest_edge": pixels, "longest_edge": pixels}

    @property
    def hidden_size(self) -> int:
        return text_hidden_size(self.model)

    def freeze(self, whole: bool, vision_only: bool) -> None:
        """Freeze the whole VLM, or only its vision encoder."""
        if whole:
            self.model.requires_grad_(False)
        elif vision_only:
            vision = _vision_tower(self.model)
            if vision is None:
                raise ValueError(
                    f"freeze_vision_tower: no vision tower found in {type(self.model).__name__} "
                    "(looked for `.visual`, `.vision_tower`, `.vision_model`)."
                )
            vision.requires_grad_(False)

    def build_inputs(self, images: list[Tensor], instructions: list[str]) -> dict[str, Tensor]:
        """Tokenise the chat turns and process the images.

        Args:
            images: One tensor per camera, each [B, 3, H, W] float in [0, 1].
            instructions: B task strings.
        """
        batch = images[0].shape[0]
        if len(instructions) != batch:
            raise ValueError(f"Got {len(instructions)} instructions for a batch of {batch} observations.")
        size = (self.image_size, self.image_size)
        resized = [
            nn.functional.interpolate(img.float(), size=size, mode="bilinear", align_corners=False)
            if tuple(img.shape[-2:]) != size
            else img.float()
            for img in images
        ]
        resized = [img.clamp(0.0, 1.0).cpu() for img in resized]
        content = [{"type": "image"} for _ in images]
        texts = [
            self.processor.apply_chat_template(
                [{"role": "user", "content": [*content, {"type": "text", "text": text}]}],
                add_generation_prompt=False,
                tokenize=False,
            )
            for text in instructions
        ]
        per_sample = [[img[b] for img in resized] for b in range(batch)]
        inputs = self.processor(
            text=texts, images=per_sample, return_tensors="pt", padding=True, do_rescale=False
        )
        return dict(inputs)

    def forward(self, images: list[Tensor], instructions: list[str]) -> tuple[list[Tensor], Tensor]:
        """Run the VLM.

        Returns:
            The selected hidden states, each [B, L, hidden_size], and the attention mask [B, L]
            (True for real tokens).
        """
        device = next(self.model.parameters()).device
        inputs = {k: v.to(device) for k, v in self.build_inputs(images, instructions).items()}
        # The base model gives the hidden states without computing vocabulary logits.
        base = getattr(self.model, "model", self.model)
        outputs = base(**inputs, output_hidden_states=True, return_dict=True)
        hidden = [outputs.hidden_states[i] for i in self.layers]
        return hidden, inputs["attention_mask"].bool()


def _patch_convs_as_matmul(model: nn.Module) -> None:
    """Run the vision tower's patch-embedding convolutions as one matrix product.

    Qwen-VL's patch embedding is a Conv3d whose kernel equals its stride and its input patch, i.e. a
    linear map of the flattened patch. On CPUs PyTorch's Conv3d path for that shape is several times
    slower than the equivalent matmul (measured here: 138 ms of a 212 ms tiny-VLM forward). Same
    weights, same result; other inputs fall back to the convolution.
    """
    for module in model.modules():
        if not isinstance(module, nn.Conv3d):
            continue
        if (
            tuple(module.kernel_size) != tuple(module.stride)
            or any(p != 0 for p in module.padding)
            or module.groups != 1
            or any(d != 1 for d in module.dilation)
        ):
            continue

        def forward(x: Tensor, conv: nn.Conv3d = module) -> Tensor:
            if tuple(x.shape[2:]) != tuple(conv.kernel_size):
                return nn.Conv3d.forward(conv, x)
            out = nn.functional.linear(
                x.reshape(x.shape[0], -1), conv.weight.reshape(conv.out_channels, -1), conv.bias
            )
            return out.view(x.shape[0], conv.out_channels, 1, 1, 1)

        module.forward = forward


def _vision_tower(model: nn.Module) -> nn.Module | None:
    for owner in (getattr(model, "model", None), model):
        if owner is None:
            continue
        for name in ("visual", "vision_tower", "vision_model"):
            module = getattr(owner, name, None)
            if isinstance(module, nn.Module):
                return module
    return None


def save_vlm_files(model: nn.Module, processor: object, directory: str | Path) -> None:
    """Save the VLM's config and processor (not its weights) next to a DS-VLA checkpoint, so the
    checkpoint rebuilds the backbone without the original id being reachable."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    model.config.save_pretrained(directory)
    processor.save_pretrained(directory)
    # LeRobot's Hub push uploads only *.json / *.safetensors / *.yaml / *.md files: keep the chat
    # template in the JSON form transformers still reads, so a pushed checkpoint keeps it.
    jinja = directory / "chat_template.jinja"
    if jinja.is_file():
        (directory / "chat_template.json").write_text(
            json.dumps({"chat_template": jinja.read_text()}, indent=2) + "\n"
        )
        jinja.unlink()
    unsupported = sorted(p.name for p in directory.iterdir() if p.suffix not in HUB_UPLOADED_SUFFIXES)
    if unsupported:
        logger.warning(
            "Files of the VLM processor that LeRobot's Hub push will not upload: %s. The checkpoint "
            "loads locally; from the Hub it needs them in tokenizer.json / *.json form.",
            unsupported,
        )
