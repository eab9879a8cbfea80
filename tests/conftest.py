"""Test-session setup: offline, CPU rendering, and LIBERO pointed at local assets and a temp config.

The environment variables are set at import time of this conftest, i.e. before any test module
imports hf-libero (which reads ``LIBERO_CONFIG_PATH`` on import and would otherwise prompt or write
to the user's ``~/.libero``).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

# repo/tests/conftest.py -> parents[2] is the folder holding the repo and its sibling `shared/`.
_DEFAULT_ASSETS = Path(__file__).resolve().parents[2] / "shared" / "libero-assets"

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("LEROBOT_DSVLA_LIBERO_ASSETS", str(_DEFAULT_ASSETS))
# A per-session config folder, so tests never read or write the user's ~/.libero.
_LIBERO_CONFIG_DIR = tempfile.mkdtemp(prefix="dsvla-libero-config-")
os.environ["LIBERO_CONFIG_PATH"] = _LIBERO_CONFIG_DIR

LIBERO_ASSETS = Path(os.environ["LEROBOT_DSVLA_LIBERO_ASSETS"])


def pytest_unconfigure(config: pytest.Config) -> None:
    shutil.rmtree(_LIBERO_CONFIG_DIR, ignore_errors=True)


@pytest.fixture(scope="session")
def libero_assets() -> Path:
    """The local LIBERO assets folder; skips the test when it is absent."""
    required = ("articulated_objects", "stable_scanned_objects", "turbosquid_objects", "stable_hope_objects")
    if not all((LIBERO_ASSETS / name).is_dir() for name in required):
        pytest.skip(
            f"LIBERO assets not found at {LIBERO_ASSETS} (set LEROBOT_DSVLA_LIBERO_ASSETS to a folder "
            f"holding {', '.join(required)})"
        )
    return LIBERO_ASSETS


@pytest.fixture(scope="session")
def backbone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random Qwen2.5-VL checkpoint with a locally built tokenizer, written once per session.

    Tests only read it (a test that needs another architecture writes its own).
    """
    from lerobot_dsvla.tools.tiny_backbone import write_tiny_backbone

    return write_tiny_backbone(tmp_path_factory.mktemp("tiny_vlm"))
