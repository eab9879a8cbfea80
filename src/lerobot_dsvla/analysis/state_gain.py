"""``lerobot-dsvla-state-gain``: how strongly a policy's actions respond to its proprioceptive state.

A cloned policy that reproduces its demonstrations' mean path but ignores where the arm actually is
cannot correct its own drift: in closed loop its small biases add up, and whether an episode lands
within the grasp tolerance becomes a matter of which training seed happened to have the smaller
bias. This tool measures the feedback a policy has learned, on dataset frames:

- **policy gain**: the change of the predicted action when chosen state dims (the end-effector
  position, by default) are shifted by ``delta`` in every row of the state history, by central
  finite differences, for the chunk's first action (what re-planning every step executes) and for
  the mean over the executed part of the chunk (``n_action_steps``);
- **demonstrations' slope**: the least-squares slope of the demonstrations' own action labels on
  the same state dims over the same frames, with its R^2, for reference. For a proportional
  controller (the scripted expert) it is the controller's gain near the selected frames.

Both in raw action units per ``delta`` of the state (with LIBERO's metres and the default
``delta=0.01``: per centimetre). ``--near X,Y,Z --radius R`` restricts the frames to a region, e.g.
around the grasp, where the feedback decides success. Works for any LeRobot policy with an
``observation.state`` input and a ``predict_action_chunk`` method; a stochastic policy is called with
the same seed for every shifted copy.

A DS-VLA checkpoint trained on end-effector targets (``--policy.action_space=eef_target``) and a
dataset of targets (``lerobot-dsvla-record --action-space eef_target``) are both read in LIBERO's
delta commands, the actions the controller executes: the policy's post-processor computes
``delta = (target - eef) / metres_per_unit``, so its gain is ``(target gain - delta) /
metres_per_unit`` in the translation dims, and the labels are converted frame by frame.

Usage::

    lerobot-dsvla-state-gain --policy CHECKPOINT --dataset-root DATA [--episodes 0,1,2] \\
        [--near -0.118,-0.243,0.06 --radius 0.04] [--frames 256] [--output gain.md]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lerobot_dsvla.envs.eef_target import eef_target_to_delta
from lerobot_dsvla.envs.perturbation import METRES_PER_ACTION_UNIT
from lerobot_dsvla.policies.dsvla.configuration_dsvla import EEF_TARGET_NAMES

OBS_STATE = "observation.state"
ACTION = "action"
DEFAULT_DIMS = (0, 1, 2)  # LIBERO: end-effector x, y, z (state) and translation x, y, z (action)


class StateGainError(ValueError):
    """Bad input to the state-gain analysis (the message says what to change)."""


@dataclass(frozen=True)
class StateGain:
    """Feedback gains of a policy next to its demonstrations' slopes.

    All matrices are ``[len(state_dims), len(action_dims)]``: entry ``[i, j]`` is the change of
    action dim ``action_dims[j]`` (raw units) per ``+delta`` of state dim ``state_dims[i]``.

    Attributes:
        state_dims: State dims shifted.
        action_dims: Action dims read.
        state_names: Their names (the dataset's, or ``state[i]``).
        action_names: Likewise for the actions.
        delta: The state shift the gains are expressed per.
        n_frames: Frames averaged over.
        demonstrations: Least-squares slope of the labels on the state dims, times ``delta``.
        demonstrations_r2: R^2 of that linear fit, per action dim.
        first_action: The policy's gain for the chunk's first action.
        executed: The policy's gain averaged over the executed steps of the chunk.
        executed_steps: How many chunk steps ``executed`` averages (the policy's ``n_action_steps``).
    """

    state_dims: tuple[int, ...]
    action_dims: tuple[int, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    delta: float
    n_frames: int
    demonstrations: np.ndarray
    demonstrations_r2: np.ndarray
    first_action: np.ndarray
    executed: np.ndarray
    executed_steps: int

    def to_markdown(self) -> str:
        """A table with one row per (state dim, action dim) pair, and how to read it."""
        lines = [
            f"Action change (raw units) per +{self.delta:g} of each state dim, over {self.n_frames} frames. "
            f"'executed' averages the chunk's first {self.executed_steps} steps.",
            "",
            "| state | action | demonstrations (R^2) | policy, first action | policy, executed | executed / demonstrations |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for i, state in enumerate(self.state_names):
            for j, action in enumerate(self.action_names):
                demo = self.demonstrations[i, j]
                ratio = self.executed[i, j] / demo if abs(demo) > 1e-12 else float("nan")
                lines.append(
                    f"| {state} | {action} | {demo:+.3f} ({self.demonstrations_r2[j]:.2f}) | "
                    f"{self.first_action[i, j]:+.3f} | {self.executed[i, j]:+.3f} | {ratio:.2f} |"
                )
        return "\n".join(lines) + "\n"


def select_frames(
    states: np.ndarray,
    near: Sequence[float] | None = None,
    radius: float | None = None,
    max_frames: int | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Indices of the frames to analyse, sorted.

    Args:
        states: Raw states ``[N, S]``.
        near: A point in the first ``len(near)`` state dims; only frames within ``radius`` of it
            (Euclidean) are kept. None keeps every frame.
        radius: Required with ``near``.
        max_frames: Keep at most this many, drawn at random without replacement.
        seed: Seed of that draw.

    Raises:
        StateGainError: If ``near`` has more dims than the state, ``radius`` is missing or not
            positive, or no frame lies within ``radius`` (the message gives the nearest distance).
    """
    index = np.arange(len(states))
    if near is not None:
        if len(near) > states.shape[1]:
            raise StateGainError(
                f"--near has {len(near)} coordinates but the state has {states.shape[1]} dims."
            )
        if radius is None or radius <= 0:
            raise StateGainError("--near needs a positive --radius (in the state's units).")
        distance = np.linalg.norm(states[:, : len(near)] - np.asarray(near, dtype=float), axis=1)
        index = index[distance <= radius]
        if len(index) == 0:
            raise StateGainError(
                f"No frame lies within {radius:g} of {list(near)}; the nearest is {distance.min():.4g} away. "
                "Widen --radius or move --near."
            )
    if max_frames is not None and len(index) > max_frames:
        index = np.sort(np.random.default_rng(seed).choice(index, size=max_frames, replace=False))
    return index


def demonstration_slopes(
    states: np.ndarray, actions: np.ndarray, state_dims: Sequence[int], action_dims: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slopes of the action labels on the state dims (with an intercept).

    Args:
        states: Raw states ``[N, S]`` of the selected frames.
        actions: Their raw action labels ``[N, A]``.
        state_dims: Regressors.
        action_dims: Regressands.

    Returns:
        ``slopes [len(state_dims), len(action_dims)]`` (action units per state unit) and the fit's
        R^2 per action dim (nan for a constant action).
    """
    design = np.column_stack([states[:, list(state_dims)], np.ones(len(states))])
    target = actions[:, list(action_dims)]
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = target - design @ coef
    variance = target.var(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(variance > 0, 1.0 - residual.var(axis=0) / variance, np.nan)
    return coef[:-1], r2


def action_scale(norm_mode: str, stats: Mapping[str, Any], action_dim: int) -> np.ndarray:
    """Raw action units per normalised unit, for LeRobot's (affine) normalisation modes.

    Args:
        norm_mode: The action's ``NormalizationMode`` value (``"MIN_MAX"``, ``"MEAN_STD"``,
            ``"QUANTILES"``, ``"QUANTILE10"`` or ``"IDENTITY"``).
        stats: The action's statistics, as the policy's normaliser holds them.
        action_dim: Size of the action (for ``IDENTITY``).

    Raises:
        StateGainError: For another mode.
    """

    def get(name: str) -> np.ndarray:
        return np.asarray(torch.as_tensor(stats[name]).double().cpu())

    if norm_mode == "MIN_MAX":
        return (get("max") - get("min")) / 2.0
    if norm_mode == "MEAN_STD":
        return get("std")
    if norm_mode == "QUANTILES":
        return (get("q99") - get("q01")) / 2.0
    if norm_mode == "QUANTILE10":
        return (get("q90") - get("q10")) / 2.0
    if norm_mode == "IDENTITY":
        return np.ones(action_dim)
    raise StateGainError(f"Action normalisation {norm_mode!r} is not affine; the gain needs one that is.")


def policy_gains(
    predict: Callable[[dict[str, Any]], Tensor],
    batches: Iterable[dict[str, Any]],
    state_dims: Sequence[int],
    action_dims: Sequence[int],
    delta: float,
    scale: np.ndarray,
    executed_steps: int,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Central finite-difference gains of ``predict`` with respect to raw state dims.

    Args:
        predict: Raw batch -> normalised action chunk ``[B, T, A]`` (preprocessing included).
        batches: Raw batches, each with ``observation.state`` ``[B, S]`` or ``[B, H, S]``.
        state_dims: State dims to shift (every history row alike).
        action_dims: Action dims to read.
        delta: Shift, in raw state units.
        scale: Raw action units per normalised unit, per action dim (:func:`action_scale`).
        executed_steps: Chunk steps averaged for the "executed" gain.
        seed: Torch seed set before every call, so that a stochastic policy draws the same noise
            for the shifted copies.

    Returns:
        ``(first_action, executed)``, each ``[len(state_dims), len(action_dims)]`` in raw action
        units per ``+delta``, averaged over all frames.

    Raises:
        StateGainError: If a batch has no state or ``delta`` is not positive.
    """
    _check_delta(delta)
    actions = list(action_dims)
    first = np.zeros((len(state_dims), len(actions)))
    executed = np.zeros_like(first)
    frames = 0
    for batch in batches:
        if OBS_STATE not in batch:
            raise StateGainError(f"The batches have no {OBS_STATE!r}; the gain needs a state input.")
        size = batch[OBS_STATE].shape[0]
        for i, dim in enumerate(state_dims):
            chunks = []
            for sign in (1.0, -1.0):
                shifted = dict(batch)
                state = batch[OBS_STATE].clone()
                state[..., dim] += sign * delta
                shifted[OBS_STATE] = state
                torch.manual_seed(seed)
                chunks.append(predict(shifted).double().cpu())
            difference = (chunks[0] - chunks[1]) / 2.0  # per +delta
            steps = min(executed_steps, difference.shape[1])
            first[i] += difference[:, 0, actions].sum(dim=0).numpy()
            executed[i] += difference[:, :steps, actions].mean(dim=1).sum(dim=0).numpy()
        frames += size
    if frames == 0:
        raise StateGainError("No frames to analyse.")
    unit = np.asarray(scale, dtype=float)[actions]
    return first / frames * unit, executed / frames * unit


def _dim_names(features: Mapping[str, Any], key: str, dims: Sequence[int], prefix: str) -> tuple[str, ...]:
    names = (features.get(key) or {}).get("names")
    if isinstance(names, Mapping):  # LeRobot sometimes nests them, e.g. {"motors": [...]}
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) > max(dims):
        return tuple(str(names[d]) for d in dims)
    return tuple(f"{prefix}[{d}]" for d in dims)


def _check_delta(delta: float) -> None:
    if delta <= 0:
        raise StateGainError(f"--delta must be positive, got {delta}.")


def _check_dims(dims: Sequence[int], size: int, what: str) -> None:
    bad = [d for d in dims if not 0 <= d < size]
    if bad:
        raise StateGainError(f"--{what}-dims {bad} out of range: the {what} has {size} dims (0..{size - 1}).")


def target_gains_to_delta_gains(
    gains: np.ndarray,
    state_dims: Sequence[int],
    action_dims: Sequence[int],
    delta: float,
    metres_per_unit: float,
) -> np.ndarray:
    """Gains of predicted targets -> gains of the deltas a target post-processor executes.

    ``delta_cmd = (target - eef) / metres_per_unit``: shifting end-effector dim ``i`` (state dims 0-2)
    by ``delta`` shifts the subtracted ``eef`` of action dim ``i`` by the same amount.
    """
    out = np.array(gains, dtype=float)
    for col, action_dim in enumerate(action_dims):
        if action_dim >= 3:
            continue
        for row, state_dim in enumerate(state_dims):
            out[row, col] = (gains[row, col] - (delta if state_dim == action_dim else 0.0)) / metres_per_unit
    return out


def _normaliser_step(preprocessor: Any) -> Any:
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    for step in getattr(preprocessor, "steps", []):
        if isinstance(step, NormalizerProcessorStep):
            return step
    raise StateGainError("The policy's preprocessor has no normaliser step; cannot convert its actions.")


def measure_state_gain(
    policy_path: Path,
    dataset_root: Path,
    repo_id: str = "local/dataset",
    episodes: Sequence[int] | None = None,
    near: Sequence[float] | None = None,
    radius: float | None = None,
    max_frames: int = 256,
    delta: float = 0.01,
    state_dims: Sequence[int] = DEFAULT_DIMS,
    action_dims: Sequence[int] = DEFAULT_DIMS,
    batch_size: int = 32,
    seed: int = 0,
) -> StateGain:
    """Load a LeRobot checkpoint and a local dataset, and measure the gains on its frames.

    Args:
        policy_path: A ``pretrained_model`` folder (``lerobot-train``'s checkpoint layout).
        dataset_root: The LeRobotDataset's local root.
        repo_id: Its repo id (any name for a local dataset).
        episodes: Episodes to draw frames from (None: all).
        near, radius, max_frames, seed: Frame selection (:func:`select_frames`).
        delta: State shift, in raw state units.
        state_dims, action_dims: Dims to shift and to read.
        batch_size: Frames per forward pass.

    Raises:
        StateGainError: For bad dims or ``delta``, an empty selection or a policy without a state
            input; all but the last found before the policy's weights are loaded.
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_dsvla  # noqa: F401  (registers DS-VLA and the dataset hooks)

    _check_delta(delta)
    config = PreTrainedConfig.from_pretrained(policy_path)
    if OBS_STATE not in config.input_features:
        raise StateGainError(f"The policy at {policy_path} takes no {OBS_STATE!r}; there is no state gain.")
    executed_steps = getattr(config, "n_action_steps", 1)

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    dataset = LeRobotDataset(
        repo_id,
        root=dataset_root,
        episodes=list(episodes) if episodes is not None else None,
        delta_timestamps=resolve_delta_timestamps(config, meta),
    )
    raw = dataset.hf_dataset.select_columns([OBS_STATE, ACTION])
    states = np.stack([np.asarray(s, dtype=float) for s in raw[OBS_STATE]])
    labels = np.stack([np.asarray(a, dtype=float) for a in raw[ACTION]])
    _check_dims(state_dims, states.shape[1], "state")
    _check_dims(action_dims, labels.shape[1], "action")
    frames = select_frames(states, near, radius, max_frames, seed)
    action_names = _dim_names(meta.features, ACTION, action_dims, "action")
    if _dim_names(meta.features, ACTION, (0, 1, 2), "action") == EEF_TARGET_NAMES:
        labels = eef_target_to_delta(labels, states[:, :3], METRES_PER_ACTION_UNIT, max_delta=None)
        action_names = tuple(name.removeprefix("target_") for name in action_names)
    slopes, r2 = demonstration_slopes(states[frames], labels[frames], state_dims, action_dims)

    # The data checks above come first, so a bad selection fails before a large policy loads.
    policy = get_policy_class(config.type).from_pretrained(policy_path, config=config)
    policy.eval()
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(policy_path))
    normaliser = _normaliser_step(preprocessor)
    mode = normaliser.norm_map.get("ACTION")
    action_dim = config.output_features[ACTION].shape[0]
    scale = action_scale(getattr(mode, "value", str(mode)), normaliser.stats.get(ACTION, {}), action_dim)

    def batches() -> Iterable[dict[str, Any]]:
        for start in range(0, len(frames), batch_size):
            items = [dataset[int(i)] for i in frames[start : start + batch_size]]
            yield torch.utils.data.default_collate(items)

    def predict(batch: dict[str, Any]) -> Tensor:
        with torch.no_grad():
            return policy.predict_action_chunk(preprocessor(batch))

    first, executed = policy_gains(
        predict, batches(), state_dims, action_dims, delta, scale, executed_steps, seed
    )
    if getattr(config, "action_space", "delta") == "eef_target":
        metres = config.eef_target_metres_per_unit
        first, executed = (
            target_gains_to_delta_gains(g, state_dims, action_dims, delta, metres) for g in (first, executed)
        )
    return StateGain(
        state_dims=tuple(state_dims),
        action_dims=tuple(action_dims),
        state_names=_dim_names(meta.features, OBS_STATE, state_dims, "state"),
        action_names=action_names,
        delta=delta,
        n_frames=len(frames),
        demonstrations=slopes * delta,
        demonstrations_r2=r2,
        first_action=first,
        executed=executed,
        executed_steps=executed_steps,
    )


def _comma_separated(cast: Callable[[str], Any], kind: str) -> Callable[[str], list[Any]]:
    """An argparse type for a comma-separated list of ``kind`` (blanks dropped)."""

    def parse(text: str) -> list[Any]:
        try:
            return [cast(x) for x in text.split(",") if x.strip()]
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind}, got {text!r}") from e

    return parse


_floats = _comma_separated(float, "numbers")
_ints = _comma_separated(int, "integers")


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``lerobot-dsvla-state-gain``)."""
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-state-gain",
        description="How much a policy's actions change per shift of its state (the feedback it learned), "
        "next to its demonstrations' own least-squares slope on the same frames.",
    )
    parser.add_argument("--policy", required=True, type=Path, help="checkpoint (pretrained_model folder)")
    parser.add_argument("--dataset-root", required=True, type=Path, help="local LeRobotDataset root")
    parser.add_argument(
        "--repo-id", default="local/dataset", help="the dataset's repo id (any for local data)"
    )
    parser.add_argument("--episodes", type=_ints, help="episodes to use, e.g. 0,1,2 (default: all)")
    parser.add_argument(
        "--near",
        type=_floats,
        help="keep frames near this point of the first state dims (write --near=-0.1,... if it starts with -)",
    )
    parser.add_argument("--radius", type=float, help="distance from --near, in state units")
    parser.add_argument("--frames", type=int, default=256, help="at most this many frames (default 256)")
    parser.add_argument("--delta", type=float, default=0.01, help="state shift, state units (default 0.01)")
    parser.add_argument("--state-dims", type=_ints, default=list(DEFAULT_DIMS), help="default 0,1,2")
    parser.add_argument("--action-dims", type=_ints, default=list(DEFAULT_DIMS), help="default 0,1,2")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the frame draw and of the policy's calls"
    )
    parser.add_argument("--output", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.exit(2, f"lerobot-dsvla-state-gain: error: --frames must be at least 1, got {args.frames}.\n")
    if not (args.policy / "config.json").is_file():
        parser.exit(2, f"lerobot-dsvla-state-gain: error: {args.policy} has no config.json; pass a "
                    "checkpoint's pretrained_model folder.\n")  # fmt: skip
    if not (args.dataset_root / "meta" / "info.json").is_file():
        parser.exit(2, f"lerobot-dsvla-state-gain: error: {args.dataset_root} is not a LeRobotDataset "
                    "root (no meta/info.json).\n")  # fmt: skip
    try:
        gain = measure_state_gain(
            args.policy, args.dataset_root, args.repo_id, args.episodes, args.near, args.radius,
            args.frames, args.delta, args.state_dims, args.action_dims, seed=args.seed,
        )  # fmt: skip
    except StateGainError as e:
        parser.exit(2, f"lerobot-dsvla-state-gain: error: {e}\n")
    table = gain.to_markdown()
    sys.stdout.write(table)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
