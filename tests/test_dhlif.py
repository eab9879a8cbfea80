"""Tests of the surrogate spike function and the DH-LIF layer against a plain reference."""

from __future__ import annotations

import pytest
import torch

from lerobot_dsvla.neurons import (
    DHLIFLayer,
    DHLIFParameters,
    DHLIFState,
    FastSigmoidSpike,
    FastSigmoidSurrogate,
    dhlif_step,
    spike,
)

B, T, D, N, NB = 2, 8, 12, 5, 2


# --------------------------------------------------------------------------- surrogate


def test_spike_forward_is_heaviside_and_keeps_dtype() -> None:
    x = torch.tensor([-2.0, -1e-6, 0.0, 1e-6, 3.0], dtype=torch.float64)
    z = spike(x)
    assert z.dtype == torch.float64
    assert z.tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]
    assert spike(torch.zeros(3, dtype=torch.bfloat16)).dtype == torch.bfloat16


@pytest.mark.parametrize("slope", [1.0, 5.0, 25.0])
def test_spike_backward_is_fast_sigmoid_derivative(slope: float) -> None:
    x = torch.tensor([-1.0, -0.1, 0.0, 0.05, 0.3, 2.0], dtype=torch.float64, requires_grad=True)
    upstream = torch.tensor([1.0, 2.0, -1.0, 0.5, 1.0, 3.0], dtype=torch.float64)
    (spike(x, slope) * upstream).sum().backward()
    expected = upstream / (1.0 + slope * x.detach().abs()) ** 2
    torch.testing.assert_close(x.grad, expected)


def test_surrogate_module_uses_its_slope_and_slope_gets_no_grad() -> None:
    x = torch.tensor([0.2, -0.4], requires_grad=True)
    FastSigmoidSurrogate(slope=10.0)(x).sum().backward()
    torch.testing.assert_close(x.grad, 1.0 / (1.0 + 10.0 * x.detach().abs()) ** 2)
    x.grad = None
    spike(x).sum().backward()  # default slope 25
    torch.testing.assert_close(x.grad, 1.0 / (1.0 + 25.0 * x.detach().abs()) ** 2)
    slope = torch.tensor(3.0, requires_grad=True)
    out = FastSigmoidSpike.apply(x, slope)
    grads = torch.autograd.grad(out.sum(), [x, slope], allow_unused=True)
    assert grads[1] is None
    with pytest.raises(ValueError):
        FastSigmoidSurrogate(slope=0.0)


# --------------------------------------------------------------------------- reference


def reference_dhlif(layer: DHLIFLayer, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Plain step-by-step DH-LIF written from the equations, independent of the layer's code."""
    n, nb, d_in = layer.num_neurons, layer.num_branches, layer.in_features
    W = layer.weight.detach().reshape(n, nb, d_in)
    M = layer.mask.reshape(n, nb, d_in)
    c = layer.bias.detach().reshape(n, nb)
    beta = torch.sigmoid(layer.branch_tau.detach())
    lam = torch.sigmoid(layer.soma_decay_logit.detach())
    alpha = layer.max_skip * torch.sigmoid(layer.skip_logit.detach())
    theta = layer.threshold.detach()
    batch, steps, _ = x.shape
    d = torch.zeros(batch, n, nb, dtype=x.dtype)
    u = torch.zeros(batch, n, dtype=x.dtype)
    spikes, membranes, gates = [], [], []
    for t in range(steps):
        xt = x[:, t]
        # I[s, i, b] = sum_j M[i, b, j] W[i, b, j] x[s, j] + c[i, b]
        current = torch.einsum("ibj,sj->sib", M * W, xt) + c
        if layer.gate is not None:
            g = torch.sigmoid(torch.einsum("ij,sj->si", layer.gate.weight.detach(), xt) + layer.gate.bias)
            current = (1 - g)[:, :, None] * current
            gates.append(g.detach())
        d = beta * d + (1 - beta) * current
        u_pre = lam * u + d.sum(-1) + alpha * u
        z = (u_pre >= theta).to(x.dtype)
        u = u_pre - z * theta
        spikes.append(z)
        membranes.append(u)
    gate = torch.stack(gates, 1) if gates else None
    return torch.stack(spikes, 1), torch.stack(membranes, 1), gate


def make_layer(gated: bool, seed: int = 0, **kwargs) -> DHLIFLayer:
    torch.manual_seed(1234)
    layer = DHLIFLayer(D, N, NB, use_inhibitory_gate=gated, mask_seed=seed, **kwargs).double()
    with torch.no_grad():
        layer.threshold.uniform_(0.05, 0.3)  # low thresholds so spikes occur within 8 steps
        layer.skip_logit.fill_(0.7)
    return layer


@pytest.mark.parametrize("gated", [True, False])
def test_layer_matches_reference(gated: bool) -> None:
    layer = make_layer(gated)
    x = 2.0 * torch.randn(B, T, D, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    out = layer(x, record=True)
    ref_z, ref_u, ref_g = reference_dhlif(layer, x)
    assert out.spikes.shape == out.membrane.shape == (B, T, N)
    assert 0 < ref_z.sum() < ref_z.numel(), "the test needs both spikes and silences"
    assert torch.equal(out.spikes, ref_z)
    torch.testing.assert_close(out.membrane, ref_u, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out.state.membrane, ref_u[:, -1], rtol=1e-10, atol=1e-10)
    assert out.dendrite.shape == (B, T, N, NB)
    assert out.state.dendrite.shape == (B, N, NB)
    if gated:
        torch.testing.assert_close(out.gate, ref_g)
    else:
        assert out.gate is None
    # Without record only the spikes, membranes and state come back.
    plain = layer(x)
    assert plain.gate is None and plain.dendrite is None
    assert torch.equal(plain.spikes, out.spikes)


def test_dhlif_step_single_step_by_hand() -> None:
    current = torch.tensor([[[1.0, 3.0]]])  # [B=1, N=1, nb=2]
    gate = torch.tensor([[0.5]])
    state = DHLIFState(dendrite=torch.tensor([[[2.0, 0.0]]]), membrane=torch.tensor([[1.0]]))
    params = DHLIFParameters(
        branch_decay=torch.tensor([[0.5, 0.25]]),
        soma_decay=torch.tensor([0.9]),
        skip=torch.tensor(0.1),
        threshold=torch.tensor([2.0]),
    )
    z, new = dhlif_step(current, gate, state, params)
    # I~ = [0.5, 1.5]; d = [0.5*2 + 0.5*0.5, 0.25*0 + 0.75*1.5] = [1.25, 1.125]; u~ = 0.9 + 2.375 + 0.1
    torch.testing.assert_close(new.dendrite, torch.tensor([[[1.25, 1.125]]]))
    assert z.item() == 1.0
    torch.testing.assert_close(new.membrane, torch.tensor([[3.375 - 2.0]]))


def test_layer_spikes_through_its_surrogate_function() -> None:
    default = make_layer(True)
    assert type(default.surrogate_function) is FastSigmoidSurrogate
    assert default.surrogate_function.slope == default.surrogate_slope == 25.0
    assert default.step_parameters().surrogate is default.surrogate_function
    assert DHLIFLayer(D, N, NB, surrogate_slope=5.0).surrogate_function.slope == 5.0

    class StraightThrough(torch.autograd.Function):  # Heaviside forward, derivative 1 backward
        @staticmethod
        def forward(ctx, v: torch.Tensor) -> torch.Tensor:
            return (v >= 0).to(v.dtype)

        @staticmethod
        def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
            return grad

    def straight_through(v: torch.Tensor) -> torch.Tensor:
        return StraightThrough.apply(v)

    x = 2.0 * torch.randn(B, 1, D, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    layers = [make_layer(True), make_layer(True, surrogate_function=straight_through)]
    grads = []
    for layer in layers:
        out = layer(x)
        out.spikes.sum().backward()
        grads.append(layer.threshold.grad)
    assert torch.equal(layers[0](x).spikes, layers[1](x).spikes)  # same forward
    # One step from rest: z = H(u~ - theta) with u~ independent of theta, so dz/dtheta = -H'(u~ - theta).
    torch.testing.assert_close(grads[1], torch.full((N,), -float(B), dtype=torch.float64))
    p = layers[0]
    current = torch.einsum("ij,sj->si", p.weight.detach() * p.mask, x[:, 0]) + p.bias.detach()
    gate = torch.sigmoid(x[:, 0] @ p.gate.weight.detach().T + p.gate.bias.detach())
    dendrite = (1 - torch.sigmoid(p.branch_tau.detach())) * ((1 - gate)[:, :, None] * current.view(B, N, NB))
    v = dendrite.sum(-1) - p.threshold.detach()
    torch.testing.assert_close(grads[0], -(1.0 / (1.0 + 25.0 * v.abs()) ** 2).sum(0))


def test_parameter_and_buffer_names_are_unchanged() -> None:
    # Checkpoints written before the surrogate became a submodule load with these exact keys.
    assert set(make_layer(True).state_dict()) == {
        "weight",
        "bias",
        "mask",
        "gate.weight",
        "gate.bias",
        "branch_tau",
        "soma_decay_logit",
        "skip_logit",
        "threshold",
    }


def test_state_carries_across_calls() -> None:
    layer = make_layer(True)
    x = 2.0 * torch.randn(B, T, D, dtype=torch.float64)
    full = layer(x)
    first = layer(x[:, :3])
    second = layer(x[:, 3:], state=first.state)
    assert torch.equal(torch.cat([first.spikes, second.spikes], 1), full.spikes)
    torch.testing.assert_close(torch.cat([first.membrane, second.membrane], 1), full.membrane)


def test_ungated_equals_gate_forced_to_zero() -> None:
    torch.manual_seed(0)
    gated = DHLIFLayer(D, N, NB, use_inhibitory_gate=True)
    with torch.no_grad():
        gated.threshold.fill_(0.2)
        gated.gate.weight.zero_()
        gated.gate.bias.fill_(-1e4)  # sigmoid underflows to exactly 0 in float32
    ungated = DHLIFLayer(D, N, NB, use_inhibitory_gate=False)
    missing, unexpected = ungated.load_state_dict(gated.state_dict(), strict=False)
    assert not missing and set(unexpected) == {"gate.weight", "gate.bias"}
    x = 2.0 * torch.randn(B, T, D)
    a, b = gated(x, record=True), ungated(x)
    assert torch.equal(a.gate, torch.zeros_like(a.gate))
    assert a.spikes.sum() > 0
    assert torch.equal(a.spikes, b.spikes)
    assert torch.equal(a.membrane, b.membrane)


def test_gate_inhibits_current() -> None:
    torch.manual_seed(0)
    layer = DHLIFLayer(D, N, NB)
    with torch.no_grad():
        layer.gate.weight.zero_()
        layer.gate.bias.fill_(1e4)  # g = 1: no current reaches the branches
    out = layer(torch.randn(B, T, D), record=True)
    assert torch.equal(out.dendrite, torch.zeros_like(out.dendrite))
    assert torch.equal(out.membrane, torch.zeros_like(out.membrane))


# --------------------------------------------------------------------------- masks


def test_mask_is_complementary_and_balanced() -> None:
    for d_in, nb in [(12, 2), (7, 2), (10, 3)]:
        layer = DHLIFLayer(d_in, N, nb, mask_seed=3)
        m = layer.mask.reshape(N, nb, d_in)
        assert set(m.unique().tolist()) <= {0.0, 1.0}
        assert torch.equal(m.sum(1), torch.ones(N, d_in))  # disjoint and covering
        sizes = m.sum(-1)
        assert sizes.max() - sizes.min() <= 1
        assert torch.all(sizes.sum(-1) == d_in)
    assert torch.equal(DHLIFLayer(D, N, NB).mask.reshape(N, NB, D).sum(-1), torch.full((N, NB), D / NB))
    # Neurons draw independent permutations.
    m = DHLIFLayer(D, 50, NB).mask.reshape(50, NB, D)
    assert len({tuple(row.tolist()) for row in m[:, 0]}) > 1
    assert torch.equal(DHLIFLayer(D, N, 1).mask, torch.ones(N, D))


def test_mask_fixed_seeded_and_restored() -> None:
    a = DHLIFLayer(D, N, NB, mask_seed=0)
    before = a.mask.clone()
    a(torch.randn(B, T, D)).spikes.sum().backward()
    assert torch.equal(a.mask, before)
    assert torch.equal(DHLIFLayer(D, N, NB, mask_seed=0).mask, before)
    assert not torch.equal(DHLIFLayer(D, N, NB, mask_seed=1).mask, before)
    assert "mask" in a.state_dict()
    assert "mask" not in dict(a.named_parameters())
    # The global RNG does not influence the mask.
    torch.manual_seed(99)
    assert torch.equal(DHLIFLayer(D, N, NB, mask_seed=0).mask, before)

    b = DHLIFLayer(D, N, NB, mask_seed=5)
    b.load_state_dict(a.state_dict())
    assert torch.equal(b.mask, a.mask)
    x = torch.randn(B, T, D)
    oa, ob = a(x), b(x)
    assert torch.equal(oa.spikes, ob.spikes) and torch.equal(oa.membrane, ob.membrane)


def test_masked_synapses_get_no_gradient() -> None:
    layer = make_layer(True)
    x = torch.randn(B, T, D, dtype=torch.float64)
    layer(x).membrane.pow(2).sum().backward()
    assert torch.all(layer.weight.grad[layer.mask == 0] == 0)
    assert layer.weight.grad[layer.mask == 1].abs().sum() > 0
    for p in (layer.threshold, layer.branch_tau, layer.soma_decay_logit, layer.skip_logit, layer.gate.weight):
        assert p.grad is not None and torch.isfinite(p.grad).all()


# --------------------------------------------------------------------------- parameters and BPTT


def test_constrained_parameters_at_init() -> None:
    layer = DHLIFLayer(D, 200, NB)
    assert layer.branch_decay.shape == (200, NB)
    assert torch.all(layer.branch_decay >= torch.sigmoid(torch.tensor(0.0)) - 1e-6)
    assert torch.all(layer.branch_decay <= torch.sigmoid(torch.tensor(4.0)) + 1e-6)
    assert torch.all((layer.soma_decay >= 0.95 - 1e-6) & (layer.soma_decay <= 0.99 + 1e-6))
    torch.testing.assert_close(layer.skip, torch.tensor(0.1))
    assert torch.equal(layer.threshold.detach(), torch.ones(200))
    with torch.no_grad():
        layer.soma_decay_logit.fill_(50.0)
        layer.skip_logit.fill_(50.0)
    assert torch.all(layer.soma_decay <= 1.0) and layer.skip <= 0.2


def test_detach_at_cuts_gradient_but_not_state() -> None:
    layer = make_layer(True)
    x = (2.0 * torch.randn(B, T, D, dtype=torch.float64)).requires_grad_()
    cut = layer(x, detach_at=(4,))
    (grad,) = torch.autograd.grad(cut.membrane[:, 4:].sum(), x)
    assert torch.all(grad[:, :4] == 0)
    assert grad[:, 4:].abs().sum() > 0
    full = layer(x)
    torch.testing.assert_close(cut.membrane, full.membrane)  # values unchanged, no reset
    (grad_full,) = torch.autograd.grad(full.membrane[:, 4:].sum(), x)
    assert grad_full[:, :4].abs().sum() > 0


def test_bad_input_shape() -> None:
    with pytest.raises(ValueError):
        DHLIFLayer(D, N, NB)(torch.randn(B, D))
    with pytest.raises(ValueError):
        DHLIFLayer(D, N, NB)(torch.randn(B, T, D + 1))


def test_inference_cache_of_masked_weights_follows_weight_updates():
    torch.manual_seed(0)
    layer = DHLIFLayer(12, 5, num_branches=2)
    x = torch.randn(2, 4, 12)
    with torch.no_grad():
        first = layer(x).membrane
        assert torch.equal(layer.masked_weight(), layer.weight * layer.mask)
        layer.weight.mul_(2.0)  # an in-place update (optimizer step, load_state_dict) invalidates it
        assert torch.equal(layer.masked_weight(), layer.weight * layer.mask)
        second = layer(x).membrane
    assert not torch.equal(first, second)
    reference = DHLIFLayer(12, 5, num_branches=2)
    reference.load_state_dict(layer.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(reference(x).membrane, second)
    # With autograd the product is rebuilt, so gradients reach only unmasked weights.
    layer(x).membrane.sum().backward()
    assert torch.all(layer.weight.grad[layer.mask == 0] == 0)
