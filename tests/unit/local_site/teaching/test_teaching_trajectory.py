"""Taught poses -> timed joint trajectories: limits, straight lines, collisions, refusals."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S, ArmKinematics
from common.transforms import matrix_from_quat, quat_from_matrix
from remote_site.world import SCENE_MJCF
from local_site.teaching.collision import CollisionChecker, scene_obstacles
from local_site.teaching.ik import ArmIk
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ
from local_site.teaching.trajectory import (
    ARM_ACCELERATION_LIMIT_RAD_S2,
    PlanError,
    PlannerConfig,
    TrajectoryPlanner,
    joint_accelerations_rad_s2,
)
from remote_site.arm_control import ArmController, ArmLimits

# tool down, tipped 30 deg forward (away from the robot): reachable just above the table
TILTED_WXYZ = quat_from_matrix(pin.utils.rotate("y", -np.radians(30.0)) @ matrix_from_quat(TOOL_DOWN_WXYZ))
SQUARE_M = np.array([[0.40, -0.08, 0.18], [0.46, -0.08, 0.18], [0.46, 0.08, 0.18], [0.40, 0.08, 0.16]])
CANDLE = np.zeros(5)


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def planner(kin: ArmKinematics) -> TrajectoryPlanner:
    return TrajectoryPlanner(
        kinematics=kin, ik=ArmIk(kin), collisions=CollisionChecker(kin, scene_obstacles(SCENE_MJCF))
    )


@pytest.fixture(scope="module")
def square(planner: TrajectoryPlanner):
    return planner.plan(SQUARE_M, [TILTED_WXYZ] * 4, start_q_rad=CANDLE)


def test_a_feasible_path_has_no_problems_and_the_driver_accepts_it(square) -> None:
    assert square.ok, square.problems
    assert square.attitude_residual_deg.shape == (4,)
    assert np.all(square.attitude_residual_deg < 10.0)  # off-axis points need a little yaw
    trajectory = square.to_joint_trajectory("square")
    assert trajectory.time_from_start_s[0] > 0
    trajectory.check()
    controller = ArmController(
        ArmLimits(ARM_LIMITS_RAD[:, 0].copy(), ARM_LIMITS_RAD[:, 1].copy(), ARM_VELOCITY_LIMIT_RAD_S.copy())
    )
    controller.reset(CANDLE)
    assert controller.start_program("square", trajectory.time_from_start_s, trajectory.position_rad, 0.0) is None


@pytest.mark.parametrize("speed_scale", [0.5, 1.0, 3.0])
def test_velocity_and_acceleration_limits_hold(planner: TrajectoryPlanner, speed_scale: float) -> None:
    program = planner.plan(SQUARE_M, [TILTED_WXYZ] * 4, start_q_rad=CANDLE, speed_scale=speed_scale)
    assert program.ok, program.problems
    dt = np.diff(program.times_s)
    assert np.all(dt > 0)
    speed = np.abs(np.diff(program.q_rad, axis=0)) / dt[:, None]
    assert np.all(speed <= ARM_VELOCITY_LIMIT_RAD_S * planner.config.velocity_margin + 1e-9)
    accel = np.abs(joint_accelerations_rad_s2(program.times_s, program.q_rad))
    assert np.all(accel <= ARM_ACCELERATION_LIMIT_RAD_S2 + 1e-9)
    # the Cartesian speed the operator asked for is a bound on the taught part
    first = program.taught_index[0]
    tool_speed = np.linalg.norm(np.diff(program.ee_path_in_base[first:], axis=0), axis=1) / dt[first:]
    assert np.max(tool_speed) <= planner.config.cartesian_speed_m_s * speed_scale * (1 + 1e-9)
    assert np.max(tool_speed) > 0.5 * planner.config.cartesian_speed_m_s * min(speed_scale, 1.0)


def test_faster_speed_scale_gives_a_shorter_program(planner: TrajectoryPlanner) -> None:
    slow = planner.plan(SQUARE_M, [TILTED_WXYZ] * 4, start_q_rad=CANDLE, speed_scale=0.5)
    fast = planner.plan(SQUARE_M, [TILTED_WXYZ] * 4, start_q_rad=CANDLE, speed_scale=2.0)
    assert fast.duration_s < 0.5 * slow.duration_s


def test_the_tool_follows_each_straight_segment_within_a_millimetre(kin: ArmKinematics, square) -> None:
    worst_m = 0.0
    for i in range(len(SQUARE_M) - 1):
        p0, p1 = SQUARE_M[i], SQUARE_M[i + 1]
        direction = (p1 - p0) / np.linalg.norm(p1 - p0)
        for k in range(square.taught_index[i], square.taught_index[i + 1]):
            for s in np.linspace(0.0, 1.0, 5):  # what the driver's linear interpolation does
                offset = kin.frame_in_base((1 - s) * square.q_rad[k] + s * square.q_rad[k + 1])[:3, 3] - p0
                worst_m = max(worst_m, float(np.linalg.norm(offset - (offset @ direction) * direction)))
    assert worst_m < 1e-3, worst_m
    np.testing.assert_allclose(square.ee_path_in_base[square.taught_index], SQUARE_M, atol=2e-4)


def test_the_program_slows_to_a_stop_at_every_taught_pose(planner: TrajectoryPlanner, square) -> None:
    tool_speed = np.linalg.norm(np.diff(square.ee_path_in_base, axis=0), axis=1) / np.diff(square.times_s)
    for k in square.taught_index[1:-1]:  # segments ending / starting at rest average <= half speed
        assert max(tool_speed[k - 1], tool_speed[k]) <= 0.5 * planner.config.cartesian_speed_m_s + 1e-9


def test_a_path_through_the_table_is_reported(planner: TrajectoryPlanner) -> None:
    program = planner.plan(np.array([[0.40, 0.0, 0.18], [0.40, 0.0, 0.06]]), [TILTED_WXYZ] * 2, start_q_rad=CANDLE)
    assert any("collision on the segment 1->2" in p and "table_top" in p for p in program.problems), program.problems
    with pytest.raises(PlanError):
        program.to_joint_trajectory("through-table")


def test_an_unreachable_point_is_reported(planner: TrajectoryPlanner) -> None:
    program = planner.plan(np.array([[0.40, 0.0, 0.18], [0.85, 0.0, 0.18]]), [TILTED_WXYZ] * 2, start_q_rad=CANDLE)
    assert any(p.startswith("taught point 2:") and "from the shoulder" in p for p in program.problems)
    assert not program.ok


def test_an_unreachable_attitude_is_reported(planner: TrajectoryPlanner) -> None:
    program = planner.plan(np.array([[0.35, 0.0, 0.22]]), [TOOL_DOWN_WXYZ], start_q_rad=CANDLE)
    assert program.problems and "taught point 1" in program.problems[0]


def test_the_lead_in_starts_where_the_arm_is(planner: TrajectoryPlanner) -> None:
    start = np.array([0.2, 0.3, 0.4, 0.5, 0.1])
    program = planner.plan(SQUARE_M[:2], [TILTED_WXYZ] * 2, start_q_rad=start)
    assert program.ok, program.problems
    np.testing.assert_allclose(program.q_rad[0], start)
    assert program.times_s[0] == 0.0 and program.taught_index[0] > 0
    first_speed = np.abs(program.q_rad[1] - start) / program.times_s[1]
    assert np.all(first_speed <= ARM_VELOCITY_LIMIT_RAD_S)


def test_start_angles_outside_the_limits_are_a_problem(planner: TrajectoryPlanner) -> None:
    start = ARM_LIMITS_RAD[:, 1] + 0.1
    assert any(
        "outside the joint limits" in p for p in planner.plan(SQUARE_M[:1], [TILTED_WXYZ], start_q_rad=start).problems
    )


@pytest.mark.parametrize("kwargs", [{"speed_scale": 0.0}, {"speed_scale": 10.0}])
def test_bad_planner_inputs_raise(planner: TrajectoryPlanner, kwargs: dict) -> None:
    with pytest.raises(PlanError):
        planner.plan(SQUARE_M, [TILTED_WXYZ] * 4, start_q_rad=CANDLE, **kwargs)
    with pytest.raises(PlanError):
        planner.plan(np.array([[np.nan, 0, 0.2]]), [TILTED_WXYZ], start_q_rad=CANDLE)
    with pytest.raises(ValueError):
        PlannerConfig(velocity_margin=1.5)


def test_collision_model_pairs_and_rest_pose(kin: ArmKinematics) -> None:
    checker = CollisionChecker(kin, scene_obstacles(SCENE_MJCF))
    assert checker.collisions(CANDLE) == []
    names = {frozenset(p) for p in checker.pair_names}
    assert frozenset(("arm_link_2_col", "arm_link_3_col")) not in names  # adjacent links touch by design
    assert frozenset(("gripper_finger_left_col", "gripper_finger_right_col")) not in names
    assert frozenset(("arm_link_1_col", "arm_link_3_col")) in names
    assert frozenset(("palm_col", "table_top")) in names and frozenset(("palm_col", "floor")) in names
    folded = np.array([0.0, ARM_LIMITS_RAD[1, 0], ARM_LIMITS_RAD[2, 0], ARM_LIMITS_RAD[3, 0], 0.0])
    assert any("arm_link_1" in hit for hit in checker.collisions(folded))  # self-collision seen
