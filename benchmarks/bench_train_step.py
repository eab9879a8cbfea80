"""CPU time of one DS-VLA training step, and of ``select_action``, per action head.

Setting: the tiny CPU preset :data:`lerobot_dsvla.tools.quickstart.TINY_CPU_POLICY` on the tiny random
Qwen2.5-VL backbone (written to a temp folder), LIBERO's feature layout (two 64x64 cameras, 8-d state,
7-d actions), random batches shaped like ``tests.helpers.random_batch``. A training step is
``policy.forward`` (both rounds' L1 loss) + ``backward`` + gradient clipping at the preset's norm +
the preset's AdamW step + ``zero_grad``, as in ``lerobot-train`` minus data loading and the
processor pipeline. The three heads (``dendritic``, ``lif``, ``mlp``) are built from one seed and
timed round-robin in every repeat, so each ratio compares timings taken side by side. Inference is
``select_action`` at batch 1 (``n_action_steps=1``: every call re-plans, two rounds).

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train_step.py --repeats 10
    ```
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:  # for tests.helpers when run as `python benchmarks/bench_train_step.py`
    sys.path.insert(0, str(_REPO))

from bench_common import machine_line, run_and_report  # noqa: E402

from lerobot_dsvla import DSVLAConfig  # noqa: E402
from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy  # noqa: E402
from lerobot_dsvla.tools.quickstart import TINY_CPU_POLICY  # noqa: E402
from lerobot_dsvla.tools.tiny_backbone import write_tiny_backbone  # noqa: E402
from tests.helpers import libero_policy_features, random_batch  # noqa: E402

HEADS: tuple[str, ...] = ("dendritic", "lif", "mlp")


def build_policy(backbone: Path, head_type: str) -> DSVLAPolicy:
    """The tiny CPU policy with ``head_type``, from seed 0."""
    fields = {k: v for k, v in TINY_CPU_POLICY.items() if k != "type"}
    inputs, outputs = libero_policy_features()
    config = DSVLAConfig(
        **{**fields, "head_type": head_type},
        vlm_model_name=str(backbone),
        input_features=inputs,
        output_features=outputs,
    )
    torch.manual_seed(0)
    return DSVLAPolicy(config)


class Trainer:
    """One policy, its optimizer, and a zero-argument training step."""

    def __init__(self, policy: DSVLAPolicy) -> None:
        self.policy = policy
        self.optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
        self.clip = policy.config.optimizer_grad_clip_norm

    def step(self, batch: dict[str, Any]) -> float:
        """Forward, backward, clip, AdamW step, zero_grad; return the loss."""
        self.policy.train()
        loss, _ = self.policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.clip)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return loss.item()


def observation(batch: dict[str, Any]) -> dict[str, Any]:
    """The env-style observation of a batch: current state only."""
    obs = {k: v for k, v in batch.items() if k.startswith("observation.images") or k == "task"}
    obs["observation.state"] = batch["observation.state"][:, -1]
    return obs


def rotate(fns: dict[str, Callable[[], object]], repeats: int, warmup: int) -> dict[str, float]:
    """Median seconds per call of each function, round-robin over them in every repeat."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    """Parse flags, build the three policies, time training and inference, print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed steps per head and batch size")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps per head first")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 16])
    parser.add_argument("--infer-repeats", type=int, default=30, help="timed select_action calls per head")
    parser.add_argument("--image-size", type=int, default=64, help="camera height and width in the batch")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    run_and_report(run, args, args.json)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the three policies, time training and inference, print the table; return the medians."""
    print(machine_line())
    with tempfile.TemporaryDirectory(prefix="dsvla-bench-backbone-") as tmp:
        backbone = write_tiny_backbone(Path(tmp))
        policies = {head: build_policy(backbone, head) for head in HEADS}
    params = {h: sum(p.numel() for p in pol.parameters()) for h, pol in policies.items()}
    head_params = {
        h: sum(p.numel() for p in pol.model.action_head.parameters()) for h, pol in policies.items()
    }
    print(
        "tiny CPU preset (TINY_CPU_POLICY), tiny random Qwen2.5-VL backbone; parameters (whole policy / "
        "head): " + ", ".join(f"{h} {params[h] / 1e6:.2f}M / {head_params[h] / 1e6:.3f}M" for h in HEADS)
    )
    trainers = {head: Trainer(policy) for head, policy in policies.items()}

    train: dict[int, dict[str, float]] = {}
    for batch_size in args.batch_sizes:
        batch = random_batch(batch_size=batch_size, image_size=args.image_size)
        fns = {head: (lambda t=trainer, b=batch: t.step(b)) for head, trainer in trainers.items()}
        train[batch_size] = rotate(fns, args.repeats, args.warmup)

    obs = observation(random_batch(batch_size=1, image_size=args.image_size, seed=1))
    for policy in policies.values():
        policy.reset()
    infer_fns = {head: (lambda p=policy: p.select_action(obs)) for head, policy in policies.items()}
    with torch.no_grad():
        infer = rotate(infer_fns, args.infer_repeats, args.warmup)

    print(
        f"\nTraining step (forward + backward + clip + AdamW), {args.repeats} timed steps per cell after "
        f"{args.warmup} warm-up, median; select_action at batch 1, {args.infer_repeats} timed calls\n"
    )
    cols = "".join(f" B={b} train ms | ratio |" for b in args.batch_sizes)
    print(f"| head |{cols} select_action B=1 ms | ratio |")
    print("|---|" + "---:|---:|" * (len(args.batch_sizes) + 1))
    for head in HEADS:
        cells = "".join(
            f" {train[b][head] * 1e3:.1f} | {train[b][head] / train[b]['dendritic']:.2f} |"
            for b in args.batch_sizes
        )
        print(f"| {head} |{cells} {infer[head] * 1e3:.1f} | {infer[head] / infer['dendritic']:.2f} |")
    return {
        "machine": machine_line(),
        "params": {"policy": params, "head": head_params},
        **{f"batch_{b}": {f"{h}_train_ms": train[b][h] * 1e3 for h in HEADS} for b in args.batch_sizes},
        "select_action_batch_1": {f"{h}_ms": infer[h] * 1e3 for h in HEADS},
    }


if __name__ == "__main__":
    main()
