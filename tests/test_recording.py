"""EpisodeRecorderWrapper and the inference-timing channel, on a tiny env defined here."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from lerobot_dsvla.envs import timing
from lerobot_dsvla.envs.recording import EpisodeRecorderWrapper
from tests.helpers import TinyArm

PER_STEP = (
    "policy_actions",
    "executed_actions",
    "perturbed",
    "eef_pos",
    "loop_ms",
    "env_ms",
    "gap_ms",
    "inference_ms",
)


def _read(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _act(i: float) -> np.ndarray:
    return np.full(7, i, np.float32)


@pytest.fixture(autouse=True)
def _clean_timing():
    timing.reset()
    yield
    timing.reset()


def test_fields_lengths_success_and_single_write(tmp_path):
    path = tmp_path / "cell" / "episodes-task2-env0.jsonl"
    env = EpisodeRecorderWrapper(
        TinyArm(k=3, fake_perturbation=True), path, suite="libero_goal", task_id=2, level="d1"
    )
    obs, _ = env.reset(seed=11)
    assert obs["robot_state"]["eef"]["pos"].tolist() == [0.1, 0.2, 0.3]  # passes through unchanged
    for i in range(2):
        env.step(_act(0.1 * i))
        assert not path.exists()  # nothing written before the episode ends
    _, _, term, _, info = env.step(_act(0.2))
    assert term and "perturbation" in info
    (rec,) = _read(path)
    assert rec["format_version"] == 1
    assert (rec["suite"], rec["task_id"], rec["level"], rec["env_index"]) == ("libero_goal", 2, "d1", 0)
    assert rec["episode_key"] == 11 and rec["seeded"] is True
    assert rec["success"] is True and rec["success_step"] == 3 and rec["n_steps"] == 3
    assert rec["ended_by"] == "terminated"
    for key in PER_STEP:
        assert len(rec[key]) == rec["n_steps"], key
    assert rec["perturbed"] == [False, True, True]
    assert rec["policy_actions"][1] == pytest.approx([0.1] * 7)
    assert rec["executed_actions"][1] == pytest.approx([0.6] * 7)
    assert rec["executed_actions"][0] == pytest.approx([0.0] * 7)
    assert rec["eef_pos_initial"] == pytest.approx([0.1, 0.2, 0.3])
    assert rec["eef_pos"][-1] == pytest.approx([0.113, 0.213, 0.313])
    assert rec["inference_ms"] == [None, None, None]
    for loop, env_ms, gap in zip(rec["loop_ms"], rec["env_ms"], rec["gap_ms"], strict=True):
        assert loop >= env_ms >= 0 and gap == pytest.approx(loop - env_ms, abs=1e-3)
    # Steps after the end and a reset/close write nothing more.
    env.step(_act(0.0))
    env.close()
    assert len(_read(path)) == 1


def test_no_perturbation_info_means_executed_equals_policy_and_missing_eef(tmp_path):
    path = tmp_path / "e.jsonl"
    env = EpisodeRecorderWrapper(TinyArm(k=2, eef=False), path, suite="libero_10", task_id=0)
    env.reset(seed=0)
    env.step(_act(0.3))
    env.step(_act(-0.3))
    (rec,) = _read(path)
    assert rec["executed_actions"] == rec["policy_actions"]
    assert rec["perturbed"] == [False, False]
    assert rec["eef_pos"] == [None, None] and rec["eef_pos_initial"] is None
    assert rec["level"] == "none" and rec["protocol"] is None  # no protocol given, none inside


def test_records_carry_the_protocol_applied(tmp_path):
    """The protocol in a record is the one applied, overrides included: given, or read off the wrapper."""
    from lerobot_dsvla.envs.perturbation import ActionPerturbationWrapper, PerturbationProtocol

    applied = PerturbationProtocol.from_level("d2", translation_std=0.05, seed=3)
    inner = ActionPerturbationWrapper(TinyArm(k=40), applied, horizon=100)
    for given in (applied, applied.to_dict(), None):
        path = tmp_path / f"{type(given).__name__}.jsonl"
        env = EpisodeRecorderWrapper(inner, path, suite="libero_goal", task_id=0, level="d2", protocol=given)
        env.reset(seed=0)
        for _ in range(40):
            env.step(_act(0.0))
        (rec,) = _read(path)
        assert rec["protocol"] == applied.to_dict() and rec["protocol"]["translation_std"] == 0.05
        assert PerturbationProtocol.from_dict(rec["protocol"]) == applied
        assert rec["perturbed"] == [10 <= t < 35 for t in range(40)]


def test_ended_by_reset_close_and_never_empty(tmp_path):
    path = tmp_path / "e.jsonl"
    env = EpisodeRecorderWrapper(TinyArm(k=None), path, suite="libero_goal", task_id=0)
    env.reset(seed=1)
    env.reset(seed=2)  # zero steps: nothing written
    assert _read(path) == []
    env.step(_act(0.0))
    env.step(_act(0.0))
    env.reset()  # open episode flushed by the reset
    env.step(_act(0.0))
    env.close()
    recs = _read(path)
    assert [(r["ended_by"], r["episode_key"], r["seeded"], r["n_steps"]) for r in recs] == [
        ("reset", 2, True, 2),
        ("close", None, False, 1),
    ]
    assert all(r["success"] is False and r["success_step"] is None for r in recs)


def test_truncation_ends_episode(tmp_path):
    path = tmp_path / "e.jsonl"
    env = EpisodeRecorderWrapper(TinyArm(k=None, horizon=4), path, suite="libero_goal", task_id=0)
    env.reset(seed=3)
    for _ in range(4):
        env.step(_act(0.0))
    (rec,) = _read(path)
    assert rec["ended_by"] == "terminated" and rec["truncated"] is True and rec["n_steps"] == 4


def test_inference_channel_values_appear(tmp_path):
    path = tmp_path / "e.jsonl"
    env = EpisodeRecorderWrapper(TinyArm(k=3), path, suite="libero_goal", task_id=0)
    timing.record_inference(99.0)  # before the reset: belongs to no step
    env.reset(seed=0)
    timing.record_inference(12.5)
    timing.record_inference(0.5)
    env.step(_act(0.0))
    env.step(_act(0.0))  # no forward (action queue)
    timing.record_inference(7.0)
    env.step(_act(0.0))
    (rec,) = _read(path)
    assert rec["inference_ms"] == [13.0, None, 7.0]


def test_note_inference_ms_for_async_envs(tmp_path):
    path = tmp_path / "e.jsonl"
    env = EpisodeRecorderWrapper(TinyArm(k=1), path, suite="libero_goal", task_id=0)
    env.reset(seed=0)
    env.note_inference_ms(4.0)
    env.step(_act(0.0))
    assert _read(path)[0]["inference_ms"] == [4.0]


def test_timing_pop_and_threads():
    assert timing.pop_inference_ms() is None
    timing.record_inference(1.5)
    timing.record_inference(2.5)
    assert timing.pop_inference_ms() == 4.0
    assert timing.pop_inference_ms() is None
    cursor = timing.inference_cursor()
    worker = threading.Thread(target=timing.record_inference, args=(5.0,))
    worker.start()
    worker.join()
    assert timing.inference_since(cursor)[0] is None  # another thread's forward is not ours
    assert timing.pop_inference_ms() == 5.0


def test_sync_vector_env_autoreset(tmp_path):
    def make(i: int, k: int):
        def _fn():
            return EpisodeRecorderWrapper(
                TinyArm(k=k),
                tmp_path / f"episodes-env{i}.jsonl",
                suite="libero_spatial",
                task_id=4,
                env_index=i,
            )

        return _fn

    envs = gym.vector.SyncVectorEnv(
        [make(0, 2), make(1, 5)], autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
    )
    envs.reset(seed=[100, 101])
    for _ in range(5):  # like LeRobot's rollout: keep stepping until the slowest sub-env is done
        timing.record_inference(3.0)
        envs.step(np.zeros((2, 7), np.float32))
    envs.close()
    env0, env1 = _read(tmp_path / "episodes-env0.jsonl"), _read(tmp_path / "episodes-env1.jsonl")
    # env 0: seeded episode (2 steps), autoreset at step 3 (no step), a 2-step unseeded episode.
    assert [(r["seeded"], r["episode_key"], r["n_steps"], r["success_step"]) for r in env0] == [
        (True, 100, 2, 2),
        (False, None, 2, 2),
    ]
    assert env0[1]["env_index"] == 0 and env1[0]["env_index"] == 1
    assert [(r["seeded"], r["episode_key"], r["n_steps"], r["ended_by"]) for r in env1] == [
        (True, 101, 5, "terminated")
    ]
    # Every sub-env sees the batched forward, not only the first one stepped.
    assert env1[0]["inference_ms"] == [3.0] * 5
    assert env0[0]["inference_ms"] == [3.0, 3.0]


# fork, not spawn: a spawned worker re-imports the package (about 15 s); the worker only runs the tiny env.
@pytest.mark.filterwarnings("ignore:.*use of fork\\(\\) may lead to deadlocks:DeprecationWarning")
def test_async_vector_env_passes_through(tmp_path):
    def make(i: int):
        def _fn():
            return EpisodeRecorderWrapper(
                TinyArm(k=2), tmp_path / f"episodes-env{i}.jsonl", suite="libero_goal", task_id=0, env_index=i
            )

        return _fn

    envs = gym.vector.AsyncVectorEnv([make(0), make(1)], context="fork")
    try:
        obs, _ = envs.reset(seed=[7, 8])
        assert obs["robot_state"]["eef"]["pos"].shape == (2, 3)
        envs.call("note_inference_ms", 2.0)
        envs.step(np.zeros((2, 7), np.float32))
        _, _, term, _, _ = envs.step(np.zeros((2, 7), np.float32))
        assert term.tolist() == [True, True]
    finally:
        envs.close()
    for i, seed in enumerate((7, 8)):
        (rec,) = _read(tmp_path / f"episodes-env{i}.jsonl")
        assert (rec["episode_key"], rec["n_steps"], rec["inference_ms"]) == (seed, 2, [2.0, None])
