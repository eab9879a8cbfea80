"""Per-sample loading time of an image-stored LIBERO-format dataset with DS-VLA's delta windows:
LeRobot's own row query against the plugin's one-column reads.

A LeRobotDataset v3 is synthesized with the features ``lerobot-dsvla-record`` writes by default (two
PNG cameras in the parquet files, 8-d state, 7-d actions), then read with DS-VLA's per-key delta
timestamps (16 states, an 8-action chunk, one frame per camera) through three versions of the
reader's ``_query_hf_dataset``:

- ``lerobot``: LeRobot 0.6's own, which decodes every column of the queried rows (both cameras of
  all 16 + 8 rows) to return the state and action columns;
- ``view per query``: a one-column ``select_columns`` view made for every query (the plugin's
  previous hook);
- ``cached views``: the plugin's hook now, one view per reader and key (``lerobot_dsvla.data``).

The same random sample indices are read by the three in rotation, and every item is checked to be
identical to LeRobot's. The table gives the median time per sample and the ratio to ``lerobot``.

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_image_loading.py
    ```
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_common import machine_line, run_and_report
from bench_video_loading import delta_timestamps, write_libero_video_dataset

REPO_ID = "local/libero_images"


def view_per_query(reader: Any, query_indices: dict[str, list[int]]) -> dict:
    """The plugin's previous query: a fresh one-column view for every key of every query."""
    from lerobot_dsvla.data import query_columns

    return query_columns(reader, query_indices, view=lambda r, key: r.hf_dataset.select_columns([key]))


def same_items(a: dict, b: dict) -> bool:
    """Whether two dataset items hold the same keys and equal values."""
    import torch

    if a.keys() != b.keys():
        return False
    return all(torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k] for k in a)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    import lerobot_dsvla  # noqa: F401 - installs the hooks
    from lerobot_dsvla.data import _ORIGINAL_ATTR

    with tempfile.TemporaryDirectory(prefix="dsvla-images-") as tmp:
        root = args.root or Path(tmp) / "libero_images"
        if not (root / "meta" / "info.json").is_file():
            write_libero_video_dataset(
                root, args.episodes, args.length, args.image_size, repo_id=REPO_ID, use_videos=False
            )
        meta = LeRobotDatasetMetadata(REPO_ID, root=root)  # fps and features, without loading the data
        delta = delta_timestamps("dsvla", meta.fps, list(meta.features))
        dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)
        hook = DatasetReader._query_hf_dataset
        queries = {
            "lerobot": getattr(hook, _ORIGINAL_ATTR),
            "view per query": view_per_query,
            "cached views": hook,
        }
        indices = random.Random(args.seed).sample(range(len(dataset)), min(args.samples, len(dataset)))
        times: dict[str, list[float]] = {name: [] for name in queries}
        identical = True
        try:
            for query in queries.values():  # warm each version's caches, untimed
                DatasetReader._query_hf_dataset = query
                for i in indices[:3]:
                    dataset[i]
            for i in indices:
                items = {}
                for name, query in queries.items():
                    DatasetReader._query_hf_dataset = query
                    start = time.perf_counter()
                    items[name] = dataset[i]
                    times[name].append(time.perf_counter() - start)
                identical &= all(same_items(items["lerobot"], item) for item in items.values())
        finally:
            DatasetReader._query_hf_dataset = hook
        n_frames = len(dataset)

    medians = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    print(machine_line())
    print(
        f"{args.episodes} episodes x {args.length} frames ({n_frames}), two {args.image_size} px PNG cameras; "
        f"DS-VLA's delta windows; {len(indices)} samples per version, in rotation"
    )
    print("| reader query | ms per sample | speed-up over lerobot |")
    print("|---|---:|---:|")
    for name, ms in medians.items():
        print(f"| {name} | {ms:.2f} | {medians['lerobot'] / ms:.1f}x |")
    print(f"every item identical to LeRobot's: {identical}")
    return {"ms_per_sample": medians, "identical": identical, "frames": n_frames, "samples": len(indices)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--length", type=int, default=140, help="frames per episode (the quickstart's ~145)")
    parser.add_argument("--image-size", type=int, default=64, help="camera side (the quickstart's 64)")
    parser.add_argument("--samples", type=int, default=100, help="timed samples per version")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, help="reuse or write the dataset here (default: a temp folder)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    run_and_report(run, args, args.json)


if __name__ == "__main__":
    main()
