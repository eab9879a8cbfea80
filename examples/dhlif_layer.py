"""Dendritic spiking neurons in your own model, without the VLM.

A DH-LIF layer takes ``[batch, time, features]`` and returns binary spikes, post-reset membrane
potentials and its state; states can be carried into the next call, and gradients flow through
the fast-sigmoid surrogate. Run: ``python examples/dhlif_layer.py``.
"""

import torch
from torch import nn

from lerobot_dsvla.neurons import DHLIFLayer


class TinySpikingRegressor(nn.Module):
    """Two DH-LIF layers and a linear readout of the last layer's mean membrane."""

    def __init__(self, in_features: int, hidden: int, out_features: int) -> None:
        super().__init__()
        self.layer1 = DHLIFLayer(in_features, hidden, num_branches=2, mask_seed=0)
        self.layer2 = DHLIFLayer(hidden, hidden, num_branches=2, mask_seed=1)
        self.readout = nn.Linear(hidden, out_features)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[float]]:
        first = self.layer1(x)
        second = self.layer2(first.spikes)  # binary spikes feed the next layer
        rates = [first.spikes.mean().item(), second.spikes.mean().item()]
        return self.readout(second.membrane.mean(dim=1)), rates


def main() -> None:
    torch.manual_seed(0)
    model = TinySpikingRegressor(in_features=16, hidden=64, out_features=2)
    x = torch.randn(32, 10, 16)  # 32 sequences of 10 steps
    target = x[:, :, :2].sum(dim=1)  # a quantity that needs integration over time
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(201):
        prediction, rates = model(x)
        loss = nn.functional.mse_loss(prediction, target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 50 == 0:
            print(f"step {step:3d}  loss {loss.item():.3f}  firing rates {rates[0]:.2f} / {rates[1]:.2f}")
    # The fixed complementary masks are buffers: saved and restored with the weights.
    print("mask shape", tuple(model.layer1.mask.shape), "inputs per branch", int(model.layer1.mask[0].sum()))


if __name__ == "__main__":
    main()
