"""Dendritic heterogeneous leaky integrate-and-fire (DH-LIF) neurons with inhibitory gating.

A DH-LIF neuron has ``nb`` dendritic branches in front of one LIF soma. Each branch sees only its own
subset of the layer inputs (a fixed binary mask; a neuron's branch subsets are disjoint and together
cover every input), filters its current with its own learnable time constant, and the soma adds up the
branch states. An optional input-dependent inhibitory gate, one value per neuron shared by all of its
branches, scales down the incoming current before it reaches the branches.

Equations, for neuron ``i``, branch ``b`` and internal step ``t`` (``x_t`` is the layer input)::

    I[i,b,t]  = sum_j M[i,b,j] * W[i,b,j] * x[j,t] + c[i,b]        masked synaptic current
    g[i,t]    = sigmoid(sum_j Wg[i,j] * x[j,t] + bg[i])             inhibition (gated layers only)
    I~[i,b,t] = (1 - g[i,t]) * I[i,b,t]                             ungated: I~ = I
    d[i,b,t]  = beta[i,b] * d[i,b,t-1] + (1 - beta[i,b]) * I~[i,b,t],   beta = sigmoid(tau)
    u~[i,t]   = lambda[i] * u[i,t-1] + sum_b d[i,b,t] + alpha * u[i,t-1]
    z[i,t]    = H(u~[i,t] - theta[i])                               spike (fast-sigmoid surrogate)
    u[i,t]    = u~[i,t] - z[i,t] * theta[i]                         subtractive reset

with ``lambda = sigmoid(soma_decay_logit)`` in (0, 1) per neuron, ``alpha = max_skip * sigmoid(rho)``
one bounded skip coefficient per layer, and ``theta`` a learnable threshold per neuron. The gate only
touches the incoming current, so it never erases what the branches have already stored.

Code layout follows Norse: :func:`dhlif_step` is a pure single-step function
``(current, gate, state, params) -> (spikes, state)`` over two small NamedTuples, :class:`DHLIFState`
and :class:`DHLIFParameters` (as Norse's ``LIFState`` and ``LIFParameters``). The spike nonlinearity is
an argument, as SpikingJelly's ``surrogate_function``: by default the layer's
:class:`~lerobot_dsvla.neurons.surrogate.FastSigmoidSurrogate`.
:class:`DHLIFLayer` works in SpikingJelly's multi-step mode: since the layer has no recurrent synapses,
the masked synaptic product and the gate product are computed once for all ``B * T`` rows and only the
cheap elementwise recurrence loops over ``T``.

Example:
    >>> import torch
    >>> layer = DHLIFLayer(in_features=16, num_neurons=32, num_branches=2)
    >>> x = torch.randn(4, 8, 16)  # [batch, internal steps, features]
    >>> out = layer(x)
    >>> out.spikes.shape, out.membrane.shape, out.state.dendrite.shape
    (torch.Size([4, 8, 32]), torch.Size([4, 8, 32]), torch.Size([4, 32, 2]))
    >>> nxt = layer(torch.randn(4, 8, 16), state=out.state, detach_at=(0,))  # carry state, cut BPTT

Setting ``num_branches=1`` gives point LIF neurons (mask of ones); ``use_inhibitory_gate=False`` drops
the gate.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_dsvla.neurons.surrogate import FastSigmoidSurrogate

__all__ = [
    "DHLIFLayer",
    "DHLIFOutput",
    "DHLIFParameters",
    "DHLIFState",
    "complementary_branch_mask",
    "dhlif_step",
]

Surrogate = Callable[[Tensor], Tensor]
"""A spike function: Heaviside of ``u - theta`` forward, a surrogate derivative backward."""


class DHLIFState(NamedTuple):
    """State of a DH-LIF layer between internal steps.

    Attributes:
        dendrite: Branch states ``d``, shape ``[B, N, nb]``.
        membrane: Post-reset somatic membrane ``u``, shape ``[B, N]``.
    """

    dendrite: Tensor
    membrane: Tensor


class DHLIFParameters(NamedTuple):
    """Parameters of DH-LIF neurons for :func:`dhlif_step`, in their constrained form.

    :meth:`DHLIFLayer.step_parameters` builds them from a layer's learnable logits.

    Attributes:
        branch_decay: Branch decay ``beta`` in (0, 1), shape ``[N, nb]``.
        soma_decay: Somatic decay ``lambda`` in (0, 1), shape ``[N]``.
        skip: Membrane skip coefficient ``alpha`` (scalar tensor).
        threshold: Firing threshold ``theta``, shape ``[N]``.
        surrogate: Spike function applied to ``u~ - theta`` (default: fast sigmoid, slope 25).
    """

    branch_decay: Tensor
    soma_decay: Tensor
    skip: Tensor
    threshold: Tensor
    surrogate: Surrogate = FastSigmoidSurrogate()


class DHLIFOutput(NamedTuple):
    """Output of :meth:`DHLIFLayer.forward` over ``T`` internal steps.

    Attributes:
        spikes: Binary spikes ``z``, shape ``[B, T, N]``.
        membrane: Post-reset membrane ``u`` per step, shape ``[B, T, N]``.
        state: State after the last step (feed it to the next call to continue).
        gate: Inhibition ``g`` per step, ``[B, T, N]``; ``None`` unless ``record=True`` on a gated layer.
        dendrite: Branch states per step, ``[B, T, N, nb]``; ``None`` unless ``record=True``.
    """

    spikes: Tensor
    membrane: Tensor
    state: DHLIFState
    gate: Tensor | None = None
    dendrite: Tensor | None = None


def dhlif_step(
    current: Tensor, gate: Tensor | None, state: DHLIFState, params: DHLIFParameters
) -> tuple[Tensor, DHLIFState]:
    """Advance DH-LIF neurons by one internal step.

    Args:
        current: Masked synaptic branch currents ``I``, shape ``[B, N, nb]``.
        gate: Inhibition ``g`` in (0, 1), shape ``[B, N]`` (shared by a neuron's branches), or ``None``
            for an ungated layer.
        state: Previous state (``dendrite`` ``[B, N, nb]``, post-reset ``membrane`` ``[B, N]``).
        params: Decays, skip coefficient, threshold and spike function of the neurons.

    Returns:
        Spikes ``z`` of shape ``[B, N]`` and the new state.
    """
    if gate is not None:
        current = (1.0 - gate).unsqueeze(-1) * current
    beta, theta = params.branch_decay, params.threshold
    dendrite = beta * state.dendrite + (1.0 - beta) * current
    u_prev = state.membrane
    u_pre = params.soma_decay * u_prev + dendrite.sum(dim=-1) + params.skip * u_prev
    z = params.surrogate(u_pre - theta)
    membrane = u_pre - z * theta
    return z, DHLIFState(dendrite=dendrite, membrane=membrane)


def complementary_branch_mask(in_features: int, num_neurons: int, num_branches: int, seed: int) -> Tensor:
    """Draw the fixed complementary dendritic connectivity mask.

    Per neuron, an independent random permutation of the inputs is split into ``num_branches``
    near-equal consecutive chunks and branch ``b`` receives chunk ``b`` (DH-SNN's construction), so a
    neuron's branches see disjoint input subsets that together cover all inputs.

    Args:
        in_features: Number of layer inputs ``D``.
        num_neurons: Number of neurons ``N``.
        num_branches: Branches per neuron ``nb``.
        seed: Seed of the private generator (the global RNG is untouched).

    Returns:
        Float 0/1 tensor ``[N * nb, D]``; row ``n * nb + b`` is neuron ``n``'s branch ``b``.
    """
    if num_branches == 1:
        return torch.ones(num_neurons, in_features)
    gen = torch.Generator().manual_seed(seed)
    perms = torch.stack([torch.randperm(in_features, generator=gen) for _ in range(num_neurons)])
    # Position p of a permutation belongs to chunk floor(p * nb / D): chunk sizes differ by at most one.
    chunk = (torch.arange(in_features) * num_branches) // in_features
    mask = torch.zeros(num_neurons, num_branches, in_features)
    neuron_idx = torch.arange(num_neurons).unsqueeze(1).expand_as(perms)
    mask[neuron_idx, chunk.expand_as(perms), perms] = 1.0
    return mask.reshape(num_neurons * num_branches, in_features)


class DHLIFLayer(nn.Module):
    """Multi-step layer of DH-LIF neurons with complementary dendritic masks and an inhibitory gate.

    Args:
        in_features: Input width ``D``.
        num_neurons: Number of somatic neurons ``N``.
        num_branches: Dendritic branches per neuron ``nb`` (1 gives point LIF neurons).
        use_inhibitory_gate: Whether to gate branch currents with ``g = sigmoid(W_g x + b_g)``.
        surrogate_slope: Slope of the default surrogate, :class:`FastSigmoidSurrogate`.
        surrogate_function: Spike function with a surrogate derivative, e.g. a
            :class:`FastSigmoidSurrogate`; ``None`` builds the default from ``surrogate_slope``.
            An ``nn.Module`` becomes a submodule; it must not hold parameters or buffers of its own
            for checkpoints to keep their keys.
        branch_tau_init: Range of the uniform init of the branch time-constant logits ``tau``.
        soma_decay_init: Range of the uniform init of the somatic decay ``lambda``.
        threshold_init: Initial firing threshold of every neuron.
        max_skip: Upper bound of the skip coefficient ``alpha = max_skip * sigmoid(rho)``.
        mask_seed: Seed of the fixed connectivity mask (stored in the state dict).
        synapse_gain: Std of the synaptic weights times ``sqrt(D / nb)``, i.e. of a branch current
            for unit-variance inputs (see ``reset_parameters``).
    """

    def __init__(
        self,
        in_features: int,
        num_neurons: int,
        num_branches: int = 2,
        use_inhibitory_gate: bool = True,
        surrogate_slope: float = 25.0,
        surrogate_function: Surrogate | None = None,
        branch_tau_init: tuple[float, float] = (0.0, 4.0),
        soma_decay_init: tuple[float, float] = (0.95, 0.99),
        threshold_init: float = 1.0,
        max_skip: float = 0.2,
        mask_seed: int = 0,
        synapse_gain: float = 3.0,
    ) -> None:
        super().__init__()
        if in_features < 1 or num_neurons < 1 or num_branches < 1:
            raise ValueError("in_features, num_neurons and num_branches must all be >= 1")
        if num_branches > in_features:
            raise ValueError(f"num_branches ({num_branches}) exceeds in_features ({in_features})")
        if surrogate_slope <= 0:
            raise ValueError(f"surrogate_slope must be > 0, got {surrogate_slope}")
        lo, hi = soma_decay_init
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"soma_decay_init must satisfy 0 < lo <= hi < 1, got {soma_decay_init}")
        if branch_tau_init[0] > branch_tau_init[1]:
            raise ValueError(f"branch_tau_init must be (low, high), got {branch_tau_init}")
        self.in_features = in_features
        self.num_neurons = num_neurons
        self.num_branches = num_branches
        self.use_inhibitory_gate = use_inhibitory_gate
        self.surrogate_function: Surrogate = (
            FastSigmoidSurrogate(surrogate_slope) if surrogate_function is None else surrogate_function
        )
        self.branch_tau_init = tuple(branch_tau_init)
        self.soma_decay_init = tuple(soma_decay_init)
        self.threshold_init = float(threshold_init)
        self.max_skip = float(max_skip)
        self.mask_seed = mask_seed
        self.synapse_gain = float(synapse_gain)

        rows = num_neurons * num_branches
        self.weight = nn.Parameter(torch.empty(rows, in_features))
        self.bias = nn.Parameter(torch.empty(rows))
        # Persistent so a reloaded checkpoint reproduces the exact connectivity, whatever its seed.
        self.register_buffer(
            "mask",
            complementary_branch_mask(in_features, num_neurons, num_branches, mask_seed),
            persistent=True,
        )
        self.gate = nn.Linear(in_features, num_neurons) if use_inhibitory_gate else None
        self.branch_tau = nn.Parameter(torch.empty(num_neurons, num_branches))
        self.soma_decay_logit = nn.Parameter(torch.empty(num_neurons))
        self.skip_logit = nn.Parameter(torch.zeros(()))
        self.threshold = nn.Parameter(torch.empty(num_neurons))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Re-initialise all learnable parameters (the mask is fixed and kept)."""
        # Uniform with std = synapse_gain / sqrt(fan-in of a branch) (D / nb inputs survive the mask).
        # The branch low-pass (1 - beta ~ 0.15) and the gate (1 - g ~ 0.5) shrink each step's current
        # about tenfold, so with nn.Linear's default (std 1 / sqrt(3 D)) the layers fed by sparse
        # spikes never reached threshold: measured rates 0.007 / 0 / 0 at the paper's dims. Gain 3
        # gives about 0.06 / 0.03 / 0.01 in the first round and 0.12 / 0.13 / 0.11 in the second,
        # the range of firing rates the paper assumes.
        fan_in = max(1, self.in_features // self.num_branches)
        bound = self.synapse_gain * math.sqrt(3.0 / fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in))
        if self.gate is not None:
            self.gate.reset_parameters()
        nn.init.uniform_(self.branch_tau, *self.branch_tau_init)
        with torch.no_grad():
            lam = torch.empty_like(self.soma_decay_logit).uniform_(*self.soma_decay_init)
            self.soma_decay_logit.copy_(torch.logit(lam))
            self.skip_logit.zero_()
            self.threshold.fill_(self.threshold_init)

    def masked_weight(self) -> Tensor:
        """The synaptic weights with the fixed mask applied.

        Without autograd (inference) the product is cached until the weights or the mask change
        (tracked through their version counters): it is about 40% of a batch-1 forward at the
        paper's dimensions. With autograd it is recomputed, so masked weights get no gradient.
        """
        if torch.is_grad_enabled() and self.weight.requires_grad:
            return self.weight * self.mask
        key = (
            self.weight.data_ptr(),
            self.weight._version,
            self.mask.data_ptr(),
            self.mask._version,
            self.weight.dtype,
            self.weight.device,
        )
        cache = self.__dict__.get("_masked_weight_cache")
        if cache is None or cache[0] != key:
            cache = (key, (self.weight * self.mask).detach())
            self.__dict__["_masked_weight_cache"] = cache
        return cache[1]

    @property
    def branch_decay(self) -> Tensor:
        """Branch decay ``beta = sigmoid(tau)``, shape ``[N, nb]``."""
        return torch.sigmoid(self.branch_tau)

    @property
    def soma_decay(self) -> Tensor:
        """Somatic decay ``lambda = sigmoid(soma_decay_logit)`` in (0, 1), shape ``[N]``."""
        return torch.sigmoid(self.soma_decay_logit)

    @property
    def skip(self) -> Tensor:
        """Membrane skip coefficient ``alpha = max_skip * sigmoid(rho)`` (scalar)."""
        return self.max_skip * torch.sigmoid(self.skip_logit)

    @property
    def surrogate_slope(self) -> float | None:
        """Slope of the layer's surrogate, when it has one (``FastSigmoidSurrogate`` does)."""
        slope = getattr(self.surrogate_function, "slope", None)
        return None if slope is None else float(slope)

    def step_parameters(self) -> DHLIFParameters:
        """The neurons' parameters for :func:`dhlif_step` (differentiable in the layer's logits)."""
        return DHLIFParameters(
            branch_decay=self.branch_decay,
            soma_decay=self.soma_decay,
            skip=self.skip,
            threshold=self.threshold,
            surrogate=self.surrogate_function,
        )

    def initial_state(
        self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> DHLIFState:
        """Zero state for a fresh sequence.

        Args:
            batch_size: Batch size ``B``.
            device: Device of the state (defaults to the parameters').
            dtype: Dtype of the state (defaults to the parameters').

        Returns:
            A :class:`DHLIFState` of zeros.
        """
        device = self.weight.device if device is None else device
        dtype = self.weight.dtype if dtype is None else dtype
        return DHLIFState(
            dendrite=torch.zeros(batch_size, self.num_neurons, self.num_branches, device=device, dtype=dtype),
            membrane=torch.zeros(batch_size, self.num_neurons, device=device, dtype=dtype),
        )

    def forward(
        self,
        x: Tensor,
        state: DHLIFState | None = None,
        detach_at: Sequence[int] = (),
        record: bool = False,
    ) -> DHLIFOutput:
        """Run ``T`` internal steps.

        Args:
            x: Input ``[B, T, D]`` (batch first, ``T`` internal steps).
            state: State to continue from; ``None`` starts from zeros.
            detach_at: Step indices ``t`` (0-based within this call) before whose update the incoming
                state is detached: truncated BPTT without resetting the state.
            record: Also return the per-step gate and branch states.

        Returns:
            A :class:`DHLIFOutput`.
        """
        if x.dim() != 3 or x.shape[-1] != self.in_features:
            raise ValueError(f"expected input [B, T, {self.in_features}], got {tuple(x.shape)}")
        B, T, _ = x.shape
        N, nb = self.num_neurons, self.num_branches
        if state is None:
            state = self.initial_state(B, device=x.device, dtype=x.dtype)
        cut = set(detach_at)

        # Multi-step: the synaptic and gate products cover all B*T rows at once.
        current = F.linear(x, self.masked_weight(), self.bias).view(B, T, N, nb)
        gate = torch.sigmoid(self.gate(x)) if self.gate is not None else None

        params = self.step_parameters()
        spikes, membranes, dendrites = [], [], []
        for t in range(T):
            if t in cut:
                state = DHLIFState(state.dendrite.detach(), state.membrane.detach())
            g_t = gate[:, t] if gate is not None else None
            z, state = dhlif_step(current[:, t], g_t, state, params)
            spikes.append(z)
            membranes.append(state.membrane)
            if record:
                dendrites.append(state.dendrite)

        return DHLIFOutput(
            spikes=torch.stack(spikes, dim=1),
            membrane=torch.stack(membranes, dim=1),
            state=state,
            gate=gate if record else None,
            dendrite=torch.stack(dendrites, dim=1) if record else None,
        )

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, num_neurons={self.num_neurons}, "
            f"num_branches={self.num_branches}, use_inhibitory_gate={self.use_inhibitory_gate}, "
            f"mask_seed={self.mask_seed}"
        )
