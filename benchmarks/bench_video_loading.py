"""Per-sample loading time of a video-encoded LIBERO-format dataset: DS-VLA's 16-step state history
against a single-frame load.

A LeRobotDataset v3 is synthesized with the public LIBERO datasets' features (two MP4 cameras, 8-d
state, 7-d actions; ``LeRobotDataset.create(..., use_videos=True)``), then read three ways, each
loading an 8-action chunk:

- ``single-frame``: one frame of every observation key (what a policy without history loads);
- ``dsvla``: the policy's per-key delta indices (``DSVLAConfig.delta_indices_for``): 16 states, one
  frame per camera;
- ``lerobot-default``: LeRobot's own rule, the 16-step history on every observation key, cameras
  included (what the plugin's per-key hook avoids).

The same random sample indices are read by the three in rotation; the result is the median time
per sample and the ratios to ``single-frame`` (goal for ``dsvla``: at most 1.5x).

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_video_loading.py --json
    ```
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import machine_line, print_result

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

TASK = "put the black bowl on the plate"


def write_libero_video_dataset(
    root: Path,
    n_episodes: int = 3,
    length: int = 60,
    image_size: int = 128,
    repo_id: str = "local/libero_video",
    use_videos: bool = True,
) -> Path:
    """A video-encoded LeRobotDataset v3 with the public LIBERO datasets' features.

    Camera frames are smooth moving gradients (so the encoder sees video-like content), the state and
    actions smooth random walks. ``use_videos=False`` stores the frames as PNG images in the parquet
    files instead, as ``lerobot-dsvla-record`` does by default.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_dsvla.tools.record import FPS, dataset_features

    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(image_size, use_videos=use_videos),
        root=root,
        robot_type="panda",
        use_videos=use_videos,
    )
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:image_size, 0:image_size]
    for _ in range(n_episodes):
        state = rng.normal(size=8).astype(np.float32)
        for t in range(length):
            action = np.clip(rng.normal(scale=0.3, size=7), -1, 1).astype(np.float32)
            action[6] = 1.0 if t % 20 < 10 else -1.0
            state = (state + 0.05 * np.concatenate([action, [action[6]]])).astype(np.float32)
            frames = []
            for cam in range(2):
                phase = (xx + yy * (cam + 1) + 3 * t) % 256
                frames.append(np.stack([phase, (phase + 85) % 256, (phase + 170) % 256], -1).astype(np.uint8))
            dataset.add_frame(
                {
                    "observation.images.image": frames[0],
                    "observation.images.image2": frames[1],
                    "observation.state": state,
                    "action": action,
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def delta_timestamps(mode: str, fps: int, keys: list[str]) -> dict[str, list[float]]:
    """Delta timestamps of the three loading modes (see the module docstring)."""
    from lerobot_dsvla import DSVLAConfig

    config = DSVLAConfig()
    history = [i / fps for i in config.observation_delta_indices]
    chunk = [i / fps for i in config.action_delta_indices]
    out: dict[str, list[float]] = {"action": chunk}
    for key in keys:
        if not key.startswith("observation."):
            continue
        if mode == "single-frame":
            out[key] = [0.0]
        elif mode == "dsvla":
            indices = config.delta_indices_for(key)
            if indices is not None:
                out[key] = [i / fps for i in indices]
        else:
            out[key] = history
    return out


def bench(root: Path, samples: int, seed: int) -> dict[str, Any]:
    """Median seconds per sample of each mode, read in rotation over the same indices."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    probe = LeRobotDataset("local/libero_video", root=root)
    keys = list(probe.meta.features)
    datasets = {
        mode: LeRobotDataset(
            "local/libero_video", root=root, delta_timestamps=delta_timestamps(mode, probe.fps, keys)
        )
        for mode in ("single-frame", "dsvla", "lerobot-default")
    }
    indices = random.Random(seed).sample(range(len(probe)), min(samples, len(probe)))
    shapes = {
        mode: {k: tuple(v.shape) for k, v in ds[indices[0]].items() if hasattr(v, "shape") and v.ndim >= 1}
        for mode, ds in datasets.items()
    }
    for ds in datasets.values():  # open the video files and warm the caches, untimed
        for i in indices[:3]:
            ds[i]
    times: dict[str, list[float]] = {mode: [] for mode in datasets}
    for i in indices:
        for mode, ds in datasets.items():
            t0 = time.perf_counter()
            ds[i]
            times[mode].append(time.perf_counter() - t0)
    medians = {mode: statistics.median(v) * 1e3 for mode, v in times.items()}
    ref = medians["single-frame"]
    return {
        "video_backend": datasets["dsvla"].video_backend
        if hasattr(datasets["dsvla"], "video_backend")
        else None,
        "samples": len(indices),
        "ms_per_sample": medians,
        "ratio_to_single_frame": {mode: m / ref for mode, m in medians.items()},
        "shapes": {mode: {k: list(s) for k, s in v.items()} for mode, v in shapes.items()},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--length", type=int, default=60, help="frames per episode")
    parser.add_argument("--image-size", type=int, default=128, help="camera side (the public data: 256)")
    parser.add_argument("--samples", type=int, default=60, help="timed samples per mode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, help="reuse or write the dataset here (default: a temp folder)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    with tempfile.TemporaryDirectory(prefix="dsvla-video-") as tmp:
        root = args.root or Path(tmp) / "libero_video"
        quiet = contextlib.redirect_stdout(io.StringIO()) if args.json else contextlib.nullcontext()
        with quiet:
            t0 = time.perf_counter()
            if not (root / "meta" / "info.json").is_file():
                write_libero_video_dataset(root, args.episodes, args.length, args.image_size)
            written_s = time.perf_counter() - t0
            result = bench(root, args.samples, args.seed)
    result = {
        "machine": machine_line(),
        "dataset": f"{args.episodes} episodes x {args.length} frames, two {args.image_size}x{args.image_size} "
        "MP4 cameras, LIBERO features",
        "write_s": round(written_s, 1),
        **result,
    }
    print_result(result, args.json)


if __name__ == "__main__":
    main()
