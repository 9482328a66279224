"""Rigid transforms, on Pinocchio's SE3 so we do not hand-roll rotation maths.

Conventions, stated once for all of farside:
- A pose is a 4x4 homogeneous matrix named ``<to>_from_<from>``: ``base_from_camera``
  maps a point in the camera frame to the base frame (``p_base = base_from_camera @ p_cam``).
- Quaternions are ordered **(w, x, y, z)** everywhere in farside (as MuJoCo stores them);
  Pinocchio's x,y,z,w order is converted only inside this module.
- Units are SI: metres and radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin


def pose(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """A 4x4 pose from a 3x3 rotation (default identity) and a translation (default zero)."""
    out = np.eye(4)
    if rotation is not None:
        out[:3, :3] = rotation
    if translation is not None:
        out[:3, 3] = translation
    return out


def invert(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` from ``a_from_b``."""
    return pin.SE3(np.asarray(a_from_b, dtype=float)).inverse().homogeneous


def transform_points(a_from_b: np.ndarray, points_in_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) or (3,) points from frame b to frame a."""
    points = np.asarray(points_in_b, dtype=float)
    return points @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def quat_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation, with w >= 0."""
    x, y, z, w = pin.Quaternion(np.asarray(rotation, dtype=float)).normalized().coeffs()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def matrix_from_quat(quat_wxyz: np.ndarray) -> np.ndarray:
    """3x3 rotation of a (w, x, y, z) quaternion; it is normalised first."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=float)
    return pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()


def pose_from_pos_quat(position: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """4x4 pose from a position and a (w, x, y, z) quaternion."""
    return pose(matrix_from_quat(quat_wxyz), position)


def pos_quat_from_pose(a_from_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion w,x,y,z) of a 4x4 pose."""
    return np.array(a_from_b[:3, 3], dtype=float), quat_from_matrix(a_from_b[:3, :3])


def rotation_z(yaw_rad: float) -> np.ndarray:
    """3x3 rotation about z."""
    return pin.utils.rotate("z", float(yaw_rad))


def planar_pose(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """4x4 pose of a planar (x, y, yaw) configuration, as the youBot base moves."""
    return pose(rotation_z(yaw_rad), np.array([x_m, y_m, 0.0]))


def planar_of(a_from_b: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a planar 4x4 pose (the inverse of ``planar_pose``)."""
    return np.array([a_from_b[0, 3], a_from_b[1, 3], math.atan2(a_from_b[1, 0], a_from_b[0, 0])])


def compose_planar(a_from_b: Sequence[float], b_from_c: Sequence[float]) -> np.ndarray:
    """(x, y, yaw) of a_from_c from two planar poses given as (x, y, yaw)."""
    return planar_of(planar_pose(*a_from_b) @ planar_pose(*b_from_c))


def invert_planar(a_from_b: Sequence[float]) -> np.ndarray:
    """(x, y, yaw) of b_from_a."""
    return planar_of(invert(planar_pose(*a_from_b)))


def wrap_angle(angle_rad: float) -> float:
    """The angle in [-pi, pi]: the short way round."""
    return math.remainder(angle_rad, math.tau)


def rotation_angle_rad(a_from_b: np.ndarray, c_from_d: np.ndarray) -> float:
    """The angle of the rotation between two poses' orientations."""
    relative = a_from_b[:3, :3].T @ c_from_d[:3, :3]
    return float(np.linalg.norm(pin.log3(relative)))
