"""``lerobot-dsvla-record``: record scripted-expert LIBERO episodes into a LeRobotDataset (v3).

Episodes start from LIBERO's fixed initial states and are driven by
:class:`~lerobot_dsvla.experts.ScriptedExpert`. Observations go through LeRobot's own
evaluation path (``LiberoEnv`` -> ``preprocess_observation`` -> ``LiberoProcessorStep``), so the
recorded pixels (rotated 180 degrees) and the 8-d state are exactly what a policy sees in
``lerobot-eval``. The features match the public LIBERO LeRobot datasets:
``observation.images.image`` / ``observation.images.image2`` (uint8 HWC), ``observation.state``
(8 float32: eef position, axis-angle, two gripper finger joints), ``action`` (7 float32) and the
instruction as ``task``; 20 fps.

Only successful expert episodes are saved; failures are counted and reported. With ``--perturb`` the
executed actions pass through :class:`~lerobot_dsvla.envs.ActionPerturbationWrapper`, while the
*recorded* action stays the expert's own command: the dataset then shows how the expert recovers
from perturbations, never the corrupted actions themselves.

``--action-noise STD`` injects zero-mean Gaussian noise of that std (in action units) into the
executed translation at every step, again recording the expert's clean command (noise injection in
the manner of DART, Laskey et al. 2017). A policy cloned from clean demonstrations only ever sees
the expert's smooth path and has no example of returning to it once its own small errors push it
off; noisy executions give it those examples at no labelling cost.

``--policy CKPT`` lets a trained policy drive instead, while the expert still labels every state
(DAgger-style relabelling; ``--expert-share P`` executes the expert's command on a fraction P of
the steps). Those episodes are saved whether or not they succeed; merge them with the original
demonstrations (LeRobot's ``lerobot-edit-dataset --operation.type merge``) and train again.

Example:
    lerobot-dsvla-record --suite libero_object --task-ids 0 --episodes-per-task 5 \\
        --output-dir data/libero_object_expert --image-size 128
    lerobot-dsvla-record --suite libero_object --task-ids 0 --episodes-per-task 10 --image-size 64 \\
        --policy outputs/train/run/checkpoints/last/pretrained_model --output-dir data/relabelled
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_dsvla.envs.eef_target import (
    ACTION_SPACES,
    EEF_TARGET_ACTION_NAMES,
    TARGET_DIMS,
    check_action_space,
    delta_to_eef_target,
)
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS
from lerobot_dsvla.experts.missed_approach import MAX_MISS_DISTANCE
from lerobot_dsvla.experts.pick_place import MAX_RELEASE_RADIUS, ExpertParams

logger = logging.getLogger(__name__)

DEFAULT_REPO_ID = "local/dsvla_libero_expert"
FPS = 20  # LIBERO's control frequency, LeRobot's LiberoEnv config fps
STATE_NAMES = ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper_left", "gripper_right"]
ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
IMAGE_KEYS = ("observation.images.image", "observation.images.image2")
MISS_STREAM = 3  # keys the per-episode miss draws apart from the expert-share draws of the same episode
DATASET_MARKER = Path("meta") / "info.json"  # every LeRobotDataset has it; --overwrite replaces only these


@dataclass
class RecordSummary:
    """What :func:`record_dataset` did.

    Attributes:
        n_saved: Episodes written to the dataset.
        n_failed: Episodes that did not succeed (saved only with ``keep_failed``).
        root: Dataset root folder.
        repo_id: Dataset repo id.
        wall_time_s: Total wall time, seconds.
        episode_lengths: Frames of each saved episode.
        failures: ``(task_id, init_state)`` of each failed episode.
        kept_failed: Whether failed episodes were saved too.
        n_missed: Saved episodes whose first approach was a deliberate miss (``miss_share``).
    """

    n_saved: int
    n_failed: int
    root: Path
    repo_id: str
    wall_time_s: float
    episode_lengths: list[int] = field(default_factory=list)
    failures: list[tuple[int, int]] = field(default_factory=list)
    kept_failed: bool = False
    n_missed: int = 0


def dataset_features(
    image_size: int, use_videos: bool = False, action_space: str = "delta"
) -> dict[str, dict[str, Any]]:
    """LeRobot feature spec of the recorded dataset (same keys as the public LIBERO datasets).

    ``action_space="eef_target"`` names action dims 0-2 ``target_x/y/z`` (see
    :mod:`lerobot_dsvla.envs.eef_target`); the shapes are the same.
    """
    action_names = EEF_TARGET_ACTION_NAMES if action_space == "eef_target" else ACTION_NAMES
    image = {
        "dtype": "video" if use_videos else "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channel"],
    }
    return {
        IMAGE_KEYS[0]: dict(image),
        IMAGE_KEYS[1]: dict(image),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (7,), "names": list(action_names)},
    }


def _batch(tree: Any) -> Any:
    """Add a leading batch axis to every array, as a one-env ``SyncVectorEnv`` would."""
    if isinstance(tree, dict):
        return {k: _batch(v) for k, v in tree.items()}
    if isinstance(tree, np.ndarray):
        return tree[None]
    return tree


class _PolicyView:
    """Turns a ``LiberoEnv`` observation into the policy's pixels and state, via LeRobot's pipeline."""

    def __init__(self, env_cfg: Any) -> None:
        self._preprocessor, _ = env_cfg.get_env_processors()

    def process(self, obs: dict[str, Any], task: str) -> dict[str, Any]:
        """The one-env batch ``lerobot-eval`` hands the policy's preprocessor."""
        from lerobot.envs.utils import preprocess_observation

        processed = preprocess_observation(_batch(obs))
        processed["task"] = [task]
        return self._preprocessor(processed)

    @staticmethod
    def frame(processed: dict[str, Any]) -> dict[str, np.ndarray]:
        """A dataset frame (uint8 HWC images, float32 state) from a processed batch."""
        import torch

        frame: dict[str, np.ndarray] = {}
        for key in IMAGE_KEYS:
            # Policy images are uint8/255 floats: *255 and rounding recovers the exact bytes.
            img = processed[key][0].permute(1, 2, 0).mul(255.0).round().clamp(0, 255).to(torch.uint8)
            frame[key] = img.numpy()
        frame["observation.state"] = processed["observation.state"][0].numpy().astype(np.float32)
        return frame


def _check_output_dir(root: Path, overwrite: bool) -> None:
    """Refuse an output folder that may not be replaced; deletes nothing.

    Raises:
        FileExistsError: ``root`` is a file, or a non-empty folder and ``overwrite`` is false, or
            a non-empty folder that is not a LeRobot dataset (no ``meta/info.json``).
    """
    if not root.exists():
        return
    if not root.is_dir():
        raise FileExistsError(f"Output dir {root} exists and is a file; choose another --output-dir.")
    if not any(root.iterdir()):
        return
    if not overwrite:
        raise FileExistsError(
            f"Output dir {root} exists and is not empty; pass --overwrite (overwrite=True) to replace it."
        )
    if not (root / DATASET_MARKER).is_file():
        raise FileExistsError(
            f"Output dir {root} is not a LeRobot dataset (it has no {DATASET_MARKER.as_posix()}), so "
            "--overwrite will not delete it; choose another --output-dir or remove the folder yourself."
        )


def _replace_folder(new: Path, root: Path) -> None:
    """Move the finished dataset ``new`` to ``root``, replacing what is there only now."""
    if root.exists() and not any(root.iterdir()):
        root.rmdir()
    if not root.exists():
        os.replace(new, root)
        return
    old = root.with_name(f".{root.name}.replaced-{os.getpid()}")
    os.replace(root, old)
    os.replace(new, root)
    shutil.rmtree(old)


def check_miss_options(miss_share: float, miss_distance: float) -> None:
    """Raise a ``ValueError`` naming the bad value unless ``miss_share`` is a probability and, with a
    share above 0, ``miss_distance`` is in ``(0, MAX_MISS_DISTANCE]`` metres."""
    if not np.isfinite(miss_share) or not 0 <= miss_share <= 1:
        raise ValueError(f"miss_share must be a probability in [0, 1], got {miss_share!r}.")
    if miss_share > 0 and not 0 < miss_distance <= MAX_MISS_DISTANCE:
        raise ValueError(
            f"miss_distance must be in (0, {MAX_MISS_DISTANCE}] metres past the grasp point, got "
            f"{miss_distance!r}."
        )


def record_dataset(
    suite: str,
    task_ids: Sequence[int],
    output_dir: str | Path,
    *,
    episodes_per_task: int = 1,
    start_init_state: int = 0,
    first_episode: int = 0,
    image_size: int = 128,
    repo_id: str = DEFAULT_REPO_ID,
    perturb: str = "none",
    action_noise: float = 0.0,
    action_noise_correlation: float = 0.0,
    max_steps: int | None = None,
    assets_dir: str | Path | None = None,
    seed: int = 0,
    use_videos: bool = False,
    overwrite: bool = False,
    hard_reset: bool = True,
    progress: bool = True,
    policy_path: str | Path | None = None,
    expert_share: float = 0.0,
    policy_overrides: dict[str, Any] | None = None,
    keep_failed: bool | None = None,
    action_space: str = "delta",
    expert_params: ExpertParams | None = None,
    miss_share: float = 0.0,
    miss_distance: float = 0.03,
) -> RecordSummary:
    """Record scripted-expert episodes of LIBERO tasks into a local LeRobotDataset.

    Without ``policy_path`` the expert drives and labels. With it, a trained policy drives and the
    expert labels every state the policy visits (one round of DAgger, Ross et al. 2011): the dataset
    then shows the expert's correction from exactly the states where the policy's own errors lead,
    which noise injection only approximates.

    Args:
        suite: LIBERO suite, e.g. ``"libero_object"``.
        task_ids: Task ids of the suite to record.
        output_dir: Dataset root (must not exist or be empty unless ``overwrite``). The episodes are
            recorded into a hidden sibling folder that replaces it at the end, and only if at least
            one episode was saved: a failed or interrupted run leaves an old dataset as it was.
        episodes_per_task: Episodes attempted per task, from consecutive fixed initial states.
        start_init_state: Index of the first initial state (wraps around the task's 50).
        first_episode: Where this recording starts in a longer one that it is a piece of: episode
            ``k`` resets with ``seed + first_episode + k`` (the noise and perturbation generators are
            keyed by ``seed`` and that reset seed), so consecutive pieces, each with the whole's
            ``seed``, its own ``first_episode`` and ``start_init_state`` moved on by as much, draw the
            whole's noise and perturbations (of one task). With ``hard_reset=False`` their frames can
            still differ slightly: a soft reset after a whole episode leaves the next first frame up
            to 0.2 mm off a fresh env's.
        image_size: Height and width of both cameras.
        repo_id: Repo id stored in the dataset metadata.
        perturb: Action-perturbation level applied to executed actions (one of
            ``PERTURBATION_LEVELS``); the recorded action is always the expert's own command.
        action_noise: Std of Gaussian noise added to the executed translation (dims 0-2, action
            units) at every step; the recorded action stays the expert's command. 0 disables it.
        action_noise_correlation: Step-to-step correlation of that noise in ``[0, 1)``: 0 draws it
            afresh every step, 0.9 holds an offset for about 10 steps so the arm drifts as a
            policy's errors would (:class:`~lerobot_dsvla.envs.action_noise.CorrelatedTranslationNoise`).
        max_steps: Policy-step limit per episode; defaults to the suite's horizon (``PAPER_HORIZONS``).
        assets_dir: LIBERO assets folder (see :func:`~lerobot_dsvla.envs.libero_setup.prepare_libero`).
        seed: Base seed; episode ``i`` (counted over the whole run) resets with ``seed + i``.
        use_videos: Encode cameras as MP4 videos instead of PNG images.
        overwrite: Replace an existing LeRobot dataset at ``output_dir`` (a non-empty folder that is
            not a dataset is never deleted).
        hard_reset: LeRobot's ``hard_reset`` (rebuild the sim on every reset; slower, LeRobot's default).
        progress: Show a tqdm bar over episodes.
        policy_path: A LeRobot ``pretrained_model`` folder (any policy type) that drives the episodes
            while the expert labels them; ``None``: the expert drives.
        expert_share: With a policy, the probability that a step executes the expert's command
            instead of the policy's (DAgger's beta; drawn per step, seeded per episode). 0: the
            policy drives every step.
        policy_overrides: Policy config fields replaced at loading (e.g. ``{"n_action_steps": 1}``).
        keep_failed: Also save the episodes that did not succeed. ``None`` (default): saved when a
            policy drives (its failures are where the labels matter most), dropped when the expert does.
        action_space: ``"delta"`` records the expert's commands as LIBERO takes them; ``"eef_target"``
            records dims 0-2 as the end-effector position each command aims at, in metres
            (:func:`~lerobot_dsvla.envs.eef_target.delta_to_eef_target` of the frame's own state), for
            policies trained with ``--policy.action_space=eef_target``. A driving ``policy_path`` acts
            through its own post-processor, so it may use either space.
        expert_params: The scripted expert's gains, tolerances and leads (e.g.
            ``ExpertParams(release_lead=0.02)``: aim 2 cm below the release point and open on passing
            it); ``None``: the defaults.
        miss_share: The probability (drawn per episode, seeded by ``seed`` and the episode) that the
            episode's first approach is a :class:`~lerobot_dsvla.experts.MissedApproach`: it drives
            the open fingers down onto the object's top past its grasp point, then the expert drives
            on. The expert labels every step, so these episodes show its recovery from a policy's
            missed grasp (give ``expert_params`` a ``descent_cone``, which makes it rise from there
            instead of pressing on). 0: none.
        miss_distance: How far past the grasp point a miss aims, at most (metres; each miss draws
            its distance uniformly from half this to this).

    Returns:
        A :class:`RecordSummary`. The dataset exists only when ``n_saved > 0``.

    Raises:
        FileExistsError: ``output_dir`` is non-empty and ``overwrite`` is false, or it is not a
            LeRobot dataset.
        FileNotFoundError: ``policy_path`` is not a policy checkpoint.
        ValueError: Invalid arguments (an unknown suite or task id included), or a task the
            expert cannot solve.

    Every argument is checked before anything is recorded or replaced.
    """
    from lerobot_dsvla.envs.libero_setup import prepare_libero

    if perturb not in PERTURBATION_LEVELS:
        raise ValueError(f"perturb must be one of {', '.join(PERTURBATION_LEVELS)}, got {perturb!r}.")
    if not np.isfinite(action_noise) or action_noise < 0:
        raise ValueError(f"action_noise must be a finite std >= 0 (action units), got {action_noise!r}.")
    if not np.isfinite(action_noise_correlation) or not 0 <= action_noise_correlation < 1:
        raise ValueError(
            f"action_noise_correlation must be in [0, 1) (0: fresh noise every step), got "
            f"{action_noise_correlation!r}."
        )
    check_action_space(action_space)
    expert_params = expert_params or ExpertParams()  # checks its own leads on construction
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}.")
    task_ids = [int(t) for t in task_ids]
    if not task_ids:
        raise ValueError("task_ids must name at least one task.")
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1 policy step, got {max_steps}.")
    if start_init_state < 0:
        raise ValueError(f"start_init_state must be >= 0, got {start_init_state}.")
    if first_episode < 0:
        raise ValueError(f"first_episode must be >= 0, got {first_episode}.")
    if not np.isfinite(expert_share) or not 0 <= expert_share <= 1:
        raise ValueError(f"expert_share must be a probability in [0, 1], got {expert_share!r}.")
    if policy_path is None and (expert_share != 0 or policy_overrides):
        raise ValueError(
            "expert_share and policy_overrides apply only when a policy drives: pass policy_path."
        )
    check_miss_options(miss_share, miss_distance)
    if miss_share > 0 and policy_path is not None:
        raise ValueError("miss_share applies only when the expert drives: leave out policy_path or it.")
    if policy_path is not None:
        from lerobot_dsvla.envs.policy_actor import require_checkpoint

        require_checkpoint(policy_path)  # before anything is loaded, recorded or replaced
    if keep_failed is None:
        keep_failed = policy_path is not None
    root = Path(output_dir).expanduser().resolve()
    _check_output_dir(root, overwrite)
    prepare_libero(assets_dir)

    # Imported late: these import hf-libero, which prepare_libero made prompt- and Hub-free.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.libero import _get_suite, _select_task_ids
    from tqdm.auto import tqdm

    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig
    from lerobot_dsvla.experts import MissedApproach, ScriptedExpert, raw_observation

    t0 = time.perf_counter()
    suite_obj = _get_suite(suite)
    task_ids = _select_task_ids(len(suite_obj.tasks), task_ids)
    # The evaluation env's own config (unperturbed here: the wrappers below perturb), so recorded
    # episodes see exactly the env, horizon and observation processing of lerobot-eval.
    env_cfg = LiberoPerturbedEnvConfig(
        task=suite,
        observation_height=image_size,
        observation_width=image_size,
        episode_length=None if max_steps is None else int(max_steps),
        hard_reset=hard_reset,
    )
    horizon = env_cfg.horizon_for(suite)
    view = _PolicyView(env_cfg)
    actor = None
    if policy_path is not None:
        from lerobot_dsvla.envs.policy_actor import PolicyActor

        actor = PolicyActor(policy_path, env_cfg, overrides=policy_overrides)

    dataset: LeRobotDataset | None = None
    summary = RecordSummary(
        n_saved=0, n_failed=0, root=root, repo_id=repo_id, wall_time_s=0.0, kept_failed=keep_failed
    )
    # Recorded beside the target and moved there at the end, so the target stays as it was until
    # a dataset with at least one episode exists (LeRobotDataset.create makes the folder itself).
    staging = root.with_name(f".{root.name}.recording-{os.getpid()}")
    root.parent.mkdir(parents=True, exist_ok=True)
    if staging.exists():
        shutil.rmtree(staging)
    episode_counter = first_episode
    bar = tqdm(total=len(task_ids) * episodes_per_task, desc="episodes", unit="ep", disable=not progress)
    finished = False
    try:
        for task_id in task_ids:
            (make_base,) = env_cfg.base_env_fns(suite_obj, suite, task_id, n_envs=1)
            base = make_base()
            env = perturb_executed_actions(
                base, perturb, action_noise, horizon, seed, correlation=action_noise_correlation
            )
            instruction = base.task_description
            try:
                for k in range(episodes_per_task):
                    init_state = start_init_state + k
                    base.init_state_id = init_state  # LiberoEnv uses init_states[id % n]
                    obs, _ = env.reset(seed=seed + episode_counter)
                    share_rng = np.random.default_rng([seed, episode_counter])
                    episode_counter += 1
                    expert = ScriptedExpert.from_env(base, expert_params)
                    miss = None
                    if miss_share > 0:
                        miss_rng = np.random.default_rng([seed, episode_counter - 1, MISS_STREAM])
                        if miss_rng.random() < miss_share:
                            distance = miss_rng.uniform(0.5, 1.0) * miss_distance
                            miss = MissedApproach.from_env(base, expert_params, distance)
                    if actor is not None:
                        actor.reset()
                    frames: list[dict[str, Any]] = []
                    success = False
                    for _ in range(horizon):
                        raw = raw_observation(base)
                        action = expert.act(raw).astype(np.float32)
                        processed = view.process(obs, instruction)
                        frame = view.frame(processed)
                        eef = frame["observation.state"][TARGET_DIMS]
                        # The label is always the expert's command, in the dataset's action space.
                        frame["action"] = (
                            delta_to_eef_target(action, eef) if action_space == "eef_target" else action
                        )
                        frames.append(frame)
                        missed_action = miss.act(raw) if miss is not None else None
                        if missed_action is not None:
                            action = missed_action  # executed; the label stays the expert's
                        if actor is not None:
                            # The policy is asked every step, so its action queue advances as in eval.
                            policy_action = actor.act(processed)
                            if share_rng.random() >= expert_share:
                                action = policy_action
                        obs, _, terminated, truncated, info = env.step(action)
                        if info.get("is_success", False):
                            success = True
                            break
                        if terminated or truncated:
                            break
                    if success or keep_failed:
                        if dataset is None:
                            dataset = LeRobotDataset.create(
                                repo_id=repo_id,
                                fps=FPS,
                                features=dataset_features(image_size, use_videos, action_space),
                                root=staging,
                                robot_type="panda",
                                use_videos=use_videos,
                            )
                        for frame in frames:
                            dataset.add_frame({**frame, "task": instruction})
                        dataset.save_episode()
                        summary.n_saved += 1
                        summary.n_missed += miss is not None
                        summary.episode_lengths.append(len(frames))
                    if not success:
                        summary.n_failed += 1
                        summary.failures.append((task_id, init_state % len(base._init_states)))
                        logger.info(
                            "task %d init state %d: %s failed",
                            task_id,
                            init_state,
                            "policy" if actor else "expert",
                        )
                    bar.update(1)
                    bar.set_postfix(saved=summary.n_saved, failed=summary.n_failed)
            finally:
                env.close()
        finished = True
    finally:
        bar.close()
        if dataset is not None:
            dataset.finalize()
        if finished and summary.n_saved > 0:
            _replace_folder(staging, root)
        elif staging.exists():
            shutil.rmtree(staging)
    summary.wall_time_s = time.perf_counter() - t0
    return summary


def merge_datasets_into(target: Path, others: Sequence[Path], repo_id: str) -> None:
    """Append the episodes of the datasets at ``others`` to the one at ``target`` (LeRobot's own merge).

    Episode indices follow the order ``target, *others``. The merged dataset replaces ``target``
    and the folders of ``others`` are removed.

    Args:
        target: Root of the first dataset; it becomes the merged one.
        others: Roots of the datasets appended to it, in order.
        repo_id: Repo id of every dataset (and of the merged one).
    """
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    target = Path(target)
    datasets = [LeRobotDataset(repo_id, root=p) for p in [target, *others]]
    merged_root = target.with_name(target.name + "-merged")
    merge_datasets(datasets, output_repo_id=repo_id, output_dir=merged_root)
    for path in [target, *others]:
        shutil.rmtree(path)
    merged_root.rename(target)


def perturb_executed_actions(
    base: Any, perturb: str, action_noise: float, horizon: int, seed: int, correlation: float = 0.0
) -> Any:
    """Wrap ``base`` so that its executed actions carry the requested perturbations.

    Args:
        base: The env the expert acts in (7-d actions).
        perturb: Perturbation level (one of ``PERTURBATION_LEVELS``), applied outermost.
        action_noise: Std of the per-step Gaussian noise on the executed translation (0: none),
            applied innermost, so a level's overrides are noisy too, as the policy's would be.
        horizon: Episode length in policy steps (the noise lasts all of it).
        seed: Base seed of the noise's generator (combined with each reset's seed).
        correlation: Step-to-step correlation of ``action_noise`` (0: independent draws, as the
            perturbation wrapper makes them; > 0: an AR(1) drift of the same per-step std).

    Returns:
        ``base`` itself when nothing is perturbed, else the wrapped env.
    """
    from lerobot_dsvla.envs.action_noise import CorrelatedTranslationNoise
    from lerobot_dsvla.envs.perturbation import ActionPerturbationWrapper, PerturbationProtocol

    env: Any = base
    if action_noise > 0 and correlation > 0:
        env = CorrelatedTranslationNoise(env, std=action_noise, rho=correlation, seed=seed)
    elif action_noise > 0:
        noise = PerturbationProtocol(start=0, length=horizon, translation_std=action_noise, seed=seed)
        env = ActionPerturbationWrapper(env, noise, horizon=horizon)
    if perturb != "none":
        env = ActionPerturbationWrapper(env, perturb, horizon=horizon)
    return env


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``lerobot-dsvla-record``."""
    parser = argparse.ArgumentParser(
        prog="lerobot-dsvla-record",
        description=(
            "Record scripted-expert LIBERO episodes (fixed initial states) into a local LeRobotDataset "
            "v3 with the public LIBERO datasets' features. Only successful episodes are saved, unless a "
            "trained policy drives (--policy) while the expert labels."
        ),
    )
    parser.add_argument("--suite", required=True, help="LIBERO suite, e.g. libero_object, libero_spatial.")
    parser.add_argument(
        "--task-ids", type=int, nargs="+", required=True, help="Task ids of the suite (space separated)."
    )
    parser.add_argument("--episodes-per-task", type=int, default=1, help="Episodes per task (default 1).")
    parser.add_argument(
        "--start-init-state", type=int, default=0, help="First fixed initial state index (default 0)."
    )
    parser.add_argument("--image-size", type=int, default=128, help="Camera height and width (default 128).")
    parser.add_argument("--output-dir", required=True, help="Dataset root folder.")
    parser.add_argument(
        "--repo-id", default=DEFAULT_REPO_ID, help=f"Dataset repo id (default {DEFAULT_REPO_ID})."
    )
    parser.add_argument(
        "--perturb",
        choices=PERTURBATION_LEVELS,
        default="none",
        help="Perturb the executed actions with a level's protocol; the recorded action is the expert's own "
        "command.",
    )
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help=(
            "Std of Gaussian noise added to the executed translation at every step (action units, "
            "e.g. 0.3); the recorded action is the expert's own command (default 0: none)."
        ),
    )
    parser.add_argument(
        "--action-noise-correlation",
        type=float,
        default=0.0,
        help=(
            "Step-to-step correlation of --action-noise in [0, 1): 0 draws it afresh every step; 0.9 "
            "holds an offset for about 10 steps, so the arm drifts as a policy's errors do (default 0)."
        ),
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="Step limit per episode (default: the suite's horizon)."
    )
    parser.add_argument(
        "--assets-dir",
        default=None,
        help="LIBERO assets folder (default: $LEROBOT_DSVLA_LIBERO_ASSETS, else hf-libero's Hub download).",
    )
    parser.add_argument("--seed", type=int, default=0, help="Base reset seed (default 0).")
    parser.add_argument("--use-videos", action="store_true", help="Store cameras as MP4 videos (slower).")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="Replace the LeRobot dataset at --output-dir, once at least one new episode is saved.",
    )
    parser.add_argument(
        "--soft-reset",
        action="store_true",
        help="Reuse the simulator between episodes (faster; LeRobot's default is a hard reset).",
    )
    parser.add_argument("--no-progress", action="store_true", help="Hide the progress bar.")
    parser.add_argument(
        "--policy",
        default=None,
        metavar="PRETRAINED_MODEL",
        help="A LeRobot pretrained_model folder that drives the episodes while the expert labels every "
        "state it visits (DAgger-style); its episodes are saved whether or not they succeed.",
    )
    parser.add_argument(
        "--expert-share",
        type=float,
        default=0.0,
        help="With --policy: probability that a step executes the expert's command instead (default 0).",
    )
    parser.add_argument(
        "--policy-override",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="With --policy: a policy config field set at loading, e.g. n_action_steps=1 (repeatable).",
    )
    parser.add_argument(
        "--successful-only",
        action="store_true",
        help="With --policy: save only the episodes that succeeded.",
    )
    parser.add_argument(
        "--action-space",
        default="delta",
        choices=list(ACTION_SPACES),
        help=(
            "Action labels: LIBERO's translation deltas (default), or the end-effector position each "
            "command aims at (eef_target; train DS-VLA on it with --policy.action_space=eef_target)."
        ),
    )
    parser.add_argument(
        "--expert-release-lead",
        type=float,
        default=0.0,
        help=(
            "Metres the expert aims below its release point while lowering; it opens once it reaches or "
            "passes the point (default 0: aim at the point)."
        ),
    )
    parser.add_argument(
        "--expert-grasp-lead",
        type=float,
        default=0.0,
        help="The same below the grasp point while descending, closing as it passes (default 0).",
    )
    tol_fine_mm, tol_coarse_mm = 1000 * ExpertParams.tol_fine, 1000 * ExpertParams.tol_coarse
    parser.add_argument(
        "--expert-descent-cone",
        type=float,
        default=0.0,
        help=(
            f"Metres the descent's goal is raised per metre the end effector is more than {tol_fine_mm:.0f} "
            "mm (the expert's tol_fine) off the grasp point's vertical, at most the hover height, so the "
            "fingers line up before they reach the object's top (default 0: descend straight)."
        ),
    )
    parser.add_argument(
        "--expert-place-funnel",
        type=float,
        default=0.0,
        help=(
            "Metres the carry's goal sits above the lowered goal per metre the end effector is more than "
            f"{tol_coarse_mm:.0f} mm (the expert's tol_coarse) off the place point horizontally, at most the "
            "carry height, so the object comes down while it closes in (default 0: move over at carry "
            "height, then lower)."
        ),
    )
    parser.add_argument(
        "--expert-release-radius",
        type=float,
        default=0.0,
        help=(
            "Metres off the place point horizontally within which the expert opens once at or below the "
            f"release height, at most {MAX_RELEASE_RADIUS} (default 0: the expert's tol_coarse, "
            f"{tol_coarse_mm:.0f} mm)."
        ),
    )
    parser.add_argument(
        "--miss-share",
        type=float,
        default=0.0,
        help=(
            "Share of episodes whose first approach misses on purpose: it drives the open fingers down "
            "onto the object's top past the grasp point, then the expert drives on, labelling every step "
            "(its recovery from a policy's missed grasp: give --expert-descent-cone, which lifts it). Default 0."
        ),
    )
    parser.add_argument(
        "--miss-distance",
        type=float,
        default=0.03,
        help=(
            "Metres past the grasp point a miss aims at most, along the arm's approach; each draws "
            f"uniformly from half this to this (at most {MAX_MISS_DISTANCE}; default 0.03)."
        ),
    )
    return parser


def parse_field_values(items: Sequence[str], option: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> a dict, values read as JSON where they parse (``8``, ``true``).

    Args:
        items: The ``KEY=VALUE`` strings.
        option: The option they came from, named in the error.

    Raises:
        ValueError: An item is not ``KEY=VALUE``.
    """
    import json

    values: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{option}: {item!r} is not KEY=VALUE.")
        try:
            values[key] = json.loads(value)
        except json.JSONDecodeError:
            values[key] = value
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lerobot-dsvla-record``; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        summary = record_dataset(
            suite=args.suite,
            task_ids=args.task_ids,
            output_dir=args.output_dir,
            episodes_per_task=args.episodes_per_task,
            start_init_state=args.start_init_state,
            image_size=args.image_size,
            repo_id=args.repo_id,
            perturb=args.perturb,
            action_noise=args.action_noise,
            action_noise_correlation=args.action_noise_correlation,
            max_steps=args.max_steps,
            assets_dir=args.assets_dir,
            seed=args.seed,
            use_videos=args.use_videos,
            overwrite=args.overwrite,
            hard_reset=not args.soft_reset,
            progress=not args.no_progress,
            policy_path=args.policy,
            expert_share=args.expert_share,
            policy_overrides=parse_field_values(args.policy_override, "--policy-override") or None,
            keep_failed=False if args.successful_only else None,
            action_space=args.action_space,
            expert_params=ExpertParams(
                grasp_lead=args.expert_grasp_lead,
                release_lead=args.expert_release_lead,
                descent_cone=args.expert_descent_cone,
                place_funnel=args.expert_place_funnel,
                release_radius=args.expert_release_radius,
            ),
            miss_share=args.miss_share,
            miss_distance=args.miss_distance,
        )
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"lerobot-dsvla-record: error: {err}", file=sys.stderr)
        return 2
    if summary.kept_failed:
        print(
            f"Recorded {summary.n_saved} episodes in {summary.wall_time_s:.1f} s "
            f"({summary.n_saved - summary.n_failed} succeeded, {summary.n_failed} failed; all saved) "
            f"-> {summary.root}"
        )
    else:
        total = summary.n_saved + summary.n_failed
        print(
            f"Recorded {summary.n_saved}/{total} successful episodes in {summary.wall_time_s:.1f} s "
            f"({summary.n_failed} failed, not saved) -> {summary.root}"
        )
    if summary.n_missed:
        print(f"{summary.n_missed} of them began with a missed approach (--miss-share).")
    if summary.failures:
        print("Failed (task_id, init_state): " + ", ".join(f"({t}, {s})" for t, s in summary.failures))
    if summary.n_saved == 0:
        print(
            "lerobot-dsvla-record: error: no expert episode succeeded, so no dataset was written. Check "
            "that the expert supports these tasks (lerobot_dsvla.experts.SUPPORTED_TASKS) and that "
            "--max-steps is long enough.",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
