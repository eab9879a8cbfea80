"""Scripted LIBERO expert: succeeds from fixed initial states (physics only, no rendering)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lerobot_dsvla.experts import (
    SUPPORTED_TASKS,
    ExpertParams,
    MissedApproach,
    ScriptedExpert,
    raw_env_of,
    supports,
)
from lerobot_dsvla.experts.missed_approach import LANDED_HEIGHT
from lerobot_dsvla.experts.pick_place import Phase

SETTLE_STEPS = 10  # LeRobot's LiberoEnv no-ops after each reset


def test_supports_and_unsupported_goal() -> None:
    assert supports("libero_object", 0)
    assert not supports("libero_object", 999)
    assert not supports("no_such_suite", 0)
    with pytest.raises(ValueError, match="pick-and-place"):
        ScriptedExpert([["open", "wooden_cabinet_1_middle_region"]])
    with pytest.raises(ValueError, match="turnon"):
        ScriptedExpert([["in", "a_1", "b_1"], ["turnon", "flat_stove_1"]])


def test_expert_params_reject_leads_out_of_range() -> None:
    with pytest.raises(ValueError, match=r"grasp_lead must be in \[0, 0.05\] metres, got -0.01"):
        ExpertParams(grasp_lead=-0.01)
    with pytest.raises(ValueError, match="release_lead must be in"):
        ExpertParams(release_lead=float("nan"))
    assert ExpertParams(grasp_lead=0.05, release_lead=0.02).release_lead == 0.02


def test_expert_params_reject_a_negative_descent_cone() -> None:
    with pytest.raises(ValueError, match=r"descent_cone must be a finite slope >= 0 .* got -1.0"):
        ExpertParams(descent_cone=-1.0)
    with pytest.raises(ValueError, match="descent_cone"):
        ExpertParams(descent_cone=float("inf"))


def test_descent_cone_raises_the_goal_while_off_the_grasp_axis() -> None:
    params = ExpertParams(descent_cone=6.0, grasp_lead=0.01)
    expert = ScriptedExpert([["in", "a_1", "b_1"]], params)
    grasp = np.array([0.1, -0.2, 0.05])
    # On the axis, or within tol_fine of it: the goal is the lead below the grasp point.
    for off in (0.0, params.tol_fine * 0.99):
        goal = expert.descent_goal(grasp + np.array([off, 0.0, 0.04]), grasp)
        np.testing.assert_allclose(goal, grasp - [0, 0, params.grasp_lead])
    # 1 cm off: raised by (0.01 - tol_fine) * 6, horizontally still at the grasp point.
    goal = expert.descent_goal(grasp + np.array([0.0, 0.01, 0.04]), grasp)
    np.testing.assert_allclose(goal, grasp + [0, 0, 6.0 * (0.01 - params.tol_fine) - params.grasp_lead])
    # Far off: raised by the hover height at most.
    goal = expert.descent_goal(grasp + np.array([0.1, 0.0, 0.0]), grasp)
    np.testing.assert_allclose(goal, grasp + [0, 0, params.hover_height - params.grasp_lead])
    # Off: straight at the lead point however far off.
    straight = ScriptedExpert([["in", "a_1", "b_1"]], ExpertParams(grasp_lead=0.01))
    np.testing.assert_allclose(straight.descent_goal(grasp + [0.1, 0, 0], grasp), grasp - [0, 0, 0.01])


def test_expert_params_reject_a_bad_place_funnel_or_release_radius() -> None:
    with pytest.raises(ValueError, match=r"place_funnel must be a finite slope >= 0 .* got -0.5"):
        ExpertParams(place_funnel=-0.5)
    with pytest.raises(ValueError, match=r"release_radius must be in \[0, 0.05\] metres .* got 0.08"):
        ExpertParams(release_radius=0.08)
    with pytest.raises(ValueError, match="release_radius"):
        ExpertParams(release_radius=float("nan"))
    assert ExpertParams(place_funnel=1.5, release_radius=0.05).release_radius == 0.05


def test_place_funnel_lowers_the_carry_goal_as_the_end_effector_closes_in() -> None:
    params = ExpertParams(place_funnel=1.5, release_lead=0.02)
    expert = ScriptedExpert([["in", "a_1", "b_1"]], params)
    release, carry_z = np.array([0.02, 0.26, 0.215]), 0.255
    lowered = release - [0, 0, params.release_lead]
    # Within tol_coarse of the place point horizontally: the lowered goal, whatever the height.
    np.testing.assert_allclose(expert.lowering_goal(release + [0.01, 0, 0.04], release, carry_z), lowered)
    # 2 cm off: (0.02 - tol_coarse) * 1.5 above it, horizontally at the place point.
    goal = expert.lowering_goal(release + [0.0, -0.02, 0.04], release, carry_z)
    np.testing.assert_allclose(goal, lowered + [0, 0, 1.5 * (0.02 - params.tol_coarse)])
    # Far off: the carry height, never above it.
    np.testing.assert_allclose(expert.lowering_goal(release + [0.2, 0, 0.04], release, carry_z)[2], carry_z)
    # No funnel: the carry height however close.
    straight = ScriptedExpert([["in", "a_1", "b_1"]], ExpertParams(release_lead=0.02))
    np.testing.assert_allclose(straight.lowering_goal(release, release, carry_z), [*release[:2], carry_z])


@pytest.mark.parametrize("distance", [0.0, -0.01, 0.051, float("nan")])
def test_missed_approach_rejects_a_distance_out_of_range(distance: float) -> None:
    with pytest.raises(ValueError, match=r"distance must be in \(0, 0.05\] metres past the grasp point"):
        MissedApproach([["in", "a_1", "b_1"]], ExpertParams(), distance)


def test_raw_env_of_rejects_unbuilt_env() -> None:
    class Unbuilt:
        _env = None

    with pytest.raises(ValueError, match="reset"):
        raw_env_of(Unbuilt())


def _physics_env(suite_name: str, task_id: int) -> tuple[Any, np.ndarray]:
    """hf-libero's ControlEnv without cameras: the expert reads only state, so skip rendering."""
    from lerobot_dsvla.envs.libero_setup import prepare_libero

    prepare_libero()
    from lerobot.envs.libero import get_task_init_states
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    suite = benchmark.get_benchmark_dict()[suite_name]()
    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = ControlEnv(
        bddl_file_name=bddl,
        use_camera_obs=False,
        has_offscreen_renderer=False,
        control_freq=20,
        hard_reset=False,
    )
    env.reset()
    return env, get_task_init_states(suite, task_id)


def _run_episodes(
    suite_name: str,
    task_id: int,
    init_states: list[int],
    max_steps: int = 400,
    params: ExpertParams | None = None,
    on_step: Callable[[ScriptedExpert, dict, Phase, np.ndarray], np.ndarray] | None = None,
) -> list[int | None]:
    """Run the expert from each initial state and return each episode's length (None: it failed).

    ``on_step(expert, obs, phase, action)``, if given, sees every step's observation, the phase the
    expert acted in and its action, and returns the action to execute.
    """
    env, states = _physics_env(suite_name, task_id)
    lengths: list[int | None] = []
    try:
        for k in init_states:
            env.reset()
            obs = env.set_init_state(states[k % len(states)])
            for _ in range(SETTLE_STEPS):
                obs, *_ = env.step([0, 0, 0, 0, 0, 0, -1])
            expert = ScriptedExpert.from_env(env, params)
            length = None
            for step in range(max_steps):
                phase = expert.phase
                action = expert.act(obs)
                assert action.shape == (7,) and action.dtype == np.float32
                assert np.all(np.abs(action) <= 1.0) and np.all(action[3:6] == 0.0)
                if on_step is not None:
                    action = on_step(expert, obs, phase, action)
                obs, *_ = env.step(action)
                if env.check_success():
                    length = step + 1
                    break
            lengths.append(length)
    finally:
        env.close()
    return lengths


@pytest.mark.libero
def test_expert_solves_libero_object_task0(libero_assets: Path) -> None:
    lengths = _run_episodes("libero_object", 0, [0, 1])
    assert all(n is not None for n in lengths), lengths


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.parametrize(
    ("suite", "task_id"), [(suite, task_id) for suite, ids in SUPPORTED_TASKS.items() for task_id in ids]
)
def test_expert_solves_supported_tasks(libero_assets: Path, suite: str, task_id: int) -> None:
    lengths = _run_episodes(suite, task_id, list(range(5)), max_steps=520)
    assert sum(n is not None for n in lengths) >= 4, lengths


@pytest.mark.libero
def test_expert_with_leads_aims_below_its_grasp_and_release_points_and_acts_as_it_passes(
    libero_assets: Path,
) -> None:
    lead = 0.02
    env, states = _physics_env("libero_object", 0)
    try:
        env.reset()
        obs = env.set_init_state(states[0])
        for _ in range(SETTLE_STEPS):
            obs, *_ = env.step([0, 0, 0, 0, 0, 0, -1])
        expert = ScriptedExpert.from_env(env, ExpertParams(grasp_lead=lead, release_lead=lead))
        params = expert.params
        aims: list[float] = []
        closed_at, success, lowest = None, False, np.inf
        lowering_goals: list[float] = []
        opened_z = None
        for _ in range(400):
            phase, eef = expert.phase, np.asarray(obs["robot0_eef_pos"], dtype=float)
            action = expert.act(obs)
            grasp = expert.grasp_point(obs)
            if phase is Phase.DESCEND and expert.phase is Phase.DESCEND:
                to_aim = grasp - np.array([0.0, 0.0, lead]) - eef
                command = params.action_scale * action[:3]
                aims.append(command @ to_aim / (np.linalg.norm(command) * np.linalg.norm(to_aim)))
                lowest = min(lowest, (eef + command)[2] - grasp[2])
            if phase is Phase.DESCEND and expert.phase is Phase.CLOSE:
                closed_at = eef - grasp
            if phase is Phase.LOWER:
                lowering_goals.append(eef[2] + params.action_scale * action[2])
                if expert.phase is Phase.OPEN:
                    opened_z = eef[2]
            obs, *_ = env.step(action)
            if env.check_success():
                success = True
                break
    finally:
        env.close()
    assert success
    # Every descending command points at the aim point below the grasp point.
    assert len(aims) > 2 and min(aims) > 0.999, aims
    assert lowest < -lead / 2, f"the descent never commanded a goal below the grasp point ({lowest:+.4f} m)"
    # Closed once level with the grasp point (or below it), not short of it.
    assert closed_at is not None and closed_at[2] < params.tol_fine, closed_at
    assert np.linalg.norm(closed_at[:2]) < params.tol_fine
    # Lowering aims below the release point: its goals reach well below where the gripper opened
    # (without a lead they stay above the release point, at most tol_coarse below the opening height).
    assert opened_z is not None and lowering_goals
    assert opened_z - min(lowering_goals) > params.tol_coarse + 0.003, (opened_z, min(lowering_goals))


def _pushed_descents(params: ExpertParams, init_states: list[int], push: float = 0.35) -> tuple[list, list]:
    """Run the expert with its executed motion pushed sideways (+x, ``push`` action units) for the first
    15 steps of every descent, as an unlucky policy or a perturbation would.

    Returns:
        Per episode whether it succeeded, and for every DESCEND step the end effector's horizontal
        distance from the grasp point's vertical, its height above the object's top and the
        commanded vertical motion (action units).
    """
    steps: list[tuple[float, float, float]] = []
    episode: dict[str, Any] = {"expert": None, "descending": 0}  # DESCEND steps of this episode's expert

    def push_while_descending(
        expert: ScriptedExpert, obs: dict, phase: Phase, action: np.ndarray
    ) -> np.ndarray:
        if episode["expert"] is not expert:
            episode.update(expert=expert, descending=0)
        if phase is Phase.DESCEND:
            eef, grasp = np.asarray(obs["robot0_eef_pos"], dtype=float), expert.grasp_point(obs)
            above_top = eef[2] - (grasp[2] + params.grasp_depth)
            steps.append((float(np.linalg.norm(eef[:2] - grasp[:2])), float(above_top), float(action[2])))
            episode["descending"] += 1
            if episode["descending"] <= 15:
                action[0] = np.clip(action[0] + push, -1.0, 1.0)
        return action

    lengths = _run_episodes("libero_object", 0, init_states, params=params, on_step=push_while_descending)
    return [n is not None for n in lengths], steps


@pytest.mark.libero
def test_descent_cone_stops_descending_onto_the_object_top_while_off_axis(libero_assets: Path) -> None:
    """Pushed off the can's axis while descending, the straight descent drives the open fingers down
    onto the can's rim; inside the cone the expert stays above the can until it is back over the axis,
    and still grasps."""
    off_axis, near_top = 0.012, 0.02  # further off than this, the open fingers land on the can's rim

    def over_rim(steps: list) -> list:
        return [
            (round(xy, 4), round(dz, 4)) for xy, dz, vz in steps if xy > off_axis and dz < near_top and vz < 0
        ]

    # The quickstart's expert (a 2 cm grasp lead), with and without its cone.
    straight_ok, straight = _pushed_descents(ExpertParams(grasp_lead=0.02), [0, 1])
    cone_ok, cone = _pushed_descents(ExpertParams(grasp_lead=0.02, descent_cone=9.0), [0, 1])
    assert all(cone_ok), cone_ok
    assert over_rim(straight), ("the straight descent never drove down over the rim", straight_ok)
    assert max(xy for xy, *_ in cone) > 1.5 * off_axis, "the push never took the cone run off the axis"
    assert not over_rim(cone), over_rim(cone)


def _hesitant_carries(params: ExpertParams, init_states: list[int]) -> tuple[list[bool], list, list]:
    """Run the expert with its horizontal motion slowed to a third within 5 cm of the release point, as
    a hesitant policy would close in.

    Returns:
        Per episode whether it succeeded; for every carry step over the target (ABOVE_TARGET or
        LOWER) the end effector's horizontal distance from the release point, its height above it
        and the commanded vertical motion (action units); and per release the horizontal distance.
    """
    steps: list[tuple[float, float, float]] = []
    releases: list[float] = []

    def slow_over_target(expert: ScriptedExpert, obs: dict, phase: Phase, action: np.ndarray) -> np.ndarray:
        if phase in (Phase.ABOVE_TARGET, Phase.LOWER):
            eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
            release, _ = expert.release_point(obs)
            xy = float(np.linalg.norm(eef[:2] - release[:2]))
            steps.append((xy, float(eef[2] - release[2]), float(action[2])))
            if expert.phase is Phase.OPEN:
                releases.append(xy)
            if xy < 0.05:
                action[:2] /= 3.0
        return action

    lengths = _run_episodes("libero_object", 0, init_states, params=params, on_step=slow_over_target)
    return [n is not None for n in lengths], steps, releases


@pytest.mark.libero
def test_place_funnel_lowers_while_closing_in_and_releases_within_its_radius(libero_assets: Path) -> None:
    """Approaching the basket slowly, the straight carry stays at its height until it is within
    tol_coarse of the place point (its corrections of an overshoot command a few millimetres); with the
    funnel it is already going down by centimetres 1.2-3 cm out, and it opens
    at the release height within the release radius, inside the basket."""
    params = ExpertParams(grasp_lead=0.02, release_lead=0.02, descent_cone=9.0)
    funnel = ExpertParams(
        grasp_lead=0.02, release_lead=0.02, descent_cone=9.0, place_funnel=1.5, release_radius=0.025
    )
    straight_ok, straight, _ = _hesitant_carries(params, [0, 1])
    funnel_ok, funneled, releases = _hesitant_carries(funnel, [0, 1])
    assert all(straight_ok) and all(funnel_ok), (straight_ok, funnel_ok)

    def downward_in_band(steps: list) -> list[bool]:
        """Per step 1.2-3 cm out and above the release point: whether it commands over 1 cm down."""
        return [
            vz * params.action_scale < -0.01
            for xy, dz, vz in steps
            if params.tol_coarse < xy < 0.03 and dz > 0
        ]

    straight_band, funnel_band = downward_in_band(straight), downward_in_band(funneled)
    assert straight_band and funnel_band, "no carry step passed 1.2-3 cm from the release point"
    assert not any(straight_band), straight_band
    assert np.mean(funnel_band) > 0.5, funnel_band
    assert len(releases) == 2 and max(releases) < funnel.release_radius, releases


QUICKSTART_EXPERT = ExpertParams(
    grasp_lead=0.02, release_lead=0.02, descent_cone=9.0, place_funnel=1.5, release_radius=0.025
)


@pytest.mark.libero
@pytest.mark.parametrize("distance", [0.015, 0.03])
def test_missed_approach_lands_on_the_object_top_past_it_and_the_expert_recovers(
    libero_assets: Path, distance: float
) -> None:
    """The miss brings the open fingers down onto the can's top beyond the grasp point along the arm's
    approach, as a policy that misjudges the can does, and hands over there; the expert, labelling
    every step, commands the arm up from there and then grasps and places the can."""
    env, states = _physics_env("libero_object", 0)
    try:
        for k in (0, 1):
            env.reset()
            obs = env.set_init_state(states[k])
            for _ in range(SETTLE_STEPS):
                obs, *_ = env.step([0, 0, 0, 0, 0, 0, -1])
            expert = ScriptedExpert.from_env(env, QUICKSTART_EXPERT)
            miss = MissedApproach.from_env(env, QUICKSTART_EXPERT, distance)
            start = np.asarray(obs["robot0_eef_pos"], dtype=float)
            grasp = expert.grasp_point(obs)
            np.testing.assert_allclose(np.linalg.norm(miss.miss_point[:2] - grasp[:2]), distance, rtol=1e-6)
            handover, success, labels_after = None, False, []
            for step in range(400):
                label = expert.act(obs)
                driven = miss.act(obs)
                eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
                if driven is None and handover is None:
                    handover = (step, eef, expert.grasp_point(obs), expert.object_top(obs))
                if handover is not None and step < handover[0] + 3:
                    labels_after.append(float(label[2]))
                obs, *_ = env.step(label if driven is None else driven)
                if env.check_success():
                    success = True
                    break
            assert handover is not None, "the miss never handed over"
            _, eef, grasp, top = handover
            past = eef[:2] - grasp[:2]
            approach = (grasp[:2] - start[:2]) / np.linalg.norm(grasp[:2] - start[:2])
            # Down at the can's top (not at grasp height beside it), more than a centimetre past its
            # axis, on the far side along the approach.
            assert top - 0.01 < eef[2] < top + LANDED_HEIGHT, (eef, top)
            assert np.linalg.norm(past) > 0.01 and past @ approach > 0.005, past
            assert miss.act(obs) is None and not miss.driving  # handed over for good
            assert min(labels_after) > 0.2, labels_after  # the expert's label: up, off the can's top
            assert success, f"initial state {k}: the expert did not recover from the miss"
    finally:
        env.close()
