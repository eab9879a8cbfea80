"""The README's main command in a shrunken form: demos -> lerobot-train -> benchmark -> report."""

from __future__ import annotations

import json

import pytest

from lerobot_dsvla.tools.quickstart import main

LEVELS = ["none", "d1", "d2", "d3"]


@pytest.mark.libero
def test_quickstart_runs_end_to_end_and_resumes(tmp_path, libero_assets, capsys):
    out = tmp_path / "quickstart"
    args = [
        "--output-dir", str(out), "--demos", "2", "--train-steps", "4", "--batch-size", "4",
        "--eval-episodes", "1", "--episode-length", "48", "--assets-dir", str(libero_assets),
    ]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert str(out / "report" / "report.md") in printed
    for stage in ("backbone", "data", "train", "benchmark", "report"):
        assert (out / stage / ".complete.json").is_file(), stage
    data_marker = json.loads((out / "data" / ".complete.json").read_text())
    assert data_marker["action_noise"] == 0.3 and data_marker["n_saved"] == 2
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert set(summary) == {"dsvla_tiny", "scripted_expert", "comparisons", "protocols"}
    for policy in (summary["dsvla_tiny"], summary["scripted_expert"]):
        assert set(policy) == set(LEVELS)
        for level in LEVELS:
            cell = policy[level]["libero_object"]
            assert cell["n_episodes"] == 1 and 0.0 <= cell["success_rate"] <= 100.0
            assert policy[level]["average"] == cell["success_rate"]
    for figure in ("success_vs_difficulty.png", "suite_bars.png"):
        assert (out / "report" / figure).stat().st_size > 0
    assert list((out / "report").glob("dynamics_dsvla_tiny_*.png")), "no head-dynamics plot"
    times = json.loads((out / "stage_times.json").read_text())
    assert set(times) == {"backbone", "data", "train", "benchmark", "report"}

    # A second run finds every stage complete and redoes nothing.
    assert main(args) == 0
    assert printed.count("running") == 5
    assert capsys.readouterr().out.count("complete, skipped") == 5


def test_assets_default_to_a_sibling_shared_folder(tmp_path, monkeypatch):
    from lerobot_dsvla.envs.libero_setup import ASSETS_ENV_VAR, REQUIRED_ASSET_SUBDIRS
    from lerobot_dsvla.tools.quickstart import default_assets_dir

    repo = tmp_path / "repo"
    repo.mkdir()
    monkeypatch.chdir(repo)
    monkeypatch.delenv(ASSETS_ENV_VAR, raising=False)
    assert default_assets_dir() is None
    for name in REQUIRED_ASSET_SUBDIRS:
        (tmp_path / "shared" / "libero-assets" / name).mkdir(parents=True)
    assert default_assets_dir() == str((tmp_path / "shared" / "libero-assets").resolve())
    monkeypatch.setenv(ASSETS_ENV_VAR, "/somewhere/else")
    assert default_assets_dir() is None  # the env reads the variable itself


def test_noise_correlation_and_train_workers_reach_their_stages(tmp_path, monkeypatch):
    """--demo-noise-correlation reaches the recorder, --train-workers lerobot-train's --num_workers."""
    import lerobot_dsvla.tools.record as record
    from lerobot_dsvla.tools.quickstart import QuickstartConfig, train_arguments

    class RecorderCalledError(Exception):
        pass

    seen: dict = {}

    def fake_record(*args, **kwargs):
        seen.update(kwargs)
        raise RecorderCalledError

    monkeypatch.setattr(record, "record_dataset", fake_record)
    argv = ["--output-dir", str(tmp_path / "qs"), "--demo-noise", "0.2", "--demo-noise-correlation", "0.9"]
    with pytest.raises(RecorderCalledError):
        main(argv)
    assert seen["action_noise"] == 0.2 and seen["action_noise_correlation"] == 0.9
    config = QuickstartConfig(output_dir=tmp_path, train_workers=1)
    arguments = train_arguments(config, tmp_path / "backbone", tmp_path / "data", tmp_path / "train")
    assert "--num_workers=1" in arguments and "--num_workers=0" not in arguments
    default = train_arguments(QuickstartConfig(output_dir=tmp_path), tmp_path, tmp_path, tmp_path / "t")
    assert "--num_workers=0" in default
