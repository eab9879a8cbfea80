"""LeRobot's dataset loading with the plugin: DS-VLA decodes fewer frames, other policies get LeRobot's own
items, and a missing FFmpeg costs one line, not a traceback wall."""

from __future__ import annotations

import logging
import re
import sys

import numpy as np
import pytest
import torch
from lerobot.datasets import factory
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import lerobot_dsvla  # noqa: F401 - installs the hooks
from lerobot_dsvla.data import _ORIGINAL_ATTR, reads_per_key_history, torchcodec_notice
from tests.helpers import tiny_config, write_libero_like_dataset


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return write_libero_like_dataset(tmp_path_factory.mktemp("ds") / "libero_like", n_episodes=2, length=20)


def test_hooks_are_installed_once():
    assert hasattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)
    assert getattr(DatasetReader._query_hf_dataset, _ORIGINAL_ATTR, None) is not None
    lerobot_dsvla.data.install_per_key_delta_timestamps()
    lerobot_dsvla.data.install_column_queries()
    lerobot_dsvla.data.install_video_backend_notice()
    notices = logging.getLogger("lerobot.utils.import_utils").filters
    assert sum(isinstance(f, lerobot_dsvla.data.TorchcodecFallbackFilter) for f in notices) == 1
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


def test_column_views_are_made_once_per_reader_and_rebuilt_for_a_new_dataset(dataset_root, monkeypatch):
    import datasets

    fps = 20
    delta = {"observation.state": [i / fps for i in range(-15, 1)], "action": [i / fps for i in range(8)]}
    dataset = LeRobotDataset("local/libero_like", root=dataset_root, delta_timestamps=delta)
    made: list[list[str]] = []
    select_columns = datasets.Dataset.select_columns

    def counting(self, column_names, *args, **kwargs):
        made.append(list(column_names))
        return select_columns(self, column_names, *args, **kwargs)

    monkeypatch.setattr(datasets.Dataset, "select_columns", counting)
    first = dataset[5]
    assert sorted(map(tuple, made)) == [("action",), ("observation.state",)]
    for index in (6, 19, 30):
        dataset[index]
    assert len(made) == 2  # the views of the first query serve every later one
    # A reloaded dataset (LeRobot reloads hf_dataset after recording) gets views of its own.
    reader = dataset.reader
    reader.hf_dataset = reader._load_hf_dataset()
    again = dataset[5]
    assert len(made) == 4
    for key, value in first.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(again[key], value), key


def test_column_queries_only_for_readers_with_per_key_history(dataset_root, tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    meta = LeRobotDataset("local/libero_like", root=dataset_root).meta
    config = tiny_config(tmp_path)
    lerobots_own = getattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)

    def reader(delta):
        return LeRobotDataset("local/libero_like", root=dataset_root, delta_timestamps=delta).reader

    assert reads_per_key_history(reader(factory.resolve_delta_timestamps(config, meta)))
    # LeRobot's layouts: one list for every observation key (DS-VLA without the plugin), or none (ACT).
    assert not reads_per_key_history(reader(lerobots_own(config, meta)))
    assert not reads_per_key_history(reader(factory.resolve_delta_timestamps(ACTConfig(), meta)))
    assert not reads_per_key_history(reader(None))


def _items(dataset_root, config) -> tuple[dict, list[dict]]:
    meta = LeRobotDataset("local/libero_like", root=dataset_root).meta
    delta = factory.resolve_delta_timestamps(config, meta)
    dataset = LeRobotDataset("local/libero_like", root=dataset_root, delta_timestamps=delta)
    return delta, [dataset[i] for i in (0, 7, 19, 20, 39)]


@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_other_policies_items_are_identical_without_the_plugins_hooks(dataset_root, policy, monkeypatch):
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    config = ACTConfig() if policy == "act" else DiffusionConfig()
    delta, items = _items(dataset_root, config)
    # LeRobot as it is without the plugin: both hooks replaced by LeRobot's own functions.
    monkeypatch.setattr(
        factory, "resolve_delta_timestamps", getattr(factory.resolve_delta_timestamps, _ORIGINAL_ATTR)
    )
    monkeypatch.setattr(
        DatasetReader, "_query_hf_dataset", getattr(DatasetReader._query_hf_dataset, _ORIGINAL_ATTR)
    )
    reference_delta, references = _items(dataset_root, config)
    assert delta == reference_delta
    for reference, item in zip(references, items, strict=True):
        assert item.keys() == reference.keys()
        for key, value in reference.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(item[key], value), key
            else:
                assert item[key] == value, key
    if policy == "diffusion":  # its two-frame history goes through the reader's query on every key
        assert items[1]["observation.state"].shape == (2, 8)
        assert items[1]["observation.images.image"].shape == (2, 3, 64, 64)
    else:
        assert items[1]["action"].shape == (100, 7)


def test_torchcodec_notice_names_the_missing_libraries_and_the_fix():
    text = (
        "FFmpeg version 7:\nTraceback (most recent call last):\n  File ...\n"
        "OSError: libavutil.so.59: cannot open shared object file: No such file or directory\n"
        "FFmpeg version 6:\nOSError: libavutil.so.58: cannot open shared object file: No such file\n"
    )
    notice = torchcodec_notice(text)
    assert "\n" not in notice
    assert "libavutil.so.59, libavutil.so.58 not found" in notice
    assert "PyAV" in notice and "apt-get install libavutil57 libavcodec59" in notice
    assert "cannot be loaded: undefined symbol: foo." in torchcodec_notice("\nundefined symbol: foo\nmore")


def _without_ffmpeg(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make torchcodec fail as it does without FFmpeg: the dynamic loader cannot open libavutil."""
    avutil = {8: 60, 7: 59, 6: 58, 5: 57, 4: 56}  # FFmpeg major -> libavutil soname
    load_library = torch.ops.load_library

    def load(path: str) -> None:
        match = re.search(r"libtorchcodec_\w+?(\d)\.so", str(path))
        if match:
            raise OSError(
                f"libavutil.so.{avutil[int(match[1])]}: cannot open shared object file: No such file"
            )
        load_library(path)

    monkeypatch.setattr(torch.ops, "load_library", load)
    for name in [name for name in sys.modules if name.split(".")[0] == "torchcodec"]:
        monkeypatch.delitem(sys.modules, name)  # restored after the test


def test_missing_ffmpeg_is_one_line_and_videos_decode_with_pyav(tmp_path, monkeypatch, caplog):
    from lerobot.configs.default import DatasetConfig
    from lerobot.utils.import_utils import get_safe_default_video_backend

    _without_ffmpeg(monkeypatch)
    logger = logging.getLogger("lerobot.utils.import_utils")
    (notice,) = [f for f in logger.filters if isinstance(f, lerobot_dsvla.data.TorchcodecFallbackFilter)]
    monkeypatch.setattr(notice, "reported", False)
    caplog.set_level(logging.WARNING, logger="lerobot.utils.import_utils")

    # LeRobot on its own logs the loader's traceback for every FFmpeg version it tried...
    logger.removeFilter(notice)
    try:
        assert get_safe_default_video_backend() == "pyav"
    finally:
        logger.addFilter(notice)
    assert caplog.text.count("Traceback") >= 5 and len(caplog.text.splitlines()) > 50
    caplog.clear()

    # ...and with the plugin, a video dataset written and read as `record` and `train` do it costs one
    # line, once, for two backend choices (the training config's and the dataset's).
    backend = DatasetConfig(repo_id="local/video").video_backend
    features = {
        "observation.images.image": {
            "dtype": "video",
            "shape": (32, 32, 3),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    dataset = LeRobotDataset.create(
        "local/video", fps=10, features=features, root=tmp_path / "video", use_videos=True
    )
    for t in range(6):
        frame = np.full((32, 32, 3), 40 * t, dtype=np.uint8)
        dataset.add_frame({"observation.images.image": frame, "action": np.zeros(2, np.float32), "task": "t"})
    dataset.save_episode()
    dataset.finalize()
    (line,) = [r.getMessage() for r in caplog.records if "torchcodec" in r.getMessage()]
    assert "Traceback" not in caplog.text and "\n" not in line
    assert "libavutil.so.60" in line and "PyAV" in line and "apt-get install libavutil57" in line

    # LeRobot's PyAV fallback decodes the frame that was written (value 120 at t = 3).
    assert backend == "pyav"
    image = LeRobotDataset("local/video", root=tmp_path / "video", video_backend=backend)[3]
    image = image["observation.images.image"]
    assert image.shape == (3, 32, 32)
    assert abs(float(image.float().mean()) - 120 / 255) < 0.02
