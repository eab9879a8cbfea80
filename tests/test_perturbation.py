"""Tests of the action-perturbation protocol and wrapper (README, "The protocol"). No LIBERO needed."""

from __future__ import annotations

import dataclasses
import doctest
import json

import gymnasium as gym
import numpy as np
import pytest

from lerobot_dsvla.envs import perturbation as perturbation_module
from lerobot_dsvla.envs.perturbation import (
    DEFAULT_LEVELS,
    PAPER_PRINTED_VALUES,
    PERTURBATION_LEVELS,
    PERTURBATION_PRESETS,
    ActionPerturbationWrapper,
    PerturbationProtocol,
    perturb_action,
)
from tests.helpers import FAKE_ENV_HORIZON as HORIZON
from tests.helpers import RecordingEnv


def _policy_actions(n: int, seed: int, low: float = -0.5, high: float = 0.5) -> np.ndarray:
    return np.random.default_rng(seed).uniform(low, high, (n, 7)).astype(np.float32)


def _rollout(wrapper: ActionPerturbationWrapper, actions: np.ndarray, seed: int | None, env_draws: int = 0):
    wrapper.reset(seed=seed)
    wrapper.unwrapped.np_random.random(env_draws)  # the env's own generator use must not matter
    infos = []
    for a in actions:
        *_, info = wrapper.step(a)
        infos.append(info["perturbation"])
    return infos


# ------------------------------------------------------------------ presets / windows


# Written out from the README's protocol table (not derived from the presets).
TABLE = {
    # level: (active steps, translation-overwrite steps, gripper steps, trans std, rot std, override, mode)
    "none": ([], [], [], 0.0, 0.0, None, "none"),
    "d1": (list(range(10, 20)), [], list(range(10, 20)), 0.005, 0.002, None, "flip"),
    # d1 with the translation std the paper prints.
    "d1_printed": (list(range(10, 20)), [], list(range(10, 20)), 0.1, 0.002, None, "flip"),
    "d2": (list(range(10, 35)), list(range(10, 20)), list(range(10, 28)), 0.010, 0.004, (0.5, 0, 0), "close"),
    "d3": (
        list(range(10, 45)),
        list(range(10, 22)),
        list(range(10, 35)),
        0.015,
        0.008,
        (0.65, -0.40, 0.0),
        "close",
    ),
}


def test_preset_keys_and_paper_note():
    assert PERTURBATION_LEVELS == ("none", "d1", "d1_printed", "d2", "d3") == tuple(PERTURBATION_PRESETS)
    assert DEFAULT_LEVELS == ("none", "d1", "d2", "d3")
    assert PAPER_PRINTED_VALUES["d1"]["translation_std"] == 0.1
    assert PERTURBATION_PRESETS["d1"].translation_std == 0.005
    printed = PerturbationProtocol.from_level("d1", **PAPER_PRINTED_VALUES["d1"])
    assert printed == PerturbationProtocol.from_level("D1_Printed")
    assert dataclasses.replace(printed, translation_std=0.005) == PERTURBATION_PRESETS["d1"]


def test_d1_printed_noise_has_the_printed_std():
    p = PERTURBATION_PRESETS["d1_printed"]
    rng = np.random.default_rng(0)
    noise = np.stack([perturb_action(np.zeros(7, np.float32), 10, p, rng)[1]["noise"] for _ in range(20000)])
    np.testing.assert_allclose(noise.std(axis=0), [0.1] * 3 + [0.002] * 3, rtol=0.03)


@pytest.mark.parametrize("level", PERTURBATION_LEVELS)
def test_every_level_has_an_env_preset_file(level):
    from pathlib import Path

    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig

    path = Path(__file__).resolve().parents[1] / "configs" / "env" / f"libero_perturbed_{level}.json"
    env = dict(json.loads(path.read_text())["env"])
    assert env.pop("type") == "libero_perturbed"
    assert LiberoPerturbedEnvConfig(**env).protocol == PERTURBATION_PRESETS[level]


@pytest.mark.parametrize("level", list(TABLE))
def test_level_windows_step_by_step(level):
    active, overwrite, gripper, t_std, r_std, override, mode = TABLE[level]
    p = PerturbationProtocol.from_level(level)
    assert (p.translation_std, p.rotation_std, p.gripper_mode) == (t_std, r_std, mode)
    assert p.translation_override == (None if override is None else tuple(float(v) for v in override))
    assert p.is_identity == (level == "none")

    rng = np.random.default_rng(0)
    got_active, got_over, got_grip = [], [], []
    for step in range(HORIZON):
        assert p.active(step) == (step in active)
        _, rec = perturb_action(np.zeros(7, np.float32), step, p, rng)
        assert rec["active"] == (step in active)
        assert rec["window_step"] == (step - 10 if step in active else -1)
        if rec["active"]:
            got_active.append(step)
        if rec["translation_overridden"]:
            got_over.append(step)
        if rec["gripper_overridden"]:
            got_grip.append(step)
    assert (got_active, got_over, got_grip) == (active, overwrite, gripper)
    if active:
        assert (p.start, p.end) == (active[0], active[-1] + 1)


def test_level_executed_values_in_the_window():
    policy = np.array([0.1, 0.2, -0.3, 0.05, -0.05, 0.0, -1.0], np.float32)
    rng = np.random.default_rng(1)
    d1, d2, d3 = (PERTURBATION_PRESETS[k] for k in ("d1", "d2", "d3"))
    for step in range(10, 20):  # d1: whole window flipped, no overwrite
        out, rec = perturb_action(policy, step, d1, rng)
        assert out[6] == 1.0
        np.testing.assert_allclose(out[:6], policy[:6] + rec["noise"], atol=1e-6)
    out, _ = perturb_action(policy, 19, d2, rng)  # d2 window step 9: overwritten, closed
    np.testing.assert_allclose(out[:3], [0.5, 0, 0], atol=0.1)
    assert out[6] == 1.0
    out, _ = perturb_action(policy, 20, d2, rng)  # window step 10: policy's translation is back
    np.testing.assert_allclose(out[:3], policy[:3], atol=0.1)
    out, _ = perturb_action(policy, 28, d2, rng)  # window step 18: gripper is the policy's again
    assert out[6] == -1.0
    out, _ = perturb_action(policy, 21, d3, rng)  # d3 window step 11: still overwritten
    np.testing.assert_allclose(out[:3], [0.65, -0.4, 0], atol=0.1)
    out, _ = perturb_action(policy, 34, d3, rng)
    assert out[6] == 1.0
    out, _ = perturb_action(policy, 35, d3, rng)
    assert out[6] == -1.0


# ------------------------------------------------------------------ order of operations


def test_overwrite_before_noise_gripper_after_noise_clip_last():
    p = PerturbationProtocol(
        start=0,
        length=5,
        translation_std=0.05,
        rotation_std=0.03,
        translation_override=(0.2, -0.1, 0.0),
        override_steps=5,
        gripper_mode="close",
        gripper_steps=5,
    )
    policy = np.array([0.9, 0.9, 0.9, 0.1, 0.2, 0.3, -1.0], np.float32)
    out, rec = perturb_action(policy, 0, p, np.random.default_rng(3))
    assert rec["translation_overridden"] and rec["gripper_overridden"]
    # overwritten dims = override + noise (noise not lost under the overwrite)
    np.testing.assert_allclose(out[:3], np.array([0.2, -0.1, 0.0]) + rec["noise"][:3], atol=1e-6)
    np.testing.assert_allclose(out[3:6], policy[3:6] + rec["noise"][3:], atol=1e-6)
    assert np.all(rec["noise"] != 0)
    assert out[6] == 1.0  # exactly: the gripper gets no noise

    flip = p.replace(gripper_mode="flip")
    out, _ = perturb_action(policy, 0, flip, np.random.default_rng(3))
    assert out[6] == 1.0  # -(-1)
    out, _ = perturb_action(policy.copy() * 0 + np.float32(0.25), 0, flip, np.random.default_rng(3))
    assert out[6] == -0.25

    # clip last: a huge overwrite plus noise, and out-of-range inputs, end exactly at +-1
    big = p.replace(translation_override=(10.0, -10.0, 0.0), rotation_std=0.0)
    wild = np.array([0, 0, 0, 3.0, -3.0, 1.0, 5.0], np.float32)
    out, _ = perturb_action(wild, 0, big.replace(gripper_mode="none"), np.random.default_rng(3))
    np.testing.assert_array_equal(out[[0, 1, 3, 4, 5, 6]], [1.0, -1.0, 1.0, -1.0, 1.0, 1.0])
    out, _ = perturb_action(wild, 0, big.replace(gripper_mode="flip"), np.random.default_rng(3))
    assert out[6] == -1.0  # flipped -5, then clipped


def test_perturb_action_is_pure_and_float32():
    p = PERTURBATION_PRESETS["d2"]
    policy = np.array([0.1] * 6 + [-1.0], np.float64)
    before = policy.copy()
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    out, rec = perturb_action(policy, 3, p, rng)  # outside the window
    assert out.dtype == np.float32 and out is not policy
    np.testing.assert_array_equal(out, policy.astype(np.float32))
    assert rng.bit_generator.state == state  # no draws outside the window
    assert rec == {**rec, "active": False, "window_step": -1}
    np.testing.assert_array_equal(rec["noise"], np.zeros(6))
    out, _ = perturb_action(policy, 12, p, rng)
    np.testing.assert_array_equal(policy, before)
    assert out.dtype == np.float32


def test_six_draws_per_active_step_whatever_the_stds():
    # Same 5-step window, different components enabled: the generator ends in the same state.
    layouts = [
        PerturbationProtocol(start=0, length=5),
        PerturbationProtocol(start=0, length=5, translation_std=0.1),
        PerturbationProtocol(
            start=0,
            length=5,
            rotation_std=0.2,
            translation_override=(1, 0, 0),
            override_steps=5,
            gripper_mode="close",
            gripper_steps=3,
        ),
    ]
    states = []
    for p in layouts:
        rng = np.random.default_rng(5)
        for step in range(8):  # steps 5-7 are outside the window: no draws
            perturb_action(np.zeros(7), step, p, rng)
        states.append(rng.bit_generator.state)
    ref = np.random.default_rng(5)
    ref.standard_normal(5 * 6)
    assert all(s == ref.bit_generator.state for s in states)


# ------------------------------------------------------------------ noise statistics


def test_noise_statistics():
    p = PerturbationProtocol(start=0, length=1, translation_std=0.01, rotation_std=0.004)
    rng = np.random.default_rng(123)
    n = 20_000
    policy = np.zeros(7, np.float32)
    out = np.stack([perturb_action(policy, 0, p, rng)[0] for _ in range(n)])
    std = np.array([0.01] * 3 + [0.004] * 3)
    np.testing.assert_array_less(np.abs(out[:, :6].mean(0)), 5 * std / np.sqrt(n))
    np.testing.assert_allclose(out[:, :6].std(0), std, rtol=0.03)
    assert np.all(out[:, 6] == 0.0)  # no noise on the gripper
    # dims are independent
    corr = np.corrcoef(out[:, :6].T)
    np.testing.assert_array_less(np.abs(corr - np.eye(6)), 0.05)


# ------------------------------------------------------------------ wrapper determinism / identity


def test_same_seed_same_perturbation_whatever_the_policy_and_env_draws():
    for level in ("d1", "d2", "d3"):
        a = ActionPerturbationWrapper(RecordingEnv(), level)
        b = ActionPerturbationWrapper(RecordingEnv(), level)
        acts_a, acts_b = _policy_actions(HORIZON, 0), _policy_actions(HORIZON, 1)
        np.random.default_rng(0).random(5)  # nor global/other generators
        ia = _rollout(a, acts_a, seed=42)
        ib = _rollout(b, acts_b, seed=42, env_draws=17)
        for step, (ra, rb) in enumerate(zip(ia, ib, strict=True)):
            da = ra["executed_action"] - ra["policy_action"]
            db = rb["executed_action"] - rb["policy_action"]
            p = a.protocol
            if p.active(step) and step - p.start < p.override_steps:
                # overwritten: executed translation is identical, whatever the policy sent
                np.testing.assert_array_equal(ra["executed_action"][:3], rb["executed_action"][:3])
                np.testing.assert_allclose(da[3:6], db[3:6], atol=1e-6)
            else:
                np.testing.assert_allclose(da[:6], db[:6], atol=1e-6)
        assert a.episode_key == b.episode_key == (0, 42)


def test_different_episodes_differ_and_seedless_keys():
    w = ActionPerturbationWrapper(RecordingEnv(), "d1")
    acts = np.zeros((HORIZON, 7), np.float32)
    e0 = np.stack([r["executed_action"] for r in _rollout(w, acts, seed=0)])
    e0_again = np.stack([r["executed_action"] for r in _rollout(w, acts, seed=0)])
    e1 = np.stack([r["executed_action"] for r in _rollout(w, acts, seed=1)])
    np.testing.assert_array_equal(e0, e0_again)
    assert not np.allclose(e0[10:20, :6], e1[10:20, :6])

    other_base = ActionPerturbationWrapper(RecordingEnv(), PERTURBATION_PRESETS["d1"].replace(seed=9))
    e0_base9 = np.stack([r["executed_action"] for r in _rollout(other_base, acts, seed=0)])
    assert not np.allclose(e0[10:20, :6], e0_base9[10:20, :6])

    fresh = ActionPerturbationWrapper(RecordingEnv(), "d1")
    s0 = np.stack([r["executed_action"] for r in _rollout(fresh, acts, seed=None)])
    assert fresh.episode_key == (0, 2**31)
    s1 = np.stack([r["executed_action"] for r in _rollout(fresh, acts, seed=None)])
    assert fresh.episode_key == (0, 2**31 + 1)
    assert not np.allclose(s0[10:20, :6], s1[10:20, :6])
    replay = ActionPerturbationWrapper(RecordingEnv(), "d1")
    np.testing.assert_array_equal(s0, np.stack([r["executed_action"] for r in _rollout(replay, acts, None)]))


def test_none_is_identity_bit_for_bit_and_obs_unchanged():
    inner = RecordingEnv()
    w = ActionPerturbationWrapper(inner, "none")
    ref = RecordingEnv()
    obs, info = w.reset(seed=3)
    ref_obs, _ = ref.reset(seed=3)
    np.testing.assert_array_equal(obs, ref_obs)
    assert info == {"reset_info": 1}
    acts = _policy_actions(HORIZON, 7, -1.0, 1.0)
    for t, a in enumerate(acts):
        obs, _, _, _, info = w.step(a)
        ref_obs, *_ = ref.step(a)
        np.testing.assert_array_equal(obs, ref_obs)
        p = info["perturbation"]
        assert info["inner"] == 1
        assert p["executed_action"].tobytes() == a.tobytes()
        assert p["policy_action"].tobytes() == a.tobytes()
        assert inner.actions[t].tobytes() == a.tobytes()
        assert not p["active"] and p["window_step"] == -1 and p["step"] == t
    assert w.policy_step == HORIZON


def test_outside_window_untouched_and_inner_env_gets_executed_action():
    inner = RecordingEnv()
    w = ActionPerturbationWrapper(inner, "d3")
    acts = _policy_actions(HORIZON, 11, -1.5, 1.5)  # out-of-range values pass untouched outside too
    infos = _rollout(w, acts, seed=5)
    for t, (a, p) in enumerate(zip(acts, infos, strict=True)):
        np.testing.assert_array_equal(inner.actions[t], p["executed_action"])
        assert p["executed_action"].dtype == np.float32 and p["executed_action"].shape == (7,)
        if not 10 <= t < 45:
            assert p["executed_action"].tobytes() == a.tobytes()
        else:
            assert np.all(np.abs(p["executed_action"]) <= 1.0)
    # a reset restarts the count
    w.reset(seed=5)
    assert w.policy_step == 0


# ------------------------------------------------------------------ protocol API


def test_protocol_api_round_trip():
    p = PERTURBATION_PRESETS["d3"]
    d = p.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert PerturbationProtocol.from_dict(d) == p
    assert hash(p) == hash(PerturbationProtocol.from_dict(d))
    assert p.replace(start=0).end == 35
    assert PerturbationProtocol.from_level("D2", seed=3).seed == 3
    assert PerturbationProtocol(translation_override=[1, 2, 3], override_steps=0).translation_override == (
        1.0,
        2.0,
        3.0,
    )
    p.validate_horizon(45)
    PERTURBATION_PRESETS["none"].validate_horizon(1)  # empty window fits any horizon
    with pytest.raises(ValueError, match="Unknown PerturbationProtocol field"):
        PerturbationProtocol.from_dict({**d, "bogus": 1})
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.start = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"start": -1}, r"start must be >= 0"),
        ({"length": -2}, r"length must be >= 0"),
        ({"length": 5, "override_steps": -1}, r"override_steps must be >= 0"),
        ({"start": 1.5}, r"start must be a non-negative integer"),
        ({"translation_std": -0.1}, r"translation_std .* finite and >= 0"),
        ({"rotation_std": float("nan")}, r"rotation_std .* finite and >= 0"),
        ({"rotation_std": float("inf")}, r"rotation_std .* finite and >= 0"),
        (
            {"length": 5, "translation_override": (1, 0, 0), "override_steps": 6},
            r"override_steps=6 .*length=5",
        ),
        ({"length": 5, "gripper_mode": "flip", "gripper_steps": 6}, r"gripper_steps=6 .*length=5"),
        ({"translation_override": (1, 0)}, r"3 finite numbers"),
        ({"translation_override": (1, 0, float("nan"))}, r"3 finite numbers"),
        ({"translation_override": "abc"}, r"3 finite numbers"),
        ({"length": 5, "override_steps": 2}, r"needs a translation_override"),
        ({"gripper_mode": "open"}, r"gripper_mode must be one of \['none', 'flip', 'close'\]"),
        ({"seed": -1}, r"seed must be a non-negative integer"),
    ],
)
def test_protocol_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PerturbationProtocol(**kwargs)


def test_unknown_level():
    with pytest.raises(
        ValueError, match=r"Unknown perturbation level 'd4'; valid levels are none, d1, d1_printed, d2, d3\."
    ):
        PerturbationProtocol.from_level("d4")
    with pytest.raises(ValueError, match=r"Unknown perturbation level 'hard'"):
        ActionPerturbationWrapper(RecordingEnv(), "hard")
    with pytest.raises(ValueError, match=r"translation_std .* finite and >= 0"):
        PerturbationProtocol.from_level("d1", translation_std=-1.0)


def test_window_past_horizon():
    with pytest.raises(ValueError, match=r"ends at policy step 45, past the episode horizon of 40"):
        PERTURBATION_PRESETS["d3"].validate_horizon(40)
    with pytest.raises(ValueError, match=r"step 45.*horizon of 44"):
        ActionPerturbationWrapper(RecordingEnv(max_episode_steps=44), "d3")  # from _max_episode_steps
    with pytest.raises(ValueError, match=r"step 35.*horizon of 30"):
        ActionPerturbationWrapper(RecordingEnv(), "d2", horizon=30)
    w = ActionPerturbationWrapper(RecordingEnv(max_episode_steps=45), "d3")
    assert w.horizon == 45


# ------------------------------------------------------------------ wrapper validation


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros((1, 7)), r"one unbatched array of 7 floats .* shape \(7,\); got shape \(1, 7\)"),
        (np.zeros(6), r"shape \(7,\); got shape \(6,\)"),
        (np.zeros((7, 1)), r"shape \(7,\); got shape \(7, 1\)"),
        (0.5, r"shape \(7,\); got a single number \(0\.5\)"),
        (None, r"action is None; an action must be 7 finite floats in \[-1, 1\] \(3 translation"),
        (["a"] * 7, r"must be numeric"),
        ([0, 0, np.nan, 0, 0, np.inf, 0], r"non-finite values \(NaN/inf\) in dims \[2, 5\].*policy's output"),
        ([0, 0, 0, 0, 0, 0, 1e300], r"non-finite values \(NaN/inf\) in dims \[6\]"),
    ],
)
def test_bad_actions_are_rejected_before_the_simulator(action, match):
    inner = RecordingEnv()
    w = ActionPerturbationWrapper(inner, "d1")
    w.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        w.step(action)
    assert inner.actions == []
    assert w.policy_step == 0


def test_list_actions_are_accepted():
    w = ActionPerturbationWrapper(RecordingEnv(), "none")
    w.reset(seed=0)
    *_, info = w.step([0.0] * 6 + [1])
    assert info["perturbation"]["policy_action"].dtype == np.float32


@pytest.mark.parametrize(
    "space", [gym.spaces.Box(-1, 1, (6,)), gym.spaces.Box(-1, 1, (1, 7)), gym.spaces.Discrete(7)]
)
def test_non_7d_action_space(space):
    env = RecordingEnv()
    env.action_space = space
    with pytest.raises(ValueError, match=r"needs a Box action space of shape \(7,\)"):
        ActionPerturbationWrapper(env, "d1")


def test_step_before_reset_and_bad_protocol_type():
    w = ActionPerturbationWrapper(RecordingEnv(), "d1")
    with pytest.raises(gym.error.ResetNeeded):
        w.step(np.zeros(7))
    with pytest.raises(ValueError, match="protocol must be"):
        ActionPerturbationWrapper(RecordingEnv(), 3)  # type: ignore[arg-type]


def test_constructor_args_recorded_and_accepts_dict():
    w = ActionPerturbationWrapper(RecordingEnv(), "d2", horizon=50)
    assert w._saved_kwargs == {"protocol": PERTURBATION_PRESETS["d2"].to_dict(), "horizon": 50}
    rebuilt = ActionPerturbationWrapper(RecordingEnv(), **w._saved_kwargs)
    assert rebuilt.protocol == w.protocol
    assert w.get_wrapper_attr("_max_episode_steps") == HORIZON


def test_class_docstring_doctest():
    results = doctest.testmod(perturbation_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert results.attempted > 0
    assert results.failed == 0


# ------------------------------------------------------------------ vector envs


def _make(level: str):
    def thunk() -> gym.Env:
        return ActionPerturbationWrapper(RecordingEnv(max_episode_steps=40), level)

    return thunk


def _single_rollout(level: str, seed: int, actions: np.ndarray) -> np.ndarray:
    w = ActionPerturbationWrapper(RecordingEnv(max_episode_steps=40), level)
    return np.stack([r["executed_action"] for r in _rollout(w, actions, seed)])


@pytest.mark.parametrize("vector_cls", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_vector_envs(vector_cls):
    n, steps = 3, 40
    seeds = [100, 101, 102]
    envs = vector_cls([_make("d2")] * n, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    try:
        assert envs.call("_max_episode_steps") == (40, 40, 40)
        assert envs.get_attr("policy_step") == (0, 0, 0)
        envs.reset(seed=seeds)
        assert envs.get_attr("episode_key") == tuple((0, s) for s in seeds)
        actions = np.stack([_policy_actions(steps, i) for i in range(n)], axis=1)  # (steps, n, 7)
        executed = []
        for t in range(steps):
            _, _, term, _, info = envs.step(actions[t])
            p = info["perturbation"]
            assert info["_perturbation"].all()
            assert p["executed_action"].shape == (n, 7) and p["executed_action"].dtype == np.float32
            assert p["policy_action"].shape == (n, 7)
            np.testing.assert_array_equal(p["policy_action"], actions[t])
            np.testing.assert_array_equal(p["step"], [t] * n)
            np.testing.assert_array_equal(p["active"], [10 <= t < 35] * n)
            np.testing.assert_array_equal(p["window_step"], [t - 10 if 10 <= t < 35 else -1] * n)
            executed.append(p["executed_action"])
        assert term.all()
        executed = np.stack(executed)  # (steps, n, 7)
        for i, s in enumerate(seeds):  # per-env seeds -> the single-env perturbation of that seed
            np.testing.assert_array_equal(executed[:, i], _single_rollout("d2", s, actions[:, i]))
        assert not np.allclose(executed[10:, 0, 3:6], executed[10:, 1, 3:6])

        # NEXT_STEP autoreset: this step only resets (seedless key), no perturbation info
        _, _, _, _, info = envs.step(actions[0])
        assert not info.get("_perturbation", np.zeros(n, bool)).any()
        assert envs.get_attr("policy_step") == (0, 0, 0)
        assert envs.get_attr("episode_key") == ((0, 2**31 + 1),) * n
    finally:
        envs.close()


def test_info_reports_everything_the_wrapper_applied():
    """The overwrite and gripper flags and the noise the wrapper applied reach ``info`` (not dropped)."""
    w = ActionPerturbationWrapper(RecordingEnv(), "d2")
    actions = _policy_actions(HORIZON, 11)
    infos = _rollout(w, actions, seed=4)
    rng = np.random.default_rng(np.random.SeedSequence([0, 4]))  # the wrapper's documented key
    for step, (action, info) in enumerate(zip(actions, infos, strict=True)):
        executed, record = perturb_action(action, step, PERTURBATION_PRESETS["d2"], rng)
        assert bool(info["translation_overridden"]) == record["translation_overridden"] == (10 <= step < 20)
        assert bool(info["gripper_overridden"]) == record["gripper_overridden"] == (10 <= step < 28)
        np.testing.assert_array_equal(info["noise"], record["noise"])
        np.testing.assert_array_equal(info["executed_action"], executed)
