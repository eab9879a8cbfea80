"""Run ``lerobot-eval`` with the policy's forward timed, for the episode records.

``python -m lerobot_dsvla.benchmark.eval_launcher <lerobot-eval arguments>`` is ``lerobot-eval``
itself (same parser, same loop, same outputs) with one addition: the policy that LeRobot builds
gets its ``predict_action_chunk`` (and, for policies that do not route through it,
``select_action``) wrapped to report each forward's wall time to
:mod:`lerobot_dsvla.envs.timing`, where the episode recorder picks it up. Nothing else of
the loop changes, so any LeRobot policy is measured the same way.

``--dsvla.dynamics_dir=DIR`` (read here, not passed on) attaches a
:class:`~lerobot_dsvla.benchmark.dynamics_recorder.DynamicsRecorder` to a DS-VLA policy, which then
writes its head's per-step dynamics to ``DIR``.

Before LeRobot builds anything, a local ``--policy.path`` is checked (:func:`check_checkpoint`):
LeRobot builds the envs before it loads the weights, so a truncated ``model.safetensors`` would
otherwise fail only after the simulator is up, with a message that does not name the file.
"""

from __future__ import annotations

import functools
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from lerobot_dsvla.envs import timing
from lerobot_dsvla.policies.dsvla.checkpoint_files import CheckpointError, check_safetensors

__all__ = ["CheckpointError", "check_checkpoint", "check_safetensors", "instrument_policy", "main"]

_state = threading.local()

WEIGHTS_FILE = "model.safetensors"
DYNAMICS_FLAG = "--dsvla.dynamics_dir="
CONFIG_FILE = "config.json"


def check_checkpoint(folder: str | Path) -> None:
    """Check a local LeRobot checkpoint folder: a readable ``config.json`` and complete weights.

    Args:
        folder: The folder given as ``--policy.path``.

    Raises:
        CheckpointError: If ``config.json`` or ``model.safetensors`` is missing or broken.
    """
    folder = Path(folder)
    config = folder / CONFIG_FILE
    if not config.is_file():
        raise CheckpointError(
            f"{folder} is not a LeRobot checkpoint: it has no {CONFIG_FILE}. A training run writes "
            "checkpoints to <output_dir>/checkpoints/<step>/pretrained_model."
        )
    try:
        data = json.loads(config.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{config} is not valid JSON ({err}).") from None
    if not isinstance(data, dict) or "type" not in data:
        raise CheckpointError(f'{config} is not a LeRobot policy config (no "type" field).')
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"{folder} has no {WEIGHTS_FILE}: the checkpoint's weights are missing.")
    check_safetensors(weights)


def _timed_forward(method: Any) -> Any:
    @functools.wraps(method)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            _state.chunk_seen = True
            timing.record_inference((time.perf_counter() - start) * 1000.0)

    return wrapper


def _timed_select(method: Any) -> Any:
    @functools.wraps(method)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        _state.chunk_seen = False
        start = time.perf_counter()
        result = method(*args, **kwargs)
        if not getattr(_state, "chunk_seen", False):
            # This policy computes its actions without predict_action_chunk: time the whole call.
            # Calls that only pop a queued action take microseconds and are counted too.
            timing.record_inference((time.perf_counter() - start) * 1000.0)
        return result

    return wrapper


def instrument_policy(policy: Any) -> Any:
    """Wrap a policy instance's forward methods with timing (idempotent)."""
    if getattr(policy, "_dsvla_timed", False):
        return policy
    if hasattr(policy, "predict_action_chunk"):
        policy.predict_action_chunk = _timed_forward(policy.predict_action_chunk)
    policy.select_action = _timed_select(policy.select_action)
    policy._dsvla_timed = True
    return policy


def _policy_path(argv: list[str]) -> str | None:
    for arg in argv:
        if arg.startswith("--policy.path="):
            return arg.split("=", 1)[1]
    return None


def main(argv: list[str] | None = None) -> None:
    """Entry point: the arguments are ``lerobot-eval``'s.

    Raises:
        SystemExit: With the checkpoint's problem as the message, if a local ``--policy.path`` is
            broken (see :func:`check_checkpoint`).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    dynamics_dirs = [a.split("=", 1)[1] for a in args if a.startswith(DYNAMICS_FLAG)]
    args = [a for a in args if not a.startswith(DYNAMICS_FLAG)]
    path = _policy_path(args)
    if path is not None and Path(path).is_dir():
        try:
            check_checkpoint(path)
        except CheckpointError as err:
            raise SystemExit(f"eval_launcher: {err}") from None

    from lerobot.scripts import lerobot_eval

    original = lerobot_eval.make_policy

    @functools.wraps(original)
    def make_timed_policy(*args: Any, **kwargs: Any) -> Any:
        policy = instrument_policy(original(*args, **kwargs))
        if dynamics_dirs and hasattr(policy, "register_dynamics_hook"):
            from lerobot_dsvla.benchmark.dynamics_recorder import DynamicsRecorder

            policy.register_dynamics_hook(DynamicsRecorder(dynamics_dirs[-1]))
        return policy

    lerobot_eval.make_policy = make_timed_policy
    sys.argv = [sys.argv[0], *args]
    lerobot_eval.main()


if __name__ == "__main__":
    main()
