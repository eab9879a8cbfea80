"""``lerobot-dsvla-study``: variants trained alike and evaluated on the same paired episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_dsvla.tools.study import HEAD_STUDY_VARIANTS, StudyConfig, main, parse_variant


def test_parse_variant():
    assert parse_variant("gated=") == ("gated", {})
    assert parse_variant("lif=head_type=lif,head_hidden_size=64") == (
        "lif",
        {"head_type": "lif", "head_hidden_size": 64},
    )
    assert parse_variant("ungated=use_inhibitory_gate=false") == ("ungated", {"use_inhibitory_gate": False})
    with pytest.raises(ValueError, match="NAME=KEY=VALUE"):
        parse_variant("gated")
    with pytest.raises(ValueError, match="is not KEY=VALUE"):
        parse_variant("x=head_type")


def test_default_variants_are_the_four_heads():
    assert HEAD_STUDY_VARIANTS == {
        "gated": {},
        "ungated": {"use_inhibitory_gate": False},
        "lif": {"head_type": "lif"},
        "mlp": {"head_type": "mlp"},
    }


def test_demonstrations_never_share_initial_states_with_evaluation(tmp_path: Path):
    with pytest.raises(ValueError, match="initial states the evaluation does not use"):
        StudyConfig(output_dir=tmp_path, eval_episodes=20, demos_per_task=31)
    assert main(["--output-dir", str(tmp_path), "--variant", "bad"]) == 2


@pytest.mark.libero
def test_study_shrunken_form(tmp_path: Path, libero_assets: Path):
    out = tmp_path / "study"
    args = [
        "--output-dir", str(out), "--task-ids", "0", "--demos-per-task", "2", "--train-steps", "2",
        "--batch-size", "4", "--variant", "gated=head_hidden_size=32", "--variant", "mlp=head_type=mlp",
        "--levels", "none,d1", "--eval-episodes", "2", "--episode-length", "24", "--jobs", "2",
        "--assets-dir", str(libero_assets),
    ]  # fmt: skip
    assert main(args) == 0
    for run in ("gated-s1000", "mlp-s1000"):
        config = json.loads(
            (out / "train" / run / "checkpoints/last/pretrained_model/config.json").read_text()
        )
        assert config["head_type"] == ("mlp" if run.startswith("mlp") else "dendritic")
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert {"gated-s1000", "mlp-s1000"} <= set(summary)
    for name in ("gated-s1000", "mlp-s1000"):
        for level in ("none", "d1"):
            assert summary[name][level]["libero_object"]["n_episodes"] == 2
    # A rerun trains nothing again.
    marker = (out / "train" / "gated-s1000" / ".complete.json").stat().st_mtime
    assert main(args) == 0
    assert (out / "train" / "gated-s1000" / ".complete.json").stat().st_mtime == marker
