"""The paper preset at full size: Qwen2.5-VL-3B's architecture (random weights) under DS-VLA.

On a CPU (default) it measures what this machine allows: parameter counts, image tokens per
camera, ``select_action`` at batch 1 and one training step with the VLM frozen in bf16 storage at
batch 1 (the full fine-tune's fp32 weights and optimizer state need about 60 GB), peak RSS, the
precision check (on the tiny backbone: the fraction of trainable VLM elements one AdamW step at
lr 1e-5 changes, the paper preset's precision against pure bf16 weights), and an analytic GPU
memory model of the full fine-tune at batch 32 over 8 GPUs for DDP, FSDP and ZeRO-2.

With ``--device cuda`` it runs the GPU check instead (under 5 minutes on one H100): ``select_action``
latency at batch 1, and a full fine-tune training step's time and peak memory at batch 8, with
and without ``torch.compile`` of the head.

The stand-in comes from ``lerobot-dsvla-tiny-backbone --preset qwen2_5_vl_3b`` (``--backbone DIR``);
without ``--backbone`` it is written to a temporary folder first (about 3.5 min and 9 GB of RAM on a
2-core CPU).

Example:
    ```bash
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_full_scale.py --backbone outputs/qwen2_5_vl_3b-random --json
    .venv/bin/python benchmarks/bench_full_scale.py --device cuda --json   # on a GPU machine
    ```
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:  # for tests.helpers when run as `python benchmarks/bench_full_scale.py`
    sys.path.insert(0, str(_REPO))

from bench_common import machine_line, print_result  # noqa: E402

from lerobot_dsvla import DSVLAConfig  # noqa: E402
from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy  # noqa: E402
from lerobot_dsvla.tools.tiny_backbone import write_qwen2_5_vl_3b_standin, write_tiny_backbone  # noqa: E402
from tests.helpers import libero_policy_features, random_batch  # noqa: E402

PAPER_PRESET = _REPO / "configs" / "policy" / "dsvla_paper.json"
GPU_SIZES_GB = (24, 40, 48, 80, 141)
GIB = 1024**3


def paper_config(backbone: Path, image_size: int = 224, **overrides: Any) -> DSVLAConfig:
    """The paper preset (configs/policy/dsvla_paper.json) on ``backbone`` with LIBERO's features."""
    fields = dict(json.loads(PAPER_PRESET.read_text())["policy"])
    fields.pop("type")
    inputs, outputs = libero_policy_features(image_size)
    fields.update(vlm_model_name=str(backbone), input_features=inputs, output_features=outputs, **overrides)
    return DSVLAConfig(**fields)


def median_ms(fn: Callable[[], object], repeats: int, warmup: int, sync: Callable[[], None]) -> float:
    """Median wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def observation(batch: dict[str, Any]) -> dict[str, Any]:
    """The env-style observation of a batch: current state only."""
    obs = {k: v for k, v in batch.items() if k.startswith("observation.images") or k == "task"}
    obs["observation.state"] = batch["observation.state"][:, -1]
    return obs


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def train_step_fn(policy: DSVLAPolicy, batch: dict[str, Any]) -> Callable[[], float]:
    """One lerobot-train step: forward under the config's autocast, backward, clip, AdamW."""
    config = policy.config
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    device_type = next(policy.parameters()).device.type
    bf16 = config.dtype == "bfloat16"

    def step() -> float:
        policy.train()
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):  # accelerator.autocast()
            loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return loss.item()

    return step


def count_params(policy: DSVLAPolicy) -> dict[str, int]:
    vlm = sum(p.numel() for p in policy.model.vlm.parameters())
    head = sum(p.numel() for p in policy.model.action_head.parameters())
    total = sum(p.numel() for p in policy.parameters())
    return {"vlm": vlm, "head": head, "total": total, "rest": total - vlm - head}


def image_tokens_per_camera(policy: DSVLAPolicy) -> int:
    ip = policy.model.vlm.processor.image_processor
    side = policy.config.image_size // ip.patch_size
    return side * side // (ip.merge_size**2)


# ---- precision -----------------------------------------------------------------------------------


def changed_fraction(backbone: Path, *, pure_bf16: bool, lr: float = 1e-5) -> dict[str, float]:
    """Fraction of trainable VLM elements one AdamW step at ``lr`` changes, on the tiny backbone.

    The policy takes the paper preset's precision fields (``vlm_torch_dtype=bfloat16``,
    ``dtype=bfloat16``: fp32 trainable weights, bf16 autocast). ``pure_bf16`` puts the trainable VLM
    weights back into bf16 storage afterwards, the defect this replaces.

    Returns:
        ``touched``: over the elements whose gradient was non-zero (those an update reaches);
        ``all``: over every trainable element (rows of the token embedding whose token is absent from
        the batch get an exactly-zero gradient in any precision).
    """
    from tests.helpers import tiny_config

    torch.manual_seed(0)
    policy = DSVLAPolicy(
        tiny_config(backbone, vlm_torch_dtype="bfloat16", dtype="bfloat16", optimizer_lr_vlm=lr)
    )
    params = [p for p in policy.model.vlm.parameters() if p.requires_grad]
    if pure_bf16:
        for p in params:
            p.data = p.data.bfloat16()
    before = [p.detach().clone() for p in params]
    config = policy.config
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):  # what accelerator.autocast() opens for bf16
        loss, _ = policy.forward(random_batch(batch_size=2))
    loss.backward()
    touched_masks = [
        p.grad != 0 if p.grad is not None else torch.zeros_like(p, dtype=torch.bool) for p in params
    ]
    torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
    optimizer.step()
    changed = touched = touched_changed = 0
    for p, b, moved in zip(params, before, touched_masks, strict=True):
        diff = p.detach() != b
        changed += int(diff.sum())
        touched += int(moved.sum())
        touched_changed += int((diff & moved).sum())
    total = sum(p.numel() for p in params)
    return {"touched": touched_changed / max(touched, 1), "all": changed / total}


# ---- analytic GPU memory model ---------------------------------------------------------------------


def activation_bytes(per_gpu_batch: int, text_tokens: int, image_patches: int, cameras: int) -> float:
    """Activations kept for backward, bf16, with SDPA/flash attention (no s^2 term).

    Per token and layer, Korthikanti et al. (2022) count ``34 h`` bytes for a GPT block of MLP
    width ``4h``; Qwen's SwiGLU MLP stores its gate, up and product (3 x I) instead of 4h in and out:
    ``(34 - 16) h + 2 * 3 * I`` bytes. Text: 36 layers, h 2048, I 11008. Vision: 32 blocks, h 1280,
    I 3420, ``image_patches`` patches per camera before the 2x2 merge.
    """
    text = per_gpu_batch * text_tokens * 36 * (18 * 2048 + 6 * 11008)
    vision = per_gpu_batch * cameras * image_patches * 32 * (18 * 1280 + 6 * 3420)
    return float(text + vision)


def memory_model(params: dict[str, int], text_tokens: int, image_patches: int) -> dict[str, Any]:
    """GPU memory per device of the paper's full fine-tune (batch 32 over 8 GPUs) by strategy.

    fp32 trainable weights, fp32 gradients and AdamW's two fp32 moments (16 bytes per parameter),
    bf16 autocast compute. DDP replicates all of it and keeps a bucket copy of the gradients
    (``gradient_as_bucket_view=False``, PyTorch's default: 4 bytes); autocast caches a bf16 copy of
    the weights during forward and backward (2 bytes). FSDP (full shard) splits weights, gradients
    and optimizer state 8 ways and gathers one wrapped layer at a time (bf16, two in flight).
    DeepSpeed ZeRO-2 keeps bf16 weights replicated (2 bytes) and splits gradients, the fp32 master
    weights and the moments (2 + 12 bytes) 8 ways (Rajbhandari et al., 2020). Activations as in
    :func:`activation_bytes`; 1.5 GB per GPU for the CUDA context, kernels and allocator slack.
    """
    n_gpus, global_batch = 8, 32
    p = params["total"]
    acts = activation_bytes(global_batch // n_gpus, text_tokens, image_patches, cameras=2)
    overhead = 1.5 * GIB
    largest_unit = 2048 * (2048 + 2 * 256 + 2048) + 3 * 2048 * 11008  # one Qwen2.5-VL decoder layer
    strategies = {
        "ddp": {"weights": 4 * p, "gradients": 4 * p + 4 * p, "optimizer": 8 * p, "bf16_weight_cache": 2 * p},
        "fsdp_full_shard": {
            "weights": 4 * p / n_gpus + 2 * 2 * largest_unit,
            "gradients": 4 * p / n_gpus,
            "optimizer": 8 * p / n_gpus,
            "bf16_weight_cache": 0.0,
        },
        "zero2": {
            "weights": 2 * p + 4 * p / n_gpus,
            "gradients": 2 * p / n_gpus,
            "optimizer": 8 * p / n_gpus,
        },
    }
    out: dict[str, Any] = {
        "setting": f"full fine-tune, global batch {global_batch} over {n_gpus} GPUs "
        f"({global_batch // n_gpus} per GPU), fp32 master weights + AdamW, bf16 compute",
        "activations_gb": round(acts / GIB, 2),
    }
    for name, parts in strategies.items():
        total = sum(parts.values()) + acts + overhead
        out[name] = {
            **{f"{k}_gb": round(v / GIB, 2) for k, v in parts.items()},
            "total_gb": round(total / GIB, 1),
            "fits_gb": [size for size in GPU_SIZES_GB if total / GIB <= size * 0.95],
        }
    return out


# ---- runs --------------------------------------------------------------------------------------------


def cpu_run(backbone: Path, repeats: int) -> dict[str, Any]:
    """Paper preset on the full-size stand-in, VLM frozen in bf16 storage, batch 1."""
    torch.manual_seed(0)
    policy = DSVLAPolicy(paper_config(backbone, freeze_vlm=True, device="cpu"))
    params = count_params(policy)
    tokens = image_tokens_per_camera(policy)
    batch = random_batch(batch_size=1, image_size=224)
    obs = observation(batch)

    def act() -> None:
        policy.reset()
        policy.select_action(obs)

    select_ms = median_ms(act, repeats, 1, lambda: None)
    step = train_step_fn(policy, batch)
    train_ms = median_ms(step, repeats, 1, lambda: None)
    with torch.no_grad():
        text_tokens = int(
            policy.model.vlm.build_inputs([batch[k] for k in policy.config.camera_keys], batch["task"])[
                "attention_mask"
            ].sum()
        )
    return {
        "params": params,
        "image_tokens_per_camera": tokens,
        "sequence_tokens": text_tokens,
        "cpu": {
            "select_action_ms": round(select_ms, 1),
            "train_step_ms": round(train_ms, 1),
            "train_step_setting": "paper preset, VLM frozen in bf16 storage (freeze_vlm=true), batch 1, "
            "bf16 autocast, AdamW on the rest (fp32)",
            "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB, 2),
            "repeats": repeats,
        },
    }


def cuda_run(backbone: Path, repeats: int, batch_size: int) -> dict[str, Any]:
    """The GPU check: select_action at batch 1, full fine-tune step at ``batch_size``, compile or not."""
    device = torch.device("cuda")
    sync = torch.cuda.synchronize
    torch.manual_seed(0)
    policy = DSVLAPolicy(paper_config(backbone, device="cuda")).to(device)
    obs = to_device(observation(random_batch(batch_size=1, image_size=224)), device)
    batch = to_device(random_batch(batch_size=batch_size, image_size=224), device)
    result: dict[str, Any] = {"device": torch.cuda.get_device_name(0), "params": count_params(policy)}
    eager_head = policy.model.action_head
    for compiled in (False, True):
        label = "compiled_head" if compiled else "eager_head"
        try:
            policy.model.action_head = torch.compile(eager_head) if compiled else eager_head

            def act() -> None:
                policy.reset()
                policy.select_action(obs)

            with torch.no_grad():
                select_ms = median_ms(act, repeats, 3, sync)
            step = train_step_fn(policy, batch)
            torch.cuda.reset_peak_memory_stats()
            train_ms = median_ms(step, max(3, repeats // 3), 2, sync)
            result[label] = {
                "select_action_ms_batch_1": round(select_ms, 2),
                f"train_step_ms_batch_{batch_size}": round(train_ms, 1),
                f"peak_memory_gb_batch_{batch_size}": round(torch.cuda.max_memory_allocated() / GIB, 2),
            }
        except Exception as err:  # noqa: BLE001 - report the failure of one variant, keep the others
            result[label] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"}
        torch.cuda.empty_cache()
    policy.model.action_head = eager_head
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--backbone", type=Path, help="folder of the full-size stand-in (else written to a temp dir)"
    )
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (cuda: 20)")
    parser.add_argument("--batch-size", type=int, default=8, help="training batch of the cuda check")
    parser.add_argument("--skip-model", action="store_true", help="only the precision check and memory model")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="dsvla-full-scale-") as tmp:
        tiny = write_tiny_backbone(Path(tmp) / "tiny")
        fp32_master = changed_fraction(tiny, pure_bf16=False)
        pure = changed_fraction(tiny, pure_bf16=True)
        result: dict[str, Any] = {
            "machine": machine_line(),
            "precision": {
                "lr": 1e-5,
                "setting": "tiny backbone, paper preset precision (vlm_torch_dtype=bfloat16, dtype=bfloat16): "
                "fp32 trainable weights, bf16 autocast; one AdamW step",
                "vlm_weights_changed_fraction": round(fp32_master["touched"], 4),
                "vlm_weights_changed_fraction_of_all_trainable": round(fp32_master["all"], 4),
                "pure_bf16_weights_changed_fraction": round(pure["touched"], 4),
                "pure_bf16_weights_changed_fraction_of_all_trainable": round(pure["all"], 4),
            },
        }
        if not args.skip_model:
            backbone = args.backbone
            if backbone is None:
                backbone = write_qwen2_5_vl_3b_standin(Path(tmp) / "qwen2_5_vl_3b")
            if args.device == "cuda":
                result["cuda"] = cuda_run(backbone, max(args.repeats, 20), args.batch_size)
                result["params"] = result["cuda"]["params"]
            else:
                result.update(cpu_run(backbone, args.repeats))
    params = result.get("params") or {"total": 3_754_622_976 + 17_737_738 + 20_000_000}
    patches = (224 // 14) ** 2
    result["gpu_memory_gb"] = memory_model(params, int(result.get("sequence_tokens", 160)), patches)
    print_result(result, args.json)


if __name__ == "__main__":
    main()
