"""hf-libero without prompts or Hub: config file, assets resolution, offline failure."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_dsvla.envs import libero_setup
from lerobot_dsvla.envs.libero_setup import (
    ASSETS_ENV_VAR,
    REQUIRED_ASSET_SUBDIRS,
    ensure_libero_config,
    prepare_libero,
    resolve_assets_dir,
)


def _fake_assets(root: Path, subdirs: tuple[str, ...] = REQUIRED_ASSET_SUBDIRS) -> Path:
    for name in subdirs:
        (root / name).mkdir(parents=True)
    return root


def test_config_written_without_prompt_matches_hf_libero_defaults(tmp_path: Path) -> None:
    config_dir = tmp_path / "libero-config"
    code = (
        "import yaml\n"
        "from lerobot_dsvla.envs.libero_setup import ensure_libero_config\n"
        "path = ensure_libero_config()\n"
        "import libero.libero as L\n"
        "written = yaml.safe_load(open(path))\n"
        "assert written == L.get_default_path_dict(), (written, L.get_default_path_dict())\n"
        "print('CONFIG', path)\n"
    )
    env = {**os.environ, "LIBERO_CONFIG_PATH": str(config_dir)}
    result = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert f"CONFIG {config_dir / 'config.yaml'}" in result.stdout
    # hf-libero found the file: it did not create its own.
    assert "Initializing the default config file" not in result.stdout
    assert (config_dir / "config.yaml").is_file()


def test_ensure_config_is_idempotent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "cfg"))
    first = ensure_libero_config()
    content = first.read_text()
    assert ensure_libero_config() == first
    assert first.read_text() == content
    assert set(libero_setup.default_libero_path_dict()) == {
        "benchmark_root",
        "bddl_files",
        "init_states",
        "datasets",
        "assets",
    }


def test_assets_folder_missing_subfolders_raises(tmp_path: Path) -> None:
    folder = _fake_assets(tmp_path / "assets", ("scenes", "articulated_objects"))
    with pytest.raises(FileNotFoundError) as excinfo:
        resolve_assets_dir(folder)
    message = str(excinfo.value)
    assert str(folder.resolve()) in message
    for missing in ("stable_scanned_objects", "turbosquid_objects", "stable_hope_objects"):
        assert missing in message
    assert "--env.assets_dir" in message and ASSETS_ENV_VAR in message


def test_assets_folder_absent_raises(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_assets_dir(tmp_path / "nowhere")


def test_valid_assets_folder_accepted_explicit_over_env(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    explicit = _fake_assets(tmp_path / "a")
    from_env = _fake_assets(tmp_path / "b")
    monkeypatch.setenv(ASSETS_ENV_VAR, str(from_env))
    assert resolve_assets_dir(explicit) == explicit.resolve()
    assert resolve_assets_dir() == from_env.resolve()


def test_env_var_folder_checked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ASSETS_ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=ASSETS_ENV_VAR):
        resolve_assets_dir()


def test_offline_without_assets_fails_fast(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if Path(libero_setup.default_libero_path_dict()["assets"]).is_dir():
        pytest.skip("this hf-libero install ships its own assets")
    monkeypatch.delenv(ASSETS_ENV_VAR, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.cache/libero/assets
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError) as excinfo:
        resolve_assets_dir()
    message = str(excinfo.value)
    assert str(tmp_path / ".cache" / "libero" / "assets") in message
    assert "HF_HUB_OFFLINE" in message and ASSETS_ENV_VAR in message


def test_online_without_assets_defers_to_hf_libero(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ASSETS_ENV_VAR, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    assert resolve_assets_dir() is None


def test_prepare_libero_points_hf_libero_at_folder(libero_assets: Path) -> None:
    prepare_libero(libero_assets)
    prepare_libero(libero_assets)  # idempotent
    import libero.libero as hf_libero

    assert hf_libero._assets_path_cache == str(libero_assets.resolve())
    assert hf_libero.get_assets_path() == str(libero_assets.resolve())
