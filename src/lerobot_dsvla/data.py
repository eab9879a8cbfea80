"""Hooks into LeRobot's dataset loading: per-key history lengths, and a quiet video-decoder fallback.

LeRobot gives one ``observation_delta_indices`` list to every ``observation.*`` key, so a 16-step
state history would also decode 16 frames of every camera per sample (measured on a local LIBERO
dataset: 106 ms per sample against 47 ms with the history on the state alone). A config that
defines ``delta_indices_for(key)`` gets its frames per key instead; every other config is resolved
by LeRobot's own function, untouched.

The reader also decodes whole rows to return one column; :func:`install_column_queries` makes a
reader with per-key delta indices read the queried column only (same result, several times faster
for image datasets). Readers with LeRobot's own layout (ACT, diffusion, any config without
``delta_indices_for``) keep LeRobot's own query.

When torchcodec cannot load FFmpeg's libraries, LeRobot falls back to PyAV after logging the
loader's tracebacks (about 100 lines); :func:`install_video_backend_notice` turns them into one
line that says what is missing and how to install it.

All hooks are installed when :mod:`lerobot_dsvla` is imported (which LeRobot's plugin discovery
does). Without them the policy still trains correctly, only slower: the model keeps the last image
frame when it receives a history of them.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from typing import Any

_ORIGINAL_ATTR = "_lerobot_dsvla_original"


def resolve_delta_timestamps_per_key(original: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap LeRobot's ``resolve_delta_timestamps`` with per-key resolution for opting-in configs."""

    def resolve(cfg: Any, ds_meta: Any) -> dict[str, list[float]] | None:
        per_key = getattr(cfg, "delta_indices_for", None)
        if per_key is None:
            return original(cfg, ds_meta)
        delta_timestamps = {}
        for key in ds_meta.features:
            indices = per_key(key)
            if indices is not None:
                delta_timestamps[key] = [i / ds_meta.fps for i in indices]
        return delta_timestamps or None

    setattr(resolve, _ORIGINAL_ATTR, original)
    resolve.__doc__ = original.__doc__
    return resolve


def install_per_key_delta_timestamps() -> None:
    """Install the per-key resolver into LeRobot's dataset factory (idempotent)."""
    from lerobot.datasets import factory

    if not hasattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR):
        factory.resolve_delta_timestamps = resolve_delta_timestamps_per_key(factory.resolve_delta_timestamps)


def reads_per_key_history(reader: Any) -> bool:
    """Whether a LeRobot ``DatasetReader`` was given per-key delta indices.

    LeRobot's own resolution gives every ``observation.*`` key the same delta indices (or none), so
    a reader whose observation keys load different frames was built from per-key delta timestamps:
    DS-VLA's (history on the state, one camera frame), or a user's own.
    """
    delta_indices = reader.delta_indices or {}
    per_observation_key = {
        tuple(delta_indices[key]) if key in delta_indices else None
        for key in reader._meta.features
        if key.startswith("observation.")
    }
    return len(per_observation_key) > 1


_COLUMN_VIEWS_ATTR = "_lerobot_dsvla_column_views"


def column_view(reader: Any, key: str) -> Any:
    """A one-column view of ``reader.hf_dataset``, made once per reader and key.

    ``select_columns`` is a schema projection (no data is copied), but building one fingerprints
    and deep-copies the dataset's metadata: about 3 ms, paid four times per sample when it was
    made per query, more than the query itself. The views are rebuilt when the reader's dataset
    or its transform changes (LeRobot reloads ``hf_dataset`` after recording new episodes). A
    view keeps the dataset's transform (``hf_transform_to_torch`` works column by column), so its
    rows are those of a full-row query, restricted to the key.
    """
    dataset = reader.hf_dataset
    transform = dataset.format["format_kwargs"].get("transform")
    cached = reader.__dict__.get(_COLUMN_VIEWS_ATTR)
    if cached is None or cached[0] is not dataset or cached[1] is not transform:
        cached = (dataset, transform, {})
        reader.__dict__[_COLUMN_VIEWS_ATTR] = cached
    views = cached[2]
    if key not in views:
        views[key] = dataset.select_columns([key])
    return views[key]


def query_columns(
    reader: Any, query_indices: dict[str, list[int]], view: Callable[[Any, str], Any] = column_view
) -> dict:
    """The rows ``query_indices`` names, per non-video key, each read through ``view(reader, key)``.

    Args:
        reader: A LeRobot ``DatasetReader``.
        query_indices: Absolute row indices per key (LeRobot's ``_get_query_indices``).
        view: The dataset that serves a key's rows; :func:`column_view` by default.

    Returns:
        ``{key: stacked tensor}``, as LeRobot's ``_query_hf_dataset`` returns it.
    """
    import torch

    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in reader._meta.video_keys:
            continue
        rows = (
            q_idx
            if reader._absolute_to_relative_idx is None
            else [reader._absolute_to_relative_idx[i] for i in q_idx]
        )
        result[key] = torch.stack(view(reader, key)[rows][key])
    return result


def _query_hf_dataset_by_column(self: Any, query_indices: dict[str, list[int]]) -> dict:
    """LeRobot's ``DatasetReader._query_hf_dataset``, reading only the queried column.

    The stock version indexes ``hf_dataset[key][rows]``, which decodes every column of those rows,
    images included, to return one of them: for a 16-step state history on an image dataset that
    is 48 PNG decodes per sample for nothing. Here each key is read through a one-column view of
    the dataset (:func:`column_view`), kept for the reader's life, so only that column is decoded.
    Same rows, same tensors; video keys are skipped as before. Readers without per-key delta
    indices (:func:`reads_per_key_history`) run LeRobot's own query.
    """
    if not reads_per_key_history(self):
        return getattr(_query_hf_dataset_by_column, _ORIGINAL_ATTR)(self, query_indices)
    return query_columns(self, query_indices)


def install_column_queries() -> None:
    """Make LeRobot's dataset reader decode only the columns it returns (idempotent)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    if getattr(DatasetReader._query_hf_dataset, _ORIGINAL_ATTR, None) is None:
        original = DatasetReader._query_hf_dataset
        _query_hf_dataset_by_column.__dict__[_ORIGINAL_ATTR] = original
        DatasetReader._query_hf_dataset = _query_hf_dataset_by_column


# ---- torchcodec without FFmpeg ------------------------------------------------------------------

FFMPEG_INSTALL_HINT = (
    "to use torchcodec, install FFmpeg's shared libraries (versions 4 to 8), e.g. on Debian 12: "
    "apt-get install libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 "
    "libswresample4"
)
"""How to make torchcodec load (Debian's FFmpeg 5.1 packages)."""

_LEROBOT_FALLBACK_MARK = "'torchcodec' is installed but cannot be loaded"
_VIDEO_BACKEND_LOGGER = "lerobot.utils.import_utils"  # where LeRobot logs its decoder fallback


def torchcodec_notice(error_text: str) -> str:
    """One line saying why torchcodec failed to load and how to fix it, from its error text."""
    missing = list(
        dict.fromkeys(re.findall(r"(lib[\w.+-]+\.so[\w.]*): cannot open shared object", error_text))
    )
    if missing:
        cause = f"FFmpeg's libraries are missing ({', '.join(missing)} not found)"
    else:
        lines = [line.strip() for line in error_text.splitlines() if line.strip()]
        cause = lines[0] if lines else "unknown error"
    return (
        f"torchcodec cannot be loaded: {cause}. LeRobot decodes videos with PyAV instead (slower); "
        f"{FFMPEG_INSTALL_HINT}."
    )


class TorchcodecFallbackFilter(logging.Filter):
    """Shortens LeRobot's torchcodec-fallback warning to :func:`torchcodec_notice`, once per process.

    LeRobot logs ``f"{error}\\n'torchcodec' is installed but cannot be loaded ..."`` each time it
    picks a video backend, where ``error`` holds the tracebacks of every FFmpeg version torchcodec
    tried. The full text stays available at DEBUG level on this module's logger.
    """

    def __init__(self) -> None:
        super().__init__()
        self.reported = False

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if _LEROBOT_FALLBACK_MARK not in message:
            return True
        logging.getLogger(__name__).debug("torchcodec failed to load:\n%s", message)
        if self.reported:
            return False
        self.reported = True
        record.msg, record.args = torchcodec_notice(message.split(_LEROBOT_FALLBACK_MARK)[0]), None
        return True


def install_video_backend_notice() -> None:
    """Filter LeRobot's decoder-fallback warning down to one line (idempotent)."""
    logger = logging.getLogger(_VIDEO_BACKEND_LOGGER)
    if not any(isinstance(f, TorchcodecFallbackFilter) for f in logger.filters):
        logger.addFilter(TorchcodecFallbackFilter())
