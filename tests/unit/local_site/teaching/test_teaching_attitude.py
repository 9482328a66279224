"""Eq. 8 (q_w = Q * q_g), the one-step yaw calibration, and the device -> tool convention."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.transforms import matrix_from_quat, quat_from_matrix
from local_site.teaching.attitude import (
    DEVICE_FROM_TOOL_WXYZ,
    calibrate_yaw_offset,
    device_to_base,
    tool_from_device_reading,
    yaw_part,
)
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ


def rot(axis: str, deg: float) -> np.ndarray:
    return pin.utils.rotate(axis, np.radians(deg))


def q_of(matrix: np.ndarray) -> np.ndarray:
    return quat_from_matrix(matrix)


def same_rotation(q_a: np.ndarray, q_b: np.ndarray, tol: float = 1e-9) -> bool:
    return float(np.linalg.norm(pin.log3(matrix_from_quat(q_a).T @ matrix_from_quat(q_b)))) < tol


def test_eq8_is_the_quaternion_product() -> None:
    yaw = q_of(rot("z", 35.0))
    q_g = q_of(rot("z", 10.0) @ rot("y", 20.0) @ rot("x", -15.0))
    expected = rot("z", 35.0) @ matrix_from_quat(q_g)
    np.testing.assert_allclose(matrix_from_quat(device_to_base(yaw, q_g)), expected, atol=1e-12)


def test_level_device_commands_the_tool_straight_down() -> None:
    tool = tool_from_device_reading(np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 0, 0]))
    assert same_rotation(tool, TOOL_DOWN_WXYZ)
    np.testing.assert_allclose(matrix_from_quat(tool)[:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    assert same_rotation(DEVICE_FROM_TOOL_WXYZ, TOOL_DOWN_WXYZ)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_tilting_the_device_tilts_the_tool_about_the_same_base_axis(axis: str) -> None:
    q_device = q_of(rot(axis, 25.0))
    tool = matrix_from_quat(tool_from_device_reading(np.array([1.0, 0, 0, 0]), q_device))
    np.testing.assert_allclose(tool, rot(axis, 25.0) @ matrix_from_quat(TOOL_DOWN_WXYZ), atol=1e-12)


@pytest.mark.parametrize("true_yaw_deg", [-170.0, -40.0, 0.0, 65.0, 179.0])
def test_calibration_recovers_the_yaw_offset_despite_tilt_at_calibration(true_yaw_deg: float) -> None:
    rng = np.random.default_rng(int(true_yaw_deg) + 500)
    base_from_geo = rot("z", true_yaw_deg)
    reference_tool = matrix_from_quat(TOOL_DOWN_WXYZ)
    aligned_device = reference_tool @ matrix_from_quat(DEVICE_FROM_TOOL_WXYZ).T  # level
    for _ in range(10):
        # the operator's hand is off by up to 8 deg about a horizontal axis (pitch/roll error)
        axis = np.array([*rng.normal(size=2), 0.0])
        wobble = pin.AngleAxis(np.radians(rng.uniform(-8, 8)), axis / np.linalg.norm(axis)).matrix()
        reading = base_from_geo.T @ aligned_device @ wobble
        q_offset = calibrate_yaw_offset(q_of(reading))
        assert same_rotation(q_offset, q_of(base_from_geo), tol=1e-9)
        # afterwards, any device attitude maps to the attitude it really has in the base frame
        held = rot("z", 20.0) @ rot("x", 30.0)
        assert same_rotation(device_to_base(q_offset, q_of(base_from_geo.T @ held)), q_of(held))


def test_calibration_against_a_tilted_reference_keeps_yaw_only() -> None:
    base_from_geo = rot("z", 50.0)
    reference_tool = rot("y", -30.0) @ matrix_from_quat(TOOL_DOWN_WXYZ)
    aligned_device = reference_tool @ matrix_from_quat(DEVICE_FROM_TOOL_WXYZ).T
    reading = base_from_geo.T @ aligned_device @ rot("x", 3.0)
    q_offset = calibrate_yaw_offset(q_of(reading), q_of(reference_tool))
    offset = matrix_from_quat(q_offset)
    np.testing.assert_allclose(offset[:, 2], [0.0, 0.0, 1.0], atol=1e-12)  # a pure yaw
    yaw_deg = np.degrees(np.arctan2(offset[1, 0], offset[0, 0]))
    assert yaw_deg == pytest.approx(50.0, abs=2.0)  # small error: the reference is not level


def test_yaw_part_of_an_upside_down_attitude_is_refused() -> None:
    with pytest.raises(ValueError):
        yaw_part(q_of(rot("x", 180.0)))
    with pytest.raises(ValueError):
        device_to_base(np.zeros(4), np.array([1.0, 0, 0, 0]))
