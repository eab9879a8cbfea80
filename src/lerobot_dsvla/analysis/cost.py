"""Analytical cost of DS-VLA's action heads: parameters, MACs / ACCs and arithmetic energy.

Counting only (pure functions returning dataclasses); the command line is
:mod:`lerobot_dsvla.analysis.cost_cli` (``lerobot-dsvla-cost``). Every head is the module that
:func:`~lerobot_dsvla.policies.dsvla.action_heads.build_action_head_from_config` builds from a
:class:`~lerobot_dsvla.policies.dsvla.configuration_dsvla.DSVLAConfig`, the same call the policy makes:
its layer widths, branches, gates and masks are read off the built module, so the counts cannot drift
from what the policy runs. Nothing is timed; only :func:`measure_firing_rates` runs a head.

Example::

    >>> from lerobot_dsvla.analysis.cost import head_cost, oft_head_cost
    >>> ds = head_cost(convention="paper")  # the paper's dendritic head, rates 0.10 / 0.05
    >>> round(ds.params / 1e6, 3), round(ds.dense_macs / 1e6, 3), round(ds.energy_mj, 3)
    (17.738, 141.644, 0.182)
    >>> oft = oft_head_cost(convention="paper")  # OFT-style MLP head at H = 2048, 8 tokens
    >>> round(oft.params / 1e6, 3), round(oft.dense_macs / 1e6, 3), round(oft.energy_mj, 3)
    (42.004, 335.774, 1.074)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
from torch import nn

from lerobot_dsvla.policies.dsvla.action_heads import (
    DendriticSpikingHead,
    MLPActionHead,
    build_action_head,
    build_action_head_from_config,
)
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

__all__ = [
    "CONVENTIONS",
    "CONVENTION_TEXT",
    "DEFAULT_LAYER_RATES",
    "E_ADD_PJ",
    "E_MUL_PJ",
    "GROOT_NOT_COUNTED",
    "HEAD_VARIANTS",
    "LIBERO_ACTION_DIM",
    "OFT_HIDDEN_SIZE",
    "PAPER_STATE_OPS_PER_NEURON",
    "PAPER_TABLE",
    "HeadCost",
    "OpCounts",
    "count_head",
    "head_cost",
    "energy_mj",
    "layer_rates",
    "load_head_weights",
    "measure_firing_rates",
    "oft_head_cost",
    "paper_config",
    "variant_config",
]

E_MUL_PJ = 3.1  # pJ per multiply (CLIF / Lemaire et al., as in the paper)
E_ADD_PJ = 0.1  # pJ per add
DEFAULT_LAYER_RATES: tuple[float, ...] = (0.10, 0.05)  # spikes of layers 1, 2 (= into layers 2, 3)
OFT_HIDDEN_SIZE = 2048  # Qwen2.5-VL-3B's hidden size: the width OFT's MLP head reads
LIBERO_ACTION_DIM = 7
# Paper convention: the state update of a DH-LIF neuron costs this many MACs and ACCs per step.
PAPER_STATE_OPS_PER_NEURON = 6
HEAD_VARIANTS: tuple[str, ...] = ("dendritic", "dendritic_ungated", "lif")

CONVENTIONS: tuple[str, ...] = ("full", "paper")
CONVENTION_TEXT: dict[str, str] = {
    "full": (
        "full (default): every arithmetic operation we can name. Dense = every weight product (mask "
        "ignored) plus bias adds and the neuron state arithmetic, at every neuron every step. "
        "Effective = mask zeros skipped; synapses fed by binary spikes become ACCs weighted by the "
        "input's firing rate; gates and readout stay MACs; bias adds are ACCs; per neuron and step: "
        "(1 - g) 1 ACC and (1 - g) * I nb MACs (gated layers), branch filter 2 MACs + 1 ACC per branch, "
        "soma 1 MAC + nb ACCs, threshold compare 1 ACC, reset 1 ACC (effective: weighted by the layer's "
        "own rate); cumulative-mean readout 1 MAC + 1 ACC per last-layer neuron. MLP head: every Linear "
        "weight (MACs), bias and residual adds (ACCs); LayerNorm and ReLU not counted."
    ),
    "paper": (
        "paper (reproduces the paper's Table 5): dense = weight products only (masked synapses "
        "counted dense, gate, readout), no bias adds, no state arithmetic. Effective = synapses with "
        "mask zeros skipped, spike-fed ones as ACCs weighted by the input's firing rate, gates and "
        f"readout as MACs, plus exactly {PAPER_STATE_OPS_PER_NEURON} MACs and "
        f"{PAPER_STATE_OPS_PER_NEURON} ACCs of state update per neuron per layer per step (whatever "
        "the branches), no bias adds. MLP head: weight products only, no ACCs."
    ),
}
# Figures the paper prints (Table 5, "Action-head cost"): counts in millions, energy in mJ, per
# prediction round for DS-VLA (8 internal steps), one pass for OFT, ten denoising steps for GR00T.
PAPER_TABLE: dict[str, dict[str, float]] = {
    "dendritic": {
        "params": 17.738,
        "dense_macs": 141.644,
        "effective_macs": 56.930,
        "effective_accs": 3.052,
        "energy_mj": 0.182,
    },
    "mlp": {"params": 42.004, "dense_macs": 335.774, "energy_mj": 1.074},
    "groot": {"params": 100.865, "dense_macs": 78327.0},
}
GROOT_NOT_COUNTED = (
    "GR00T is not counted: LeRobot 0.6.1's lerobot.policies.groot implements GR00T N1.7 only (its N1.5 "
    "support was removed), whose action head at its config's defaults (32-layer DiT of width 1536, "
    "horizon 40, 132-d actions, 32 embodiments) has 1,620.516 M parameters (built with random weights "
    "on the meta device); that is not the paper's ten-step GR00T head (100.865 M parameters, "
    "78.327 G dense MACs), and the module also needs the optional package diffusers, which this "
    "package does not install. The paper's GR00T figures are shown for reference only."
)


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
        return energy_mj(self.effective_macs, self.effective_accs)

    @property
    def dense_energy_mj(self) -> float:
        """Arithmetic energy of the dense counts, in mJ."""
        return energy_mj(self.dense_macs, self.dense_accs)

    def to_dict(self) -> dict[str, float]:
        """Counts and energies as a flat dict (integral counts as ``int``)."""
        out: dict[str, float] = {k: _num(v) for k, v in asdict(self).items()}
        out["energy_mj"] = round(self.energy_mj, 12)
        out["dense_energy_mj"] = round(self.dense_energy_mj, 12)
        return out


@dataclass(frozen=True)
class HeadCost:
    """Cost of one action head under one counting convention.

    Attributes:
        kind: ``"spiking"`` or ``"mlp"``.
        convention: One of :data:`CONVENTIONS`.
        dims: The built module's dimensions (layer widths, neurons, branches, gates, readout).
        params: Stored parameters (every element of every parameter; the mask is a buffer).
        params_effective: Stored parameters minus the masked-out synapse weights.
        per_step: Counts per internal step (spiking) or per token (MLP).
        steps_per_round: Internal steps or tokens per prediction round (one pass of the head).
        rounds_per_prediction: Rounds per full prediction (DS-VLA: ``n_rounds``; OFT: one pass).
        firing_rates: Rate of each spiking layer's output spikes used for the effective counts
            (``None`` for the MLP head).
    """

    kind: str
    convention: str
    dims: dict[str, Any]
    params: int
    params_effective: int
    per_step: OpCounts
    steps_per_round: int
    rounds_per_prediction: int
    firing_rates: tuple[float, ...] | None

    @property
    def per_round(self) -> OpCounts:
        """Counts per prediction round (the paper's table reports these)."""
        return self.per_step.scaled(self.steps_per_round)

    @property
    def per_prediction(self) -> OpCounts:
        """Counts per full prediction (``rounds_per_prediction`` rounds)."""
        return self.per_round.scaled(self.rounds_per_prediction)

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
        """JSON-ready dict: per-round figures at the top level, full-prediction ones under ``per_prediction``."""
        return {
            "convention": self.convention,
            "params": self.params,
            "params_effective": self.params_effective,
            **self.per_round.to_dict(),
            "firing_rates": list(self.firing_rates) if self.firing_rates is not None else None,
            "dims": dict(self.dims),
            "steps_per_round": self.steps_per_round,
            "per_step": self.per_step.to_dict(),
            "per_prediction": {"rounds": self.rounds_per_prediction, **self.per_prediction.to_dict()},
        }


def energy_mj(macs: float, accs: float) -> float:
    """Arithmetic energy ``E = C_MAC (3.1 + 0.1) pJ + C_ACC 0.1 pJ``, in mJ."""
    return (macs * (E_MUL_PJ + E_ADD_PJ) + accs * E_ADD_PJ) * 1e-9  # 1 pJ = 1e-9 mJ


def _num(value: float) -> float:
    # Rates make effective counts fractional; round away float noise for the JSON.
    return int(value) if float(value).is_integer() else round(float(value), 6)


def _check_convention(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {', '.join(CONVENTIONS)}, got {convention!r}")


# ----------------------------------------------------------------------------- configs


def paper_config(**overrides: Any) -> DSVLAConfig:
    """The paper's DS-VLA config (the :class:`DSVLAConfig` defaults) with LIBERO's 7-d action.

    Args:
        **overrides: Config fields to change (e.g. ``head_num_branches=4``).
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION

    features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(LIBERO_ACTION_DIM,))}
    return DSVLAConfig(**{"output_features": features, **overrides})


def variant_config(config: DSVLAConfig, variant: str) -> DSVLAConfig:
    """The config of one head variant behind the same dimensions.

    Args:
        config: The policy config (its head fields give the dimensions).
        variant: ``"dendritic"`` (the config's gate setting), ``"dendritic_ungated"`` or ``"lif"``.

    Raises:
        ValueError: On an unknown variant, or a config that cannot hold it (e.g. a dendritic
            variant of a config with ``head_num_branches=1``).
    """
    if variant == "dendritic":
        return replace(config, head_type="dendritic")
    if variant == "dendritic_ungated":
        return replace(config, head_type="dendritic", use_inhibitory_gate=False)
    if variant == "lif":
        return replace(config, head_type="lif")
    raise ValueError(f"unknown head variant {variant!r}; valid: {', '.join(HEAD_VARIANTS)}")


# ----------------------------------------------------------------------------- counting


def layer_rates(num_layers: int, rates: Sequence[float] | None = None) -> tuple[float, ...]:
    """Resolve the firing rate of each spiking layer's output spikes.

    Args:
        num_layers: Spiking layers ``L``.
        rates: ``L - 1`` rates (layers 1..L-1, i.e. the spikes entering layers 2..L; the last layer's own
            rate, which only weights its resets in the full convention, is then taken equal to the
            last one given) or ``L`` rates. ``None``: :data:`DEFAULT_LAYER_RATES`, continued with its
            last value as needed.

    Returns:
        ``L`` rates in [0, 1].

    Raises:
        ValueError: On a wrong number of rates or a rate outside [0, 1].
    """
    L = num_layers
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


def _spiking_step(head: DendriticSpikingHead, rates: tuple[float, ...], convention: str) -> OpCounts:
    dm = da = em = ea = 0.0
    for index, layer in enumerate(head.layers):
        D, N, nb = layer.in_features, layer.num_neurons, layer.num_branches
        kept = int(torch.count_nonzero(layer.mask))  # synapses the mask keeps (N * D for a partition)
        gated = layer.gate is not None
        dm += N * nb * D  # every synapse weight, mask ignored
        if index == 0:
            em += kept  # real-valued input: kept synapses stay MACs
        else:
            ea += rates[index - 1] * kept  # one accumulate per input spike and target synapse
        if gated:  # the gate sees the whole input: dense MACs in both counts, even on spikes
            dm += N * D
            em += N * D
        if convention == "paper":
            em += PAPER_STATE_OPS_PER_NEURON * N
            ea += PAPER_STATE_OPS_PER_NEURON * N
            continue
        bias = N * nb + (N if gated else 0)
        mults = N * nb * 2 + N + (N * nb if gated else 0)  # branch filter, soma, (1 - g) * I
        adds = N * nb + N * nb + N + (N if gated else 0)  # branch add, branch sum, compare, 1 - g
        dm += mults
        em += mults
        da += bias + adds + N  # reset on every neuron
        ea += bias + adds + rates[index] * N  # reset only where a spike fired
    N, A = head.readout.in_features, head.readout.out_features
    dm += N * A
    em += N * A
    if convention == "full":
        dm += N  # cumulative mean: times the constant 1/t
        em += N
        da += N + A  # running sum, readout bias
        ea += N + A
    return OpCounts(dm, da, em, ea)


def _mlp_token(head: MLPActionHead, convention: str) -> OpCounts:
    linears = [m for m in head.modules() if isinstance(m, nn.Linear)]
    macs = float(sum(m.in_features * m.out_features for m in linears))
    accs = 0.0
    if convention == "full":
        accs = float(sum(m.out_features for m in linears if m.bias is not None))
        accs += float(sum(block.fc.out_features for block in head.blocks))  # residual adds
    return OpCounts(macs, accs, macs, accs)


def _spiking_dims(head: DendriticSpikingHead) -> dict[str, Any]:
    return {
        "layer_inputs": [layer.in_features for layer in head.layers],
        "neurons": head.hidden_size,
        "layers": head.num_layers,
        "branches": head.num_branches,
        "gated": head.use_inhibitory_gate,
        "action_dim": head.action_dim,
    }


def count_head(
    head: nn.Module,
    *,
    steps_per_round: int,
    rounds_per_prediction: int,
    rates: Sequence[float] | None = None,
    convention: str = "full",
) -> HeadCost:
    """Count a built action head's parameters, operations and arithmetic energy.

    Args:
        head: A :class:`DendriticSpikingHead` (``dendritic`` or ``lif``) or an :class:`MLPActionHead`.
        steps_per_round: Internal steps (spiking) or tokens (MLP) per round.
        rounds_per_prediction: Rounds per full prediction.
        rates: Firing rates of the spiking layers' output spikes (see :func:`layer_rates`); ``None``
            uses the paper's. Ignored for the MLP head.
        convention: One of :data:`CONVENTIONS` (see :data:`CONVENTION_TEXT`).

    Returns:
        The :class:`HeadCost`.

    Raises:
        ValueError: On an unknown head class, convention, or invalid rates or step counts.
    """
    _check_convention(convention)
    for name, value in (
        ("steps_per_round", steps_per_round),
        ("rounds_per_prediction", rounds_per_prediction),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    params = sum(p.numel() for p in head.parameters())
    if isinstance(head, DendriticSpikingHead):
        resolved: tuple[float, ...] | None = layer_rates(head.num_layers, rates)
        masked = sum(int(layer.mask.numel() - torch.count_nonzero(layer.mask)) for layer in head.layers)
        return HeadCost(
            kind="spiking",
            convention=convention,
            dims=_spiking_dims(head),
            params=params,
            params_effective=params - masked,
            per_step=_spiking_step(head, resolved, convention),
            steps_per_round=steps_per_round,
            rounds_per_prediction=rounds_per_prediction,
            firing_rates=resolved,
        )
    if isinstance(head, MLPActionHead):
        dims = {
            "in_features": head.in_features,
            "width": head.fc_in.out_features,
            "blocks": len(head.blocks),
            "action_dim": head.action_dim,
        }
        return HeadCost(
            kind="mlp",
            convention=convention,
            dims=dims,
            params=params,
            params_effective=params,
            per_step=_mlp_token(head, convention),
            steps_per_round=steps_per_round,
            rounds_per_prediction=rounds_per_prediction,
            firing_rates=None,
        )
    raise ValueError(
        f"cannot count a {type(head).__name__}; expected a DendriticSpikingHead or MLPActionHead"
    )


def head_cost(
    config: DSVLAConfig | None = None,
    variant: str | None = None,
    rates: Sequence[float] | None = None,
    convention: str = "full",
) -> HeadCost:
    """Count the action head a DS-VLA config builds.

    Args:
        config: The policy config; ``None``: :func:`paper_config`.
        variant: A :data:`HEAD_VARIANTS` name behind the config's dimensions; ``None``: the config's
            own ``head_type``.
        rates: Firing rates (spiking heads), see :func:`layer_rates`.
        convention: One of :data:`CONVENTIONS`.

    Returns:
        The :class:`HeadCost`: ``chunk_size`` steps per round, ``n_rounds`` rounds per prediction.
    """
    config = paper_config() if config is None else config
    if variant is not None:
        config = variant_config(config, variant)
    head = build_action_head_from_config(config)
    return count_head(
        head,
        steps_per_round=config.chunk_size,
        rounds_per_prediction=config.n_rounds,
        rates=rates,
        convention=convention,
    )


def oft_head_cost(
    hidden_size: int = OFT_HIDDEN_SIZE,
    action_dim: int = LIBERO_ACTION_DIM,
    tokens: int = 8,
    convention: str = "full",
) -> HeadCost:
    """Count the OpenVLA-OFT-style MLP head as OFT runs it: on the VLM's hidden states, one pass.

    Args:
        hidden_size: Token width ``H`` (the VLM hidden size; 2048 for Qwen2.5-VL-3B).
        action_dim: Action dimension.
        tokens: Action tokens per pass (one action each).
        convention: One of :data:`CONVENTIONS`.
    """
    if isinstance(hidden_size, bool) or not isinstance(hidden_size, int) or hidden_size < 1:
        raise ValueError(f"the MLP head's width must be an integer >= 1, got {hidden_size!r}")
    head = build_action_head(
        "mlp", in_features=hidden_size, hidden_size=0, num_layers=0, action_dim=action_dim
    )
    return count_head(head, steps_per_round=tokens, rounds_per_prediction=1, convention=convention)


def load_head_weights(head: nn.Module, state_dict: Mapping[str, torch.Tensor]) -> None:
    """Load trained weights into a head built from the same config.

    Raises:
        ValueError: If the weights do not fit the head (names or shapes).
    """
    try:
        head.load_state_dict(dict(state_dict), strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0:3]
        raise ValueError(f"checkpoint weights do not fit the head: {' '.join(first)}") from err


def measure_firing_rates(
    head: DendriticSpikingHead,
    steps_per_round: int,
    n_rounds: int,
    batch_size: int = 4,
    seed: int = 0,
) -> tuple[float, ...]:
    """Measure each spiking layer's mean firing rate on random inputs.

    Runs ``n_rounds`` rounds of ``steps_per_round`` internal steps, carrying the state from round to
    round as the policy does, on N(0, 1) inputs, and averages each layer's spikes over neurons, batch,
    steps and rounds.

    Args:
        head: A spiking head (random-init or with trained weights).
        steps_per_round: Internal steps per round.
        n_rounds: Rounds.
        batch_size: Random input sequences.
        seed: Seed of the inputs (the global RNG state is restored).

    Returns:
        ``L`` rates in [0, 1].

    Raises:
        ValueError: If ``head`` is not a spiking head.
    """
    if not isinstance(head, DendriticSpikingHead):
        raise ValueError("firing rates exist only for spiking heads")
    was_training = head.training
    head.eval()
    state, rates = None, []
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        for _ in range(n_rounds):
            x = torch.randn(batch_size, steps_per_round, head.in_features)
            out = head(x, state, record_dynamics=True)
            state = out.state
            rates.append(out.dynamics["firing_rate"])  # [L, B, T]
    head.train(was_training)
    return tuple(float(r) for r in torch.cat(rates, dim=-1).mean(dim=(1, 2)))
