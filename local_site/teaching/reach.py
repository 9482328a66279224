"""The nearest attitude the 5-DOF arm can actually hold at a taught point.

``ik.project_attitude`` brings the tool axis into the arm's plane; that is necessary but
not sufficient near the edge of the workspace, where only some tilts in the plane leave
the wrist within reach and joint 4 within its limits. This searches the tilt in the arm
plane outwards from the requested one (1 degree steps) until the IK converges, so the
taught attitude is the closest one the robot can execute, and the residual says how far
it is from what the operator asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.transforms import matrix_from_quat, quat_from_matrix, rotation_angle_rad, pose
from local_site.teaching.ik import ArmIk, IkResult, project_attitude, shoulder_in_base
from local_site.teaching.tool import ee_pose_for_tip

MAX_TILT_SEARCH_DEG = 60


@dataclass(frozen=True)
class ReachableAttitude:
    quat_wxyz: np.ndarray  # the attitude to use
    residual_deg: float  # between the requested and the reachable attitude
    ik: IkResult  # the joint solution for it


def nearest_reachable(
    ik: ArmIk, tip_in_base_m: np.ndarray, wanted_wxyz: np.ndarray, *, q_seed_rad: np.ndarray | None = None
) -> ReachableAttitude | None:
    """The reachable attitude nearest ``wanted_wxyz`` for the tool tip at ``tip_in_base_m``;
    None if no tilt within the search range reaches the point."""
    in_plane, _ = project_attitude(tip_in_base_m, wanted_wxyz)
    radial = np.asarray(tip_in_base_m, float) - shoulder_in_base(tip_in_base_m)
    radial[2] = 0.0
    pitch_axis = np.cross([0.0, 0.0, 1.0], radial / max(np.linalg.norm(radial), 1e-9))
    for step in range(2 * MAX_TILT_SEARCH_DEG + 1):
        delta = np.radians((step + 1) // 2 * (1 if step % 2 else -1))
        candidate = quat_from_matrix(pin.AngleAxis(delta, pitch_axis).matrix() @ matrix_from_quat(in_plane))
        result = ik.solve(*ee_pose_for_tip(tip_in_base_m, candidate), q_seed_rad=q_seed_rad, restarts=True)
        if result.converged:
            residual = rotation_angle_rad(pose(matrix_from_quat(wanted_wxyz)), pose(matrix_from_quat(candidate)))
            return ReachableAttitude(candidate, float(np.degrees(residual)), result)
    return None
