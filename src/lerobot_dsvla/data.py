"""Per-key history lengths for LeRobot's dataset loader.

LeRobot gives one ``observation_delta_indices`` list to every ``observation.*`` key, so a 16-step
state history would also decode 16 frames of every camera per sample (measured on a local LIBERO
dataset: 106 ms per sample against 47 ms with the history on the state alone). A config that
defines ``delta_indices_for(key)`` gets its frames per key instead; every other config is resolved
by LeRobot's own function, untouched.

The reader itself also decodes whole rows to return one column; :func:`install_column_queries`
makes it read the queried column only (same result, several times faster for image datasets).

Both hooks are installed when :mod:`lerobot_dsvla` is imported (which LeRobot's plugin discovery
does). Without them the policy still trains correctly, only slower: the model keeps the last image
frame when it receives a history of them.
"""

from __future__ import annotations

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


def _query_hf_dataset_by_column(self: Any, query_indices: dict[str, list[int]]) -> dict:
    """LeRobot's ``DatasetReader._query_hf_dataset`` reading only the queried column.

    The stock version indexes ``hf_dataset[key][rows]``, which decodes every column of those rows,
    images included, to return one of them: for a 16-step state history on an image dataset that
    is 48 PNG decodes per sample for nothing (measured here: 22.7 ms against 3.0 ms per query with
    ``select_columns``). Same rows, same tensors; video keys are skipped as before.
    """
    import torch

    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        rows = (
            q_idx
            if self._absolute_to_relative_idx is None
            else [self._absolute_to_relative_idx[i] for i in q_idx]
        )
        result[key] = torch.stack(self.hf_dataset.select_columns([key])[rows][key])
    return result


def install_column_queries() -> None:
    """Make LeRobot's dataset reader decode only the columns it returns (idempotent)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    if getattr(DatasetReader._query_hf_dataset, _ORIGINAL_ATTR, None) is None:
        original = DatasetReader._query_hf_dataset
        _query_hf_dataset_by_column.__dict__[_ORIGINAL_ATTR] = original
        DatasetReader._query_hf_dataset = _query_hf_dataset_by_column
