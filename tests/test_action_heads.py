"""Tests of the DS-VLA action heads: spiking heads (dendritic, lif) and the OFT-style MLP head."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lerobot_dsvla.neurons import DHLIFLayer
from lerobot_dsvla.policies.dsvla.action_heads import (
    DendriticSpikingHead,
    HeadOutput,
    HeadState,
    MLPActionHead,
    build_action_head,
    build_action_head_from_config,
)

B, T, D, H, L, A = 2, 8, 12, 16, 3, 7


def small_head(gated: bool = True, tbptt_steps: int = 8, num_branches: int = 2) -> DendriticSpikingHead:
    torch.manual_seed(0)
    head = DendriticSpikingHead(
        in_features=D,
        hidden_size=H,
        num_layers=L,
        num_branches=num_branches,
        action_dim=A,
        use_inhibitory_gate=gated,
        tbptt_steps=tbptt_steps,
    ).double()
    with torch.no_grad():
        for layer in head.layers:
            layer.threshold.fill_(0.2)  # low thresholds so every layer spikes within a round
    return head


def inputs(steps: int = T, seed: int = 1) -> torch.Tensor:
    return 3.0 * torch.randn(B, steps, D, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def capture_last_layer(head: DendriticSpikingHead) -> list:
    """Collect the last layer's DHLIFOutput of every call via a forward hook."""
    seen: list = []
    head.layers[-1].register_forward_hook(lambda mod, args, out: seen.append(out))
    return seen


def capture_all_layers(head: DendriticSpikingHead) -> list:
    """Collect every layer's DHLIFOutput, in call order."""
    seen: list = []
    for layer in head.layers:
        layer.register_forward_hook(lambda mod, args, out: seen.append(out))
    return seen


# --------------------------------------------------------------------------- shapes, state, readout


def test_head_shapes_and_state() -> None:
    head = small_head()
    out = head(inputs())
    assert isinstance(out, HeadOutput)
    assert out.actions.shape == (B, T, A)
    assert out.dynamics is None
    assert isinstance(out.state, HeadState) and out.state.step == T
    assert len(out.state.layers) == L
    for s in out.state.layers:
        assert s.dendrite.shape == (B, H, 2) and s.membrane.shape == (B, H)
    nxt = head(inputs(seed=2), state=out.state)
    assert nxt.state.step == 2 * T
    assert all(isinstance(layer, DHLIFLayer) for layer in head.layers)
    assert [layer.mask_seed for layer in head.layers] == [0, 1, 2]
    assert [layer.in_features for layer in head.layers] == [D, H, H]


def test_layers_spike_and_pass_binary_spikes() -> None:
    head = small_head()
    seen: list = []
    for layer in head.layers:
        layer.register_forward_hook(lambda mod, args, out: seen.append((args[0], out)))
    head(inputs())
    for (_, out_prev), (inp_next, _) in zip(seen[:-1], seen[1:], strict=True):
        assert torch.equal(inp_next, out_prev.spikes)
    for _, out in seen:
        assert set(out.spikes.unique().tolist()) <= {0.0, 1.0}
        assert out.spikes.sum() > 0


def test_cumulative_mean_readout_restarts_each_call() -> None:
    head = small_head()
    seen = capture_last_layer(head)
    r0 = head(inputs(seed=1))
    r1 = head(inputs(seed=2), state=r0.state)
    for out, layer_out in zip((r0, r1), seen, strict=True):
        u = layer_out.membrane
        m = torch.stack([u[:, : t + 1].mean(1) for t in range(T)], 1)  # mean over this call's steps only
        expected = m @ head.readout.weight.T + head.readout.bias
        torch.testing.assert_close(out.actions, expected)
    assert torch.allclose(r0.actions[:, 0], head.readout(seen[0].membrane[:, 0]))


def test_state_carries_between_rounds() -> None:
    head = small_head()
    seen = capture_last_layer(head)
    x0, x1 = inputs(seed=1), inputs(seed=2)
    carried = head(x1, state=head(x0).state)
    fresh = head(x1)
    assert not torch.allclose(carried.actions, fresh.actions)
    # One call over 16 steps has the same neural trajectory as two calls of 8 carrying state.
    head(torch.cat([x0, x1], 1))
    torch.testing.assert_close(seen[-1].membrane[:, T:], seen[1].membrane)
    assert torch.equal(seen[-1].spikes[:, T:], seen[1].spikes)


def test_dynamics_keys_and_shapes() -> None:
    for gated in (True, False):
        head = small_head(gated=gated)
        seen = capture_all_layers(head)
        out = head(inputs(), record_dynamics=True)
        expected = {"firing_rate", "dendrite_abs_mean", "membrane_abs_mean"} | (
            {"gate_mean"} if gated else set()
        )
        assert set(out.dynamics) == expected
        for value in out.dynamics.values():
            assert value.shape == (L, B, T)
            assert torch.isfinite(value).all() and not value.requires_grad
        rates = torch.stack([o.spikes.mean(-1) for o in seen])
        torch.testing.assert_close(out.dynamics["firing_rate"], rates)
        torch.testing.assert_close(
            out.dynamics["membrane_abs_mean"], torch.stack([o.membrane.abs().mean(-1) for o in seen])
        )
        torch.testing.assert_close(
            out.dynamics["dendrite_abs_mean"], torch.stack([o.dendrite.abs().mean((-2, -1)) for o in seen])
        )
        if gated:
            g = out.dynamics["gate_mean"]
            assert torch.all((g > 0) & (g < 1))


# --------------------------------------------------------------------------- truncated BPTT


def test_tbptt_cuts_gradient_at_round_boundary_without_reset() -> None:
    head = small_head(tbptt_steps=8)
    x0 = inputs(seed=1).requires_grad_()
    x1 = inputs(seed=2).requires_grad_()
    r1 = head(x1, state=head(x0).state)
    g0, g1 = torch.autograd.grad(r1.actions.abs().sum(), [x0, x1], allow_unused=True)
    assert g0 is None or torch.all(g0 == 0)
    assert g1.abs().sum() > 0


def test_tbptt_longer_than_rounds_lets_gradient_flow() -> None:
    head = small_head(tbptt_steps=100)
    x0 = inputs(seed=1).requires_grad_()
    r1 = head(inputs(seed=2), state=head(x0).state)
    (g0,) = torch.autograd.grad(r1.actions.abs().sum(), x0)
    assert g0.abs().sum() > 0


@pytest.mark.parametrize(("tbptt_steps", "cut"), [(8, True), (16, False)])
def test_tbptt_inside_one_long_call(tbptt_steps: int, cut: bool) -> None:
    head = small_head(tbptt_steps=tbptt_steps)
    seen = capture_last_layer(head)
    x = inputs(steps=2 * T).requires_grad_()
    head(x)
    (g,) = torch.autograd.grad(seen[0].membrane[:, T:].pow(2).sum(), x)
    assert g[:, T:].abs().sum() > 0
    if cut:
        assert torch.all(g[:, :T] == 0)
    else:
        assert g[:, :T].abs().sum() > 0


def test_tbptt_cut_points_follow_global_step() -> None:
    head = small_head(tbptt_steps=4)
    calls: list = []
    for layer in head.layers:
        layer.register_forward_pre_hook(
            lambda mod, args, kw: calls.append(list(kw["detach_at"])), with_kwargs=True
        )
    out = head(inputs())
    assert calls == [[4]] * L  # s = 0..7: cut at s = 4 only (never at s = 0)
    calls.clear()
    shifted = HeadState(layers=out.state.layers, step=5)
    head(inputs(), state=shifted)
    assert calls == [[3, 7]] * L  # s = 5..12: cuts at s = 8 and s = 12


# --------------------------------------------------------------------------- head variants


def test_lif_head_is_point_neuron_head() -> None:
    head = build_action_head("lif", D, H, L, A, True, 25.0, 8, 0)
    assert isinstance(head, DendriticSpikingHead)
    assert all(layer.num_branches == 1 for layer in head.layers)
    assert all(torch.equal(layer.mask, torch.ones_like(layer.mask)) for layer in head.layers)
    out = head(torch.randn(B, T, D))
    assert out.actions.shape == (B, T, A)
    assert out.state.layers[0].dendrite.shape == (B, H, 1)
    dendritic = build_action_head("dendritic", D, H, L, A, False, 25.0, 8, 3)
    assert all(layer.num_branches == 2 and layer.gate is None for layer in dendritic.layers)
    assert [layer.mask_seed for layer in dendritic.layers] == [3, 4, 5]


def test_mlp_head_matches_hand_built_reference() -> None:
    torch.manual_seed(0)
    head = build_action_head("mlp", D, H, L, A, True, 25.0, 8, 0)
    assert isinstance(head, MLPActionHead) and len(head.blocks) == 2
    with torch.no_grad():  # non-trivial LayerNorm affine parameters
        for module in head.modules():
            if isinstance(module, torch.nn.LayerNorm):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.5, 0.5)
    x = torch.randn(B, T, D)
    out = head(x)
    assert out.state is None and out.dynamics is None
    assert out.actions.shape == (B, T, A)

    h = F.layer_norm(x, (D,), head.norm.weight, head.norm.bias)
    h = torch.relu(h @ head.fc_in.weight.T + head.fc_in.bias)
    assert h.shape[-1] == 2 * D
    for block in head.blocks:
        z = F.layer_norm(h, (2 * D,), block.norm.weight, block.norm.bias)
        h = h + torch.relu(z @ block.fc.weight.T + block.fc.bias)
    expected = h @ head.fc_out.weight.T + head.fc_out.bias
    torch.testing.assert_close(out.actions, expected)
    # Tokens are regressed independently (parallel decoding).
    perm = torch.randperm(T)
    torch.testing.assert_close(head(x[:, perm]).actions, out.actions[:, perm])


def test_build_action_head_rejects_unknown_type() -> None:
    with pytest.raises(ValueError, match="dendritic.*lif.*mlp"):
        build_action_head("transformer", D, H, L, A, True, 25.0, 8, 0)


def small_config(**overrides):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

    fields = {"query_dim": D, "query_num_heads": 4, "head_hidden_size": H, "head_num_layers": L}
    action = PolicyFeature(type=FeatureType.ACTION, shape=(A,))
    return DSVLAConfig(**{**fields, "output_features": {"action": action}, **overrides})


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_build_from_config_honours_every_head_field() -> None:
    config = small_config(
        head_num_branches=3, use_inhibitory_gate=False, surrogate_slope=7.0, tbptt_steps=4, mask_seed=11
    )
    head = build_action_head_from_config(config)
    assert isinstance(head, DendriticSpikingHead)
    assert (head.in_features, head.hidden_size, head.num_layers, head.action_dim) == (D, H, L, A)
    assert head.num_branches == 3 and head.tbptt_steps == 4 and not head.use_inhibitory_gate
    for i, layer in enumerate(head.layers):
        assert layer.num_branches == 3 and layer.gate is None
        assert layer.surrogate_slope == 7.0 and layer.mask_seed == 11 + i
    assert isinstance(build_action_head_from_config(small_config(head_type="mlp")), MLPActionHead)
    # A point-neuron head keeps one branch per neuron whatever head_num_branches says.
    lif = build_action_head_from_config(small_config(head_type="lif", head_num_branches=4))
    assert all(layer.num_branches == 1 for layer in lif.layers)


def test_four_branch_head_partitions_each_neuron_inputs() -> None:
    head = build_action_head_from_config(small_config(head_num_branches=4))
    assert all(layer.num_branches == 4 for layer in head.layers)
    for layer in head.layers:
        d = layer.in_features
        mask = layer.mask.view(H, 4, d)
        # Every input reaches exactly one branch of every neuron (disjoint subsets covering all).
        assert torch.equal(mask.sum(dim=1), torch.ones(H, d))
        sizes = mask.sum(dim=2)
        assert sizes.min() >= d // 4 and sizes.max() <= -(-d // 4) and int(sizes.sum()) == H * d
        # Per-neuron random permutations: neurons do not share one split.
        assert len({tuple(mask[n].argmax(dim=0).tolist()) for n in range(H)}) > 1
    out = head(torch.randn(B, T, D))
    assert out.actions.shape == (B, T, A)
    assert all(s.dendrite.shape == (B, H, 4) for s in out.state.layers)
    # Branches add synapse rows (weight + bias) and a time constant each, and nothing else.
    two = build_action_head_from_config(small_config(head_num_branches=2))
    widths = [D] + [H] * (L - 1)
    assert n_params(head) - n_params(two) == sum(H * 2 * (d + 1) + H * 2 for d in widths)


def test_four_branch_head_parameters_match_the_cost_tool() -> None:
    from lerobot_dsvla.analysis.cost import head_cost

    for branches in (2, 4):
        config = small_config(head_num_branches=branches)
        head = build_action_head_from_config(config)
        cost = head_cost(config)
        assert cost.dims["branches"] == branches
        assert cost.params == n_params(head)
        assert cost.params_effective == cost.params - sum(int((lay.mask == 0).sum()) for lay in head.layers)


def test_dendritic_head_needs_two_branches() -> None:
    with pytest.raises(ValueError, match="num_branches >= 2"):
        build_action_head("dendritic", D, H, L, A, num_branches=1)
    with pytest.raises(ValueError, match="exceeds in_features"):
        build_action_head("dendritic", D, H, L, A, num_branches=D + 1)


# --------------------------------------------------------------------------- paper dimensions


def paper_param_count(
    gated: bool, d_in: int = 768, n: int = 1536, nb: int = 2, layers: int = 3, a: int = 7
) -> int:
    """Closed form: per layer synapses N*nb*(D+1), gate N*(D+1), tau N*nb, lambda N, theta N, rho 1."""
    total = 0
    for layer in range(layers):
        d = d_in if layer == 0 else n
        total += n * nb * (d + 1) + (n * (d + 1) if gated else 0) + n * nb + n + n + 1
    return total + n * a + a


@pytest.mark.parametrize("gated", [True, False])
def test_paper_dim_parameter_count(gated: bool) -> None:
    head = DendriticSpikingHead(use_inhibitory_gate=gated)
    assert [(layer.in_features, layer.num_neurons, layer.num_branches) for layer in head.layers] == [
        (768, 1536, 2),
        (1536, 1536, 2),
        (1536, 1536, 2),
    ]
    count = sum(p.numel() for p in head.parameters())
    assert count == paper_param_count(gated)
    assert count == (17_737_738 if gated else 11_834_890)
    assert all(layer.mask.shape == layer.weight.shape for layer in head.layers)
    if gated:
        with torch.no_grad():
            out = head(torch.randn(1, T, 768))
        assert out.actions.shape == (1, T, 7)
