"""The ``libero_perturbed`` env type: LeRobot's LIBERO env under the closed-loop action-perturbation
protocol.

Every LIBERO option of LeRobot's ``--env.type=libero`` keeps working (suites, task ids, cameras,
image sizes, control mode, ...). On top of it:

- ``--env.perturb=none|d1|d1_printed|d2|d3`` picks a preset of :data:`PERTURBATION_PRESETS`; each
  protocol field can be overridden (``--env.perturb_translation_std=0.1``, ...);
- the default episode horizon is the paper's per suite (:data:`PAPER_HORIZONS`); LIBERO's 10
  settle steps run inside ``reset`` and stay outside it;
- ``--env.assets_dir`` points hf-libero at a local copy of the LIBERO assets (no Hub needed);
- ``--env.record_dir`` writes one JSON line per episode (executed actions, timings, success step,
  end-effector path) for the benchmark report, without touching LeRobot's eval loop.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
from lerobot.envs.configs import EnvConfig, LiberoEnv

from lerobot_dsvla.envs.eef_target import EefTargetActionWrapper, check_action_space
from lerobot_dsvla.envs.perturbation import PERTURBATION_LEVELS, PerturbationProtocol

# Policy-step horizons of the paper (and starVLA's LIBERO eval); LeRobot uses 280 for spatial.
PAPER_HORIZONS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
}
DEFAULT_HORIZON = 520

# Protocol field -> the --env flag that overrides it (the seed always comes from --env.perturb_seed).
PROTOCOL_FLAGS: dict[str, str] = {
    "start": "perturb_start",
    "length": "perturb_length",
    "translation_std": "perturb_translation_std",
    "rotation_std": "perturb_rotation_std",
    "translation_override": "perturb_translation_override",
    "override_steps": "perturb_override_steps",
    "gripper_mode": "perturb_gripper_mode",
    "gripper_steps": "perturb_gripper_steps",
    "seed": "perturb_seed",
}


class PerturbationConfigError(Exception):
    """An invalid ``--env.perturb*`` setting (unknown level, bad value, window past the horizon).

    Deliberately not a ``ValueError``: draccus, which parses ``lerobot-eval``'s command line, turns a
    ``ValueError`` raised while building a config into "Couldn't instantiate class ..." and prints
    the real cause above it. This exception passes through, so its message is the last line a user
    sees.
    """


@EnvConfig.register_subclass("libero_perturbed")
@dataclass
class LiberoPerturbedEnvConfig(LiberoEnv):
    """LeRobot's LIBERO env config plus the action-perturbation protocol.

    Args:
        perturb: Perturbation level, one of :data:`PERTURBATION_LEVELS` ("none", "d1", "d1_printed",
            "d2", "d3").
        perturb_start: Override of the window's first policy step.
        perturb_length: Override of the window's length in policy steps.
        perturb_translation_std: Override of the Gaussian noise std on action dims 0-2.
        perturb_rotation_std: Override of the Gaussian noise std on action dims 3-5.
        perturb_translation_override: Override of the translation command written into dims 0-2.
        perturb_override_steps: Override of how many window steps get that translation.
        perturb_gripper_mode: Override of the gripper rule: "none", "flip" or "close".
        perturb_gripper_steps: Override of how many window steps the gripper rule lasts.
        perturb_seed: Base seed of the perturbation's private generator.
        assets_dir: Folder with the LIBERO assets (else ``$LEROBOT_DSVLA_LIBERO_ASSETS``, else
            hf-libero's own Hub download).
        record_dir: Folder for per-episode records; None records nothing.
        action_space: ``"delta"`` (LIBERO's own translation deltas) or ``"eef_target"``: action dims 0-2
            are end-effector position targets in metres, converted to deltas at every step by
            :class:`~lerobot_dsvla.envs.eef_target.EefTargetActionWrapper` (for policies trained on
            data recorded or converted to that space).
    """

    perturb: str = "none"
    perturb_start: int | None = None
    perturb_length: int | None = None
    perturb_translation_std: float | None = None
    perturb_rotation_std: float | None = None
    perturb_translation_override: list[float] | None = None
    perturb_override_steps: int | None = None
    perturb_gripper_mode: str | None = None
    perturb_gripper_steps: int | None = None
    perturb_seed: int = 0
    assets_dir: str | None = None
    record_dir: str | None = None
    action_space: str = "delta"

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            check_action_space(self.action_space, "--env.action_space")
        except ValueError as err:
            raise PerturbationConfigError(f"libero_perturbed: {err}") from None
        # Builds and validates the protocol now, so a bad level or value fails before any sim starts.
        protocol = self.protocol
        for suite in self.suites:
            try:
                protocol.validate_horizon(self.horizon_for(suite))
            except ValueError as err:
                raise PerturbationConfigError(
                    f"libero_perturbed: --env.perturb={self.perturb} on {suite}: {err} (the horizon is "
                    "--env.episode_length, else the paper's per-suite horizon)"
                ) from None

    @property
    def suites(self) -> list[str]:
        return [s.strip() for s in str(self.task).split(",") if s.strip()]

    @property
    def protocol(self) -> PerturbationProtocol:
        """The perturbation protocol: the preset of ``perturb`` with the CLI overrides applied.

        Raises:
            PerturbationConfigError: If the level is unknown or an override is invalid; the
                message names the flags involved.
        """
        if self.perturb not in PERTURBATION_LEVELS:
            raise PerturbationConfigError(
                f"libero_perturbed: unknown perturbation level --env.perturb={self.perturb}; "
                f"choose one of {', '.join(PERTURBATION_LEVELS)}."
            )
        changes: dict[str, Any] = {}
        for name, flag in PROTOCOL_FLAGS.items():
            value = getattr(self, flag)
            if value is not None:
                changes[name] = tuple(value) if name == "translation_override" else value
        try:
            return PerturbationProtocol.from_level(self.perturb, **changes)
        except ValueError as err:
            flags = " ".join(f"--env.{PROTOCOL_FLAGS[k]}={v}" for k, v in changes.items() if k != "seed")
            raise PerturbationConfigError(
                f"libero_perturbed: invalid perturbation settings (--env.perturb={self.perturb}"
                f"{' ' + flags if flags else ''}): {err}"
            ) from None

    def horizon_for(self, suite: str) -> int:
        """Policy-step horizon of ``suite``: ``episode_length`` if set, else the paper's."""
        if self.episode_length is not None:
            return self.episode_length
        return PAPER_HORIZONS.get(suite, DEFAULT_HORIZON)

    def base_env_fns(self, suite: Any, suite_name: str, task_id: int, n_envs: int) -> list[Callable[[], Any]]:
        """Factories of LeRobot's own ``LiberoEnv`` for one task, as this config sets it up, unwrapped.

        Call :func:`~lerobot_dsvla.envs.libero_setup.prepare_libero` first in the calling process:
        this imports hf-libero.

        Args:
            suite: The LIBERO benchmark object of ``suite_name`` (``lerobot.envs.libero._get_suite``).
            suite_name: Suite name, e.g. ``"libero_object"`` (sets the horizon, see :meth:`horizon_for`).
            task_id: Task id within the suite.
            n_envs: Number of factories (one per vector sub-env).

        Returns:
            ``n_envs`` callables, each building a fresh ``LiberoEnv``.
        """
        from lerobot.envs.libero import _make_env_fns
        from lerobot.envs.utils import parse_camera_names

        gym_kwargs = dict(self.gym_kwargs)
        gym_kwargs.pop("task_ids", None)
        return _make_env_fns(
            suite=suite,
            suite_name=suite_name,
            task_id=task_id,
            n_envs=n_envs,
            camera_names=parse_camera_names(self.camera_name),
            episode_length=self.horizon_for(suite_name),
            init_states=self.init_states,
            gym_kwargs=gym_kwargs,
            control_mode=self.control_mode,
            camera_name_mapping=self.camera_name_mapping,
            is_libero_plus=self.is_libero_plus,
        )

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """Build ``{suite: {task_id: vector env}}`` like LeRobot's LIBERO config, each sub-env wrapped
        with the perturbation (and, if asked, the episode recorder)."""
        from lerobot_dsvla.envs.libero_setup import prepare_libero

        prepare_libero(self.assets_dir)
        # Imported only now: importing LeRobot's LIBERO module imports hf-libero.
        from lerobot.envs.libero import _get_suite, _select_task_ids
        from lerobot.envs.utils import _LazyAsyncVectorEnv

        if not isinstance(n_envs, int) or n_envs <= 0:
            raise ValueError(f"n_envs must be a positive int; got {n_envs}.")
        task_ids_filter = self.gym_kwargs.get("task_ids")
        protocol = self.protocol

        out: dict[str, dict[int, Any]] = defaultdict(dict)
        for suite_name in self.suites:
            suite = _get_suite(suite_name)
            selected = _select_task_ids(len(suite.tasks), task_ids_filter)
            if not selected:
                raise ValueError(f"No tasks selected for suite {suite_name!r} (it has {len(suite.tasks)}).")
            horizon = self.horizon_for(suite_name)
            for task_id in selected:
                base_fns = self.base_env_fns(suite, suite_name, task_id, n_envs)
                fns = [
                    partial(
                        _make_wrapped_env,
                        base_fn,
                        protocol=protocol,
                        horizon=horizon,
                        assets_dir=self.assets_dir,
                        record_dir=self.record_dir,
                        suite=suite_name,
                        task_id=task_id,
                        level=self.perturb,
                        env_index=env_index,
                        action_space=self.action_space,
                    )
                    for env_index, base_fn in enumerate(base_fns)
                ]
                if use_async_envs:
                    out[suite_name][task_id] = _LazyAsyncVectorEnv(fns)
                else:
                    out[suite_name][task_id] = gym.vector.SyncVectorEnv(
                        fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
                    )
        return {suite: dict(tasks) for suite, tasks in out.items()}


def _make_wrapped_env(
    base_fn: Any,
    *,
    protocol: PerturbationProtocol,
    horizon: int,
    assets_dir: str | None,
    record_dir: str | None,
    suite: str,
    task_id: int,
    level: str,
    env_index: int,
    action_space: str = "delta",
) -> gym.Env:
    """Create one LIBERO sub-env with its wrappers; runs in the worker process for async envs."""
    from lerobot_dsvla.envs.libero_setup import prepare_libero
    from lerobot_dsvla.envs.perturbation import ActionPerturbationWrapper
    from lerobot_dsvla.envs.rendering import LastObservationFrameWrapper

    prepare_libero(assets_dir)
    env: gym.Env = ActionPerturbationWrapper(
        LastObservationFrameWrapper(base_fn()), protocol, horizon=horizon
    )
    if record_dir is not None:
        from lerobot_dsvla.envs.recording import EpisodeRecorderWrapper

        path = Path(record_dir) / f"episodes-{suite}-task{task_id}-env{env_index}-pid{os.getpid()}.jsonl"
        env = EpisodeRecorderWrapper(
            env, path, suite=suite, task_id=task_id, level=level, env_index=env_index, protocol=protocol
        )
    if action_space == "eef_target":
        # Outermost: the perturbation and the records see the deltas the controller executes.
        env = EefTargetActionWrapper(env)
    return env
