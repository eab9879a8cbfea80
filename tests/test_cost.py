"""Tests of the analytical action-head cost counter (``lerobot-dsvla-cost``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import save_file

from lerobot_dsvla.analysis.cost import count_head, head_cost, layer_rates, oft_head_cost, paper_config
from lerobot_dsvla.analysis.cost_cli import CHECKPOINT_HEAD_PREFIX, main
from lerobot_dsvla.policies.dsvla.action_heads import (
    DendriticSpikingHead,
    MLPActionHead,
    build_action_head_from_config,
)
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig

REPO = Path(__file__).resolve().parents[1]
# The paper's Table 5 as printed: counts in millions (per prediction round; OFT one pass), energy in mJ.
PAPER_DSVLA = {"params": 17.738, "dense_macs": 141.644, "effective_macs": 56.930, "effective_accs": 3.052}
PAPER_DSVLA_MJ = 0.182
PAPER_OFT = {"params": 42.004, "dense_macs": 335.774}
PAPER_OFT_MJ = 1.074

# Small dimensions for the hand counts: D_1=4 inputs, N=3 neurons, nb=2 branches, L=2 layers,
# T=2 internal steps per round, 2 rounds, A=2 actions, rate 0.5 of layer 1's (and layer 2's) spikes.
SMALL = {
    "query_dim": 4,
    "query_num_heads": 2,
    "head_hidden_size": 3,
    "head_num_layers": 2,
    "head_num_branches": 2,
    "chunk_size": 2,
    "n_rounds": 2,
}


def small_config(**overrides) -> DSVLAConfig:
    action = PolicyFeature(type=FeatureType.ACTION, shape=(2,))
    return DSVLAConfig(**{**SMALL, "output_features": {"action": action}, **overrides})


def _energy_mj(macs: float, accs: float) -> float:
    return (macs * (3.1 + 0.1) + accs * 0.1) * 1e-9


def _check(cost, *, params, params_eff, dense_macs, dense_accs, eff_macs, eff_accs, T=2, rounds=2) -> None:
    """Compare every field of a HeadCost with per-step hand counts."""
    assert cost.params == params
    assert cost.params_effective == params_eff
    for ops, k in ((cost.per_step, 1), (cost.per_round, T), (cost.per_prediction, T * rounds)):
        assert ops.dense_macs == pytest.approx(k * dense_macs)
        assert ops.dense_accs == pytest.approx(k * dense_accs)
        assert ops.effective_macs == pytest.approx(k * eff_macs)
        assert ops.effective_accs == pytest.approx(k * eff_accs)
        assert ops.energy_mj == pytest.approx(_energy_mj(k * eff_macs, k * eff_accs))
        assert ops.dense_energy_mj == pytest.approx(_energy_mj(k * dense_macs, k * dense_accs))
    assert cost.dense_macs == cost.per_round.dense_macs
    assert cost.energy_mj == cost.per_round.energy_mj


# Per layer: synapse weight + bias, gate weight + bias, tau, decay, threshold, skip; then the readout.
SMALL_PARAMS = (
    ((3 * 2 * 4 + 3 * 2) + (3 * 4 + 3) + 3 * 2 + 3 + 3 + 1)
    + ((3 * 2 * 3 + 3 * 2) + (3 * 3 + 3) + 3 * 2 + 3 + 3 + 1)
    + (3 * 2 + 2)
)  # = 115


# --------------------------------------------------------------------------- full convention


def test_dendritic_gated_small_by_hand() -> None:
    cost = head_cost(small_config(), rates=[0.5])
    assert cost.convention == "full" and cost.firing_rates == (0.5, 0.5)  # layer 2's own = last given
    # Layer 1 (D=4, real input).
    l1_dense_macs = 3 * 2 * 4 + 3 * 4 + 3 * 2 + 3 * 2 * 2 + 3  # synapses, gate, (1-g)I, branch, soma = 57
    l1_eff_macs = 3 * 4 + 3 * 4 + 3 * 2 + 3 * 2 * 2 + 3  # mask zeros skipped = 45
    # syn bias, gate bias, 1-g, branch, soma, compare, reset = 30
    l1_dense_accs = 3 * 2 + 3 + 3 + 3 * 2 + 3 * 2 + 3 + 3
    l1_eff_accs = 3 * 2 + 3 + 3 + 3 * 2 + 3 * 2 + 3 + 0.5 * 3  # reset weighted by own rate = 28.5
    # Layer 2 (D=3, spike input at rate 0.5).
    l2_dense_macs = 3 * 2 * 3 + 3 * 3 + 3 * 2 + 3 * 2 * 2 + 3  # = 48
    l2_eff_macs = 3 * 3 + 3 * 2 + 3 * 2 * 2 + 3  # gate stays dense; synapses become ACCs = 30
    l2_dense_accs = 3 * 2 + 3 + 3 + 3 * 2 + 3 * 2 + 3 + 3  # = 30
    l2_eff_accs = 0.5 * 3 * 3 + 3 * 2 + 3 + 3 + 3 * 2 + 3 * 2 + 3 + 0.5 * 3  # = 33
    # Readout: W_o (3x2) + cumulative mean (1 mult per neuron); bias 2 + running sum 3.
    ro_macs, ro_accs = 3 * 2 + 3, 2 + 3
    _check(
        cost,
        params=SMALL_PARAMS,
        params_eff=SMALL_PARAMS - 3 * 1 * 4 - 3 * 1 * 3,
        dense_macs=l1_dense_macs + l2_dense_macs + ro_macs,
        dense_accs=l1_dense_accs + l2_dense_accs + ro_accs,
        eff_macs=l1_eff_macs + l2_eff_macs + ro_macs,
        eff_accs=l1_eff_accs + l2_eff_accs + ro_accs,
    )
    assert cost.per_step.dense_macs == 114 and cost.per_step.effective_accs == 66.5


def test_dendritic_ungated_small_by_hand() -> None:
    cost = head_cost(small_config(), variant="dendritic_ungated", rates=[0.5, 0.25])
    assert cost.firing_rates == (0.5, 0.25)
    l1_dense_macs = 3 * 2 * 4 + 3 * 2 * 2 + 3  # synapses, branch, soma = 39
    l1_eff_macs = 3 * 4 + 3 * 2 * 2 + 3  # = 27
    l1_dense_accs = 3 * 2 + 3 * 2 + 3 * 2 + 3 + 3  # syn bias, branch, soma, cmp, reset = 24
    l1_eff_accs = 3 * 2 + 3 * 2 + 3 * 2 + 3 + 0.5 * 3  # = 22.5
    l2_dense_macs = 3 * 2 * 3 + 3 * 2 * 2 + 3  # = 33
    l2_eff_macs = 3 * 2 * 2 + 3  # = 15
    l2_dense_accs = 3 * 2 + 3 * 2 + 3 * 2 + 3 + 3  # = 24
    l2_eff_accs = 0.5 * 3 * 3 + 3 * 2 + 3 * 2 + 3 * 2 + 3 + 0.25 * 3  # = 26.25
    ro_macs, ro_accs = 3 * 2 + 3, 2 + 3
    params = (3 * 2 * 4 + 3 * 2 + 3 * 2 + 3 + 3 + 1) + (3 * 2 * 3 + 3 * 2 + 3 * 2 + 3 + 3 + 1) + (3 * 2 + 2)
    _check(
        cost,
        params=params,
        params_eff=params - 3 * 4 - 3 * 3,
        dense_macs=l1_dense_macs + l2_dense_macs + ro_macs,
        dense_accs=l1_dense_accs + l2_dense_accs + ro_accs,
        eff_macs=l1_eff_macs + l2_eff_macs + ro_macs,
        eff_accs=l1_eff_accs + l2_eff_accs + ro_accs,
    )


def test_lif_small_by_hand() -> None:
    cost = head_cost(small_config(), variant="lif", rates=[0.5])
    assert cost.dims["branches"] == 1
    l1_macs = 3 * 4 + 3 * 4 + 3 + 3 * 2 + 3  # synapses (no mask zeros), gate, (1-g)I, branch, soma
    l2_dense_macs = 3 * 3 + 3 * 3 + 3 + 3 * 2 + 3
    l2_eff_macs = 3 * 3 + 3 + 3 * 2 + 3
    l_dense_accs = 3 + 3 + 3 + 3 + 3 + 3 + 3  # syn bias, gate bias, 1-g, branch, soma, cmp, reset
    l_eff_accs = 3 + 3 + 3 + 3 + 3 + 3 + 0.5 * 3
    params = (3 * 4 + 3 + 3 * 4 + 3 + 3 + 3 + 3 + 1) + (3 * 3 + 3 + 3 * 3 + 3 + 3 + 3 + 3 + 1) + (3 * 2 + 2)
    _check(
        cost,
        params=params,
        params_eff=params,  # one branch: the mask is all ones
        dense_macs=l1_macs + l2_dense_macs + 3 * 2 + 3,
        dense_accs=2 * l_dense_accs + 2 + 3,
        eff_macs=l1_macs + l2_eff_macs + 3 * 2 + 3,
        eff_accs=l_eff_accs + (0.5 * 3 * 3 + l_eff_accs) + 2 + 3,
    )


def test_mlp_small_by_hand() -> None:
    cost = oft_head_cost(hidden_size=3, action_dim=2, tokens=2)
    assert cost.firing_rates is None and cost.rounds_per_prediction == 1  # OFT predicts in one pass
    macs = 3 * 6 + 2 * (6 * 6) + 6 * 2  # fc_in, 2 blocks, fc_out = 102
    accs = (6 + 6 + 6 + 2) + (6 + 6)  # bias adds, residual adds = 32
    params = (3 + 3) + (3 * 6 + 6) + 2 * ((6 + 6) + (6 * 6 + 6)) + (6 * 2 + 2)  # = 152
    _check(
        cost,
        params=params,
        params_eff=params,
        dense_macs=macs,
        dense_accs=accs,
        eff_macs=macs,
        eff_accs=accs,
        rounds=1,
    )
    # The DS-VLA policy's own MLP head (head_type="mlp", fed the queries) runs every round.
    own = head_cost(small_config(head_type="mlp"))
    assert own.dims["in_features"] == 4 and own.rounds_per_prediction == 2


# --------------------------------------------------------------------------- paper convention


def test_paper_convention_small_by_hand() -> None:
    cost = head_cost(small_config(), rates=[0.5], convention="paper")
    # Dense: weight products only. Layer 1 synapses 3*2*4 + gate 3*4; layer 2 3*2*3 + 3*3; readout 3*2.
    dense = 24 + 12 + 18 + 9 + 6
    # Effective: kept layer-1 synapses 3*4, gates 12 + 9, readout 6, 6 state MACs per neuron and layer.
    eff_macs = 12 + 12 + 9 + 6 + 6 * 3 * 2
    eff_accs = 0.5 * 3 * 3 + 6 * 3 * 2  # spike-fed kept synapses of layer 2, 6 state ACCs per neuron
    _check(
        cost,
        params=SMALL_PARAMS,
        params_eff=SMALL_PARAMS - 3 * 4 - 3 * 3,
        dense_macs=dense,
        dense_accs=0,
        eff_macs=eff_macs,
        eff_accs=eff_accs,
    )
    oft = oft_head_cost(hidden_size=3, action_dim=2, tokens=2, convention="paper")
    macs = 3 * 6 + 2 * (6 * 6) + 6 * 2
    _check(
        oft, params=152, params_eff=152, dense_macs=macs, dense_accs=0, eff_macs=macs, eff_accs=0, rounds=1
    )


def test_paper_table_5_exactly(capsys: pytest.CaptureFixture[str]) -> None:
    out = _json(capsys, "--convention", "paper")
    ds, oft = out["dendritic"], out["mlp"]
    assert ds["convention"] == "paper" and out["conventions"]["used"] == "paper"
    for key, paper in PAPER_DSVLA.items():
        assert round(ds[key] / 1e6, 3) == paper, key
    assert round(ds["energy_mj"], 3) == PAPER_DSVLA_MJ
    for key, paper in PAPER_OFT.items():
        assert round(oft[key] / 1e6, 3) == paper, key
    assert round(oft["energy_mj"], 3) == PAPER_OFT_MJ
    assert oft["effective_macs"] == oft["dense_macs"] and oft["effective_accs"] == 0  # the paper's "--"
    # Per prediction: DS-VLA's two rounds against OFT's single pass.
    assert ds["per_prediction"]["rounds"] == 2 and oft["per_prediction"]["rounds"] == 1
    assert ds["per_prediction"]["dense_macs"] == 2 * ds["dense_macs"]
    assert oft["per_prediction"]["dense_macs"] == oft["dense_macs"]
    ratio = out["comparison"]["energy_per_prediction"]
    assert ratio == pytest.approx(oft["energy_mj"] / (2 * ds["energy_mj"]))
    assert out["groot"]["counted"] is False and "N1.7" in out["groot"]["reason"]
    assert out["groot"]["paper"] == {"params": 100.865, "dense_macs": 78327.0}


def test_paper_table_in_text_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--convention", "paper"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # the convention text is wrapped
    assert "convention 'paper'" in out and "6 MACs and 6 ACCs" in out
    assert "Paper's Table 5" in out and "DIFFERS" not in out and out.count("equal") == 8
    assert "GR00T is not counted" in out


def test_conventions_agree_on_synapses_and_differ_on_the_rest() -> None:
    full, paper = head_cost(convention="full"), head_cost(convention="paper")
    assert full.params == paper.params
    # Full adds the state arithmetic and the cumulative mean to the weight products (per step).
    N, L, nb = 1536, 3, 2
    state_mults = L * (N * nb * 2 + N + N * nb)  # branch filter, soma, (1 - g) * I
    assert full.per_step.dense_macs - paper.per_step.dense_macs == state_mults + N
    with pytest.raises(ValueError, match="convention"):
        head_cost(convention="exact")


# --------------------------------------------------------------------------- built modules


def test_counts_follow_the_built_module() -> None:
    for variant in ("dendritic", "dendritic_ungated", "lif"):
        cost = head_cost(small_config(), variant=variant)
        cfg = small_config(head_type="lif" if variant == "lif" else "dendritic")
        if variant == "dendritic_ungated":
            cfg = small_config(use_inhibitory_gate=False)
        head = build_action_head_from_config(cfg)
        zeros = sum(int((layer.mask == 0).sum()) for layer in head.layers)
        assert cost.params == sum(p.numel() for p in head.parameters())
        assert cost.params_effective == cost.params - zeros


@pytest.fixture(scope="module")
def paper_cost():
    return head_cost(convention="paper")


def test_paper_params_match_module(paper_cost) -> None:
    head = build_action_head_from_config(paper_config())
    stored = sum(p.numel() for p in head.parameters())
    assert paper_cost.params == stored and paper_cost.dims["branches"] == 2
    assert paper_cost.params_effective == stored - sum(int((layer.mask == 0).sum()) for layer in head.layers)


@pytest.mark.parametrize("branches", [3, 4])
def test_paper_dims_branches(branches: int, paper_cost) -> None:
    config = paper_config(head_num_branches=branches)
    head = build_action_head_from_config(config)
    cost = count_head(head, steps_per_round=8, rounds_per_prediction=2, convention="paper")
    stored = sum(p.numel() for p in head.parameters())
    assert cost.params == stored and cost.dims["branches"] == branches
    assert cost.params_effective == stored - sum(int((layer.mask == 0).sum()) for layer in head.layers)
    # Closed form: branches add synapse rows (weight + bias) and a tau per branch; the gate, decay,
    # threshold, skip and readout do not depend on them.
    N, widths = 1536, (768, 1536, 1536)
    extra = branches - 2
    base = paper_cost
    assert cost.params - base.params == sum(N * extra * (D + 1) + N * extra for D in widths)
    # Dense MACs grow with the masked-dense synapses; the kept synapses (a partition) stay N * D.
    assert cost.per_step.dense_macs - base.per_step.dense_macs == sum(N * extra * D for D in widths)
    assert cost.per_step.effective_macs == base.per_step.effective_macs
    assert cost.per_step.effective_accs == base.per_step.effective_accs


def test_paper_mlp_params_match_module() -> None:
    cost = oft_head_cost()
    assert cost.dims["in_features"] == 2048
    assert cost.params == sum(p.numel() for p in MLPActionHead(in_features=2048).parameters())


def test_count_head_rejects_other_modules() -> None:
    with pytest.raises(ValueError, match="cannot count a Linear"):
        count_head(torch.nn.Linear(2, 2), steps_per_round=1, rounds_per_prediction=1)
    with pytest.raises(ValueError, match="steps_per_round"):
        count_head(MLPActionHead(3), steps_per_round=0, rounds_per_prediction=1)


def test_layer_rates() -> None:
    assert layer_rates(3) == (0.10, 0.05, 0.05)
    assert layer_rates(4) == (0.10, 0.05, 0.05, 0.05)
    assert layer_rates(1) == (0.10,)
    assert layer_rates(3, [0.2, 0.3]) == (0.2, 0.3, 0.3)
    assert layer_rates(3, [0.2, 0.3, 0.4]) == (0.2, 0.3, 0.4)
    for bad in ([0.1], [0.1, 0.2, 0.3, 0.4], [-0.1, 0.2], [0.1, 1.5], [float("nan"), 0.1]):
        with pytest.raises(ValueError):
            layer_rates(3, bad)


# --------------------------------------------------------------------------- command line


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    out = _json(capsys)
    assert set(out) == {"dendritic", "mlp", "groot", "comparison", "conventions", "notes"}
    assert out["conventions"]["used"] == "full" and out["dendritic"]["convention"] == "full"
    for name in ("dendritic", "mlp"):
        for key in ("params", "dense_macs", "effective_macs", "effective_accs", "energy_mj"):
            assert isinstance(out[name][key], int | float)
            assert isinstance(out[name]["per_prediction"].get(key, 0), int | float)
    assert out["dendritic"]["firing_rates"] == [0.10, 0.05, 0.05]
    assert out["dendritic"]["params"] == head_cost().params
    assert out["mlp"]["params"] == oft_head_cost().params
    assert "paper" not in out["dendritic"]  # the paper's figures come with --convention paper
    assert "lif" in _json(capsys, "--heads", "dendritic", "lif", "mlp")


def test_cli_help_states_both_conventions(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "full (default)" in text and "paper (reproduces the paper's Table 5)" in text
    assert "3.1 + 0.1" in text and "GR00T is not counted" in text


def test_cli_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "convention 'full'" in out and "Per full prediction" in out
    assert "dendritic" in out and "mlp" in out and "energy mJ" in out
    assert "2 DS-VLA rounds vs 1 OFT pass" in out
    assert f"{head_cost().params / 1e6:,.3f} M" in out


def _save_config(folder: Path, **overrides) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    small_config(**overrides)._save_pretrained(folder)
    return folder / "config.json"


def test_cli_config_changes_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _save_config(tmp_path / "gated")
    out = _json(capsys, "--config", str(path), "--rates", "0.5", "--mlp-hidden", "3")
    # Hand counts of test_dendritic_gated_small_by_hand / test_mlp_small_by_hand, times T=2 (x2 rounds).
    assert out["dendritic"]["params"] == 115
    assert out["dendritic"]["dense_macs"] == 114 * 2
    assert out["dendritic"]["effective_accs"] == pytest.approx(66.5 * 2)
    assert out["dendritic"]["per_prediction"]["effective_macs"] == 84 * 4
    assert out["mlp"]["dense_macs"] == 102 * 2 and out["mlp"]["params"] == 152

    path = _save_config(tmp_path / "ungated", use_inhibitory_gate=False)
    out = _json(capsys, "--config", str(path), "--rates", "0.5", "--heads", "dendritic")
    assert out["dendritic"]["dense_macs"] == 81 * 2  # ungated hand count

    path = _save_config(tmp_path / "b3", query_dim=6, head_num_branches=3)
    out = _json(capsys, "--config", str(path.parent), "--heads", "dendritic")
    assert out["dendritic"]["dims"]["branches"] == 3
    assert out["dendritic"]["params"] == head_cost(small_config(query_dim=6, head_num_branches=3)).params


def test_cli_config_from_a_train_preset(capsys: pytest.CaptureFixture[str]) -> None:
    preset = REPO / "configs" / "policy" / "dsvla_tiny_cpu.json"
    policy = json.loads(preset.read_text())["policy"]
    out = _json(capsys, "--config", str(preset), "--heads", "dendritic")
    dims = out["dendritic"]["dims"]
    assert dims["neurons"] == policy["head_hidden_size"] and dims["layer_inputs"][0] == policy["query_dim"]
    assert dims["action_dim"] == 7 and any("action_dim 7 (LIBERO) assumed" in n for n in out["notes"])


def _write_checkpoint(folder: Path, threshold: float, vlm_width: int | None = None) -> Path:
    from transformers import AutoConfig

    _save_config(folder)
    config = small_config()
    head = build_action_head_from_config(config)
    assert isinstance(head, DendriticSpikingHead)
    with torch.no_grad():
        for layer in head.layers:
            layer.threshold.fill_(threshold)
    tensors = {CHECKPOINT_HEAD_PREFIX + k: v.contiguous() for k, v in head.state_dict().items()}
    tensors["model.queries.tokens"] = torch.zeros(2, 4)  # other policy weights are ignored
    save_file(tensors, str(folder / "model.safetensors"))
    if vlm_width is not None:
        text = {"hidden_size": vlm_width, "num_hidden_layers": 1, "num_attention_heads": 2}
        AutoConfig.for_model("qwen2_5_vl", text_config=text).save_pretrained(folder / "vlm")
    return folder


def test_cli_checkpoint_mlp_width_and_rates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    silent = _write_checkpoint(tmp_path / "silent", threshold=1e6, vlm_width=24)  # never fires
    out = _json(capsys, "--checkpoint", str(silent), "--measure-rates", "--heads", "dendritic", "lif", "mlp")
    assert out["dendritic"]["firing_rates"] == [0.0, 0.0]
    assert "checkpoint weights" in out["dendritic"]["rates_source"]
    assert "random-init" in out["lif"]["rates_source"]  # the checkpoint holds a dendritic head
    # The MLP row takes the checkpoint's VLM width, not 2048, and runs once over chunk_size tokens.
    assert out["mlp"]["dims"]["in_features"] == 24
    assert out["mlp"]["params"] == oft_head_cost(24, action_dim=2, tokens=2).params
    assert out["mlp"]["steps_per_round"] == 2
    saturated = _write_checkpoint(tmp_path / "saturated", threshold=-1e6)  # fires every step
    out = _json(capsys, "--checkpoint", str(saturated), "--measure-rates", "--heads", "dendritic")
    assert out["dendritic"]["firing_rates"] == [1.0, 1.0]
    # Without --measure-rates the checkpoint only supplies the dimensions.
    out = _json(capsys, "--checkpoint", str(saturated), "--rates", "0.5", "--mlp-hidden", "3")
    assert out["dendritic"]["dense_macs"] == 114 * 2 and out["mlp"]["params"] == 152


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rates", "-0.1", "0.05"], "[0, 1]"),
        (["--rates", "0.1", "1.5"], "[0, 1]"),
        (["--rates", "0.1"], "expected 2 firing rates"),
        (["--rates", "0.1", "0.05", "0.05", "0.05"], "expected 2 firing rates"),
        (["--config", "/nonexistent/config.json"], "config file not found"),
        (["--checkpoint", "/nonexistent/ckpt"], "no config.json"),
        (["--rates", "0.1", "0.05", "--measure-rates"], "not allowed with"),
        (["--mlp-hidden", "0"], "--mlp-hidden"),
        (["--convention", "exact"], "invalid choice"),
    ],
)
def test_cli_bad_input(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_bad_config_and_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "config.json"
    for text, message in (
        ("{not json", "cannot read config"),
        ("[1, 2]", "not a JSON object"),
        (json.dumps({"query_dim": 4}), "Missing 'type'"),
        (json.dumps({"type": "act"}), "not a DS-VLA"),
        (json.dumps({"type": "dsvla", "head_hidden_size": "big"}), "cannot read the policy config"),
        (json.dumps({"type": "dsvla", "head_num_branches": 1}), "head_num_branches >= 2"),
    ):
        path.write_text(text)
        with pytest.raises(SystemExit) as exc:
            main(["--config", str(path)])
        assert exc.value.code == 2 and message in capsys.readouterr().err, text
    # Weights that do not fit the configured dimensions.
    ckpt = _write_checkpoint(tmp_path / "ckpt", threshold=1.0)
    _save_config(ckpt, head_hidden_size=5)
    with pytest.raises(SystemExit) as exc:
        main(["--checkpoint", str(ckpt), "--measure-rates"])
    assert exc.value.code == 2 and "do not fit" in capsys.readouterr().err


def test_entry_point_is_the_cli() -> None:
    from importlib.metadata import entry_points

    (script,) = entry_points(group="console_scripts", name="lerobot-dsvla-cost")
    assert script.value == "lerobot_dsvla.analysis.cost_cli:main"
    assert script.load() is main
