"""Arm jog steps: where the joints go next when the operator jogs a joint or the tool.

A tool jog moves the tool point along x/y/z of the base frame (x forward, y left, z up) or
of the tool frame (z = approach, out of the gripper; x = finger opening), and, with five
axes, also turns it in the two attitudes the 5-DOF arm can hold: the tilt in the arm plane
(about the horizontal axis across it) and the roll about the approach axis (joint 5).

Pure maths on the shared model (common/robot_model.py, the teaching IK), no I/O. Each step
returns the target to stream and, when it stopped short, why: a joint at its limit, a
tool point out of reach, or a step that would need a joint faster than its limit (near a
singularity). A stopped step stays at the boundary; it never jumps, and every target is
inside the joint limits, so the driver never has to refuse one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.robot_model import ARM_LIMITS_RAD, ARM_MOUNT_IN_BASE_M, ARM_VELOCITY_LIMIT_RAD_S
from common.transforms import quat_from_matrix
from local_site.teaching.ik import IK_FRAME, ArmIk

LOWER_RAD, UPPER_RAD = ARM_LIMITS_RAD[:, 0], ARM_LIMITS_RAD[:, 1]
TOOL_FRAMES = ("base", "tool")  # Cartesian jog axes: the base frame (x forward, y left, z up) or the tool's


@dataclass(frozen=True)
class JogStep:
    q_rad: np.ndarray  # (5,) the target to stream, inside the joint limits
    reason: str = ""  # "" when the whole step was taken, else why the jog stopped there


class ArmJog:
    def __init__(self, ik: ArmIk | None = None) -> None:
        self.ik = ik if ik is not None else ArmIk()

    @staticmethod
    def joint(q_rad: np.ndarray, velocity_rad_s: np.ndarray, dt_s: float) -> JogStep:
        """Each joint moved at its velocity for ``dt_s``, stopped at its limit."""
        wanted = np.asarray(q_rad, float) + np.asarray(velocity_rad_s, float) * dt_s
        q = np.clip(wanted, LOWER_RAD, UPPER_RAD)
        stopped = [
            j
            for j in range(len(q))
            if velocity_rad_s[j] > 0 and q[j] >= UPPER_RAD[j] or velocity_rad_s[j] < 0 and q[j] <= LOWER_RAD[j]
        ]
        reason = "; ".join(
            f"joint {j + 1} at its {'upper' if velocity_rad_s[j] > 0 else 'lower'} limit "
            f"({(UPPER_RAD if velocity_rad_s[j] > 0 else LOWER_RAD)[j]:.3f} rad)"
            for j in stopped
        )
        return JogStep(q, reason)

    def tool(
        self,
        q_rad: np.ndarray,
        velocity_m_s: np.ndarray,
        dt_s: float,
        *,
        frame: str = "base",
        angular_rad_s: tuple[float, float] = (0.0, 0.0),
    ) -> JogStep:
        """The tool point moved at ``velocity_m_s`` (in ``frame``: "base" or "tool") for
        ``dt_s`` and turned at ``angular_rad_s`` (tilt in the arm plane, roll about the
        approach axis); the attitude otherwise kept as far as the 5-DOF arm can (the nearest
        one it can hold), by warm-started IK."""
        if frame not in TOOL_FRAMES:
            raise ValueError(f"frame {frame!r} is not one of {TOOL_FRAMES}")
        q = np.clip(np.asarray(q_rad, float), LOWER_RAD, UPPER_RAD)
        tilt_rad_s, roll_rad_s = angular_rad_s
        if dt_s <= 0 or not (np.any(velocity_m_s) or tilt_rad_s or roll_rad_s):
            return JogStep(q)
        base_from_tool = self.ik.kinematics.frame_in_base(q, IK_FRAME)
        rotation = base_from_tool[:3, :3]
        velocity = np.asarray(velocity_m_s, float)
        position = base_from_tool[:3, 3] + (rotation @ velocity if frame == "tool" else velocity) * dt_s
        if tilt_rad_s:  # about the horizontal axis across the arm plane (the plane joint 1 turns)
            radial = (position - ARM_MOUNT_IN_BASE_M)[:2]
            radial = radial / np.linalg.norm(radial) if np.linalg.norm(radial) > 1e-6 else np.array([1.0, 0.0])
            across = np.array([-radial[1], radial[0], 0.0])
            rotation = pin.AngleAxis(tilt_rad_s * dt_s, across).matrix() @ rotation
        if roll_rad_s:  # about the approach axis, the tool's own z
            rotation = rotation @ pin.AngleAxis(roll_rad_s * dt_s, np.array([0.0, 0.0, 1.0])).matrix()
        result = self.ik.solve(position, quat_from_matrix(rotation), q_seed_rad=q, restarts=False)
        if not result.converged:
            return JogStep(q, f"tool jog stopped: {result.reason}")
        speed = np.abs(result.q_rad - q) / dt_s
        too_fast = [j for j in range(len(q)) if speed[j] > ARM_VELOCITY_LIMIT_RAD_S[j]]
        if too_fast:
            j = too_fast[0]
            return JogStep(
                q,
                f"tool jog stopped: joint {j + 1} would need {speed[j]:.2f} rad/s "
                f"(limit {ARM_VELOCITY_LIMIT_RAD_S[j]:.2f}): near a singularity; jog a joint instead",
            )
        return JogStep(result.q_rad)
