"""The dataset-loading hooks give LeRobot's own results, only with fewer frames decoded."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets import factory
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import lerobot_dsvla  # noqa: F401 - installs the hooks
from lerobot_dsvla.data import _ORIGINAL_ATTR
from tests.helpers import tiny_config, write_libero_like_dataset


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return write_libero_like_dataset(tmp_path_factory.mktemp("ds") / "libero_like", n_episodes=2, length=20)


def test_hooks_are_installed_once():
    assert hasattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)
    assert getattr(DatasetReader._query_hf_dataset, _ORIGINAL_ATTR, None) is not None
    lerobot_dsvla.data.install_per_key_delta_timestamps()
    lerobot_dsvla.data.install_column_queries()
    assert not hasattr(getattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR), _ORIGINAL_ATTR)


def test_dsvla_loads_history_for_state_only(dataset_root, tmp_path):
    meta = LeRobotDataset("local/libero_like", root=dataset_root).meta
    config = tiny_config(tmp_path)
    delta = factory.resolve_delta_timestamps(config, meta)
    assert delta["observation.state"] == [i / meta.fps for i in range(-15, 1)]
    assert delta["action"] == [i / meta.fps for i in range(8)]
    assert delta["observation.images.image"] == [0.0]
    assert delta["observation.images.image2"] == [0.0]
    # LeRobot's own resolution would give every camera the 16-step history.
    original = getattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)(config, meta)
    assert len(original["observation.images.image"]) == 16


def test_other_policies_resolve_as_lerobot_does(dataset_root):
    from lerobot.policies.act.configuration_act import ACTConfig

    meta = LeRobotDataset("local/libero_like", root=dataset_root).meta
    config = ACTConfig(chunk_size=5, n_action_steps=5)
    original = getattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)
    assert factory.resolve_delta_timestamps(config, meta) == original(config, meta)


def test_column_queries_return_lerobot_results(dataset_root):
    fps = 20
    delta = {"observation.state": [i / fps for i in range(-15, 1)], "action": [i / fps for i in range(8)]}
    dataset = LeRobotDataset("local/libero_like", root=dataset_root, delta_timestamps=delta)
    patched = DatasetReader._query_hf_dataset
    original = getattr(patched, _ORIGINAL_ATTR)
    for index in (0, 5, 19, 20, 39):
        fast = dataset[index]
        DatasetReader._query_hf_dataset = original
        try:
            reference = dataset[index]
        finally:
            DatasetReader._query_hf_dataset = patched
        assert fast.keys() == reference.keys()
        for key, value in reference.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(fast[key], value), (index, key)
            else:
                assert fast[key] == value
        assert fast["observation.state"].shape == (16, 8)
        assert fast["observation.images.image"].shape == (3, 64, 64)
    # Episode start: the history is padded with the first state and flagged.
    first = dataset[0]
    assert torch.equal(first["observation.state"][0], first["observation.state"][-1])
    assert first["observation.state_is_pad"][:-1].all()
