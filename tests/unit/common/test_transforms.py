"""Rigid transforms: conventions ((w, x, y, z) quaternions, ``a_from_b`` poses) and maths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.transforms import (
    compose_planar,
    invert,
    invert_planar,
    matrix_from_quat,
    planar_of,
    planar_pose,
    pos_quat_from_pose,
    pose,
    pose_from_pos_quat,
    quat_from_matrix,
    rotation_angle_rad,
    rotation_z,
    transform_points,
    wrap_angle,
)

FUZZ = settings(max_examples=100, deadline=None, database=None)
C45 = math.cos(math.pi / 4)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return pose(_random_rotation(rng), rng.uniform(-5.0, 5.0, 3))


seeds = st.integers(0, 2**32 - 1)


def _quat_conj_times_vec(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by q with plain Hamilton products (independent of pinocchio)."""

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        aw, ax, ay, az = a
        bw, bx, by, bz = b
        return np.array(
            [
                aw * bw - ax * bx - ay * by - az * bz,
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
            ]
        )

    q = np.asarray(q_wxyz) / np.linalg.norm(q_wxyz)
    conj = q * np.array([1, -1, -1, -1])
    return mul(mul(q, np.concatenate([[0.0], v])), conj)[1:]


# --- poses ----------------------------------------------------------------------------


def test_pose_defaults_and_parts() -> None:
    np.testing.assert_array_equal(pose(), np.eye(4))
    r = rotation_z(0.3)
    p = pose(r, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(p[:3, :3], r)
    np.testing.assert_array_equal(p[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(p[3], [0.0, 0.0, 0.0, 1.0])


@given(seeds)
@FUZZ
def test_invert_is_the_inverse(seed: int) -> None:
    a = _random_pose(np.random.default_rng(seed))
    inv = invert(a)
    np.testing.assert_allclose(inv @ a, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(a @ inv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(inv, np.linalg.inv(a), atol=1e-12)
    np.testing.assert_array_equal(inv[3], [0.0, 0.0, 0.0, 1.0])


def test_invert_of_a_known_pose() -> None:
    a = pose(rotation_z(math.pi / 2), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(invert(a), pose(rotation_z(-math.pi / 2), np.array([0.0, 1.0, 0.0])), atol=1e-15)


def test_invert_does_not_modify_its_input() -> None:
    a = _random_pose(np.random.default_rng(0))
    before = a.copy()
    invert(a)
    np.testing.assert_array_equal(a, before)


@given(seeds, st.integers(0, 6))
@FUZZ
def test_transform_points_matches_matrix_multiplication(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    a_from_b = _random_pose(rng)
    points = rng.uniform(-3, 3, (n, 3))
    homogeneous = np.hstack([points, np.ones((n, 1))])
    expected = (a_from_b @ homogeneous.T).T[:, :3]
    got = transform_points(a_from_b, points)
    assert got.shape == (n, 3)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    single = transform_points(a_from_b, points[0] if n else np.zeros(3))
    assert single.shape == (3,)
    np.testing.assert_allclose(single, (a_from_b @ np.append(points[0] if n else np.zeros(3), 1.0))[:3], atol=1e-12)


def test_transform_points_known_case_and_round_trip() -> None:
    base_from_cam = pose(rotation_z(math.pi / 2), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(transform_points(base_from_cam, [1.0, 0.0, 0.0]), [1.0, 3.0, 3.0], atol=1e-15)
    pts = np.random.default_rng(3).normal(size=(5, 3))
    np.testing.assert_allclose(
        transform_points(invert(base_from_cam), transform_points(base_from_cam, pts)), pts, atol=1e-12
    )


def test_transform_points_accepts_lists() -> None:
    np.testing.assert_allclose(transform_points(np.eye(4), [[1, 2, 3]]), [[1.0, 2.0, 3.0]])


# --- quaternions ----------------------------------------------------------------------


def test_quaternion_of_90_degrees_about_z_is_wxyz() -> None:
    q = quat_from_matrix(rotation_z(math.pi / 2))
    np.testing.assert_allclose(q, [C45, 0.0, 0.0, C45], atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(np.array([C45, 0.0, 0.0, C45])), rotation_z(math.pi / 2), atol=1e-12)


@pytest.mark.parametrize(
    ("quat", "matrix"),
    [
        ([1.0, 0.0, 0.0, 0.0], np.eye(3)),
        ([0.0, 1.0, 0.0, 0.0], np.diag([1.0, -1.0, -1.0])),  # 180 deg about x
        ([0.0, 0.0, 1.0, 0.0], np.diag([-1.0, 1.0, -1.0])),  # 180 deg about y
        ([C45, C45, 0.0, 0.0], np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])),  # 90 deg about x
        ([C45, 0.0, C45, 0.0], np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])),  # 90 deg about y
    ],
)
def test_known_quaternions(quat: list[float], matrix: np.ndarray) -> None:
    np.testing.assert_allclose(matrix_from_quat(np.array(quat)), matrix, atol=1e-12)
    np.testing.assert_allclose(quat_from_matrix(matrix), quat, atol=1e-12)


def test_rotation_z_is_counter_clockwise() -> None:
    np.testing.assert_allclose(rotation_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


@given(seeds)
@FUZZ
def test_quaternion_matrix_round_trip_with_non_negative_w(seed: int) -> None:
    r = _random_rotation(np.random.default_rng(seed))
    q = quat_from_matrix(r)
    assert q.shape == (4,)
    assert q[0] >= 0.0
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(matrix_from_quat(q), r, atol=1e-12)
    # (w, x, y, z) order: rotating a vector with the quaternion equals the matrix
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(_quat_conj_times_vec(q, v), r @ v, atol=1e-12)


@given(st.lists(st.floats(-10, 10), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3))
@FUZZ
def test_matrix_from_quat_normalises_and_sign_does_not_matter(quat: list[float]) -> None:
    q = np.array(quat)
    r = matrix_from_quat(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(matrix_from_quat(-q), r, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(q * 3.5), r, atol=1e-12)
    unit = quat_from_matrix(r)
    expected = q / np.linalg.norm(q)
    expected = -expected if expected[0] < 0 else expected
    if abs(expected[0]) > 1e-6:  # away from w = 0 the sign is unique
        np.testing.assert_allclose(unit, expected, atol=1e-9)


@given(seeds)
@FUZZ
def test_pose_from_pos_quat_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = _random_pose(rng)
    p, q = pos_quat_from_pose(a)
    assert q[0] >= 0.0
    np.testing.assert_array_equal(p, a[:3, 3])
    np.testing.assert_allclose(pose_from_pos_quat(p, q), a, atol=1e-12)
    position, quat = rng.uniform(-2, 2, 3), rng.normal(size=4)
    back_p, back_q = pos_quat_from_pose(pose_from_pos_quat(position, quat))
    np.testing.assert_allclose(back_p, position)
    unit = quat / np.linalg.norm(quat)
    np.testing.assert_allclose(back_q, unit if unit[0] >= 0 else -unit, atol=1e-9)


def test_pos_quat_from_pose_returns_copies() -> None:
    a = pose(rotation_z(0.5), np.array([1.0, 2.0, 3.0]))
    p, _ = pos_quat_from_pose(a)
    p[0] = 99.0
    assert a[0, 3] == 1.0


# --- planar poses and angles ----------------------------------------------------------


@pytest.mark.parametrize(("x", "y", "yaw"), [(0.0, 0.0, 0.0), (1.0, -2.0, math.pi / 2), (-0.5, 0.25, -3.0)])
def test_planar_pose(x: float, y: float, yaw: float) -> None:
    p = planar_pose(x, y, yaw)
    expected = np.array(
        [
            [math.cos(yaw), -math.sin(yaw), 0.0, x],
            [math.sin(yaw), math.cos(yaw), 0.0, y],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(p, expected, atol=1e-15)


def test_planar_poses_compose_like_yaw_addition() -> None:
    a, b = planar_pose(1.0, 0.0, math.pi / 2), planar_pose(1.0, 0.0, 0.3)
    np.testing.assert_allclose(a @ b, planar_pose(1.0, 1.0, math.pi / 2 + 0.3), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 0.1, 1.0, math.pi / 2, 3.0, -2.0])
def test_rotation_angle_of_known_rotations(angle: float) -> None:
    assert rotation_angle_rad(np.eye(4), planar_pose(5.0, 1.0, angle)) == pytest.approx(abs(angle), abs=1e-9)
    tilted = pose(matrix_from_quat(np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])))
    assert rotation_angle_rad(tilted, np.eye(4)) == pytest.approx(abs(angle), abs=1e-9)


def test_rotation_angle_between_two_general_poses() -> None:
    a = planar_pose(0.0, 0.0, 0.5)
    b = planar_pose(3.0, 3.0, 1.25)
    assert rotation_angle_rad(a, b) == pytest.approx(0.75, abs=1e-12)
    assert rotation_angle_rad(b, a) == pytest.approx(0.75, abs=1e-12)
    assert rotation_angle_rad(a, a) == pytest.approx(0.0, abs=1e-12)


@given(seeds)
@FUZZ
def test_rotation_angle_is_symmetric_and_within_pi(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = _random_pose(rng), _random_pose(rng)
    angle = rotation_angle_rad(a, b)
    assert 0.0 <= angle <= math.pi + 1e-9
    assert rotation_angle_rad(b, a) == pytest.approx(angle, abs=1e-9)
    q = quat_from_matrix(a[:3, :3].T @ b[:3, :3])
    assert angle == pytest.approx(2 * math.acos(min(1.0, q[0])), abs=1e-6)


def test_planar_of_undoes_planar_pose_and_planar_poses_compose_like_their_matrices() -> None:
    a, b = (0.3, -1.2, 2.9), (-0.5, 0.4, -2.0)
    np.testing.assert_allclose(planar_of(planar_pose(*a)), a, atol=1e-12)
    np.testing.assert_allclose(planar_pose(*compose_planar(a, b)), planar_pose(*a) @ planar_pose(*b), atol=1e-12)
    np.testing.assert_allclose(planar_pose(*invert_planar(a)), invert(planar_pose(*a)), atol=1e-12)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2) and wrap_angle(-0.1) == pytest.approx(-0.1)
