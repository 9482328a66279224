"""The teaching tool: where the taught point is relative to the arm's ``ee`` frame.

A welding seam is taught on the surface, but the tool tip hovers ``TIP_STANDOFF_M`` above
it along the approach axis (the torch's stand-off; it also keeps the fingers off the
part). The tool is the closed gripper: taught programs are collision-checked and run with
the fingers closed. The reference attitude is the torch tilted forward, away from the robot: a level
handheld device at calibration means this attitude, which the 5-DOF arm reaches across
the table (straight down is out of its reach there).
"""

from __future__ import annotations

import numpy as np

from common.transforms import matrix_from_quat, quat_from_matrix
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ

TIP_STANDOFF_M = 0.025  # the fingertips reach 12.5 mm past ee: they stay clear of the part
WELD_TILT_DEG = 35.0

# Tool down, rotated about the base y axis so the approach axis leans towards +x.
_tilt = np.radians(-WELD_TILT_DEG)
_ROT_Y = np.array([[np.cos(_tilt), 0.0, np.sin(_tilt)], [0.0, 1.0, 0.0], [-np.sin(_tilt), 0.0, np.cos(_tilt)]])
WELD_REFERENCE_WXYZ: np.ndarray = quat_from_matrix(_ROT_Y @ matrix_from_quat(TOOL_DOWN_WXYZ))
WELD_REFERENCE_WXYZ.setflags(write=False)


def ee_pose_for_tip(tip_in_base_m: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``ee`` pose that puts the tool tip's stand-off point at ``tip_in_base_m``."""
    approach = matrix_from_quat(quat_wxyz)[:, 2]
    return np.asarray(tip_in_base_m, float) - TIP_STANDOFF_M * approach, np.asarray(quat_wxyz, float)


def tip_from_ee(base_from_ee: np.ndarray) -> np.ndarray:
    """The taught-point location implied by an ``ee`` pose (the inverse of ``ee_pose_for_tip``)."""
    return base_from_ee[:3, 3] + TIP_STANDOFF_M * base_from_ee[:3, 2]
