"""Forward latency of the DS-VLA action heads at the paper's dimensions (CPU, ``torch.no_grad``).

One call of a head is one prediction: ``--rounds`` rounds of ``--steps`` internal steps, the spiking
heads carrying their neural state from one round into the next, as the policy runs them. Variants:

- ``dendritic``: :class:`DendriticSpikingHead` (2 branches, gated), multi-step mode: one masked
  synaptic matmul per layer over all ``B * T`` rows, then the elementwise recurrence over ``T``;
- ``per-step``: a reference computing the same thing one step at a time (one synaptic product per
  step, then :func:`dhlif_step`), checked against ``dendritic`` before timing;
- ``pre-masked`` (diagnostic, not a repo code path): ``dendritic`` with ``weight * mask`` formed
  once outside the timed call, to show what that per-call elementwise product costs;
- ``ungated``: the dendritic head without the inhibitory gate;
- ``lif``: the point-neuron head (``num_branches=1``);
- ``mlp-768`` / ``mlp-2048``: :class:`MLPActionHead` at ``in_features`` 768 and 2048.

Variants run round-robin inside each repeat, so every ratio compares timings taken side by side.

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_head.py --repeats 20
    ```
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from bench_common import machine_line, run_and_report
from torch import Tensor, nn

from lerobot_dsvla.neurons.dhlif import dhlif_step
from lerobot_dsvla.policies.dsvla.action_heads import DendriticSpikingHead, MLPActionHead

Runner = Callable[[], Tensor]


def run_head(head: nn.Module, rounds: list[Tensor]) -> Tensor:
    """Run ``head`` over the rounds, carrying its state; return the last round's actions."""
    state = None
    out = None
    for x in rounds:
        out = head(x, state)
        state = out.state
    assert out is not None
    return out.actions


def per_step_reference(head: DendriticSpikingHead, rounds: list[Tensor]) -> Tensor:
    """The head's forward computed one internal step at a time (synaptic product per step).

    Layer by layer through the stack at every step: step ``t`` of layer ``l + 1`` only needs step
    ``t`` of layer ``l``, so the whole stack advances together, as a step-by-step (single-step mode)
    SNN would run. The masked weights are formed once per call, as the multi-step layer does.

    Args:
        head: A spiking head (any number of branches, gated or not).
        rounds: Inputs ``[B, T, D]`` of each round; the state is carried across rounds.

    Returns:
        The last round's actions ``[B, T, action_dim]``.
    """
    B = rounds[0].shape[0]
    layers = list(head.layers)
    states = [layer.initial_state(B, dtype=rounds[0].dtype) for layer in layers]
    actions = None
    for x in rounds:
        weights = [layer.weight * layer.mask for layer in layers]
        params = [ly.step_parameters() for ly in layers]
        T = x.shape[1]
        running = torch.zeros(B, head.hidden_size, dtype=x.dtype)
        outs = []
        for t in range(T):
            h = x[:, t]
            for i, layer in enumerate(layers):
                current = F.linear(h, weights[i], layer.bias).view(B, layer.num_neurons, layer.num_branches)
                gate = torch.sigmoid(layer.gate(h)) if layer.gate is not None else None
                z, states[i] = dhlif_step(current, gate, states[i], params[i])
                h = z
            running = running + states[-1].membrane
            outs.append(head.readout(running / (t + 1)))
        actions = torch.stack(outs, dim=1)
    assert actions is not None
    return actions


def multi_step_premasked(head: DendriticSpikingHead, rounds: list[Tensor], weights: list[Tensor]) -> Tensor:
    """Diagnostic: the multi-step head with ``weight * mask`` formed once, outside the timed call.

    ``DHLIFLayer.forward`` multiplies the full weight matrix by its mask at every call; this variant
    takes the masked weights as given, to show what that elementwise product costs.

    Args:
        head: A spiking head.
        rounds: Inputs ``[B, T, D]`` of each round; the state is carried across rounds.
        weights: ``layer.weight * layer.mask`` of every layer, precomputed.

    Returns:
        The last round's actions ``[B, T, action_dim]``.
    """
    B = rounds[0].shape[0]
    layers = list(head.layers)
    states = [layer.initial_state(B, dtype=rounds[0].dtype) for layer in layers]
    actions = None
    for x in rounds:
        T = x.shape[1]
        h = x
        membranes = []
        for i, layer in enumerate(layers):
            current = F.linear(h, weights[i], layer.bias).view(B, T, layer.num_neurons, layer.num_branches)
            gate = torch.sigmoid(layer.gate(h)) if layer.gate is not None else None
            params = layer.step_parameters()
            spikes, membranes = [], []
            for t in range(T):
                g_t = gate[:, t] if gate is not None else None
                z, states[i] = dhlif_step(current[:, t], g_t, states[i], params)
                spikes.append(z)
                membranes.append(states[i].membrane)
            h = torch.stack(spikes, dim=1)
        u = torch.stack(membranes, dim=1)
        counts = torch.arange(1, T + 1, dtype=u.dtype).view(1, T, 1)
        actions = head.readout(u.cumsum(dim=1) / counts)
    assert actions is not None
    return actions


def check_reference(head: DendriticSpikingHead, rounds: list[Tensor]) -> str:
    """Assert the per-step reference reproduces the multi-step head (spikes and actions)."""
    with torch.no_grad():
        multi = run_head(head, rounds)
        step = per_step_reference(head, rounds)
        premasked = multi_step_premasked(head, rounds, [ly.weight * ly.mask for ly in head.layers])
    torch.testing.assert_close(step, multi, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(premasked, multi, rtol=1e-5, atol=1e-5)
    max_diff = (step - multi).abs().max().item()
    return (
        f"per-step reference == multi-step head (max |diff| of actions {max_diff:.2e}); "
        f"pre-masked diagnostic == head (max |diff| {(premasked - multi).abs().max().item():.2e})"
    )


def time_variants(runners: dict[str, Runner], repeats: int, warmup: int) -> dict[str, float]:
    """Median seconds per call of each runner, round-robin over the variants in every repeat."""
    times: dict[str, list[float]] = {name: [] for name in runners}
    with torch.no_grad():
        for _ in range(warmup):
            for fn in runners.values():
                fn()
        for _ in range(repeats):
            for name, fn in runners.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in times.items()}


class Heads:
    """Every head variant, each built from the same seed."""

    def __init__(self, args: argparse.Namespace) -> None:
        dims = {"in_features": args.in_features, "hidden_size": args.hidden, "num_layers": args.layers}

        def spiking(**kw: object) -> DendriticSpikingHead:
            torch.manual_seed(0)
            return DendriticSpikingHead(**dims, action_dim=7, **kw).eval()

        self.dendritic = spiking(num_branches=2, use_inhibitory_gate=True)
        self.ungated = spiking(num_branches=2, use_inhibitory_gate=False)
        self.lif = spiking(num_branches=1, use_inhibitory_gate=True)
        torch.manual_seed(0)
        self.mlp = MLPActionHead(in_features=args.in_features, action_dim=7).eval()
        torch.manual_seed(0)
        self.mlp_wide = MLPActionHead(in_features=args.wide_in_features, action_dim=7).eval()
        with torch.no_grad():
            self.masked = [ly.weight * ly.mask for ly in self.dendritic.layers]

    def runners(self, rounds: list[Tensor], wide_rounds: list[Tensor], args: argparse.Namespace) -> dict:
        """Zero-argument callables, one per table row, on fixed inputs."""
        return {
            "(a) dendritic, multi-step": lambda: run_head(self.dendritic, rounds),
            "(a') dendritic, weight*mask precomputed (diagnostic)": lambda: multi_step_premasked(
                self.dendritic, rounds, self.masked
            ),
            "(b) dendritic, per-step loop reference": lambda: per_step_reference(self.dendritic, rounds),
            "(c) ungated dendritic": lambda: run_head(self.ungated, rounds),
            "(d) lif (num_branches=1)": lambda: run_head(self.lif, rounds),
            f"(e) mlp, in_features={args.in_features}": lambda: run_head(self.mlp, rounds),
            f"(e) mlp, in_features={args.wide_in_features}": lambda: run_head(self.mlp_wide, wide_rounds),
        }


def main(argv: list[str] | None = None) -> None:
    """Parse flags, check the reference, time every variant per batch size and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per variant and batch size")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls per variant first")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--in-features", type=int, default=768)
    parser.add_argument("--wide-in-features", type=int, default=2048, help="width of the second MLP head")
    parser.add_argument("--hidden", type=int, default=1536, help="neurons per spiking layer")
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--steps", type=int, default=8, help="internal steps (query tokens) per round")
    parser.add_argument("--rounds", type=int, default=2, help="prediction rounds, state carried")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    run_and_report(run, args, args.json)


# Short JSON keys of the table rows (``--json``).
JSON_KEYS = {
    "(a) dendritic, multi-step": "dendritic_ms",
    "(a') dendritic, weight*mask precomputed (diagnostic)": "premasked_ms",
    "(b) dendritic, per-step loop reference": "reference_ms",
    "(c) ungated dendritic": "ungated_ms",
    "(d) lif (num_branches=1)": "lif_ms",
}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Check the reference, time every variant per batch size, print the table; return the medians."""
    print(machine_line())
    print(
        f"heads: {args.in_features} -> {args.layers} x {args.hidden} (x2 branches for dendritic), "
        f"T={args.steps} internal steps x {args.rounds} rounds carrying state; "
        f"{args.repeats} timed calls per cell after {args.warmup} warm-up, median"
    )
    heads = Heads(args)
    gen = torch.Generator().manual_seed(0)
    medians: dict[int, dict[str, float]] = {}
    names: list[str] = []
    for batch in args.batch_sizes:
        shape = (batch, args.steps)
        rounds = [torch.randn(*shape, args.in_features, generator=gen) for _ in range(args.rounds)]
        wide = [torch.randn(*shape, args.wide_in_features, generator=gen) for _ in range(args.rounds)]
        print(f"batch {batch}: {check_reference(heads.dendritic, rounds)}")
        runners = heads.runners(rounds, wide, args)
        names = list(runners)
        medians[batch] = time_variants(runners, args.repeats, args.warmup)

    header = "| head |" + "".join(f" B={b} median ms | B={b} ratio to (a) |" for b in args.batch_sizes)
    print()
    print(header)
    print("|---|" + "---:|---:|" * len(args.batch_sizes))
    for name in names:
        cells = []
        for batch in args.batch_sizes:
            ref = medians[batch]["(a) dendritic, multi-step"]
            cells.append(f" {medians[batch][name] * 1e3:.2f} | {medians[batch][name] / ref:.2f} |")
        print(f"| {name} |" + "".join(cells))
    keys = {
        **JSON_KEYS,
        f"(e) mlp, in_features={args.in_features}": f"mlp_{args.in_features}_ms",
        f"(e) mlp, in_features={args.wide_in_features}": f"mlp_{args.wide_in_features}_ms",
    }
    result: dict[str, Any] = {"machine": machine_line(), "repeats": args.repeats}
    for batch in args.batch_sizes:
        result[f"batch_{batch}"] = {keys[name]: medians[batch][name] * 1e3 for name in names}
    return result


if __name__ == "__main__":
    main()
