"""Per-episode, per-step records of LIBERO rollouts, taken from the env side.

:class:`EpisodeRecorderWrapper` wraps each sub-env (outside the action-perturbation wrapper) and
writes one JSON line per episode, so the benchmark gets actions, end-effector positions and
timings without forking LeRobot's eval loop. The record format is described in
``docs/records.md``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from lerobot_dsvla.envs import timing
from lerobot_dsvla.envs.perturbation import PerturbationProtocol

RECORD_FORMAT_VERSION = 1
"""Version of the episode record format written by :class:`EpisodeRecorderWrapper`."""

_DIGITS = 7  # decimals kept for actions and positions (float32 precision; keeps lines short)


PER_STEP_FIELDS: tuple[str, ...] = (
    "policy_actions",
    "executed_actions",
    "perturbed",
    "eef_pos",
    "loop_ms",
    "env_ms",
    "gap_ms",
    "inference_ms",
)
"""Per-step lists of an episode record, each ``n_steps`` long (docs/records.md)."""


def _floats(x: Any, digits: int = _DIGITS) -> list[float]:
    return [round(float(v), digits) for v in np.asarray(x, dtype=np.float64).ravel()]


def _eef_pos(obs: Any) -> list[float] | None:
    """``obs["robot_state"]["eef"]["pos"]`` as 3 floats, or None where the observation lacks it."""
    try:
        pos = obs["robot_state"]["eef"]["pos"]
    except (KeyError, TypeError, IndexError):
        return None
    if pos is None:
        return None
    arr = np.asarray(pos, dtype=np.float64).ravel()
    return _floats(arr) if arr.size == 3 else None


class EpisodeRecorderWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Records every episode of the wrapped env as one JSON line.

    Observations, actions, rewards and infos pass through unchanged. Per step the wrapper keeps
    the policy's and the executed action (from ``info["perturbation"]`` when an
    :class:`~lerobot_dsvla.envs.ActionPerturbationWrapper` is inside, else both are the action
    passed in), the perturbation flag, the end-effector position and four timings (ms):

    - ``loop_ms``: from the end of the previous ``step``/``reset`` to the end of this step, i.e. one
      full control step (observation processing, policy, env step);
    - ``env_ms``: inside the inner ``env.step``;
    - ``gap_ms``: ``loop_ms - env_ms``, everything outside the simulator (valid for any policy);
    - ``inference_ms``: model forward time since the previous step, read from
      :mod:`lerobot_dsvla.envs.timing` (or :meth:`note_inference_ms`); None without a forward.

    Records are buffered in memory and appended to ``output_path`` once per episode: when it
    terminates or is truncated, else at the next ``reset`` or at ``close``. Steps sent after the
    end of an episode and before the next reset are not recorded; an episode without steps is
    never written. A reset without an explicit seed (Gymnasium's NEXT_STEP autoreset in LeRobot's
    vector envs) yields ``seeded: false``, so analysis can drop those extra episodes.

    Example:
        >>> import tempfile, json
        >>> class Arm(gym.Env):
        ...     observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
        ...     action_space = gym.spaces.Box(-1.0, 1.0, (7,))
        ...     def reset(self, *, seed=None, options=None):
        ...         super().reset(seed=seed)
        ...         self.t = 0
        ...         return np.zeros(1, np.float32), {}
        ...     def step(self, action):
        ...         self.t += 1
        ...         return np.zeros(1, np.float32), 0.0, self.t == 3, False, {"is_success": self.t == 3}
        >>> path = Path(tempfile.mkdtemp()) / "episodes.jsonl"
        >>> env = EpisodeRecorderWrapper(Arm(), path, suite="libero_goal", task_id=0)
        >>> _ = env.reset(seed=5)
        >>> for _ in range(3):
        ...     _ = env.step(np.zeros(7, np.float32))
        >>> rec = json.loads(path.read_text())
        >>> rec["episode_key"], rec["success"], rec["success_step"], rec["n_steps"], rec["ended_by"]
        (5, True, 3, 3, 'terminated')
    """

    def __init__(
        self,
        env: gym.Env,
        output_path: str | Path,
        suite: str,
        task_id: int,
        level: str = "none",
        env_index: int = 0,
        protocol: PerturbationProtocol | Mapping[str, Any] | None = None,
    ) -> None:
        """Wrap ``env``.

        Args:
            env: The sub-env (typically LeRobot's ``LiberoEnv`` inside an ``ActionPerturbationWrapper``).
            output_path: JSON-lines file the episodes are appended to; parent folders are created.
            suite: LIBERO suite name, e.g. ``"libero_goal"``.
            task_id: Task index within the suite.
            level: Perturbation level name (one of ``PERTURBATION_LEVELS``).
            env_index: Index of this sub-env in its vector env.
            protocol: The perturbation protocol actually applied, overrides included; written into
                every record. Defaults to the ``protocol`` of an
                :class:`~lerobot_dsvla.envs.ActionPerturbationWrapper` inside ``env``, if any.
        """
        if protocol is None:
            try:
                protocol = env.get_wrapper_attr("protocol")
            except AttributeError:
                protocol = None
        if isinstance(protocol, Mapping):
            protocol = PerturbationProtocol.from_dict(protocol)
        protocol_dict = None if protocol is None else protocol.to_dict()
        gym.utils.RecordConstructorArgs.__init__(
            self,
            output_path=str(output_path),
            suite=suite,
            task_id=int(task_id),
            level=level,
            env_index=int(env_index),
            protocol=protocol_dict,
        )
        gym.Wrapper.__init__(self, env)
        self.output_path = Path(output_path)
        self.output_path.parent.mkdir(parents=True, exist_ok=True)
        self.suite = str(suite)
        self.task_id = int(task_id)
        self.level = str(level)
        self.env_index = int(env_index)
        self.protocol: dict[str, Any] | None = protocol_dict
        self.n_written = 0
        self._episode: dict[str, Any] | None = None
        self._finished = False  # the open episode ended; steps until the next reset are ignored
        self._last_t = time.perf_counter()
        self._cursor = timing.inference_cursor()
        self._noted_ms: float | None = None

    # -- inference time --------------------------------------------------------------------------

    def note_inference_ms(self, ms: float) -> None:
        """Add ``ms`` of model forward time to the coming step (use via ``envs.call`` in async envs)."""
        self._noted_ms = (self._noted_ms or 0.0) + float(ms)

    def _take_inference_ms(self) -> float | None:
        ms, self._cursor = timing.inference_since(self._cursor)
        if self._noted_ms is not None:
            ms = (ms or 0.0) + self._noted_ms
            self._noted_ms = None
        return ms

    # -- gym API ---------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Flush an open episode (``ended_by: "reset"``), reset the env and start a new record."""
        self._flush("reset")
        obs, info = self.env.reset(seed=seed, options=options)
        seeded = seed is not None
        self._episode = {
            "episode_key": int(seed) if seeded else None,
            "seeded": seeded,
            "eef_pos_initial": _eef_pos(obs),
            "success_step": None,
            "truncated": False,
            **{key: [] for key in PER_STEP_FIELDS},
        }
        self._finished = False
        # A forward before the reset belongs to no step of this episode (e.g. the batch forward
        # that accompanies a NEXT_STEP autoreset of this sub-env).
        self._take_inference_ms()
        self._last_t = time.perf_counter()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and append this step to the open episode's buffers."""
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        t1 = time.perf_counter()
        inference_ms = self._take_inference_ms()
        loop_ms = (t1 - self._last_t) * 1000.0
        self._last_t = t1
        ep = self._episode
        if ep is None or self._finished:
            return obs, reward, terminated, truncated, info

        env_ms = (t1 - t0) * 1000.0
        pert = info.get("perturbation") if isinstance(info, Mapping) else None
        if isinstance(pert, Mapping) and "executed_action" in pert:
            policy_action = pert.get("policy_action", action)
            executed = pert["executed_action"]
            perturbed = bool(pert.get("active", False))
        else:
            policy_action = executed = action
            perturbed = False
        ep["policy_actions"].append(_floats(policy_action))
        ep["executed_actions"].append(_floats(executed))
        ep["perturbed"].append(perturbed)
        ep["eef_pos"].append(_eef_pos(obs))
        ep["loop_ms"].append(round(loop_ms, 4))
        ep["env_ms"].append(round(env_ms, 4))
        ep["gap_ms"].append(round(loop_ms - env_ms, 4))
        ep["inference_ms"].append(None if inference_ms is None else round(inference_ms, 4))
        if ep["success_step"] is None and isinstance(info, Mapping) and bool(info.get("is_success", False)):
            ep["success_step"] = len(ep["loop_ms"])
        if terminated or truncated:
            ep["truncated"] = bool(truncated) and not bool(terminated)
            self._flush("terminated")
            self._finished = True
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Flush an open episode (``ended_by: "close"``) and close the env."""
        self._flush("close")
        super().close()

    # -- output ----------------------------------------------------------------------------------

    def _flush(self, ended_by: str) -> None:
        ep, self._episode = self._episode, None
        if ep is None or self._finished or not ep["loop_ms"]:
            return
        record = {
            "format_version": RECORD_FORMAT_VERSION,
            "suite": self.suite,
            "task_id": self.task_id,
            "level": self.level,
            "protocol": self.protocol,
            "env_index": self.env_index,
            "episode_key": ep["episode_key"],
            "seeded": ep["seeded"],
            "success": ep["success_step"] is not None,
            "success_step": ep["success_step"],
            "n_steps": len(ep["loop_ms"]),
            "ended_by": ended_by,
            "truncated": ep["truncated"],
            "eef_pos_initial": ep["eef_pos_initial"],
        }
        for key in PER_STEP_FIELDS:
            record[key] = ep[key]
        # One append per episode: no per-step I/O, and whole lines even with several writers.
        with self.output_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record, separators=(",", ":")) + "\n")
        self.n_written += 1
