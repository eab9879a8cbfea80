"""Process-local channel carrying the policy's forward time to the episode recorder.

The eval launcher wraps the policy's ``predict_action_chunk`` and calls :func:`record_inference`
with the wall time of each forward; :class:`lerobot_dsvla.envs.recording.EpisodeRecorderWrapper`
reads it at the next env step, so the recorder needs no fork of LeRobot's rollout loop.

Two ways to read:

- :func:`pop_inference_ms`: one consumer; returns the sum recorded since the previous pop.
- :func:`inference_cursor` / :func:`inference_since`: many consumers, each with its own cursor.
  The recorder uses these, because in a ``SyncVectorEnv`` every sub-env's recorder must see the
  same batched forward (a pop would hand it to the first sub-env only). Cursors are per thread:
  LeRobot may evaluate several tasks in threads (``max_parallel_tasks``), and a
  ``SyncVectorEnv`` steps its sub-envs in the thread that runs the rollout, which is also the one
  that ran the forward.

In an ``AsyncVectorEnv`` the sub-envs live in worker processes that cannot see this channel;
there, forward times reach the recorder only through its ``note_inference_ms`` method (via
``envs.call``), and ``gap_ms`` is the policy-agnostic measure.
"""

from __future__ import annotations

import threading

_lock = threading.Lock()
_pending_ms = 0.0
_pending_count = 0
# thread id -> (number of forwards recorded, cumulative ms), never reset, read through cursors.
_by_thread: dict[int, tuple[int, float]] = {}

Cursor = tuple[int, float]
"""Position in the current thread's stream: (forwards seen, cumulative ms seen)."""


def record_inference(ms: float) -> None:
    """Record one model forward of ``ms`` milliseconds (thread-safe)."""
    global _pending_ms, _pending_count
    ms = float(ms)
    tid = threading.get_ident()
    with _lock:
        _pending_ms += ms
        _pending_count += 1
        count, total = _by_thread.get(tid, (0, 0.0))
        _by_thread[tid] = (count + 1, total + ms)


def pop_inference_ms() -> float | None:
    """Sum of the forward times recorded since the last pop, or None if none was recorded."""
    global _pending_ms, _pending_count
    with _lock:
        if _pending_count == 0:
            return None
        ms, _pending_ms, _pending_count = _pending_ms, 0.0, 0
        return ms


def inference_cursor() -> Cursor:
    """The current position of this thread's stream (start reading from now on)."""
    with _lock:
        return _by_thread.get(threading.get_ident(), (0, 0.0))


def inference_since(cursor: Cursor) -> tuple[float | None, Cursor]:
    """Forward time this thread recorded after ``cursor``.

    Args:
        cursor: A value from :func:`inference_cursor` or a previous call.

    Returns:
        ``(ms, new_cursor)``: the summed milliseconds of the forwards recorded since ``cursor``
        (None if there were none) and the cursor to pass next time.
    """
    now = inference_cursor()
    if now[0] <= cursor[0]:
        return None, now
    return now[1] - cursor[1], now


def reset() -> None:
    """Forget everything recorded (for tests)."""
    global _pending_ms, _pending_count
    with _lock:
        _pending_ms, _pending_count = 0.0, 0
        _by_thread.clear()
