"""``lerobot-dsvla-cost``: the action-head cost table on the command line.

Dimensions come from a :class:`~lerobot_dsvla.policies.dsvla.configuration_dsvla.DSVLAConfig`: the
paper's (the config defaults) unless ``--config`` (a policy ``config.json`` or a ``lerobot-train``
config file with a ``policy`` section) or ``--checkpoint`` (a LeRobot ``pretrained_model`` folder) is
given, both read by LeRobot's ``PreTrainedConfig.from_pretrained``. The counting itself is
:mod:`lerobot_dsvla.analysis.cost`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from lerobot_dsvla.analysis.cost import (
    CONVENTION_TEXT,
    CONVENTIONS,
    DEFAULT_LAYER_RATES,
    GROOT_NOT_COUNTED,
    HEAD_VARIANTS,
    LIBERO_ACTION_DIM,
    OFT_HIDDEN_SIZE,
    PAPER_TABLE,
    HeadCost,
    count_head,
    load_head_weights,
    measure_firing_rates,
    oft_head_cost,
    paper_config,
    variant_config,
)
from lerobot_dsvla.policies.dsvla.action_heads import build_action_head_from_config
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DEFAULT_VLM, DSVLAConfig

__all__ = ["CHECKPOINT_HEAD_PREFIX", "HEAD_NAMES", "load_checkpoint_head", "load_dsvla_config", "main"]

# Keys of the action head's tensors in a DS-VLA policy's model.safetensors (policy.model.action_head).
CHECKPOINT_HEAD_PREFIX = "model.action_head."
HEAD_NAMES: tuple[str, ...] = (*HEAD_VARIANTS, "mlp")
DEFAULT_HEADS: tuple[str, ...] = ("dendritic", "mlp")


# ----------------------------------------------------------------------------- configs and checkpoints


def _checkpoint_dir(path: Path) -> Path:
    if (path / "config.json").is_file():
        return path
    if (path / "pretrained_model" / "config.json").is_file():  # a training checkpoint folder
        return path / "pretrained_model"
    raise ValueError(f"no config.json in checkpoint folder {path}")


def _from_pretrained(directory: Path, source: str) -> DSVLAConfig:
    from lerobot.configs import PreTrainedConfig

    try:
        config = PreTrainedConfig.from_pretrained(directory)
    except Exception as err:  # draccus raises its own error types for bad fields
        raise ValueError(f"cannot read the policy config of {source}: {_chain_message(err)}") from err
    if not isinstance(config, DSVLAConfig):
        raise ValueError(f"{source} is a {config.type!r} policy config, not a DS-VLA ('dsvla') one")
    return config


def _chain_message(err: BaseException) -> str:
    """The messages of an error and its causes (draccus wraps the config's own ValueError)."""
    parts: list[str] = []
    seen: BaseException | None = err
    while seen is not None and len(parts) < 4:
        text = " ".join(str(seen).strip().splitlines()[:3]) or type(seen).__name__
        if text not in parts:
            parts.append(text)
        seen = seen.__cause__ or seen.__context__
    return ": ".join(parts)


def load_dsvla_config(path: Path) -> tuple[DSVLAConfig, list[str]]:
    """Read a DS-VLA config with LeRobot's ``PreTrainedConfig.from_pretrained``.

    Args:
        path: A policy ``config.json`` (``"type": "dsvla"``), a ``lerobot-train`` config file whose
            ``policy`` section is one (as in ``configs/policy/``), or a folder holding ``config.json``.

    Returns:
        The config (with LIBERO's 7-d action if it names no action feature) and notes on what was
        assumed.

    Raises:
        ValueError: If the file is missing, unreadable or not a DS-VLA config.
    """
    notes: list[str] = []
    if path.is_dir():
        config = _from_pretrained(_checkpoint_dir(path), str(path))
    elif not path.is_file():
        raise ValueError(f"config file not found: {path}")
    else:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read config {path}: {err}") from err
        if isinstance(data, dict) and isinstance(data.get("policy"), dict):
            data = data["policy"]  # a lerobot-train config: its policy section
        if not isinstance(data, dict):
            raise ValueError(f"config {path} is not a JSON object")
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "config.json").write_text(json.dumps(data))
            config = _from_pretrained(Path(tmp), str(path))
    if not config.output_features:
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.utils.constants import ACTION

        action = PolicyFeature(type=FeatureType.ACTION, shape=(LIBERO_ACTION_DIM,))
        config = replace(config, output_features={ACTION: action})
        notes.append(f"no action feature in the config: action_dim {LIBERO_ACTION_DIM} (LIBERO) assumed")
    return config, notes


def load_checkpoint_head(checkpoint_dir: Path) -> dict[str, Any]:
    """Read only the action head's tensors from a checkpoint's ``model.safetensors``.

    Args:
        checkpoint_dir: A LeRobot ``pretrained_model`` folder.

    Returns:
        The head's state dict (keys without :data:`CHECKPOINT_HEAD_PREFIX`), as float32 tensors.

    Raises:
        ValueError: If the file is missing, unreadable or holds no tensor under the prefix.
    """
    from safetensors import SafetensorError, safe_open

    path = checkpoint_dir / "model.safetensors"
    if not path.is_file():
        raise ValueError(f"no model.safetensors in checkpoint folder {checkpoint_dir}")
    try:
        with safe_open(str(path), framework="pt") as f:
            head = {
                k[len(CHECKPOINT_HEAD_PREFIX) :]: f.get_tensor(k).float()
                for k in f.keys()  # noqa: SIM118 (safe_open has no __iter__)
                if k.startswith(CHECKPOINT_HEAD_PREFIX)
            }
    except (OSError, SafetensorError) as err:
        raise ValueError(f"cannot read {path}: {err}") from err
    if not head:
        raise ValueError(f"no tensors under {CHECKPOINT_HEAD_PREFIX!r} in {path}")
    return head


def _vlm_width(config: DSVLAConfig, checkpoint_dir: Path | None) -> tuple[int, str]:
    """Hidden size of the config's VLM (what OFT's MLP head reads), and where it came from."""
    from lerobot_dsvla.policies.dsvla.modeling_dsvla import BUNDLED_VLM_DIR

    candidates = []
    if checkpoint_dir is not None and (checkpoint_dir / BUNDLED_VLM_DIR / "config.json").is_file():
        candidates.append(checkpoint_dir / BUNDLED_VLM_DIR)
    if Path(config.vlm_model_name).is_dir():
        candidates.append(Path(config.vlm_model_name))
    for folder in candidates:
        from transformers import AutoConfig

        try:
            vlm_config = AutoConfig.from_pretrained(str(folder), local_files_only=True)
        except (OSError, ValueError):
            continue
        text = getattr(vlm_config, "text_config", None) or vlm_config
        return int(text.hidden_size), f"the hidden size of the VLM in {folder}"
    if config.vlm_model_name == DEFAULT_VLM:
        return OFT_HIDDEN_SIZE, f"{DEFAULT_VLM}'s hidden size"
    return OFT_HIDDEN_SIZE, (
        f"{DEFAULT_VLM}'s hidden size: the width of {config.vlm_model_name!r} is not readable offline, "
        "pass --mlp-hidden"
    )


# ----------------------------------------------------------------------------- running


@dataclass
class CostRun:
    """What one invocation counted.

    Attributes:
        convention: The counting convention.
        costs: Cost per head name.
        rate_sources: How each spiking head's firing rates were obtained.
        notes: Where the dimensions came from and what was assumed.
        paper_setting: Whether the dimensions and rates are the paper's (the table is comparable).
    """

    convention: str
    costs: dict[str, HeadCost]
    rate_sources: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    paper_setting: bool = False


def _matches_checkpoint(variant: str, config: DSVLAConfig) -> bool:
    if variant == "lif":
        return config.head_type == "lif"
    if config.head_type != "dendritic":
        return False
    return variant == "dendritic" or not config.use_inhibitory_gate


def run(args: argparse.Namespace) -> CostRun:
    """Count the requested heads (the CLI's work, without printing).

    Raises:
        ValueError: On invalid arguments, configs or checkpoints.
    """
    if args.mlp_hidden is not None and args.mlp_hidden < 1:
        raise ValueError(f"--mlp-hidden must be >= 1, got {args.mlp_hidden}")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    notes: list[str] = []
    ckpt_dir: Path | None = None
    if args.checkpoint is not None:
        ckpt_dir = _checkpoint_dir(args.checkpoint)
        config = _from_pretrained(ckpt_dir, f"checkpoint {ckpt_dir}")
        notes.append(f"dimensions from checkpoint {ckpt_dir}")
    elif args.config is not None:
        config, assumed = load_dsvla_config(args.config)
        notes += [f"dimensions from config {args.config}", *assumed]
    else:
        config = paper_config()
        notes.append("dimensions: the paper's (DSVLAConfig defaults)")

    weights = None
    if args.measure_rates and ckpt_dir is not None and config.head_type != "mlp":
        weights = load_checkpoint_head(ckpt_dir)

    costs: dict[str, HeadCost] = {}
    sources: dict[str, str] = {}
    for name in args.heads:
        if name == "mlp":
            if args.mlp_hidden is not None:
                width, source = args.mlp_hidden, "--mlp-hidden"
            else:
                width, source = _vlm_width(config, ckpt_dir)
            notes.append(
                f"mlp: OFT-style head at H={width} ({source}), one pass of {config.chunk_size} tokens"
            )
            costs[name] = oft_head_cost(width, config.action_dim, config.chunk_size, args.convention)
            continue
        head = build_action_head_from_config(variant_config(config, name))
        rates: Sequence[float] | None = args.rates
        if args.measure_rates:
            trained = weights is not None and _matches_checkpoint(name, config)
            if trained:
                load_head_weights(head, weights)
            rates = measure_firing_rates(head, config.chunk_size, config.n_rounds, args.batch_size, args.seed)
            origin = f"checkpoint weights ({ckpt_dir})" if trained else "random-init weights"
            sources[name] = f"measured: {origin}, N(0,1) inputs, batch {args.batch_size}, seed {args.seed}"
        elif args.rates is not None:
            sources[name] = "assumed (--rates)"
        else:
            sources[name] = (
                "assumed (the paper's: " + ", ".join(f"{r:.2f}" for r in DEFAULT_LAYER_RATES) + ")"
            )
        costs[name] = count_head(
            head,
            steps_per_round=config.chunk_size,
            rounds_per_prediction=config.n_rounds,
            rates=rates,
            convention=args.convention,
        )
    paper_setting = (
        args.config is None
        and args.checkpoint is None
        and args.rates is None
        and not args.measure_rates
        and args.mlp_hidden in (None, OFT_HIDDEN_SIZE)
    )
    return CostRun(args.convention, costs, sources, notes, paper_setting)


# ----------------------------------------------------------------------------- output


def _wrap(text: str, indent: str = "  ") -> str:
    return textwrap.fill(text, width=100, initial_indent=indent, subsequent_indent=indent + "  ")


def _m(value: float) -> str:
    return f"{value / 1e6:,.3f} M"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row: Sequence[str]) -> str:
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:], strict=True)]
        return "  ".join(cells)

    return [fmt(header), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows]


def _ops_table(costs: Mapping[str, HeadCost], which: str) -> list[str]:
    header = ("head", "passes", "params", "dense MAC", "eff. MAC", "eff. ACC", "energy mJ", "dense mJ")
    rows = []
    for name, cost in costs.items():
        ops = getattr(cost, which)
        passes = 1 if which == "per_round" else cost.rounds_per_prediction
        rows.append(
            (
                name,
                str(passes),
                _m(cost.params),
                _m(ops.dense_macs),
                _m(ops.effective_macs),
                _m(ops.effective_accs),
                f"{ops.energy_mj:.4f}",
                f"{ops.dense_energy_mj:.4f}",
            )
        )
    return _table(header, rows)


def _describe(name: str, cost: HeadCost) -> str:
    d = cost.dims
    if cost.kind == "mlp":
        return (
            f"{name}: H={d['in_features']} (hidden {d['width']}), {d['blocks']} residual blocks, "
            f"A={d['action_dim']}, {cost.steps_per_round} tokens per pass"
        )
    gate = "gated" if d["gated"] else "ungated"
    return (
        f"{name}: D_1={d['layer_inputs'][0]}, N={d['neurons']}, L={d['layers']}, nb={d['branches']}, {gate}, "
        f"A={d['action_dim']}, {cost.steps_per_round} internal steps per round"
    )


def _paper_rows(run: CostRun) -> list[str]:
    keys = ("params", "dense_macs", "effective_macs", "effective_accs", "energy_mj")
    rows = []
    for name in ("dendritic", "mlp"):
        if name not in run.costs:
            continue
        cost, paper = run.costs[name], PAPER_TABLE[name]
        ours = _rounded(cost)
        for key in keys:
            theirs = paper.get(key)
            shown = "--" if theirs is None else f"{theirs:,.3f}"
            rows.append(
                (name, key, f"{ours[key]:.3f}", shown, "" if theirs is None else _verdict(ours[key], theirs))
            )
    groot = PAPER_TABLE["groot"]
    rows.append(("groot", "params", "not counted", f"{groot['params']:,.3f}", ""))
    rows.append(("groot", "dense_macs", "not counted", f"{groot['dense_macs']:,.3f}", ""))
    lines = ["Paper's Table 5 (millions; energy in mJ; per round, OFT one pass, GR00T ten steps):"]
    return lines + _table(("head", "figure", "ours", "paper", ""), rows)


def _verdict(ours: float, theirs: float) -> str:
    return "equal" if round(ours, 3) == round(theirs, 3) else "DIFFERS"


def _rounded(cost: HeadCost) -> dict[str, float]:
    """The paper's rounding: three decimals in millions, three decimals in mJ."""
    return {
        "params": round(cost.params / 1e6, 3),
        "dense_macs": round(cost.dense_macs / 1e6, 3),
        "effective_macs": round(cost.effective_macs / 1e6, 3),
        "effective_accs": round(cost.effective_accs / 1e6, 3),
        "energy_mj": round(cost.energy_mj, 3),
    }


def _comparison(costs: Mapping[str, HeadCost]) -> dict[str, float] | None:
    if "dendritic" not in costs or "mlp" not in costs:
        return None
    d, m = costs["dendritic"], costs["mlp"]
    return {
        "params": m.params / d.params,
        "dense_macs_per_round": m.dense_macs / d.dense_macs,
        "energy_per_round": m.energy_mj / d.energy_mj,
        "dense_macs_per_prediction": m.per_prediction.dense_macs / d.per_prediction.dense_macs,
        "energy_per_prediction": m.per_prediction.energy_mj / d.per_prediction.energy_mj,
    }


def render_table(run: CostRun) -> str:
    """The readable report: convention, dimensions, rates, both tables, comparison, notes."""
    costs = run.costs
    lines = [f"Action-head cost, convention {run.convention!r} (analytical; effective = ideal event-driven)"]
    lines += [_wrap(CONVENTION_TEXT[run.convention]), ""]
    lines += ["Dimensions:"] + [f"  {_describe(n, c)}" for n, c in costs.items()]
    rated = {n: c for n, c in costs.items() if c.firing_rates is not None}
    if rated:
        lines += ["Firing rates of layers 1..L's spikes (layer l's feed layer l+1):"]
        lines += [
            f"  {n}: " + ", ".join(f"{r:.4f}" for r in c.firing_rates) + f" ({run.rate_sources.get(n, '')})"
            for n, c in rated.items()
        ]
    lines += ["Notes:"] + [f"  {note}" for note in run.notes]
    lines += ["", "Per pass (DS-VLA: one prediction round; OFT: its single pass):"]
    lines += _ops_table(costs, "per_round")
    lines += ["", "Per full prediction (DS-VLA runs its rounds; OFT runs once):"]
    lines += _ops_table(costs, "per_prediction")
    ratio = _comparison(costs)
    if ratio is not None:
        rounds = costs["dendritic"].rounds_per_prediction
        lines += [
            "",
            f"mlp / dendritic: params x{ratio['params']:.2f}; per pass: dense MACs x{ratio['dense_macs_per_round']:.2f}, "
            f"energy x{ratio['energy_per_round']:.2f}; per prediction ({rounds} DS-VLA rounds vs 1 OFT pass): "
            f"dense MACs x{ratio['dense_macs_per_prediction']:.2f}, energy x{ratio['energy_per_prediction']:.2f}",
        ]
    if run.convention == "paper" and run.paper_setting:
        lines += [""] + _paper_rows(run)
    lines += ["", _wrap(GROOT_NOT_COUNTED, indent="")]
    return "\n".join(lines)


def to_json(run: CostRun) -> dict[str, Any]:
    """One JSON object: a key per counted head, plus ``groot``, ``comparison`` and ``conventions``."""
    payload: dict[str, Any] = {}
    for name, cost in run.costs.items():
        payload[name] = cost.to_dict()
        if name in run.rate_sources:
            payload[name]["rates_source"] = run.rate_sources[name]
        if run.convention == "paper" and run.paper_setting and name in PAPER_TABLE:
            payload[name]["paper"] = PAPER_TABLE[name]
    payload["groot"] = {"counted": False, "reason": GROOT_NOT_COUNTED, "paper": PAPER_TABLE["groot"]}
    payload["comparison"] = _comparison(run.costs)
    payload["conventions"] = {"used": run.convention, "description": CONVENTION_TEXT[run.convention]}
    payload["notes"] = list(run.notes)
    return payload


def _build_parser() -> argparse.ArgumentParser:
    both = (
        "both: energy E = C_MAC (3.1 + 0.1) pJ + C_ACC 0.1 pJ; per round = chunk_size (8) internal steps; "
        "DS-VLA predicts in n_rounds (2) rounds, the OFT-style MLP head (fed the VLM's hidden states, "
        f"H = {OFT_HIDDEN_SIZE} for Qwen2.5-VL-3B or the checkpoint's VLM width) in one pass."
    )
    paragraphs = [CONVENTION_TEXT[c] for c in CONVENTIONS] + [both, GROOT_NOT_COUNTED]
    epilog = "Conventions:\n" + "\n".join(_wrap(p) for p in paragraphs)
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-cost",
        description="Analytical parameter / MAC / ACC / energy cost of DS-VLA's action heads (per pass and "
        "per full prediction). --json prints one object keyed by head, plus 'groot', 'comparison', "
        "'conventions' and 'notes'.",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--convention",
        choices=CONVENTIONS,
        default="full",
        help="counting convention: 'full' (default, every operation) or 'paper' (reproduces the paper's "
        "Table 5); see below",
    )
    parser.add_argument(
        "--heads",
        nargs="+",
        choices=HEAD_NAMES,
        default=list(DEFAULT_HEADS),
        help="heads to count (default: dendritic mlp); dendritic follows the config's gate setting",
    )
    dims = parser.add_mutually_exclusive_group()
    dims.add_argument(
        "--config",
        type=Path,
        help="DS-VLA policy config.json (or a lerobot-train config with a 'policy' section) giving the "
        "dimensions",
    )
    dims.add_argument(
        "--checkpoint",
        type=Path,
        help="LeRobot pretrained_model folder (config.json + model.safetensors [+ vlm/]); the MLP row takes "
        f"its VLM's width; with --measure-rates its head weights ({CHECKPOINT_HEAD_PREFIX}*) are used",
    )
    parser.add_argument(
        "--mlp-hidden",
        type=int,
        default=None,
        help=f"token width H of the OFT-style MLP head (default: the VLM's hidden size, {OFT_HIDDEN_SIZE} "
        "for the paper's Qwen2.5-VL-3B)",
    )
    rates = parser.add_mutually_exclusive_group()
    rates.add_argument(
        "--rates",
        type=float,
        nargs="+",
        metavar="RATE",
        help="firing rates of layers 1..L-1's spikes (entering layers 2..L), optionally plus layer L's own "
        "(default: 0.10 0.05)",
    )
    rates.add_argument(
        "--measure-rates",
        action="store_true",
        help="measure the rates with a forward on random inputs (random-init or checkpoint weights)",
    )
    parser.add_argument(
        "--batch-size", type=int, default=4, help="random input sequences for --measure-rates"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for --measure-rates")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lerobot-dsvla-cost``.

    Args:
        argv: Arguments (``None``: ``sys.argv[1:]``).

    Returns:
        The exit status (user errors exit with status 2 and a one-line message).
    """
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        result = run(args)
    except ValueError as err:
        parser.error(str(err))  # exits with status 2, no traceback
    if args.json:
        json.dump(to_json(result), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(render_table(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
