"""Make hf-libero usable without terminal prompts or a Hugging Face Hub download.

hf-libero (the ``libero`` package LeRobot installs) has two habits that break unattended and
offline runs:

- importing ``libero.libero`` asks on stdin for a dataset folder when its config file
  (``$LIBERO_CONFIG_PATH/config.yaml``, default ``~/.libero/config.yaml``) is missing;
- its scene and object files are resolved through ``libero.libero.get_assets_path()``, which
  downloads ``lerobot/libero-assets`` from the Hub into ``~/.cache/libero/assets`` on first use
  unless the module global ``_assets_path_cache`` already names an existing folder.

:func:`prepare_libero` writes the config first (with hf-libero's own defaults) and points the
asset cache at a local folder when one is given (``--env.assets_dir`` or the
``LEROBOT_DSVLA_LIBERO_ASSETS`` environment variable). Call it in every process that builds
LIBERO envs: asynchronous vector envs build theirs in worker processes.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import tempfile
from pathlib import Path

ASSETS_ENV_VAR = "LEROBOT_DSVLA_LIBERO_ASSETS"
"""Environment variable naming a local LIBERO assets folder (used when no explicit folder is given)."""

REQUIRED_ASSET_SUBDIRS: tuple[str, ...] = (
    "articulated_objects",
    "stable_scanned_objects",
    "turbosquid_objects",
    "stable_hope_objects",
    "scenes",
)
"""Subfolders a LIBERO assets folder must hold (hf-libero checks the first four; scenes are loaded too)."""

HF_LIBERO_ASSETS_CACHE = Path("~/.cache/libero/assets")
"""Where hf-libero downloads its assets from the Hub (``download_assets_from_huggingface``)."""

_prepared_assets: Path | None = None  # folder this process last installed, so repeated calls are cheap


def _libero_config_dir() -> Path:
    """The folder hf-libero reads its config from (same rule as ``libero.libero``)."""
    return Path(os.environ.get("LIBERO_CONFIG_PATH", os.path.expanduser("~/.libero")))


def _libero_benchmark_root() -> Path:
    """Locate the installed ``libero/libero`` package folder without importing it.

    Importing ``libero.libero`` runs the prompting code, so only the import machinery's file lookup
    is used: ``find_spec`` of the parent ``libero`` package executes nothing of ``libero.libero``.
    """
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "hf-libero is not installed (no module 'libero'); install it with `pip install 'lerobot[libero]'`."
        )
    for location in spec.submodule_search_locations:
        candidate = Path(location) / "libero"
        if (candidate / "__init__.py").is_file():
            return Path(os.path.abspath(candidate))
    raise ModuleNotFoundError(
        f"hf-libero's 'libero.libero' package was not found under {list(spec.submodule_search_locations)}."
    )


def default_libero_path_dict() -> dict[str, str]:
    """hf-libero's default path dict, as ``libero.libero.get_default_path_dict()`` returns it.

    Returns:
        The keys ``benchmark_root``, ``bddl_files``, ``init_states``, ``datasets`` and ``assets``, built
        with the same ``os.path.join`` expressions hf-libero uses, so the file it would write and the
        one written here are identical.
    """
    root = str(_libero_benchmark_root())
    return {
        "benchmark_root": root,
        "bddl_files": os.path.join(root, "./bddl_files"),
        "init_states": os.path.join(root, "./init_files"),
        "datasets": os.path.join(root, "../datasets"),
        "assets": os.path.join(root, "./assets"),
    }


def ensure_libero_config() -> Path:
    """Write hf-libero's default config file if it is missing, so importing it never prompts.

    The file is published atomically (write to a temporary file, then hard-link), as hf-libero does,
    so concurrent worker processes never read a half-written config nor overwrite one another.

    Returns:
        The path of the config file (``$LIBERO_CONFIG_PATH/config.yaml``).
    """
    import yaml

    config_dir = _libero_config_dir()
    config_file = config_dir / "config.yaml"
    if config_file.exists():
        return config_file
    config_dir.mkdir(parents=True, exist_ok=True)
    target = Path(os.path.realpath(config_file))
    with tempfile.TemporaryDirectory(dir=target.parent) as tmpdir:
        tmp_file = Path(tmpdir) / "config.yaml"
        tmp_file.write_text(yaml.dump(default_libero_path_dict()))
        with contextlib.suppress(FileExistsError):  # another process won the race; same content
            os.link(tmp_file, target)
    return config_file


def _missing_subdirs(folder: Path) -> list[str]:
    return [name for name in REQUIRED_ASSET_SUBDIRS if not (folder / name).is_dir()]


def _how_to_provide() -> str:
    return (
        f"Provide a LIBERO assets folder with `--env.assets_dir=/path/to/assets` or by setting "
        f"{ASSETS_ENV_VAR}=/path/to/assets (for example a checkout of the LIBERO repository's "
        f"`libero/libero/assets`, or this project's `shared/libero-assets`); it must hold "
        f"{', '.join(REQUIRED_ASSET_SUBDIRS)}."
    )


def _hub_offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def resolve_assets_dir(assets_dir: str | Path | None = None) -> Path | None:
    """Find the LIBERO assets folder to use.

    Precedence: the explicit ``assets_dir``, then the ``LEROBOT_DSVLA_LIBERO_ASSETS`` environment
    variable, then ``None``, which leaves hf-libero to its own default (its packaged assets, else
    ``~/.cache/libero/assets``, downloaded from the Hub on first use).

    Args:
        assets_dir: A folder holding the LIBERO assets, or ``None``.

    Returns:
        The resolved folder, or ``None`` for hf-libero's default.

    Raises:
        FileNotFoundError: The given folder does not exist or lacks required subfolders; or nothing
            was given, no local copy exists and the Hub is offline (``HF_HUB_OFFLINE=1``), where
            hf-libero's download would fail late and obscurely.
    """
    source = "assets_dir"
    if assets_dir is None or str(assets_dir) == "":
        env_value = os.environ.get(ASSETS_ENV_VAR, "").strip()
        if env_value:
            assets_dir, source = env_value, f"${ASSETS_ENV_VAR}"
    if assets_dir is not None and str(assets_dir) != "":
        folder = Path(assets_dir).expanduser().resolve()
        if not folder.is_dir():
            raise FileNotFoundError(
                f"LIBERO assets folder {folder} (from {source}) does not exist. {_how_to_provide()}"
            )
        missing = _missing_subdirs(folder)
        if missing:
            raise FileNotFoundError(
                f"LIBERO assets folder {folder} (from {source}) is missing the subfolders "
                f"{', '.join(missing)}. {_how_to_provide()}"
            )
        return folder

    # Nothing given: hf-libero's default. Fail fast only when it could not possibly work.
    cache = HF_LIBERO_ASSETS_CACHE.expanduser()
    packaged = Path(default_libero_path_dict()["assets"])
    has_local = any(not _missing_subdirs(candidate) for candidate in (packaged, cache) if candidate.is_dir())
    if not has_local and _hub_offline():
        raise FileNotFoundError(
            f"No LIBERO assets found: none given, none at {cache} (hf-libero's download cache), and the "
            f"Hugging Face Hub is offline (HF_HUB_OFFLINE=1), so hf-libero cannot download them. "
            f"{_how_to_provide()}"
        )
    return None


def prepare_libero(assets_dir: str | Path | None = None) -> None:
    """Make ``libero.libero`` importable without prompts and point it at a local assets folder.

    Idempotent and cheap on repeated calls. Call it before building LIBERO envs in each process.

    Args:
        assets_dir: A LIBERO assets folder; ``None`` uses ``LEROBOT_DSVLA_LIBERO_ASSETS`` or, if that
            is unset, hf-libero's default.

    Raises:
        FileNotFoundError: See :func:`resolve_assets_dir`.
    """
    global _prepared_assets
    ensure_libero_config()
    folder = resolve_assets_dir(assets_dir)
    if folder is None:
        return
    import libero.libero as hf_libero

    # get_assets_path() returns this global when it names an existing folder, skipping the Hub.
    if _prepared_assets != folder or hf_libero._assets_path_cache != str(folder):
        hf_libero._assets_path_cache = str(folder)
        _prepared_assets = folder
