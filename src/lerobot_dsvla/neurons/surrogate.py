"""Surrogate-gradient spike function.

A spiking neuron emits ``z = H(v)`` where ``H`` is the Heaviside step and ``v = u - theta`` is the
membrane potential relative to threshold. ``H`` has zero derivative almost everywhere, so training
with backpropagation replaces its derivative in the backward pass by a smooth stand-in. Here that
stand-in is the fast-sigmoid derivative (SuperSpike, Zenke & Ganguli 2018)::

    forward:   z     = 1 if v >= 0 else 0
    backward:  dz/dv = 1 / (1 + slope * |v|) ** 2

Larger ``slope`` makes the pseudo-derivative sharper around the threshold. The construction follows
SpikingJelly and snnTorch: a ``torch.autograd.Function`` for the maths, and a small ``nn.Module``
holding the slope.

Example:
    >>> import torch
    >>> x = torch.tensor([-0.5, 0.0, 0.5], requires_grad=True)
    >>> z = spike(x, slope=1.0)
    >>> z.tolist()
    [0.0, 1.0, 1.0]
    >>> z.sum().backward()
    >>> [round(g, 4) for g in x.grad.tolist()]
    [0.4444, 1.0, 0.4444]
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["FastSigmoidSpike", "FastSigmoidSurrogate", "spike"]


class FastSigmoidSpike(torch.autograd.Function):
    """Heaviside step forward, fast-sigmoid derivative backward."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, slope: float) -> Tensor:
        """Emit a spike wherever ``x >= 0``.

        Args:
            ctx: Autograd context.
            x: Membrane potential minus threshold, any shape.
            slope: Sharpness of the surrogate derivative (a Python float, not learned).

        Returns:
            Binary tensor of ``x``'s shape and dtype.
        """
        ctx.save_for_backward(x)
        ctx.slope = float(slope)
        return (x >= 0).to(x.dtype)

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor, None]:
        """Scale the incoming gradient by ``1 / (1 + slope * |x|)^2``.

        Args:
            ctx: Autograd context holding ``x`` and ``slope``.
            grad_output: Gradient of the loss with respect to the spikes.

        Returns:
            Gradient with respect to ``x``, and ``None`` for ``slope``.
        """
        (x,) = ctx.saved_tensors
        surrogate = 1.0 / (1.0 + ctx.slope * x.abs()) ** 2
        return grad_output * surrogate, None


def spike(x: Tensor, slope: float = 25.0) -> Tensor:
    """Heaviside spike with a fast-sigmoid surrogate gradient.

    Args:
        x: Membrane potential minus threshold.
        slope: Sharpness of the surrogate derivative.

    Returns:
        ``(x >= 0)`` in ``x``'s dtype, differentiable through the surrogate.
    """
    return FastSigmoidSpike.apply(x, slope)


class FastSigmoidSurrogate(nn.Module):
    """Module wrapper around :func:`spike` that holds the surrogate slope.

    Args:
        slope: Sharpness of the surrogate derivative.
    """

    def __init__(self, slope: float = 25.0) -> None:
        super().__init__()
        if slope <= 0:
            raise ValueError(f"surrogate slope must be > 0, got {slope}")
        self.slope = float(slope)

    def forward(self, x: Tensor) -> Tensor:
        """Apply the spike function.

        Args:
            x: Membrane potential minus threshold.

        Returns:
            Binary spikes of ``x``'s shape and dtype.
        """
        return spike(x, self.slope)

    def extra_repr(self) -> str:
        return f"slope={self.slope}"
