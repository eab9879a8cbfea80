"""Run ``lerobot-eval`` with the policy's forward timed, for the episode records.

``python -m lerobot_dsvla.benchmark.eval_launcher <lerobot-eval arguments>`` is ``lerobot-eval``
itself (same parser, same loop, same outputs) with one addition: the policy that LeRobot builds
gets its ``predict_action_chunk`` (and, for policies that do not route through it,
``select_action``) wrapped to report each forward's wall time to
:mod:`lerobot_dsvla.envs.timing`, where the episode recorder picks it up. Nothing else of
the loop changes, so any LeRobot policy is measured the same way.
"""

from __future__ import annotations

import functools
import sys
import threading
import time
from typing import Any

from lerobot_dsvla.envs import timing

_state = threading.local()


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


def main(argv: list[str] | None = None) -> None:
    """Entry point: the arguments are ``lerobot-eval``'s."""
    from lerobot.scripts import lerobot_eval

    original = lerobot_eval.make_policy

    @functools.wraps(original)
    def make_timed_policy(*args: Any, **kwargs: Any) -> Any:
        return instrument_policy(original(*args, **kwargs))

    lerobot_eval.make_policy = make_timed_policy
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    lerobot_eval.main()


if __name__ == "__main__":
    main()
