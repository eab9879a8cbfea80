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
from collections import OrderedDict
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
    cause = f"({type(err).__name__}: {err})"
    if Path(model_name).expanduser().exists():
        return VLMLoadError(
            f"Could not load the VLM from the folder {model_name!r} {cause}. It must hold a Hugging Face "
            "image-text-to-text model and its processor (config.json, weights, tokenizer, preprocessor)."
        )
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(model_name)
        hub = (
            "with HF_HUB_OFFLINE set, only the local Hugging Face cache was searched"
            if offline
            else "it could not be fetched from the Hugging Face Hub"
        )
        where = f"there is no folder of that name (from {Path.cwd()}), and as a Hub id {hub}"
        download = (
            f"; to use it as a Hub model offline, run `huggingface-cli download {model_name}` on a "
            "connected machine and copy the cache (HF_HOME)"
        )
    except HFValidationError:
        where, download = f"there is no folder of that name (from {Path.cwd()})", ""
    return VLMLoadError(
        f"Could not load the VLM {model_name!r}: {where} {cause}. If it is meant to be a local folder (as "
        f"the tiny CPU preset's backbone), write it with `lerobot-dsvla-tiny-backbone --output-dir "
        f"{model_name}`; to use another backbone, pass "
        "--policy.vlm_model_name=/path/to/model (or a Hub id, e.g. Qwen/Qwen2.5-VL-3B-Instruct)"
        + download
        + "."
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

    Inputs are prepared on the device the images are on: for Qwen-VL image processors (Qwen2.5-VL,
    Qwen3-VL) the resize, normalisation and patch layout run as torch ops (:func:`qwen_vl_pixel_values`,
    equal to the processor's output), and each instruction's tokenised chat turn is computed once by
    the processor and then reused. Other processors go through the processor on the CPU.

    Args:
        model: An image-text-to-text model (e.g. ``Qwen2_5_VLForConditionalGeneration``).
        processor: Its processor (tokenizer, chat template, image processor).
        layers: Indices into the tuple of hidden states (embeddings first, ``-1`` = last layer).
        image_size: Images are resized to ``image_size`` x ``image_size`` before the processor.
        compute_dtype: If set (e.g. ``torch.bfloat16``), the VLM runs under autocast to this dtype
            whatever the dtype its weights are stored in, and whatever autocast context surrounds it.
        prompt_cache_size: Instructions whose tokenised prompt is kept.
    """

    def __init__(
        self,
        model: nn.Module,
        processor: object,
        layers: list[int],
        image_size: int,
        compute_dtype: torch.dtype | None = None,
        prompt_cache_size: int = 1024,
    ) -> None:
        super().__init__()
        self.model = model
        self.processor = processor
        self.layers = list(layers)
        self.image_size = image_size
        self.compute_dtype = compute_dtype
        self.prompt_cache_size = prompt_cache_size
        self._prompt_cache: OrderedDict[tuple[str, int], dict[str, Tensor]] = OrderedDict()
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
        self.pixels_on_device = (
            _is_qwen_vl_image_processor(image_processor)
            and image_size % (image_processor.patch_size * image_processor.merge_size) == 0
        )

    @property
    def hidden_size(self) -> int:
        return text_hidden_size(self.model)

    def freeze(self, whole: bool, vision_only: bool) -> None:
        """Freeze the whole VLM, or only its vision encoder, and every part the policy never uses.

        Parameters that cannot receive a gradient stay frozen in any case, so the optimizer keeps no
        state for them and DDP has nothing unused to look for: an untied ``lm_head`` (the policy
        reads hidden states, never logits), and the decoder layers (and final norm) after the deepest
        selected hidden state. Trainable parameters are kept in float32, the master weights AdamW
        updates (bf16 weights lose most updates at lr 1e-5); frozen ones keep their storage dtype.
        """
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
        for module in self.unused_modules():
            module.requires_grad_(False)
        for param in self.model.parameters():
            if param.requires_grad and param.dtype != torch.float32:
                param.data = param.data.float()

    def unused_modules(self) -> list[nn.Module]:
        """Modules of the VLM whose output never reaches the selected hidden states."""
        unused: list[nn.Module] = []
        output = self.model.get_output_embeddings() if hasattr(self.model, "get_output_embeddings") else None
        embeddings = (
            self.model.get_input_embeddings() if hasattr(self.model, "get_input_embeddings") else None
        )
        if output is not None and (embeddings is None or output.weight is not embeddings.weight):
            unused.append(output)
        decoder = _text_decoder(self.model)
        if decoder is not None:
            layers = decoder.layers
            num_states = len(layers) + 1
            deepest = max(i % num_states for i in self.layers)
            # hidden_states[k] (k < L) is the input of layer k; hidden_states[L] is norm(last layer).
            if deepest < len(layers):
                unused.extend(layers[deepest:])
                norm = getattr(decoder, "norm", None)
                if isinstance(norm, nn.Module):
                    unused.append(norm)
        return unused

    def build_inputs(self, images: list[Tensor], instructions: list[str]) -> dict[str, Tensor]:
        """Tokenise the chat turns and process the images, on the images' device.

        Args:
            images: One tensor per camera, each [B, 3, H, W] float in [0, 1].
            instructions: B task strings.
        """
        batch = images[0].shape[0]
        if len(instructions) != batch:
            raise ValueError(f"Got {len(instructions)} instructions for a batch of {batch} observations.")
        resized = self.resize(images)
        if not self.pixels_on_device:
            return self.processor_inputs(resized, instructions)
        device = resized[0].device
        # [B, cameras, 3, H, W] -> images in the processor's order: sample by sample, cameras in order.
        stacked = torch.stack(resized, dim=1).flatten(0, 1)
        pixel_values, grid = qwen_vl_pixel_values(stacked, self.processor.image_processor)
        prompts = [self._prompt(text, len(images)) for text in instructions]
        inputs = _pad_prompts(prompts, self.processor.tokenizer, device)
        inputs["pixel_values"] = pixel_values
        inputs["image_grid_thw"] = grid.to(device).repeat(stacked.shape[0], 1)
        return inputs

    def resize(self, images: list[Tensor]) -> list[Tensor]:
        """The cameras as float [B, 3, image_size, image_size] in [0, 1] (bilinear resize if needed)."""
        size = (self.image_size, self.image_size)
        resized = [
            nn.functional.interpolate(img.float(), size=size, mode="bilinear", align_corners=False)
            if tuple(img.shape[-2:]) != size
            else img.float()
            for img in images
        ]
        return [img.clamp(0.0, 1.0) for img in resized]

    def processor_inputs(self, images: list[Tensor], instructions: list[str]) -> dict[str, Tensor]:
        """The Hugging Face processor's inputs for ``images`` (already resized) on the CPU."""
        images = [img.cpu() for img in images]
        texts = [self._chat_text(text, len(images)) for text in instructions]
        per_sample = [[img[b] for img in images] for b in range(images[0].shape[0])]
        inputs = self.processor(
            text=texts, images=per_sample, return_tensors="pt", padding=True, do_rescale=False
        )
        return dict(inputs)

    def _chat_text(self, instruction: str, num_images: int) -> str:
        content = [{"type": "image"} for _ in range(num_images)]
        return self.processor.apply_chat_template(
            [{"role": "user", "content": [*content, {"type": "text", "text": instruction}]}],
            add_generation_prompt=False,
            tokenize=False,
        )

    def _prompt(self, instruction: str, num_images: int) -> dict[str, Tensor]:
        """The processor's text outputs (1-D, unpadded) for one instruction, computed once.

        The token ids of a turn depend on the instruction and on the number and size of the images
        only (each image becomes a fixed count of image tokens), so the processor runs once on blank
        images of the right size and its text outputs are kept.
        """
        key = (instruction, num_images)
        cached = self._prompt_cache.get(key)
        if cached is not None:
            self._prompt_cache.move_to_end(key)
            return cached
        blank = [torch.zeros(1, 3, self.image_size, self.image_size) for _ in range(num_images)]
        full = self.processor_inputs(blank, [instruction])
        prompt = {k: v[0] for k, v in full.items() if k not in ("pixel_values", "image_grid_thw")}
        self._prompt_cache[key] = prompt
        if len(self._prompt_cache) > self.prompt_cache_size:
            self._prompt_cache.popitem(last=False)
        return prompt

    def forward(self, images: list[Tensor], instructions: list[str]) -> tuple[list[Tensor], Tensor]:
        """Run the VLM.

        Returns:
            The selected hidden states, each [B, L, hidden_size], and the attention mask [B, L]
            (True for real tokens).
        """
        device = next(self.model.parameters()).device
        images = [img.to(device) for img in images]
        inputs = {k: v.to(device) for k, v in self.build_inputs(images, instructions).items()}
        # The base model gives the hidden states without computing vocabulary logits.
        base = getattr(self.model, "model", self.model)
        with torch.autocast(
            device.type, dtype=self.compute_dtype or torch.float32, enabled=self.compute_dtype is not None
        ):
            outputs = base(**inputs, output_hidden_states=True, return_dict=True)
        hidden = [outputs.hidden_states[i] for i in self.layers]
        return hidden, inputs["attention_mask"].bool()


def _is_qwen_vl_image_processor(image_processor: object) -> bool:
    """Whether the image processor is Qwen-VL's (resize, normalise, patchify), which torch reproduces."""
    names = {cls.__name__ for cls in type(image_processor).__mro__}
    needed = ("patch_size", "temporal_patch_size", "merge_size", "image_mean", "image_std")
    return any(n.startswith("Qwen2VLImageProcessor") for n in names) and all(
        getattr(image_processor, a, None) is not None for a in needed
    )


def qwen_vl_pixel_values(images: Tensor, image_processor: object) -> tuple[Tensor, Tensor]:
    """Qwen-VL's image preprocessing in torch, on the images' device, for images already at size.

    Reproduces ``Qwen2VLImageProcessor`` for float images in [0, 1] whose sides are multiples of
    ``patch_size * merge_size`` and whose pixel count lies within the processor's bounds (so its
    resize keeps them as they are): with the PIL backend, the 8-bit round trip of its resize
    (``floor(255 x) / 255``, as PIL stores uint8); then normalise with the processor's mean and std,
    repeat each image ``temporal_patch_size`` times, and lay the patches out merge-window by
    merge-window.

    Args:
        images: ``[N, 3, H, W]`` float in [0, 1].
        image_processor: The Qwen-VL image processor whose settings to follow.

    Returns:
        ``pixel_values`` ``[N * (H / p) * (W / p), 3 * t * p * p]`` and the grid ``[1, 3]`` =
        ``(1, H / p, W / p)`` of one image.
    """
    p = int(image_processor.patch_size)
    t = int(image_processor.temporal_patch_size)
    m = int(image_processor.merge_size)
    n, c, h, w = images.shape
    if h % (p * m) or w % (p * m):
        raise ValueError(f"Image sides must be multiples of patch_size * merge_size = {p * m}, got {h}x{w}.")
    x = images.float()
    if _uses_pil(image_processor) and getattr(image_processor, "do_resize", True):
        # transformers' PIL resize: float64 x * 255 cast to float32, truncated to uint8, then * (1 / 255).
        x = (x.double() * 255).float().floor().clamp(0, 255).double().mul(1 / 255).float()
    if getattr(image_processor, "do_normalize", True):
        mean = torch.as_tensor(image_processor.image_mean, dtype=x.dtype, device=x.device).view(1, c, 1, 1)
        std = torch.as_tensor(image_processor.image_std, dtype=x.dtype, device=x.device).view(1, c, 1, 1)
        x = (x - mean) / std
    gh, gw = h // p, w // p
    x = x.unsqueeze(1).expand(n, t, c, h, w)
    x = x.reshape(n, 1, t, c, gh // m, m, p, gw // m, m, p).permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)
    pixel_values = x.reshape(n * gh * gw, c * t * p * p)
    return pixel_values, torch.tensor([[1, gh, gw]], dtype=torch.long)


def _uses_pil(image_processor: object) -> bool:
    return any(cls.__name__.endswith("Pil") for cls in type(image_processor).__mro__)


def _pad_prompts(
    prompts: list[dict[str, Tensor]], tokenizer: object, device: torch.device
) -> dict[str, Tensor]:
    """Stack per-sample text inputs into a batch, padded as the tokenizer pads (side and id)."""
    length = max(int(p["input_ids"].shape[0]) for p in prompts)
    left = getattr(tokenizer, "padding_side", "right") == "left"
    pad_values = {"input_ids": int(tokenizer.pad_token_id or 0)}
    out: dict[str, Tensor] = {}
    for key in prompts[0]:
        rows = []
        for prompt in prompts:
            row = prompt[key].to(device)
            pad = row.new_full((length - row.shape[0],), pad_values.get(key, 0))
            rows.append(torch.cat([pad, row] if left else [row, pad]))
        out[key] = torch.stack(rows)
    return out


def _text_decoder(model: nn.Module) -> nn.Module | None:
    """The language model's decoder (the module holding ``layers`` and ``norm``), if found."""
    base = getattr(model, "model", model)
    for candidate in (getattr(base, "language_model", None), base):
        if candidate is not None and isinstance(getattr(candidate, "layers", None), nn.ModuleList):
            return candidate
    return None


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
