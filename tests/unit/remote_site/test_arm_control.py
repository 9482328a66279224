"""The arm's safety logic with the real youBot limits: limit checks, deadman, programs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S
from remote_site.arm_control import HOLD, PROGRAM, STREAMING, ArmController, ArmLimits, Program

FUZZ = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
LOWER = ARM_LIMITS_RAD[:, 0].copy()
UPPER = ARM_LIMITS_RAD[:, 1].copy()
VEL = ARM_VELOCITY_LIMIT_RAD_S.copy()
LIMITS = ArmLimits(LOWER, UPPER, VEL)
DOF = 5
EPS = 1e-12


def _controller(q0: np.ndarray | None = None, deadman_s: float = 0.2) -> ArmController:
    arm = ArmController(LIMITS, deadman_s=deadman_s)
    arm.reset(np.zeros(DOF) if q0 is None else q0)
    return arm


def _q(*values: float) -> np.ndarray:
    return np.array(values, dtype=float)


def test_real_limits_contain_the_candle_pose_and_are_valid() -> None:
    assert np.all(LOWER < 0.0) and np.all(UPPER > 0.0)
    assert np.all(VEL > 0.0)
    assert LIMITS.position_violation(np.zeros(DOF)) is None


@pytest.mark.parametrize(
    ("lower", "upper", "vel"),
    [
        (UPPER, LOWER, VEL),
        (LOWER, LOWER, VEL),
        (LOWER, UPPER, np.zeros(DOF)),
        (LOWER, UPPER, -VEL),
        (LOWER, UPPER, np.where(np.arange(DOF) == 2, 0.0, 1.0)),
        (np.full(DOF, np.nan), UPPER, VEL),
    ],
)
def test_invalid_arm_limits_raise(lower: np.ndarray, upper: np.ndarray, vel: np.ndarray) -> None:
    with pytest.raises(ValueError):
        ArmLimits(lower, upper, vel)


# --- reset and hold ---------------------------------------------------------------------


def test_reset_holds_at_the_measured_position() -> None:
    q0 = _q(0.1, -0.2, 0.3, -0.4, 0.5)
    arm = _controller(q0)
    assert arm.mode == HOLD
    assert arm.program is None
    np.testing.assert_array_equal(arm.reference_rad, q0)
    np.testing.assert_array_equal(arm.goal_rad, q0)
    q0[0] = 9.0  # the controller keeps its own copy
    assert arm.reference_rad[0] == 0.1
    for k in range(1, 50):
        reference, finished = arm.update(k * 0.01, 0.01)
        assert finished is None
        np.testing.assert_array_equal(reference, [0.1, -0.2, 0.3, -0.4, 0.5])
    assert arm.mode == HOLD


def test_reset_aborts_everything() -> None:
    arm = _controller()
    assert arm.start_program("p", np.array([2.0]), _q(0.5, 0, 0, 0, 0)[None, :], 0.0) is None
    arm.reset(_q(0.2, 0, 0, 0, 0))
    assert arm.mode == HOLD and arm.program is None
    np.testing.assert_array_equal(arm.goal_rad, [0.2, 0, 0, 0, 0])


def test_hold_without_a_program_returns_none_and_freezes_the_goal() -> None:
    arm = _controller()
    assert arm.stream(_q(1.0, 0, 0, 0, 0), 0.0) is None
    arm.update(0.01, 0.01)
    assert arm.hold("test") is None
    assert arm.mode == HOLD
    np.testing.assert_array_equal(arm.goal_rad, arm.reference_rad)
    before = arm.reference_rad.copy()
    arm.update(0.02, 0.01)
    np.testing.assert_array_equal(arm.reference_rad, before)


# --- streaming ----------------------------------------------------------------------------


def test_stream_accepts_in_limit_targets_and_moves_at_the_velocity_limit() -> None:
    arm = _controller()
    target = _q(1.0, -0.5, 0.02, 0.0, -2.0)
    assert arm.stream(target, 0.0) is None
    assert arm.mode == STREAMING
    np.testing.assert_array_equal(arm.goal_rad, target)
    reference, finished = arm.update(0.01, 0.01)
    assert finished is None
    np.testing.assert_allclose(reference, np.clip(target, -VEL * 0.01, VEL * 0.01), atol=EPS)
    # joint 3 (0.02 rad away) and joint 4 (already there) arrive in the first step
    assert reference[2] == pytest.approx(0.012)
    assert reference[3] == 0.0


def test_stream_reaches_the_target_and_stays() -> None:
    arm = _controller()
    target = _q(0.3, 0.2, -0.1, 0.25, -0.3)
    for k in range(100):
        assert arm.stream(target, k * 0.01) is None
        arm.update(k * 0.01, 0.01)
    np.testing.assert_allclose(arm.reference_rad, target, atol=EPS)


@pytest.mark.parametrize("boundary", ["lower", "upper"])
def test_stream_accepts_targets_exactly_on_the_limits(boundary: str) -> None:
    arm = _controller()
    assert arm.stream(LOWER if boundary == "lower" else UPPER, 0.0) is None


@pytest.mark.parametrize("joint", range(DOF))
@pytest.mark.parametrize("side", ["below", "above", "nan"])
def test_stream_rejects_out_of_limit_targets_naming_the_joint(joint: int, side: str) -> None:
    arm = _controller()
    target = np.zeros(DOF)
    target[joint] = {"below": LOWER[joint] - 1e-6, "above": UPPER[joint] + 1e-6, "nan": math.nan}[side]
    reason = arm.stream(target, 0.0)
    assert reason is not None
    assert f"joint {joint + 1}" in reason
    assert "limit" in reason
    assert arm.mode == HOLD
    np.testing.assert_array_equal(arm.goal_rad, np.zeros(DOF))
    arm.update(0.01, 0.01)
    np.testing.assert_array_equal(arm.reference_rad, np.zeros(DOF))


def test_rejected_stream_keeps_the_previous_streaming_goal() -> None:
    arm = _controller()
    good = _q(0.5, 0, 0, 0, 0)
    assert arm.stream(good, 0.0) is None
    assert arm.stream(_q(0, 0, 99.0, 0, 0), 0.05) is not None
    assert arm.mode == STREAMING
    np.testing.assert_array_equal(arm.goal_rad, good)


@pytest.mark.parametrize("n", [0, 4, 6])
def test_targets_with_the_wrong_number_of_joints_are_rejected(n: int) -> None:
    arm = _controller()
    assert arm.stream(np.zeros(n), 0.0) is not None
    assert arm.mode == HOLD


# --- the deadman ------------------------------------------------------------------------


def test_deadman_holds_when_targets_stop_coming() -> None:
    arm = _controller()
    assert arm.stream(_q(2.0, 1.0, 1.0, 1.0, 2.0), 0.0) is None
    for k in range(1, 21):  # up to and including exactly deadman_s: still streaming
        arm.update(k * 0.01, 0.01)
        assert arm.mode == STREAMING, k
    moved = arm.reference_rad.copy()
    assert np.all(moved > 0.1)
    arm.update(0.21, 0.01)
    assert arm.mode == HOLD
    stopped = arm.reference_rad.copy()
    np.testing.assert_array_equal(arm.goal_rad, stopped)
    for k in range(22, 60):
        reference, _ = arm.update(k * 0.01, 0.01)
        np.testing.assert_array_equal(reference, stopped)


def test_each_new_target_resets_the_deadman() -> None:
    arm = _controller(deadman_s=0.05)
    for k in range(100):
        t = k * 0.02
        assert arm.stream(_q(0.5, 0, 0, 0, 0), t) is None
        arm.update(t + 0.01, 0.01)
        assert arm.mode == STREAMING
    arm.update(99 * 0.02 + 0.06, 0.01)
    assert arm.mode == HOLD


def test_streaming_resumes_after_the_deadman() -> None:
    arm = _controller()
    arm.stream(_q(0.5, 0, 0, 0, 0), 0.0)
    arm.update(1.0, 0.01)
    assert arm.mode == HOLD
    assert arm.stream(_q(0.5, 0, 0, 0, 0), 1.0) is None
    assert arm.mode == STREAMING
    before = arm.reference_rad.copy()
    arm.update(1.01, 0.01)
    assert arm.reference_rad[0] > before[0]


def test_the_deadman_does_not_touch_a_running_program() -> None:
    arm = _controller()
    assert arm.start_program("p", np.array([3.0]), _q(1.0, 0, 0, 0, 0)[None, :], 0.0) is None
    arm.update(1.0, 0.01)  # long after any streaming target
    assert arm.mode == PROGRAM


# --- programs -----------------------------------------------------------------------------


def test_accepted_program_follows_linear_interpolation_and_finishes_once() -> None:
    start = 5.0
    q0 = _q(0.1, 0.0, 0.0, 0.0, 0.0)
    arm = _controller(q0)
    times = np.array([1.0, 2.0, 2.5])
    waypoints = np.array(
        [
            [0.5, 0.5, 0.0, 0.0, 0.0],
            [0.5, 0.5, -0.5, 0.5, 1.0],
            [0.0, 0.4, -0.5, 0.5, 1.25],
        ]
    )
    assert arm.start_program("wave", times, waypoints, start) is None
    assert arm.mode == PROGRAM
    assert arm.program is not None and arm.program.program_id == "wave"
    assert arm.program.duration_s == 2.5
    all_times, path = np.concatenate([[0.0], times]), np.vstack([q0, waypoints])
    finished_at = []
    dt = 0.01
    for k in range(1, 400):
        now = start + k * dt
        reference, finished = arm.update(now, dt)
        expected = np.array([np.interp(min(k * dt, 2.5), all_times, path[:, j]) for j in range(DOF)])
        np.testing.assert_allclose(reference, expected, atol=1e-9, err_msg=f"t={k * dt:.2f}")
        if finished is not None:
            finished_at.append(k)
            assert finished.program_id == "wave"
    assert finished_at == [250]
    assert arm.mode == HOLD and arm.program is None
    np.testing.assert_allclose(arm.reference_rad, waypoints[-1], atol=1e-12)
    np.testing.assert_allclose(arm.goal_rad, waypoints[-1], atol=1e-12)


def test_a_program_is_done_only_when_the_reference_has_arrived_even_if_time_ran_ahead() -> None:
    # A loaded host drops physics time: the program's clock runs ahead of the servo ticks.
    arm = _controller(np.zeros(DOF))
    goal = _q(0.9 * VEL[0], 0.0, 0.0, 0.0, 0.0)  # one second at the velocity limit
    assert arm.start_program("late", np.array([1.0]), goal[None, :], 0.0) is None
    dt, now, finished = 0.002, 0.0, None
    while finished is None:
        now += 3 * dt  # three ticks of wall time per tick of the servo
        _reference, finished = arm.update(now, dt)
        if now >= 1.0 and finished is None:
            assert not np.allclose(arm.reference_rad, goal)  # time is up but the arm is not there: not done
        assert now < 10.0
    np.testing.assert_allclose(arm.reference_rad, goal, atol=1e-9)
    # The next program starts from where the arm really is: its first segment is feasible.
    assert arm.start_program("next", np.array([0.3, 1.3]), np.vstack([goal, np.zeros(DOF)]), now) is None


def test_waypoints_are_reached_at_their_times() -> None:
    arm = _controller()
    times = np.array([1.0, 3.0])
    waypoints = np.array([[0.4, 0, 0, 0, 0], [0.4, 0.9, 0, 0, 0]])
    assert arm.start_program("p", times, waypoints, 0.0) is None
    program = arm.program
    np.testing.assert_allclose(program.position_at(1.0), waypoints[0])
    np.testing.assert_allclose(program.position_at(2.0), [0.4, 0.45, 0, 0, 0])
    np.testing.assert_allclose(program.position_at(3.0), waypoints[1])
    np.testing.assert_allclose(program.position_at(10.0), waypoints[1])
    np.testing.assert_allclose(program.position_at(-5.0), np.zeros(DOF))


def test_program_position_at_is_relative_to_its_start() -> None:
    program = Program("p", np.array([0.0, 2.0]), np.array([np.zeros(DOF), np.ones(DOF)]), started_s=100.0)
    assert program.duration_s == 2.0
    np.testing.assert_allclose(program.position_at(101.0), np.full(DOF, 0.5))


def test_stream_is_refused_while_a_program_runs() -> None:
    arm = _controller()
    assert arm.start_program("pick-3", np.array([2.0]), _q(0.5, 0, 0, 0, 0)[None, :], 0.0) is None
    reason = arm.stream(_q(0.1, 0, 0, 0, 0), 0.5)
    assert reason is not None and "pick-3" in reason
    assert arm.mode == PROGRAM
    arm.update(0.5, 0.01)
    assert arm.mode == PROGRAM


def test_stream_is_accepted_again_after_the_program_finished() -> None:
    arm = _controller()
    assert arm.start_program("p", np.array([0.5]), _q(0.2, 0, 0, 0, 0)[None, :], 0.0) is None
    arm.update(0.5, 0.5)
    assert arm.mode == HOLD
    assert arm.stream(_q(0.0, 0, 0, 0, 0), 0.6) is None


@pytest.mark.parametrize("joint", range(DOF))
def test_program_with_an_out_of_limit_waypoint_is_rejected(joint: int) -> None:
    arm = _controller()
    bad = np.zeros(DOF)
    bad[joint] = UPPER[joint] + 0.01
    waypoints = np.array([np.full(DOF, 0.01), bad, np.zeros(DOF)])
    reason = arm.start_program("p", np.array([10.0, 20.0, 30.0]), waypoints, 0.0)
    assert reason is not None
    assert "waypoint 1" in reason and f"joint {joint + 1}" in reason
    assert arm.mode == HOLD and arm.program is None


def test_program_too_fast_is_rejected_naming_segment_and_joint() -> None:
    arm = _controller()
    times = np.array([2.0, 2.1])
    waypoints = np.array([[0.5, 0, 0, 0, 0], [0.5, 0, 1.0, 0, 0]])  # joint 3: 1 rad in 0.1 s
    reason = arm.start_program("fast", times, waypoints, 0.0)
    assert reason is not None
    assert "segment 1" in reason and "joint 3" in reason
    assert "10.000 rad/s" in reason and f"{VEL[2]:.3f}" in reason
    assert arm.mode == HOLD and arm.program is None


def test_program_too_fast_in_the_first_segment_is_segment_0() -> None:
    arm = _controller()
    reason = arm.start_program("fast", np.array([0.5]), _q(0, 0, 0, 0, 1.0)[None, :], 0.0)
    assert reason is not None and "segment 0" in reason and "joint 5" in reason


@pytest.mark.parametrize(("factor", "accepted"), [(1.0, True), (1.0005, True), (1.01, False), (2.0, False)])
def test_velocity_feasibility_tolerance(factor: float, accepted: bool) -> None:
    arm = _controller()
    duration = 1.0
    waypoint = VEL * duration * factor * 0.5  # half a second of motion in a 0.5 s segment
    waypoint = np.minimum(waypoint, UPPER)
    reason = arm.start_program("p", np.array([0.5]), waypoint[None, :], 0.0)
    assert (reason is None) is accepted, reason


def test_first_waypoint_at_t0_away_from_the_arm_is_rejected() -> None:
    arm = _controller(_q(0.1, 0, 0, 0, 0))
    reason = arm.start_program("p", np.array([0.0, 1.0]), np.array([np.zeros(DOF), np.zeros(DOF)]), 0.0)
    assert reason is not None and "t=0" in reason
    assert arm.mode == HOLD


def test_first_waypoint_at_t0_where_the_arm_is_is_accepted() -> None:
    q0 = _q(0.1, 0.2, 0, 0, 0)
    arm = _controller(q0)
    assert arm.start_program("p", np.array([0.0, 1.0]), np.array([q0, _q(0.1, 0.2, 0.5, 0, 0)]), 0.0) is None
    assert arm.mode == PROGRAM


def test_first_waypoint_at_t0_within_the_tolerance_is_accepted() -> None:
    arm = _controller()
    near = np.full(DOF, 1e-4)
    assert arm.start_program("p", np.array([0.0, 2.0]), np.array([near, np.full(DOF, 0.5)]), 0.0) is None


def test_rejected_program_does_not_stop_streaming() -> None:
    arm = _controller()
    assert arm.stream(_q(0.5, 0, 0, 0, 0), 0.0) is None
    assert arm.start_program("p", np.array([0.1]), _q(0, 0, 2.0, 0, 0)[None, :], 0.0) is not None
    assert arm.mode == STREAMING
    np.testing.assert_array_equal(arm.goal_rad, [0.5, 0, 0, 0, 0])


def test_program_starts_from_the_reference_not_from_zero() -> None:
    arm = _controller()
    arm.stream(_q(0.5, 0, 0, 0, 0), 0.0)
    for k in range(1, 11):
        arm.update(k * 0.01, 0.01)
    reference = arm.reference_rad.copy()
    assert reference[0] == pytest.approx(0.1)
    assert arm.start_program("p", np.array([1.0]), np.zeros(DOF)[None, :], 0.1) is None
    np.testing.assert_array_equal(arm.program.positions_rad[0], reference)
    np.testing.assert_allclose(arm.update(0.15, 0.05)[0], [0.095, 0, 0, 0, 0], atol=1e-12)


def test_hold_during_a_program_returns_the_aborted_program() -> None:
    arm = _controller()
    assert arm.start_program("long", np.array([4.0]), _q(1.0, 0, 0, 0, 0)[None, :], 0.0) is None
    for k in range(1, 101):
        arm.update(k * 0.01, 0.01)
    aborted = arm.hold("operator stop")
    assert aborted is not None and aborted.program_id == "long"
    assert arm.mode == HOLD and arm.program is None
    stopped = arm.reference_rad.copy()
    assert stopped[0] == pytest.approx(0.25)
    for k in range(101, 200):
        reference, finished = arm.update(k * 0.01, 0.01)
        assert finished is None  # an aborted program never reports finished
        np.testing.assert_array_equal(reference, stopped)
    assert arm.hold("again") is None


def test_progress_goes_from_0_to_1() -> None:
    arm = _controller()
    assert arm.progress(0.0) == 1.0  # nothing running
    assert arm.start_program("p", np.array([1.0, 2.0]), np.array([np.full(DOF, 0.2), np.full(DOF, 0.4)]), 10.0) is None
    assert arm.progress(9.0) == 0.0
    assert arm.progress(10.0) == 0.0
    assert arm.progress(10.5) == pytest.approx(0.25)
    assert arm.progress(11.0) == pytest.approx(0.5)
    values = []
    for k in range(1, 201):
        now = 10.0 + k * 0.01
        values.append(arm.progress(now))
        arm.update(now, 0.01)
    assert values == sorted(values)
    assert values[-1] == pytest.approx(1.0)
    assert arm.progress(12.5) == 1.0


def test_zero_duration_program_at_the_current_position_finishes_immediately() -> None:
    arm = _controller()
    assert arm.start_program("noop", np.array([0.0]), np.zeros(DOF)[None, :], 1.0) is None
    _, finished = arm.update(1.0, 0.01)
    assert finished is not None and finished.program_id == "noop"
    assert arm.mode == HOLD


# --- invariants under random use ------------------------------------------------------------

joint_values = st.floats(-4.0, 4.0)
targets = st.lists(joint_values, min_size=DOF, max_size=DOF).map(np.array)
actions = st.one_of(
    st.tuples(st.just("stream"), targets),
    st.tuples(st.just("program"), st.lists(st.tuples(st.floats(0.0, 3.0), targets), min_size=1, max_size=3)),
    st.tuples(st.just("hold"), st.none()),
    st.tuples(st.just("wait"), st.integers(1, 20)),
)


@given(
    start=st.lists(st.floats(0.0, 1.0), min_size=DOF, max_size=DOF).map(
        lambda u: LOWER + np.array(u) * (UPPER - LOWER)
    ),
    plan=st.lists(actions, min_size=1, max_size=8),
    dt=st.floats(1e-3, 0.05),
)
@FUZZ
def test_reference_never_moves_too_fast_nor_leaves_the_limits(start: np.ndarray, plan: list, dt: float) -> None:
    arm = _controller(start)
    now = 0.0
    reference = arm.reference_rad.copy()
    finished_ids: list[str] = []
    for i, (kind, arg) in enumerate(plan):
        if kind == "stream":
            was_program = arm.mode == PROGRAM
            reason = arm.stream(arg, now)
            inside = bool(np.all((LOWER <= arg) & (arg <= UPPER)))
            assert (reason is None) == (inside and not was_program), reason
            assert arm.mode == (PROGRAM if was_program else STREAMING if inside else arm.mode)
        elif kind == "program":
            steps = np.cumsum([t for t, _ in arg])
            reason = arm.start_program(f"p{i}", steps, np.array([q for _, q in arg]), now)
            if reason is None:
                assert arm.mode == PROGRAM
        elif kind == "hold":
            arm.hold("fuzz")
            assert arm.mode == HOLD
        ticks = arg if kind == "wait" else 3
        for _ in range(ticks):
            now += dt
            new, finished = arm.update(now, dt)
            assert np.all(np.abs(new - reference) <= VEL * dt * (1 + 1e-9) + EPS)
            assert np.all(new >= LOWER) and np.all(new <= UPPER)
            reference = new.copy()
            if finished is not None:
                finished_ids.append(finished.program_id)
    assert len(finished_ids) == len(set(finished_ids))  # each program reports finished at most once


@given(
    goal=targets,
    dt=st.floats(1e-3, 0.1),
    steps=st.integers(1, 50),
)
@settings(FUZZ, max_examples=100)
def test_streaming_a_reachable_goal_converges_at_full_speed(goal: np.ndarray, dt: float, steps: int) -> None:
    goal = np.clip(goal, LOWER, UPPER)
    arm = _controller()
    assert arm.stream(goal, 0.0) is None
    for k in range(1, steps + 1):
        reference, _ = arm.update(k * dt * 1e-3, dt)  # stay inside the deadman
        expected = np.sign(goal) * np.minimum(np.abs(goal), VEL * dt * k)
        np.testing.assert_allclose(reference, expected, atol=1e-9)


def test_a_paused_program_stays_paused_when_the_operator_is_reported_silent_again() -> None:
    # The driver hears of a silent operator twice (heartbeat, then liveliness): the second
    # must not drop the paused program without a word, it must stay resumable.
    arm = _controller()
    assert arm.start_program("p", np.array([3.0]), _q(1.0, 0, 0, 0, 0)[None, :], 0.0) is None
    arm.update(0.5, 0.5)
    assert arm.pause(0.5, "operator silent") is True
    assert arm.pause(0.7, "operator silent") is False
    assert arm.program is not None and arm.program.program_id == "p" and arm.paused_at_s == 0.5
    assert arm.resume(1.0) is True and arm.mode == PROGRAM
