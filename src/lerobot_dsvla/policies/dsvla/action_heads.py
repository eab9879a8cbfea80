"""Action heads of DS-VLA: the dendritic spiking head, its point-neuron variant, and an MLP baseline.

All heads map the state-conditioned query tokens ``X`` ``[B, T, in_features]`` to continuous actions
``[B, T, action_dim]`` and share one call signature, so the policy can swap them behind the same
backbone, queries and FiLM fusion:

- ``"dendritic"``: :class:`DendriticSpikingHead`, stacked DH-LIF layers with ``head_num_branches``
  (2 in the paper) complementary dendritic branches per neuron and (optionally) the per-neuron
  inhibitory gate.
- ``"lif"``: the same head with one branch per neuron, i.e. a point-neuron LIF spiking head (the mask
  is all ones, so each neuron sees every input).
- ``"mlp"``: :class:`MLPActionHead`, the OpenVLA-OFT-style parallel regression head used by starVLA.

In the spiking heads each query position is one internal time step. Binary spikes flow from layer to
layer, and the actions are read out linearly from the running mean of the last layer's post-reset
membrane potential over the steps of the current call, so sub-threshold information reaches the
output. Neural states can be carried from one call (prediction round) into the next.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor, nn

from lerobot_dsvla.neurons.dhlif import DHLIFLayer, DHLIFState
from lerobot_dsvla.policies.dsvla.configuration_dsvla import HEAD_TYPES

if TYPE_CHECKING:
    from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

__all__ = [
    "ACTION_HEAD_TYPES",
    "DendriticSpikingHead",
    "HeadOutput",
    "HeadState",
    "MLPActionHead",
    "build_action_head",
    "build_action_head_from_config",
]

ACTION_HEAD_TYPES: tuple[str, ...] = HEAD_TYPES  # One list of head types: the config's.


class HeadState(NamedTuple):
    """Recurrent state of a spiking head, carried between calls.

    Attributes:
        layers: One :class:`DHLIFState` per layer.
        step: Internal steps run so far in this prediction (sets where TBPTT cuts fall).
    """

    layers: tuple[DHLIFState, ...]
    step: int


class HeadOutput(NamedTuple):
    """Output of an action head.

    Attributes:
        actions: Predicted actions ``[B, T, action_dim]``.
        state: Head state after the call (``None`` for stateless heads).
        dynamics: Per-layer diagnostics ``name -> [L, B, T]`` when requested, else ``None``.
    """

    actions: Tensor
    state: HeadState | None = None
    dynamics: dict[str, Tensor] | None = None


class DendriticSpikingHead(nn.Module):
    """Stack of DH-LIF layers with a cumulative-mean membrane readout.

    With ``num_branches=1`` this is the ``"lif"`` head: point LIF neurons with the same dynamics,
    readout and training, but no dendritic compartmentalisation.

    Truncated BPTT: with global step ``s = state.step + t``, every layer's state is detached before
    step ``t`` whenever ``s > 0`` and ``s % tbptt_steps == 0``; states themselves are never reset. The
    readout's running mean spans the current call only, so cuts are complete when calls are at most
    ``tbptt_steps`` long (the policy's rounds are exactly ``tbptt_steps`` long).

    Args:
        in_features: Width of the input tokens (query width, 768 in the paper).
        hidden_size: Neurons per layer.
        num_layers: Number of stacked DH-LIF layers.
        num_branches: Dendritic branches per neuron (1 gives the point-neuron ``"lif"`` head).
        action_dim: Action dimension.
        use_inhibitory_gate: Whether each layer has the per-neuron inhibitory gate.
        surrogate_slope: Fast-sigmoid surrogate slope.
        tbptt_steps: Detach states every this many internal steps.
        mask_seed: Seed of layer 0's dendritic mask; layer ``l`` uses ``mask_seed + l``.
    """

    def __init__(
        self,
        in_features: int = 768,
        hidden_size: int = 1536,
        num_layers: int = 3,
        num_branches: int = 2,
        action_dim: int = 7,
        use_inhibitory_gate: bool = True,
        surrogate_slope: float = 25.0,
        tbptt_steps: int = 8,
        mask_seed: int = 0,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        if tbptt_steps < 1:
            raise ValueError(f"tbptt_steps must be >= 1, got {tbptt_steps}")
        self.in_features = in_features
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.num_branches = num_branches
        self.action_dim = action_dim
        self.use_inhibitory_gate = use_inhibitory_gate
        self.tbptt_steps = tbptt_steps
        self.layers = nn.ModuleList(
            DHLIFLayer(
                in_features=in_features if layer == 0 else hidden_size,
                num_neurons=hidden_size,
                num_branches=num_branches,
                use_inhibitory_gate=use_inhibitory_gate,
                surrogate_slope=surrogate_slope,
                mask_seed=mask_seed + layer,
            )
            for layer in range(num_layers)
        )
        self.readout = nn.Linear(hidden_size, action_dim)

    def forward(self, x: Tensor, state: HeadState | None = None, record_dynamics: bool = False) -> HeadOutput:
        """Predict one action per query position.

        Args:
            x: Query tokens ``[B, T, in_features]``; each position is one internal step.
            state: State from a previous call to continue from (no reset); ``None`` starts at zero.
            record_dynamics: Also return detached per-layer diagnostics, each ``[L, B, T]``:
                ``firing_rate``, ``dendrite_abs_mean``, ``membrane_abs_mean`` and, for gated heads,
                ``gate_mean`` (means over neurons, and over branches for the dendrites).

        Returns:
            A :class:`HeadOutput` with actions ``[B, T, action_dim]`` and the new :class:`HeadState`.
        """
        if x.dim() != 3:
            raise ValueError(f"expected input [B, T, {self.in_features}], got {tuple(x.shape)}")
        T = x.shape[1]
        step0 = 0 if state is None else state.step
        if state is not None and len(state.layers) != self.num_layers:
            raise ValueError(f"state has {len(state.layers)} layers, head has {self.num_layers}")
        detach_at = [t for t in range(T) if (step0 + t) > 0 and (step0 + t) % self.tbptt_steps == 0]

        layer_states: list[DHLIFState] = []
        outputs = []
        h = x
        for i, layer in enumerate(self.layers):
            out = layer(
                h, None if state is None else state.layers[i], detach_at=detach_at, record=record_dynamics
            )
            layer_states.append(out.state)
            outputs.append(out)
            h = out.spikes  # binary spikes drive the next layer

        # Running mean of the last layer's post-reset membrane over this call's steps.
        u = outputs[-1].membrane
        counts = torch.arange(1, T + 1, device=u.device, dtype=u.dtype).view(1, T, 1)
        actions = self.readout(u.cumsum(dim=1) / counts)

        dynamics = None
        if record_dynamics:
            with torch.no_grad():
                dynamics = {
                    "firing_rate": torch.stack([o.spikes.mean(-1) for o in outputs]),
                    "dendrite_abs_mean": torch.stack([o.dendrite.abs().mean((-2, -1)) for o in outputs]),
                    "membrane_abs_mean": torch.stack([o.membrane.abs().mean(-1) for o in outputs]),
                }
                if self.use_inhibitory_gate:
                    dynamics["gate_mean"] = torch.stack([o.gate.mean(-1) for o in outputs])
        return HeadOutput(actions=actions, state=HeadState(tuple(layer_states), step0 + T), dynamics=dynamics)


class _ResidualBlock(nn.Module):
    """``x + ReLU(Linear(LN(x)))``."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        return x + torch.relu(self.fc(self.norm(x)))


class MLPActionHead(nn.Module):
    """OpenVLA-OFT-style parallel regression head (as in starVLA), applied to each token independently.

    Per token: ``LN -> Linear(H, 2H) -> ReLU -> num_blocks x [x + ReLU(Linear(2H, 2H)(LN(x)))]
    -> Linear(2H, action_dim)``.

    Args:
        in_features: Token width ``H``.
        action_dim: Action dimension.
        num_blocks: Number of residual blocks.
    """

    def __init__(self, in_features: int, action_dim: int = 7, num_blocks: int = 2) -> None:
        super().__init__()
        width = 2 * in_features
        self.in_features = in_features
        self.action_dim = action_dim
        self.norm = nn.LayerNorm(in_features)
        self.fc_in = nn.Linear(in_features, width)
        self.blocks = nn.ModuleList(_ResidualBlock(width) for _ in range(num_blocks))
        self.fc_out = nn.Linear(width, action_dim)

    def forward(self, x: Tensor, state: HeadState | None = None, record_dynamics: bool = False) -> HeadOutput:
        """Regress one action per token.

        Args:
            x: Tokens ``[B, T, in_features]``.
            state: Ignored (the head is stateless); accepted for a uniform interface.
            record_dynamics: Ignored; there are no neural dynamics.

        Returns:
            A :class:`HeadOutput` with actions ``[B, T, action_dim]``, ``state=None``, ``dynamics=None``.
        """
        h = torch.relu(self.fc_in(self.norm(x)))
        for block in self.blocks:
            h = block(h)
        return HeadOutput(actions=self.fc_out(h), state=None, dynamics=None)


def build_action_head(
    head_type: str,
    in_features: int,
    hidden_size: int,
    num_layers: int,
    action_dim: int,
    use_inhibitory_gate: bool = True,
    surrogate_slope: float = 25.0,
    tbptt_steps: int = 8,
    mask_seed: int = 0,
    num_branches: int = 2,
) -> nn.Module:
    """Build an action head by name.

    Args:
        head_type: ``"dendritic"`` (``num_branches`` branches per neuron), ``"lif"`` (1 branch: point
            neurons, whatever ``num_branches`` says) or ``"mlp"`` (OFT-style regression head; the
            spiking-only arguments are ignored).
        in_features: Input token width.
        hidden_size: Neurons per spiking layer.
        num_layers: Number of spiking layers.
        action_dim: Action dimension.
        use_inhibitory_gate: Per-neuron inhibitory gate in the spiking heads.
        surrogate_slope: Fast-sigmoid surrogate slope.
        tbptt_steps: TBPTT window in internal steps.
        mask_seed: Seed of the dendritic masks.
        num_branches: Dendritic branches per neuron of a ``"dendritic"`` head (at least 2): each
            neuron's inputs are split into this many disjoint, near-equal subsets by a per-neuron
            random permutation (:func:`~lerobot_dsvla.neurons.dhlif.complementary_branch_mask`).

    Returns:
        The head module.

    Raises:
        ValueError: If ``head_type`` is unknown, or a dendritic head gets fewer than 2 branches.
    """
    if head_type == "mlp":
        return MLPActionHead(in_features=in_features, action_dim=action_dim)
    if head_type in ("dendritic", "lif"):
        if head_type == "dendritic" and num_branches < 2:
            raise ValueError(
                f"a dendritic head needs num_branches >= 2, got {num_branches}; use head_type='lif' "
                "for point neurons"
            )
        return DendriticSpikingHead(
            in_features=in_features,
            hidden_size=hidden_size,
            num_layers=num_layers,
            num_branches=num_branches if head_type == "dendritic" else 1,
            action_dim=action_dim,
            use_inhibitory_gate=use_inhibitory_gate,
            surrogate_slope=surrogate_slope,
            tbptt_steps=tbptt_steps,
            mask_seed=mask_seed,
        )
    raise ValueError(f"unknown head_type {head_type!r}; valid choices: {', '.join(ACTION_HEAD_TYPES)}")


def build_action_head_from_config(config: DSVLAConfig) -> nn.Module:
    """Build the action head a DS-VLA config describes (the one the policy and the cost tool use).

    Args:
        config: The policy config; its action feature gives ``action_dim``.

    Returns:
        The head module, from ``head_type``, ``query_dim``, ``head_hidden_size``, ``head_num_layers``,
        ``head_num_branches``, ``use_inhibitory_gate``, ``surrogate_slope``, ``tbptt_steps`` and
        ``mask_seed``.
    """
    return build_action_head(
        head_type=config.head_type,
        in_features=config.query_dim,
        hidden_size=config.head_hidden_size,
        num_layers=config.head_num_layers,
        action_dim=config.action_dim,
        use_inhibitory_gate=config.use_inhibitory_gate,
        surrogate_slope=config.surrogate_slope,
        tbptt_steps=config.tbptt_steps,
        mask_seed=config.mask_seed,
        num_branches=config.head_num_branches,
    )
