"""Tests of the analytical action-head cost counter (``lerobot-dsvla-cost``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from lerobot_dsvla.analysis.cost import (
    CHECKPOINT_HEAD_PREFIX,
    HeadSpec,
    head_cost,
    layer_rates,
    main,
)
from lerobot_dsvla.policies.dsvla.action_heads import DendriticSpikingHead, MLPActionHead

# Small dimensions for the hand counts: D_1=4 inputs, N=3 neurons, nb=2 branches, L=2 layers,
# T=2 internal steps per round, 2 rounds, A=2 actions, rate 0.5 of layer 1's (and layer 2's) spikes.
SMALL = {"in_features": 4, "hidden_size": 3, "num_layers": 2, "num_branches": 2, "action_dim": 2}
SMALL_SPEC = HeadSpec(**SMALL, steps_per_round=2, n_rounds=2)
SMALL_CONFIG = {
    "type": "dsvla",
    "query_dim": 4,
    "head_hidden_size": 3,
    "head_num_layers": 2,
    "head_num_branches": 2,
    "head_type": "dendritic",
    "use_inhibitory_gate": True,
    "chunk_size": 2,
    "n_rounds": 2,
    "output_features": {"action": {"type": "ACTION", "shape": [2]}},
}
REQUIRED = ("params", "dense_macs", "effective_macs", "effective_accs", "energy_mj")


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


def test_dendritic_gated_small_by_hand() -> None:
    cost = head_cost(SMALL_SPEC, rates=[0.5])
    assert cost.firing_rates == (0.5, 0.5)  # layer 2's own rate defaults to the last given one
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
    # Per layer: synapse weight + bias, gate weight + bias, tau, decay, threshold, skip; then the readout.
    l1_params = (3 * 2 * 4 + 3 * 2) + (3 * 4 + 3) + 3 * 2 + 3 + 3 + 1
    l2_params = (3 * 2 * 3 + 3 * 2) + (3 * 3 + 3) + 3 * 2 + 3 + 3 + 1
    params = l1_params + l2_params + (3 * 2 + 2)  # = 115
    _check(
        cost,
        params=params,
        params_eff=params - 3 * 1 * 4 - 3 * 1 * 3,
        dense_macs=l1_dense_macs + l2_dense_macs + ro_macs,
        dense_accs=l1_dense_accs + l2_dense_accs + ro_accs,
        eff_macs=l1_eff_macs + l2_eff_macs + ro_macs,
        eff_accs=l1_eff_accs + l2_eff_accs + ro_accs,
    )
    assert cost.per_step.dense_macs == 114 and cost.per_step.effective_accs == 66.5


def test_dendritic_ungated_small_by_hand() -> None:
    cost = head_cost(HeadSpec(**SMALL, use_inhibitory_gate=False, steps_per_round=2), rates=[0.5, 0.25])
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
    cost = head_cost(HeadSpec(**{**SMALL, "num_branches": 1}, head_type="lif", steps_per_round=2), [0.5])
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
    cost = head_cost(HeadSpec(head_type="mlp", in_features=3, action_dim=2, steps_per_round=2), rates=[0.7])
    assert cost.firing_rates is None  # rates do not apply
    macs = 3 * 6 + 2 * (6 * 6) + 6 * 2  # fc_in, 2 blocks, fc_out = 102
    accs = (6 + 6 + 6 + 2) + (6 + 6)  # bias adds, residual adds = 32
    params = (3 + 3) + (3 * 6 + 6) + 2 * ((6 + 6) + (6 * 6 + 6)) + (6 * 2 + 2)  # = 152
    _check(
        cost, params=params, params_eff=params, dense_macs=macs, dense_accs=accs, eff_macs=macs, eff_accs=accs
    )
    assert params == sum(p.numel() for p in MLPActionHead(3, action_dim=2).parameters())


def test_small_params_match_module() -> None:
    for gate in (True, False):
        head = DendriticSpikingHead(**SMALL, use_inhibitory_gate=gate)
        cost = head_cost(HeadSpec(**SMALL, use_inhibitory_gate=gate))
        assert cost.params == sum(p.numel() for p in head.parameters())


@pytest.mark.parametrize(
    ("head_type", "branches", "gate"), [("dendritic", 2, True), ("dendritic", 2, False), ("lif", 1, True)]
)
def test_paper_params_match_module(head_type: str, branches: int, gate: bool) -> None:
    head = DendriticSpikingHead(
        in_features=768,
        hidden_size=1536,
        num_layers=3,
        num_branches=branches,
        action_dim=7,
        use_inhibitory_gate=gate,
        surrogate_slope=25.0,
        tbptt_steps=8,
        mask_seed=0,
    )
    cost = head_cost(HeadSpec(head_type=head_type, num_branches=branches, use_inhibitory_gate=gate))
    stored = sum(p.numel() for p in head.parameters())
    mask_zeros = sum(int((layer.mask == 0).sum()) for layer in head.layers)
    assert cost.params == stored
    assert cost.params_effective == stored - mask_zeros


def test_paper_mlp_params_match_module() -> None:
    cost = head_cost(HeadSpec(head_type="mlp", in_features=2048))
    assert cost.params == sum(p.numel() for p in MLPActionHead(in_features=2048).parameters())


def test_layer_rates() -> None:
    assert layer_rates(HeadSpec()) == (0.10, 0.05, 0.05)
    assert layer_rates(HeadSpec(num_layers=4)) == (0.10, 0.05, 0.05, 0.05)
    assert layer_rates(HeadSpec(num_layers=1)) == (0.10,)
    assert layer_rates(HeadSpec(), [0.2, 0.3]) == (0.2, 0.3, 0.3)
    assert layer_rates(HeadSpec(), [0.2, 0.3, 0.4]) == (0.2, 0.3, 0.4)
    for bad in ([0.1], [0.1, 0.2, 0.3, 0.4], [-0.1, 0.2], [0.1, 1.5], [float("nan"), 0.1]):
        with pytest.raises(ValueError):
            layer_rates(HeadSpec(), bad)


def test_spec_validation() -> None:
    with pytest.raises(ValueError, match="one branch"):
        HeadSpec(head_type="lif")
    with pytest.raises(ValueError, match="head_type"):
        HeadSpec(head_type="transformer")
    with pytest.raises(ValueError, match="hidden_size"):
        HeadSpec(hidden_size=0)


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    out = _json(capsys)
    assert set(out) == {"dendritic", "mlp"}
    for head in out.values():
        for key in REQUIRED:
            assert isinstance(head[key], int | float)
        for key in REQUIRED[1:]:
            assert isinstance(head["per_prediction"][key], int | float)
        assert head["per_prediction"]["dense_macs"] == 2 * head["dense_macs"]
    assert out["dendritic"]["firing_rates"] == [0.10, 0.05, 0.05]
    assert out["dendritic"]["params"] == head_cost(HeadSpec()).params
    assert out["mlp"]["params"] == head_cost(HeadSpec(head_type="mlp", in_features=2048)).params
    assert "lif" in _json(capsys, "--heads", "dendritic", "lif", "mlp")


def test_cli_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "Per prediction round" in out and "Per full prediction" in out
    assert "dendritic" in out and "mlp" in out and "energy mJ" in out
    assert "Conventions" in out and "3.1 + 0.1" in out
    assert f"{head_cost(HeadSpec()).params / 1e6:,.3f} M" in out


def test_cli_config_changes_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "config.json"
    path.write_text(json.dumps(SMALL_CONFIG))
    out = _json(capsys, "--config", str(path), "--rates", "0.5", "--mlp-hidden", "3")
    # Hand counts of test_dendritic_gated_small_by_hand / test_mlp_small_by_hand, times T=2 (x2 rounds).
    assert out["dendritic"]["params"] == 115
    assert out["dendritic"]["dense_macs"] == 114 * 2
    assert out["dendritic"]["effective_accs"] == pytest.approx(66.5 * 2)
    assert out["dendritic"]["per_prediction"]["effective_macs"] == 84 * 4
    assert out["mlp"]["dense_macs"] == 102 * 2 and out["mlp"]["params"] == 152

    path.write_text(json.dumps({**SMALL_CONFIG, "use_inhibitory_gate": False}))
    out = _json(capsys, "--config", str(path), "--rates", "0.5", "--heads", "dendritic")
    assert out["dendritic"]["dense_macs"] == 81 * 2  # ungated hand count

    # Missing fields fall back to the paper's values, and the table says which.
    path.write_text(json.dumps({"query_dim": 4}))
    out = _json(capsys, "--config", str(path))
    assert out["dendritic"]["params"] == head_cost(HeadSpec(in_features=4)).params
    assert main(["--config", str(path)]) == 0
    assert "defaults used: head_hidden_size" in capsys.readouterr().out


def test_cli_measure_rates(capsys: pytest.CaptureFixture[str]) -> None:
    out = _json(capsys, "--measure-rates", "--batch-size", "2")
    rates = out["dendritic"]["firing_rates"]
    assert len(rates) == 3 and all(0.0 <= r <= 1.0 for r in rates)
    assert out["dendritic"]["rates_source"].startswith("measured: random-init")


def _write_checkpoint(folder: Path, threshold: float) -> Path:
    folder.mkdir()
    head = DendriticSpikingHead(**SMALL)
    with torch.no_grad():
        for layer in head.layers:
            layer.threshold.fill_(threshold)
    tensors = {CHECKPOINT_HEAD_PREFIX + k: v.contiguous() for k, v in head.state_dict().items()}
    tensors["model.query_tokens"] = torch.zeros(2, 4)  # other policy weights are ignored
    save_file(tensors, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(SMALL_CONFIG))
    return folder


def test_cli_measure_rates_from_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    silent = _write_checkpoint(tmp_path / "silent", threshold=1e6)  # never reaches threshold
    out = _json(capsys, "--checkpoint", str(silent), "--measure-rates", "--heads", "dendritic", "lif")
    assert out["dendritic"]["firing_rates"] == [0.0, 0.0]
    assert "checkpoint weights" in out["dendritic"]["rates_source"]
    assert "random-init" in out["lif"]["rates_source"]  # the checkpoint holds a dendritic head
    saturated = _write_checkpoint(tmp_path / "saturated", threshold=-1e6)  # fires every step
    out = _json(capsys, "--checkpoint", str(saturated), "--measure-rates", "--heads", "dendritic")
    assert out["dendritic"]["firing_rates"] == [1.0, 1.0]
    # Without --measure-rates the checkpoint only supplies the dimensions.
    out = _json(capsys, "--checkpoint", str(saturated), "--rates", "0.5", "--mlp-hidden", "3")
    assert out["dendritic"]["dense_macs"] == 114 * 2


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
        (json.dumps({"head_hidden_size": "big"}), "must be an integer"),
        (json.dumps({"use_inhibitory_gate": "yes"}), "true or false"),
    ):
        path.write_text(text)
        with pytest.raises(SystemExit) as exc:
            main(["--config", str(path)])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    # Weights that do not fit the configured dimensions.
    ckpt = _write_checkpoint(tmp_path / "ckpt", threshold=1.0)
    (ckpt / "config.json").write_text(json.dumps({**SMALL_CONFIG, "head_hidden_size": 5}))
    with pytest.raises(SystemExit) as exc:
        main(["--checkpoint", str(ckpt), "--measure-rates"])
    assert exc.value.code == 2 and "do not fit" in capsys.readouterr().err


def test_cli_subprocess_error_has_no_traceback() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "lerobot_dsvla.analysis.cost", "--rates", "0.1", "2.0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "error: firing rates must lie in [0, 1]" in proc.stderr and "Traceback" not in proc.stderr
