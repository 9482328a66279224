"""Where the arm stops during registration: square corners at several heights, by IK.

The marker is rigid with arm link 4, so its position depends on joints 1..4 only. Four
joints for a 3D point leave one spare degree of freedom; we spend it on the wrist pitch
(j2 + j3 + j4, the tilt of link 4 from vertical), which keeps the gripper pointing up
and forward, away from the table, at every stop. Joint 5 is held at 0.

The reachable set is tight: the marker stays ~0.12-0.33 m from joint 2 (0.176, 0, 0.247),
so the default squares (12 cm at z 0.35 and 0.50, centred x 0.33) fold the elbow up to
j3 = 2.49 of its 2.53 rad limit on the near corners, while the far upper corners are near
full reach. They all sit in front of the table edge or above it, in view of the camera,
with the marker (on link 4's -y side) facing it.

Stops are computed here once, ahead of the run; the base-frame marker positions used for
the fit come later from forward kinematics of the *measured* arm state, not from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.robot_model import ARM_LIMITS_RAD, ArmKinematics

# Arm joints that move the marker (0-based), and the pitch row of the IK task.
_MARKER_JOINTS = np.array([0, 1, 2, 3])
_PITCH_ROW = np.array([0.0, 1.0, 1.0, 1.0])


class StopPlanningError(ValueError):
    """A requested stop cannot be reached, or a path between stops is not clear."""


@dataclass(frozen=True)
class TableClearance:
    """A box the arm must stay above: the table top (base frame, metres) plus a margin."""

    x_min_m: float = 0.30
    x_max_m: float = 0.76
    y_half_m: float = 0.38
    top_z_m: float = 0.11
    margin_m: float = 0.10  # the gripper fingers and the cubes (3.5 cm) sit above the top


def square_corners(*, centre_xy_m: tuple[float, float], side_m: float, heights_m: tuple[float, ...]) -> np.ndarray:
    """(4 * len(heights), 3) marker targets: the corners of a horizontal square per height.

    Corners go round the square, and the square is walked in the opposite sense on each
    next height, so consecutive stops are always one side (or one height step) apart.
    """
    h = side_m / 2.0
    ring = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    out = []
    for i, z in enumerate(heights_m):
        corners = ring if i % 2 == 0 else ring[::-1]
        out.extend([centre_xy_m[0] + dx, centre_xy_m[1] + dy, z] for dx, dy in corners)
    return np.array(out, dtype=float)


class MarkerIk:
    """Damped least-squares IK for the marker centre, within the joint limits.

    The spare degree of freedom goes to the wrist pitch (j2 + j3 + j4) as a secondary
    task in the null space of the position task: the position is met exactly where it
    can be, the pitch as closely as the arm allows.
    """

    def __init__(
        self,
        kinematics: ArmKinematics,
        *,
        damping: float = 1e-3,
        max_iterations: int = 300,
        tolerance_m: float = 1e-5,
        max_step_rad: float = 0.2,
    ) -> None:
        self.kin = kinematics
        self.damping, self.max_iterations = damping, max_iterations
        self.tolerance_m, self.max_step_rad = tolerance_m, max_step_rad
        self._frame_id = kinematics.model.getFrameId("marker")
        model = kinematics.model
        arm_idx_v = [model.joints[model.getJointId(f"arm_joint_{i + 1}")].idx_v for i in range(5)]
        self._cols = np.array(arm_idx_v)[_MARKER_JOINTS]
        self._lower, self._upper = ARM_LIMITS_RAD[:4, 0], ARM_LIMITS_RAD[:4, 1]

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        # base_link sits at the Pinocchio world origin (planar base held at 0), so
        # world-aligned Jacobian rows are base-frame rows.
        return pin.computeFrameJacobian(
            self.kin.model, self.kin.data, self.kin.full_q(q), self._frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )[:3, self._cols]

    def solve(self, marker_in_base_m: np.ndarray, *, wrist_pitch_rad: float, seed_rad: np.ndarray) -> np.ndarray:
        """Arm angles (5,) putting the marker at ``marker_in_base_m``, pitch near the wish."""
        target = np.asarray(marker_in_base_m, dtype=float)
        q = np.zeros(5)
        q[:4] = np.clip(np.asarray(seed_rad, dtype=float)[:4], self._lower, self._upper)
        for _ in range(self.max_iterations):
            error_m = target - self.kin.marker_in_base(q)
            jac = self._jacobian(q)
            jac_pinv = jac.T @ np.linalg.inv(jac @ jac.T + self.damping**2 * np.eye(3))
            step = jac_pinv @ error_m
            null = np.eye(4) - jac_pinv @ jac
            pitch_error = wrist_pitch_rad - _PITCH_ROW @ (q[:4] + step)
            pitch_dir = null @ _PITCH_ROW
            step += pitch_dir * (pitch_error / max(float(_PITCH_ROW @ pitch_dir), 1e-6)) * 0.5
            scale = min(1.0, self.max_step_rad / max(float(np.max(np.abs(step))), 1e-12))
            q[:4] = np.clip(q[:4] + scale * step, self._lower, self._upper)
            if np.linalg.norm(error_m) < self.tolerance_m and np.max(np.abs(step)) < 1e-4:
                return q
        reached = self.kin.marker_in_base(q)
        if np.linalg.norm(target - reached) < self.tolerance_m:
            return q
        raise StopPlanningError(
            f"marker target {np.round(target, 3).tolist()} m is out of reach "
            f"(closest {np.round(reached, 3).tolist()} m at q={np.round(q, 2).tolist()})"
        )


def plan_stops(
    kinematics: ArmKinematics, targets_m: np.ndarray, *, wrist_pitch_rad: float, clearance: TableClearance
) -> np.ndarray:
    """(N, 5) joint stops for the marker targets, each seeded from the previous one."""
    ik = MarkerIk(kinematics)
    seed = np.array([0.0, 0.4, 0.6, wrist_pitch_rad - 1.0, 0.0])
    stops = []
    for target in targets_m:
        seed = ik.solve(target, wrist_pitch_rad=wrist_pitch_rad, seed_rad=seed)
        stops.append(seed.copy())
    stops_rad = np.array(stops)
    check_path(kinematics, stops_rad, clearance)
    return stops_rad


# Points along the arm that must clear the table: the wrist, the marker and the tool tip.
_CHECKED_FRAMES = ("arm_link_4", "marker", "ee")


def path_violation(
    kinematics: ArmKinematics, waypoints_rad: np.ndarray, clearance: TableClearance, step_rad: float = 0.02
) -> str | None:
    """Why the joint-space straight lines through ``waypoints_rad`` pass too close to the
    table (the driver interpolates programs linearly in joint space), or None."""
    c = clearance
    for a, b in zip(waypoints_rad[:-1], waypoints_rad[1:]):
        n = max(2, int(np.ceil(np.max(np.abs(b - a)) / step_rad)) + 1)
        for s in np.linspace(0.0, 1.0, n):
            q = a + s * (b - a)
            for frame in _CHECKED_FRAMES:
                x, y, z = kinematics.frame_in_base(q, frame)[:3, 3]
                if c.x_min_m <= x <= c.x_max_m and abs(y) <= c.y_half_m and z < c.top_z_m + c.margin_m:
                    return (
                        f"{frame} would pass {1000 * (z - c.top_z_m):.0f} mm above the table top at "
                        f"q={np.round(q, 2).tolist()}; the margin is {1000 * c.margin_m:.0f} mm"
                    )
    return None


def check_path(kinematics: ArmKinematics, waypoints_rad: np.ndarray, clearance: TableClearance) -> None:
    reason = path_violation(kinematics, waypoints_rad, clearance)
    if reason:
        raise StopPlanningError(reason)
