"""IK on the shared youBot model: random reachable targets, limits, refusals, 5-DOF attitudes."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.robot_model import ARM_LIMITS_RAD, ArmKinematics
from common.transforms import matrix_from_quat, pos_quat_from_pose, quat_from_matrix
from local_site.teaching.ik import REACH_M, ArmIk, project_attitude

LOWER, UPPER = ARM_LIMITS_RAD[:, 0], ARM_LIMITS_RAD[:, 1]


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def ik(kin: ArmKinematics) -> ArmIk:
    return ArmIk(kin)


def random_fk_targets(kin: ArmKinematics, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.uniform(LOWER, UPPER)
        out.append((q, *pos_quat_from_pose(kin.frame_in_base(q))))
    return out


def test_random_reachable_targets_converge_accurately_within_limits(kin: ArmKinematics, ik: ArmIk) -> None:
    targets = random_fk_targets(kin, 150, seed=11)
    results = [ik.solve(p, quat) for _, p, quat in targets]
    rate = np.mean([r.converged for r in results])
    assert rate >= 0.99, rate
    for (_, p, quat), r in zip(targets, results):
        assert np.all(r.q_rad >= LOWER) and np.all(r.q_rad <= UPPER)
        if r.converged:
            reached = kin.frame_in_base(r.q_rad)
            assert np.linalg.norm(reached[:3, 3] - p) < 1e-4
            assert np.linalg.norm(pin.log3(reached[:3, :3].T @ matrix_from_quat(quat))) < 1e-3
            assert r.attitude_residual_rad < 1e-6 and r.reason == ""


def test_warm_started_tracking_needs_no_restarts(kin: ArmKinematics, ik: ArmIk) -> None:
    q = np.array([0.3, 0.6, 0.9, 1.0, 0.2])
    start = ik.solve(*pos_quat_from_pose(kin.frame_in_base(q)))
    q_prev = start.q_rad
    for t in np.linspace(0.0, 1.0, 40):  # a smooth joint-space sweep seen as Cartesian targets
        p, quat = pos_quat_from_pose(kin.frame_in_base(q + t * np.array([0.4, 0.2, -0.3, 0.2, 0.5])))
        r = ik.solve(p, quat, q_seed_rad=q_prev, restarts=False)
        assert r.converged, r.reason
        assert np.max(np.abs(r.q_rad - q_prev)) < 0.1  # stays on the same branch
        q_prev = r.q_rad


def test_unreachable_target_is_refused_with_the_distance(ik: ArmIk) -> None:
    r = ik.solve(np.array([0.8, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))
    assert not r.converged
    assert "from the shoulder" in r.reason and f"reach {REACH_M:.3f} m" in r.reason
    assert np.all(r.q_rad >= LOWER) and np.all(r.q_rad <= UPPER)


def test_pose_blocked_by_a_joint_limit_says_so(ik: ArmIk) -> None:
    # tool straight down 11 cm above the table: lengths allow it, joint 4's limit does not
    r = ik.solve(np.array([0.35, 0.0, 0.22]), np.array([0.0, 0.70710678, 0.70710678, 0.0]))
    assert not r.converged
    assert "joint 4" in r.reason


def test_reachable_attitudes_project_to_themselves(kin: ArmKinematics) -> None:
    for _, p, quat in random_fk_targets(kin, 50, seed=5):
        projected, residual = project_attitude(p, quat)
        assert residual < 1e-9
        assert abs(abs(float(projected @ quat)) - 1.0) < 1e-12


def arm_plane_normal(p: np.ndarray) -> np.ndarray:
    radial = np.array([p[0] - 0.143, p[1], 0.0])
    return np.cross([0.0, 0.0, 1.0], radial / np.linalg.norm(radial))


def test_projection_puts_the_tool_axis_in_the_arm_plane_and_keeps_the_roll() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        p = rng.uniform([0.25, -0.3, 0.1], [0.6, 0.3, 0.5])
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        projected, residual = project_attitude(p, quat)
        r_in, r_out = matrix_from_quat(quat), matrix_from_quat(projected)
        assert abs(r_out[:, 2] @ arm_plane_normal(p)) < 1e-9
        correction = pin.log3(r_out @ r_in.T)
        assert abs(np.linalg.norm(correction) - residual) < 1e-9
        # the smallest rotation: its axis is perpendicular to the tool axis (no added roll)
        assert abs(correction @ r_in[:, 2]) < 1e-9 * max(1.0, np.linalg.norm(correction))
        again, residual_again = project_attitude(p, projected)
        assert residual_again < 1e-9


def test_ik_aims_for_the_projected_attitude_and_reports_the_residual(kin: ArmKinematics, ik: ArmIk) -> None:
    q = np.array([0.4, 0.7, 0.8, 1.1, -0.5])
    p, quat = pos_quat_from_pose(kin.frame_in_base(q))
    approach = matrix_from_quat(quat)[:, 2]
    out_of_plane = np.cross(approach, arm_plane_normal(p))  # turning about it tips the tool sideways
    out_of_plane /= np.linalg.norm(out_of_plane)
    tilted = quat_from_matrix(pin.AngleAxis(np.radians(12.0), out_of_plane).matrix() @ matrix_from_quat(quat))
    r = ik.solve(p, tilted, q_seed_rad=q)
    assert r.converged, r.reason
    assert np.degrees(r.attitude_residual_rad) == pytest.approx(12.0, abs=1e-6)
    reached = kin.frame_in_base(r.q_rad)
    assert np.linalg.norm(reached[:3, 3] - p) < 1e-4
    assert np.linalg.norm(pin.log3(reached[:3, :3].T @ matrix_from_quat(quat))) < 1e-3


def test_non_finite_targets_are_rejected(ik: ArmIk) -> None:
    with pytest.raises(ValueError):
        ik.solve(np.array([np.nan, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))
