"""Analytical cost of DS-VLA's action heads: parameters, MACs / ACCs and arithmetic energy.

Counts the dendritic spiking head (``"dendritic"``; its ungated ablation ``"dendritic_ungated"``), the
point-neuron spiking head (``"lif"``, one branch per neuron) and the OpenVLA-OFT-style MLP regression
head (``"mlp"``) the way the paper's "Action-Head Efficiency" table does: dense operations, plus an
ideal event-driven estimate that skips the fixed mask zeros and turns spike-driven MACs into
accumulates, and the arithmetic-energy proxy ``E = C_MAC (3.1 + 0.1) pJ + C_ACC 0.1 pJ``. Nothing is
timed or measured on hardware; only ``--measure-rates`` runs the head, to estimate firing rates.

Python API::

    >>> from lerobot_dsvla.analysis.cost import HeadSpec, head_cost
    >>> cost = head_cost(HeadSpec())  # the paper's dendritic head, rates 0.10 / 0.05
    >>> cost.params, cost.per_round.dense_macs == cost.dense_macs
    (17737738, True)
    >>> mlp = head_cost(HeadSpec(head_type="mlp", in_features=2048))
    >>> round(mlp.energy_mj / cost.energy_mj, 1)  # per round, ideal event-driven
    5.9

Conventions
-----------
Units: 1 MAC = one multiply with its accumulate (3.1 + 0.1 pJ); 1 ACC = one standalone add, subtract or
  compare (0.1 pJ). E [mJ] = (3.2 * C_MAC + 0.1 * C_ACC) * 1e-9. "energy_mj" uses the effective counts,
  "dense_energy_mj" the dense ones.
Scope: counts are per internal step (spiking heads) or per token (MLP head), times T = chunk_size = 8
  steps or tokens per prediction round (the MLP head: one pass over the round's 8 tokens), times
  n_rounds = 2 rounds per full prediction, for every head (DS-VLA's two-round protocol; OFT itself
  predicts in one pass, i.e. its per-round figure).
Parameters: "stored" = every element of every parameter, masked-out synapse weights, biases, LayerNorm
  affine, tau / decay / threshold / skip included (the mask is a buffer, not counted); "effective" =
  stored minus the masked-out synapse weights, N * (nb - 1) * D_l per layer.
Spiking head, layer l with input width D_l (D_1 = query width; D_l = N after), N neurons, nb branches:
  synapses: dense = N * nb * D_l MACs (mask ignored). Effective: mask zeros skipped, and a neuron's
    branches partition its inputs, so N * D_l synapses; layer 1 (real-valued input) -> N * D_1 MACs;
    layer l >= 2 (binary spike input) -> r_(l-1) * N * D_l ACCs, r_k = firing rate of layer k's spikes.
  inhibitory gate W_g: N * D_l MACs, dense in both counts, even on spike input (absent when ungated).
  readout W_o: N * A MACs, dense in both counts.
  bias adds are ACCs: synapse N * nb, gate N, readout A.
  per-neuron state updates, every step, in both counts; (1 - beta), (lambda + alpha) are precomputed
  constants of the weights:
    1 - g: 1 ACC; (1 - g) * I: nb MACs                          (gated layers only)
    d = beta * d + (1 - beta) * I~: 2 MACs + 1 ACC per branch
    u~ = (lambda + alpha) * u + sum_b d: 1 MAC + nb ACCs
    z = [u~ >= theta]: 1 ACC (compare)
    u = u~ - z * theta: 1 ACC (z is binary: a select, no multiply); dense: every neuron every step;
      effective: weighted by the layer's own firing rate r_l
    cumulative-mean readout m_t = (sum_k u_k) / t, per last-layer neuron: 1 ACC (running sum) + 1 MAC
      (times the constant 1/t)
  not counted: the sigmoids (gate; tau / decay / skip logits are per-weight constants), state storage
    and memory traffic.
MLP head, per token, width H in, W = 2H hidden, A out, 2 residual blocks:
  MACs = H * W + 2 * W * W + W * A (every Linear weight); ACCs = bias adds (W + 2 * W + A) + residual adds
  (2 * W); LayerNorm (statistics and affine) and ReLU not counted. Dense = effective (nothing is sparse).
Firing rates r_1..r_L (layer k's output spikes): assumed r_1 = 0.10, r_2 = 0.05 (the paper's rates into
  layers 2 and 3), the last layer's own rate (its reset only) = the last given one; --rates r_1 ..
  r_(L-1) [r_L]; or measured (--measure-rates): mean spike rate per layer over batch, steps and
  both rounds of a forward on N(0, 1) inputs, with random-init weights or a checkpoint's weights.

Command line
------------
``lerobot-dsvla-cost`` prints a table (per round and per full prediction) and these conventions;
``--json`` prints one JSON object keyed by head. Dimensions are the paper's unless ``--config`` (a DS-VLA
``config.json``) or ``--checkpoint`` (a LeRobot ``pretrained_model`` folder) is given; checkpoint head
weights are the ``model.safetensors`` tensors under :data:`CHECKPOINT_HEAD_PREFIX`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

__all__ = [
    "CHECKPOINT_HEAD_PREFIX",
    "DEFAULT_LAYER_RATES",
    "E_ADD_PJ",
    "E_MUL_PJ",
    "HEAD_NAMES",
    "HeadCost",
    "HeadSpec",
    "OpCounts",
    "head_cost",
    "layer_rates",
    "load_head_state_dict",
    "main",
    "make_specs",
    "measure_firing_rates",
]

E_MUL_PJ = 3.1  # pJ per multiply (CLIF / Lemaire et al., as in the paper)
E_ADD_PJ = 0.1  # pJ per add
DEFAULT_LAYER_RATES: tuple[float, ...] = (0.10, 0.05)  # spikes of layers 1, 2 (= into layers 2, 3)
# Keys of the action head's tensors in a DS-VLA policy's model.safetensors (policy.model.action_head).
CHECKPOINT_HEAD_PREFIX = "model.action_head."
HEAD_NAMES: tuple[str, ...] = ("dendritic", "dendritic_ungated", "lif", "mlp")
DEFAULT_HEADS: tuple[str, ...] = ("dendritic", "mlp")
_HEAD_TYPES = ("dendritic", "lif", "mlp")


@dataclass(frozen=True)
class HeadSpec:
    """Dimensions of one action head.

    Attributes:
        head_type: ``"dendritic"``, ``"lif"`` (needs ``num_branches=1``) or ``"mlp"``.
        in_features: Input width: the query width ``D_1`` of the spiking heads, the token width ``H`` of
            the MLP head.
        hidden_size: Neurons per spiking layer ``N`` (unused by the MLP head, whose width is ``2H``).
        num_layers: Spiking layers ``L``.
        num_branches: Dendritic branches per neuron ``nb``.
        action_dim: Action dimension ``A``.
        use_inhibitory_gate: Whether each spiking layer has the per-neuron inhibitory gate.
        steps_per_round: Internal steps (spiking) or tokens (MLP) per prediction round ``T``.
        n_rounds: Prediction rounds per full prediction.
        mlp_num_blocks: Residual blocks of the MLP head.
    """

    head_type: str = "dendritic"
    in_features: int = 768
    hidden_size: int = 1536
    num_layers: int = 3
    num_branches: int = 2
    action_dim: int = 7
    use_inhibitory_gate: bool = True
    steps_per_round: int = 8
    n_rounds: int = 2
    mlp_num_blocks: int = 2

    def __post_init__(self) -> None:
        if self.head_type not in _HEAD_TYPES:
            raise ValueError(f"head_type must be one of {', '.join(_HEAD_TYPES)}, got {self.head_type!r}")
        for name in ("in_features", "hidden_size", "num_layers", "num_branches", "action_dim"):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("steps_per_round", self.steps_per_round, minimum=1)
        _check_int("n_rounds", self.n_rounds, minimum=1)
        _check_int("mlp_num_blocks", self.mlp_num_blocks, minimum=0)
        if self.head_type == "lif" and self.num_branches != 1:
            raise ValueError(f"a 'lif' head has one branch per neuron, got num_branches={self.num_branches}")
        if self.is_spiking and self.num_branches > self.in_features:
            raise ValueError(f"num_branches ({self.num_branches}) exceeds in_features ({self.in_features})")

    @property
    def is_spiking(self) -> bool:
        """Whether this is a spiking (dendritic or LIF) head."""
        return self.head_type != "mlp"

    @property
    def layer_inputs(self) -> tuple[int, ...]:
        """Input width ``D_l`` of each spiking layer (real-valued queries, then binary spikes)."""
        return (self.in_features,) + (self.hidden_size,) * (self.num_layers - 1)


@dataclass(frozen=True)
class OpCounts:
    """Operation counts and the arithmetic energy they imply.

    Attributes:
        dense_macs: MACs of dense execution (every weight, mask ignored).
        dense_accs: ACCs of dense execution.
        effective_macs: MACs of ideal event-driven execution.
        effective_accs: ACCs of ideal event-driven execution.
    """

    dense_macs: float
    dense_accs: float
    effective_macs: float
    effective_accs: float

    def scaled(self, factor: float) -> OpCounts:
        """Counts times ``factor`` (steps per round, rounds per prediction)."""
        return OpCounts(*(factor * v for v in self._values()))

    def __add__(self, other: OpCounts) -> OpCounts:
        return OpCounts(*(a + b for a, b in zip(self._values(), other._values(), strict=True)))

    def _values(self) -> tuple[float, float, float, float]:
        return self.dense_macs, self.dense_accs, self.effective_macs, self.effective_accs

    @property
    def energy_mj(self) -> float:
        """Arithmetic energy of the effective counts, in mJ."""
        return _energy_mj(self.effective_macs, self.effective_accs)

    @property
    def dense_energy_mj(self) -> float:
        """Arithmetic energy of the dense counts, in mJ."""
        return _energy_mj(self.dense_macs, self.dense_accs)

    def to_dict(self) -> dict[str, float]:
        """Counts and energies as a flat dict (integral counts as ``int``)."""
        out: dict[str, float] = {k: _num(v) for k, v in asdict(self).items()}
        out["energy_mj"] = round(self.energy_mj, 12)
        out["dense_energy_mj"] = round(self.dense_energy_mj, 12)
        return out


@dataclass(frozen=True)
class HeadCost:
    """Cost of one action head.

    Attributes:
        spec: The head's dimensions.
        params: Stored parameters.
        params_effective: Parameters without the masked-out synapse weights.
        per_step: Counts per internal step (spiking) or per token (MLP).
        per_round: Counts per prediction round (``spec.steps_per_round`` steps or tokens).
        per_prediction: Counts per full prediction (``spec.n_rounds`` rounds).
        firing_rates: Rate of each spiking layer's output spikes used for the effective counts
            (``None`` for the MLP head).
    """

    spec: HeadSpec
    params: int
    params_effective: int
    per_step: OpCounts
    per_round: OpCounts
    per_prediction: OpCounts
    firing_rates: tuple[float, ...] | None

    # Per-round shortcuts: the figures of the paper's table.
    @property
    def dense_macs(self) -> float:
        """Dense MACs per round."""
        return self.per_round.dense_macs

    @property
    def effective_macs(self) -> float:
        """Effective MACs per round."""
        return self.per_round.effective_macs

    @property
    def effective_accs(self) -> float:
        """Effective ACCs per round."""
        return self.per_round.effective_accs

    @property
    def energy_mj(self) -> float:
        """Effective arithmetic energy per round, in mJ."""
        return self.per_round.energy_mj

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: per-round figures at the top level, two-round totals under ``per_prediction``."""
        spiking_only = {"hidden_size", "num_layers", "num_branches", "use_inhibitory_gate"}
        irrelevant = {"mlp_num_blocks"} if self.spec.is_spiking else spiking_only
        return {
            "params": self.params,
            "params_effective": self.params_effective,
            **self.per_round.to_dict(),
            "firing_rates": list(self.firing_rates) if self.firing_rates is not None else None,
            "spec": {k: v for k, v in asdict(self.spec).items() if k not in irrelevant},
            "per_step": self.per_step.to_dict(),
            "per_prediction": self.per_prediction.to_dict(),
        }


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _energy_mj(macs: float, accs: float) -> float:
    return (macs * (E_MUL_PJ + E_ADD_PJ) + accs * E_ADD_PJ) * 1e-9  # 1 pJ = 1e-9 mJ


def _num(value: float) -> float:
    # Rates make effective counts fractional; round away float noise for the JSON.
    return int(value) if float(value).is_integer() else round(float(value), 6)


def layer_rates(spec: HeadSpec, rates: Sequence[float] | None = None) -> tuple[float, ...]:
    """Resolve the firing rate of each spiking layer's output spikes.

    Args:
        spec: A spiking head's dimensions.
        rates: ``L - 1`` rates (layers 1..L-1, i.e. the spikes entering layers 2..L; the last layer's own
            rate, which only weights its resets, is then taken equal to the last one given) or ``L``
            rates. ``None``: :data:`DEFAULT_LAYER_RATES`, continued with its last value as needed.

    Returns:
        ``L`` rates in [0, 1].

    Raises:
        ValueError: On a wrong number of rates or a rate outside [0, 1].
    """
    L = spec.num_layers
    if rates is None:
        rates = [DEFAULT_LAYER_RATES[min(k, len(DEFAULT_LAYER_RATES) - 1)] for k in range(L - 1)]
    rates = [float(r) for r in rates]
    if len(rates) not in (L - 1, L):
        raise ValueError(
            f"expected {L - 1} firing rates (spikes of layers 1..{L - 1}, entering layers 2..{L}) "
            f"or {L} (plus layer {L}'s own), got {len(rates)}"
        )
    for r in rates:
        if not (math.isfinite(r) and 0.0 <= r <= 1.0):
            raise ValueError(f"firing rates must lie in [0, 1], got {r}")
    if len(rates) == L - 1:
        rates.append(rates[-1] if rates else DEFAULT_LAYER_RATES[0])
    return tuple(rates)


def _spiking_params(spec: HeadSpec) -> tuple[int, int]:
    N, nb, A = spec.hidden_size, spec.num_branches, spec.action_dim
    stored = masked = 0
    for D in spec.layer_inputs:
        # synapse weight + bias, branch_tau, soma_decay_logit, threshold, skip_logit
        stored += N * nb * D + N * nb + N * nb + N + N + 1
        if spec.use_inhibitory_gate:
            stored += N * D + N
        masked += N * (nb - 1) * D  # a neuron's nb branch rows keep D of their nb * D weights
    stored += N * A + A  # readout
    return stored, stored - masked


def _spiking_step(spec: HeadSpec, rates: tuple[float, ...]) -> OpCounts:
    N, nb, A = spec.hidden_size, spec.num_branches, spec.action_dim
    dm = da = em = ea = 0.0
    for layer, D in enumerate(spec.layer_inputs):
        dm += N * nb * D
        if layer == 0:
            em += N * D  # real-valued input: mask-skipped synapses stay MACs
        else:
            ea += rates[layer - 1] * N * D  # one accumulate per input spike and target neuron
        bias = N * nb
        mults = N * nb * 2 + N  # branch filter, soma decay
        adds = N * nb + N * nb + N  # branch add, soma branch sum, threshold compare
        if spec.use_inhibitory_gate:
            dm += N * D
            em += N * D  # the gate sees the whole input, dense even on spikes
            bias += N
            mults += N * nb  # (1 - g) * I
            adds += N  # 1 - g
        dm += mults
        em += mults
        da += bias + adds + N  # reset on every neuron
        ea += bias + adds + rates[layer] * N  # reset only where a spike fired
    # readout: cumulative mean (1 add + 1 mult per neuron), Linear weights, bias
    dm += N + N * A
    em += N + N * A
    da += N + A
    ea += N + A
    return OpCounts(dm, da, em, ea)


def _mlp_params(spec: HeadSpec) -> int:
    H, W, A, k = spec.in_features, 2 * spec.in_features, spec.action_dim, spec.mlp_num_blocks
    return 2 * H + (H * W + W) + k * (2 * W + W * W + W) + (W * A + A)


def _mlp_token(spec: HeadSpec) -> OpCounts:
    H, W, A, k = spec.in_features, 2 * spec.in_features, spec.action_dim, spec.mlp_num_blocks
    macs = H * W + k * W * W + W * A
    accs = (W + k * W + A) + k * W  # bias adds + residual adds
    return OpCounts(macs, accs, macs, accs)


def head_cost(spec: HeadSpec, rates: Sequence[float] | None = None) -> HeadCost:
    """Count an action head's parameters, operations and arithmetic energy.

    Args:
        spec: The head's dimensions.
        rates: Firing rates of the spiking layers' output spikes (see :func:`layer_rates`); ``None`` uses
            the paper's assumed rates. Ignored for the MLP head.

    Returns:
        The :class:`HeadCost`.

    Raises:
        ValueError: On invalid rates.
    """
    if spec.is_spiking:
        resolved: tuple[float, ...] | None = layer_rates(spec, rates)
        params, params_effective = _spiking_params(spec)
        per_step = _spiking_step(spec, resolved)
    else:
        resolved = None
        params = params_effective = _mlp_params(spec)
        per_step = _mlp_token(spec)
    per_round = per_step.scaled(spec.steps_per_round)
    return HeadCost(
        spec=spec,
        params=params,
        params_effective=params_effective,
        per_step=per_step,
        per_round=per_round,
        per_prediction=per_round.scaled(spec.n_rounds),
        firing_rates=resolved,
    )


# ----------------------------------------------------------------------------- configs and checkpoints


def _field(config: Mapping[str, Any], key: str, default: Any, kind: type, missing: list[str]) -> Any:
    value = config.get(key)
    if value is None:
        missing.append(key)
        return default
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"config field {key!r} must be an integer, got {value!r}")
    if kind is bool and not isinstance(value, bool):
        raise ValueError(f"config field {key!r} must be true or false, got {value!r}")
    if kind is str and not isinstance(value, str):
        raise ValueError(f"config field {key!r} must be a string, got {value!r}")
    return value


def _action_dim(config: Mapping[str, Any], missing: list[str]) -> int:
    try:
        shape = config["output_features"]["action"]["shape"]
        value = shape[-1]
    except (KeyError, TypeError, IndexError):
        missing.append("output_features.action.shape")
        return HeadSpec.action_dim
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(
            f"config field 'output_features.action.shape' must be a list of integers, got {shape!r}"
        )
    return value


def make_specs(
    config: Mapping[str, Any] | None = None,
    heads: Sequence[str] = DEFAULT_HEADS,
    mlp_hidden: int = 2048,
) -> tuple[dict[str, HeadSpec], list[str]]:
    """Build the specs of the heads to report from a DS-VLA config (or the paper's dimensions).

    Args:
        config: A DS-VLA policy ``config.json`` as a dict; missing fields fall back to the paper's
            values. ``None``: the paper's dimensions.
        heads: Head names from :data:`HEAD_NAMES`.
        mlp_hidden: Token width ``H`` of the MLP head (the VLM hidden size, as OFT feeds it).

    Returns:
        The specs keyed by head name, and the config fields that fell back to defaults.

    Raises:
        ValueError: On an unknown head name or an invalid config field.
    """
    config = {} if config is None else config
    missing: list[str] = []
    base = HeadSpec(
        in_features=_field(config, "query_dim", HeadSpec.in_features, int, missing),
        hidden_size=_field(config, "head_hidden_size", HeadSpec.hidden_size, int, missing),
        num_layers=_field(config, "head_num_layers", HeadSpec.num_layers, int, missing),
        num_branches=_field(config, "head_num_branches", HeadSpec.num_branches, int, missing),
        action_dim=_action_dim(config, missing),
        use_inhibitory_gate=_field(config, "use_inhibitory_gate", True, bool, missing),
        steps_per_round=_field(config, "chunk_size", HeadSpec.steps_per_round, int, missing),
        n_rounds=_field(config, "n_rounds", HeadSpec.n_rounds, int, missing),
    )
    _field(config, "head_type", "dendritic", str, missing)  # validated, used by checkpoint loading
    specs: dict[str, HeadSpec] = {}
    for name in heads:
        if name == "dendritic":
            specs[name] = base
        elif name == "dendritic_ungated":
            specs[name] = replace(base, use_inhibitory_gate=False)
        elif name == "lif":
            specs[name] = replace(base, head_type="lif", num_branches=1)
        elif name == "mlp":
            specs[name] = replace(base, head_type="mlp", in_features=mlp_hidden)
        else:
            raise ValueError(f"unknown head {name!r}; valid: {', '.join(HEAD_NAMES)}")
    return specs, missing


def _checkpoint_spec(config: Mapping[str, Any]) -> HeadSpec | None:
    """The spec of the spiking head a checkpoint holds (``None`` for an MLP-head checkpoint)."""
    head_type = config.get("head_type") or "dendritic"
    if head_type not in _HEAD_TYPES:
        raise ValueError(
            f"config field 'head_type' must be one of {', '.join(_HEAD_TYPES)}, got {head_type!r}"
        )
    if head_type == "mlp":
        return None
    specs, _ = make_specs(config, heads=(head_type,))
    return specs[head_type]


def load_config(path: Path) -> dict[str, Any]:
    """Read a policy ``config.json``.

    Raises:
        ValueError: If the file is missing or not a JSON object.
    """
    if not path.is_file():
        raise ValueError(f"config file not found: {path}")
    try:
        config = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read config {path}: {err}") from err
    if not isinstance(config, dict):
        raise ValueError(f"config {path} is not a JSON object")
    return config


def _checkpoint_dir(path: Path) -> Path:
    if (path / "config.json").is_file():
        return path
    if (path / "pretrained_model" / "config.json").is_file():  # a training checkpoint folder
        return path / "pretrained_model"
    raise ValueError(f"no config.json in checkpoint folder {path}")


def load_head_state_dict(checkpoint_dir: Path) -> dict[str, Any]:
    """Load the action head's weights from a checkpoint's ``model.safetensors``.

    Args:
        checkpoint_dir: A LeRobot ``pretrained_model`` folder.

    Returns:
        The head's state dict (keys without :data:`CHECKPOINT_HEAD_PREFIX`), as float32 tensors.

    Raises:
        ValueError: If the file is missing or holds no tensor under the prefix.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = checkpoint_dir / "model.safetensors"
    if not path.is_file():
        raise ValueError(f"no model.safetensors in checkpoint folder {checkpoint_dir}")
    try:
        tensors = load_file(str(path))
    except (OSError, SafetensorError) as err:
        raise ValueError(f"cannot read {path}: {err}") from err
    head = {
        k[len(CHECKPOINT_HEAD_PREFIX) :]: v.float()
        for k, v in tensors.items()
        if k.startswith(CHECKPOINT_HEAD_PREFIX)
    }
    if not head:
        raise ValueError(f"no tensors under {CHECKPOINT_HEAD_PREFIX!r} in {path}")
    return head


def measure_firing_rates(
    spec: HeadSpec,
    state_dict: Mapping[str, Any] | None = None,
    batch_size: int = 4,
    seed: int = 0,
    mask_seed: int = 0,
) -> tuple[float, ...]:
    """Measure each spiking layer's mean firing rate on random inputs.

    Runs ``spec.n_rounds`` rounds of ``spec.steps_per_round`` internal steps, carrying the state from
    round to round as the policy does, on N(0, 1) inputs, and averages each layer's spikes over neurons,
    batch, steps and rounds.

    Args:
        spec: A spiking head's dimensions.
        state_dict: Trained head weights (e.g. from :func:`load_head_state_dict`); ``None`` keeps the
            random initialisation.
        batch_size: Random input sequences.
        seed: Seed of the initialisation and the inputs (the global RNG state is restored).
        mask_seed: Dendritic mask seed of a random-init head.

    Returns:
        ``L`` rates in [0, 1].

    Raises:
        ValueError: If ``spec`` is not a spiking head or ``state_dict`` does not fit it.
    """
    import torch

    from lerobot_dsvla.policies.dsvla.action_heads import DendriticSpikingHead

    if not spec.is_spiking:
        raise ValueError("firing rates exist only for spiking heads")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head = DendriticSpikingHead(
            in_features=spec.in_features,
            hidden_size=spec.hidden_size,
            num_layers=spec.num_layers,
            num_branches=spec.num_branches,
            action_dim=spec.action_dim,
            use_inhibitory_gate=spec.use_inhibitory_gate,
            tbptt_steps=spec.steps_per_round,
            mask_seed=mask_seed,
        )
        if state_dict is not None:
            try:
                head.load_state_dict(dict(state_dict), strict=True)
            except RuntimeError as err:
                first = str(err).strip().splitlines()[0:3]
                raise ValueError(f"checkpoint weights do not fit the head: {' '.join(first)}") from err
        head.eval()
        state, rates = None, []
        with torch.no_grad():
            for _ in range(spec.n_rounds):
                x = torch.randn(batch_size, spec.steps_per_round, spec.in_features)
                out = head(x, state, record_dynamics=True)
                state = out.state
                rates.append(out.dynamics["firing_rate"])  # [L, B, T]
    return tuple(float(r) for r in torch.cat(rates, dim=-1).mean(dim=(1, 2)))


# ----------------------------------------------------------------------------- command line


def _conventions() -> str:
    doc = __doc__ or ""
    start, end = doc.find("Conventions\n-----------\n"), doc.find("Command line\n")
    if start < 0 or end < 0:  # docstrings stripped (python -OO)
        return "Conventions: see the docstring of lerobot_dsvla.analysis.cost."
    return doc[start:end].strip()


def _fmt_count(value: float) -> str:
    return f"{value / 1e6:,.3f} M"


def _table(rows: Mapping[str, HeadCost], which: str) -> list[str]:
    header = ("head", "params", "eff. params", "dense MAC", "eff. MAC", "eff. ACC", "energy mJ", "dense mJ")
    lines = []
    for name, cost in rows.items():
        ops = getattr(cost, which)
        lines.append(
            (
                name,
                _fmt_count(cost.params),
                _fmt_count(cost.params_effective),
                _fmt_count(ops.dense_macs),
                _fmt_count(ops.effective_macs),
                _fmt_count(ops.effective_accs),
                f"{ops.energy_mj:.4f}",
                f"{ops.dense_energy_mj:.4f}",
            )
        )
    widths = [max(len(r[i]) for r in [header, *lines]) for i in range(len(header))]

    def fmt(row: Sequence[str]) -> str:
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:], strict=True)]
        return "  ".join(cells)

    return [fmt(header), "  ".join("-" * w for w in widths)] + [fmt(r) for r in lines]


def _describe(name: str, spec: HeadSpec) -> str:
    if not spec.is_spiking:
        return (
            f"{name}: H={spec.in_features} (hidden {2 * spec.in_features}), {spec.mlp_num_blocks} residual "
            f"blocks, A={spec.action_dim}, {spec.steps_per_round} tokens/round"
        )
    gate = "gated" if spec.use_inhibitory_gate else "ungated"
    return (
        f"{name}: D_1={spec.in_features}, N={spec.hidden_size}, L={spec.num_layers}, nb={spec.num_branches}, "
        f"{gate}, A={spec.action_dim}, {spec.steps_per_round} internal steps/round"
    )


def render_table(costs: Mapping[str, HeadCost], notes: Sequence[str] = ()) -> str:
    """Render the readable report: dimensions, rates, per-round and per-prediction tables, conventions."""
    first = next(iter(costs.values())).spec
    lines = ["Action-head cost (analytical; effective = ideal event-driven execution)", ""]
    lines += ["Dimensions:"] + [f"  {_describe(n, c.spec)}" for n, c in costs.items()]
    lines += [f"  rounds per prediction: {first.n_rounds}"]
    rated = {n: c for n, c in costs.items() if c.firing_rates is not None}
    if rated:
        lines += [
            "Firing rates of layers 1..L's spikes (layer l's feeds layer l+1; the last weights resets):"
        ]
        lines += [f"  {n}: " + ", ".join(f"{r:.4f}" for r in c.firing_rates) for n, c in rated.items()]
    lines += [f"  {note}" for note in notes]
    lines += ["", f"Per prediction round ({first.steps_per_round} internal steps / tokens):"]
    lines += _table(costs, "per_round")
    lines += ["", f"Per full prediction ({first.n_rounds} rounds):"]
    lines += _table(costs, "per_prediction")
    if "dendritic" in costs and "mlp" in costs:
        d, m = costs["dendritic"], costs["mlp"]
        lines += [
            "",
            f"mlp / dendritic: params x{m.params / d.params:.2f}, dense MACs x{m.dense_macs / d.dense_macs:.2f}, "
            f"energy x{m.energy_mj / d.energy_mj:.2f} (effective), "
            f"x{m.per_round.dense_energy_mj / d.per_round.dense_energy_mj:.2f} (dense)",
        ]
    lines += ["", _conventions()]
    return "\n".join(lines)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-cost",
        description="Analytical parameter / MAC / ACC / energy cost of DS-VLA's action heads (per prediction "
        "round and per full prediction), with the counting conventions.",
    )
    parser.add_argument(
        "--heads",
        nargs="+",
        choices=HEAD_NAMES,
        default=list(DEFAULT_HEADS),
        help="heads to count (default: dendritic mlp); dendritic and lif follow the config's gate setting",
    )
    dims = parser.add_mutually_exclusive_group()
    dims.add_argument("--config", type=Path, help="DS-VLA policy config.json giving the dimensions")
    dims.add_argument(
        "--checkpoint",
        type=Path,
        help="LeRobot pretrained_model folder (config.json + model.safetensors); with --measure-rates its "
        f"head weights ({CHECKPOINT_HEAD_PREFIX}*) are used",
    )
    parser.add_argument(
        "--mlp-hidden", type=int, default=2048, help="token width H of the MLP head (default 2048)"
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
    parser.add_argument("--json", action="store_true", help="print one JSON object keyed by head")
    return parser


def _run(args: argparse.Namespace) -> tuple[dict[str, HeadCost], dict[str, str], list[str]]:
    if args.mlp_hidden < 1:
        raise ValueError(f"--mlp-hidden must be >= 1, got {args.mlp_hidden}")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    notes: list[str] = []
    config: dict[str, Any] | None = None
    ckpt_dir: Path | None = None
    if args.checkpoint is not None:
        ckpt_dir = _checkpoint_dir(args.checkpoint)
        config = load_config(ckpt_dir / "config.json")
        notes.append(f"dimensions from checkpoint {ckpt_dir}")
    elif args.config is not None:
        config = load_config(args.config)
        notes.append(f"dimensions from config {args.config}")
    specs, missing = make_specs(config, args.heads, args.mlp_hidden)
    if config is not None and missing:
        notes.append("config fields missing, defaults used: " + ", ".join(missing))

    ckpt_spec, ckpt_weights = None, None
    if args.measure_rates and ckpt_dir is not None:
        ckpt_spec = _checkpoint_spec(config or {})
        if ckpt_spec is not None:
            ckpt_weights = load_head_state_dict(ckpt_dir)
    mask_seed = (config or {}).get("mask_seed", 0)
    mask_seed = mask_seed if isinstance(mask_seed, int) and not isinstance(mask_seed, bool) else 0

    costs: dict[str, HeadCost] = {}
    sources: dict[str, str] = {}
    for name, spec in specs.items():
        rates: Sequence[float] | None = None
        if not spec.is_spiking:
            pass
        elif args.measure_rates:
            trained = ckpt_weights is not None and spec == ckpt_spec
            rates = measure_firing_rates(
                spec, ckpt_weights if trained else None, args.batch_size, args.seed, mask_seed
            )
            weights = f"checkpoint weights ({ckpt_dir})" if trained else "random-init weights"
            sources[name] = f"measured: {weights}, N(0,1) inputs, batch {args.batch_size}, seed {args.seed}"
        elif args.rates is not None:
            rates = args.rates
            sources[name] = "assumed (--rates)"
        else:
            sources[name] = "assumed (paper defaults)"
        costs[name] = head_cost(spec, rates)
    notes += [f"{n} rates: {s}" for n, s in sources.items()]
    return costs, sources, notes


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
        costs, sources, notes = _run(args)
    except ValueError as err:
        parser.error(str(err))  # exits with status 2, no traceback
    if args.json:
        payload = {}
        for name, cost in costs.items():
            payload[name] = cost.to_dict()
            if name in sources:
                payload[name]["rates_source"] = sources[name]
        json.dump(payload, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(render_table(costs, notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
