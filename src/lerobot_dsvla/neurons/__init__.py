"""Spiking neurons: surrogate spike functions and the reusable DH-LIF (dendritic LIF) layer."""

from lerobot_dsvla.neurons.dhlif import (
    DHLIFLayer,
    DHLIFOutput,
    DHLIFParameters,
    DHLIFState,
    complementary_branch_mask,
    dhlif_step,
)
from lerobot_dsvla.neurons.surrogate import FastSigmoidSpike, FastSigmoidSurrogate, spike

__all__ = [
    "DHLIFLayer",
    "DHLIFOutput",
    "DHLIFParameters",
    "DHLIFState",
    "FastSigmoidSpike",
    "FastSigmoidSurrogate",
    "complementary_branch_mask",
    "dhlif_step",
    "spike",
]
