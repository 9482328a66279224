"""The handheld device's attitude -> a tool attitude in the base frame (seed 000 §3.3, eq. 8).

Frames:
- geographic ``g``: the device's own reference (z up, yaw arbitrary: wherever its
  magnetometer/gyro integration put north). The base's z is up too, so base and
  geographic frames differ by a yaw only: ``q_w = Q * q_g`` with ``Q`` a rotation about z.
- device ``d``: the IMU body, x forward along its long axis, y left, z up out of its top
  face; held level (roll = pitch = 0) the device frame is the geographic frame up to yaw.
- tool ``t``: the ``ee`` frame, z = approach (out of the gripper), x = finger opening.

Tool convention (``DEVICE_FROM_TOOL``): the device's pointing axis is its -z (out of its
bottom face) and maps to the tool approach axis; its y axis maps to the finger-opening
axis. So a device held level with yaw 0 commands ``TOOL_DOWN_WXYZ``, the tool pointing
straight down (the welding / top-down picking attitude), and tilting the device about its
x or y axis tilts the tool about the same base axes (paper Fig. 10).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.transforms import matrix_from_quat, quat_from_matrix
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ

# device_from_tool: tool x = device y, tool y = device x, tool z = -device z.
DEVICE_FROM_TOOL_WXYZ: np.ndarray = quat_from_matrix(matrix_from_quat(TOOL_DOWN_WXYZ))
DEVICE_FROM_TOOL_WXYZ.setflags(write=False)


def _quat(q_wxyz: np.ndarray) -> pin.Quaternion:
    w, x, y, z = np.asarray(q_wxyz, dtype=float).reshape(4)
    q = pin.Quaternion(w, x, y, z)
    if not np.isfinite(q.norm()) or q.norm() < 1e-9:
        raise ValueError(f"{q_wxyz} is not a usable quaternion")
    return q.normalized()


def _wxyz(q: pin.Quaternion) -> np.ndarray:
    out = np.array([q.w, q.x, q.y, q.z])
    return -out if out[0] < 0 else out


def yaw_part(q_wxyz: np.ndarray) -> np.ndarray:
    """The rotation about z closest to ``q_wxyz`` (swing-twist decomposition, twist about z).

    The twist keeps w and z of the quaternion: ``q = twist * swing`` with the swing about a
    horizontal axis. A tilt about any horizontal axis therefore leaves the yaw unchanged,
    which Euler-angle yaw does not guarantee.
    """
    w, _, _, z = _wxyz(_quat(q_wxyz))
    norm = float(np.hypot(w, z))
    if norm < 1e-9:  # tilted by exactly 180 deg about a horizontal axis: yaw undefined
        raise ValueError(f"{q_wxyz} is upside down; its yaw is undefined")
    return np.array([w / norm, 0.0, 0.0, z / norm])


def calibrate_yaw_offset(
    q_device_wxyz: np.ndarray,
    q_robot_reference_wxyz: np.ndarray = TOOL_DOWN_WXYZ,
    *,
    device_from_tool_wxyz: np.ndarray = DEVICE_FROM_TOOL_WXYZ,
) -> np.ndarray:
    """One-step calibration of ``Q`` (base_from_geographic, yaw only).

    The operator holds the device aligned with the reference tool attitude
    ``q_robot_reference_wxyz`` (in the base frame; default: tool down, i.e. device level)
    and presses start; ``q_device_wxyz`` is the device reading then. The device attitude
    that alignment implies is ``q_ref * tool_from_device``, so
    ``Q = yaw(q_ref * tool_from_device * q_device^-1)``. Only the yaw is kept, because base
    and geographic z agree by construction: the operator's pitch/roll misalignment at that
    moment is discarded instead of biasing every later attitude. With a level reference
    (the default) a misalignment about any horizontal axis leaves Q exactly unchanged.
    """
    expected_device = _quat(q_robot_reference_wxyz) * _quat(device_from_tool_wxyz).inverse()
    return yaw_part(_wxyz(expected_device * _quat(q_device_wxyz).inverse()))


def device_to_base(yaw_offset_wxyz: np.ndarray, q_device_wxyz: np.ndarray) -> np.ndarray:
    """Eq. 8: the device's attitude in the base frame, ``q_w = Q * q_g``."""
    return _wxyz(_quat(yaw_offset_wxyz) * _quat(q_device_wxyz))


def tool_from_device_reading(
    yaw_offset_wxyz: np.ndarray, q_device_wxyz: np.ndarray, *, device_from_tool_wxyz: np.ndarray = DEVICE_FROM_TOOL_WXYZ
) -> np.ndarray:
    """The tool attitude in the base frame the device commands: ``Q * q_g * device_from_tool``."""
    return _wxyz(_quat(device_to_base(yaw_offset_wxyz, q_device_wxyz)) * _quat(device_from_tool_wxyz))
