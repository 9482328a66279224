"""Inverse kinematics of the arm's ``ee`` frame on the shared Pinocchio model.

Levenberg–Marquardt as in seed 003 eq. 22: ``dq = (J^T J + lambda D)^-1 J^T e`` with ``D``
the diagonal of ``J^T J`` (plus a small floor so a joint with no effect cannot blow up),
``lambda`` adapted per iteration, and every iterate clamped into the joint limits. The
error ``e`` stacks the position error and the attitude error ``log3(R_target R^T)``
(both in base axes), the latter weighted by ``orientation_weight_m_per_rad``.

The arm has 5 DOF: the tool axis must lie in the vertical plane through the joint-1 axis
and the tool point, and joint 5 rolls about the tool axis. ``project_attitude`` maps any
requested attitude to the nearest one of that kind; the solver aims for the projection and
reports the residual, so a 6-D target never leaves LM chasing the impossible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.robot_model import (
    ARM_LIMITS_RAD,
    ARM_MOUNT_IN_BASE_M,
    DH_A1_M,
    DH_A2_M,
    DH_A3_M,
    DH_D1_M,
    DH_D5_M,
    ArmKinematics,
)
from common.transforms import matrix_from_quat, quat_from_matrix

IK_FRAME = "ee"
SHOULDER_HEIGHT_M = float(ARM_MOUNT_IN_BASE_M[2] + DH_D1_M)  # joint 2 above the floor
REACH_M = DH_A2_M + DH_A3_M + DH_D5_M  # joint 2 to the tool point, arm stretched
WRIST_REACH_M = DH_A2_M + DH_A3_M  # joint 2 to joint 4
_AXIS_XY_M = ARM_MOUNT_IN_BASE_M[:2]
_LOWER, _UPPER = ARM_LIMITS_RAD[:, 0], ARM_LIMITS_RAD[:, 1]
# Restart shapes (j2, j3, j4) for "reach forward" (j1 facing the point) and the mirrored
# "reach over backwards" (j1 turned by pi); chosen to cover elbow-up/down and low/high wrists.
_FORWARD_SHAPES = ((0.6, 1.0, 1.2), (1.0, 0.5, 1.4), (0.2, 1.2, 0.6), (1.2, -0.6, 1.5), (0.3, 0.3, 0.3))
_BACKWARD_SHAPES = ((-0.6, -1.0, -1.2), (-0.3, -0.3, -0.3))


@dataclass(frozen=True)
class IkConfig:
    position_tolerance_m: float = 1e-4
    orientation_tolerance_rad: float = 1e-3
    orientation_weight_m_per_rad: float = 0.2  # 1 rad of attitude error weighs like 0.2 m
    max_iterations: int = 80  # per start
    lambda_init: float = 1e-3
    diagonal_floor: float = 1e-4  # added to D so rows with no effect stay damped

    def __post_init__(self) -> None:
        if min(self.position_tolerance_m, self.orientation_tolerance_rad, self.orientation_weight_m_per_rad) <= 0:
            raise ValueError("IK tolerances and the orientation weight must be > 0")
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")


@dataclass(frozen=True)
class IkResult:
    q_rad: np.ndarray  # (5,), always inside the joint limits
    position_error_m: float
    orientation_error_rad: float  # to the attitude that was aimed for (the projection)
    converged: bool
    reason: str  # "" when converged
    attitude_residual_rad: float = 0.0  # requested vs reachable (projected) attitude
    quat_solved_wxyz: np.ndarray | None = None  # the attitude aimed for


def _radial_direction(position_m: np.ndarray) -> np.ndarray | None:
    """Horizontal unit vector from the joint-1 axis to the point; None on the axis."""
    r = np.asarray(position_m, dtype=float)[:2] - _AXIS_XY_M
    norm = float(np.hypot(*r))
    return None if norm < 1e-6 else np.array([r[0] / norm, r[1] / norm, 0.0])


def shoulder_in_base(position_m: np.ndarray) -> np.ndarray:
    """Joint 2's position when joint 1 turns the arm to face ``position_m``."""
    f = _radial_direction(position_m)
    f = np.zeros(3) if f is None else f
    return np.array([*_AXIS_XY_M, SHOULDER_HEIGHT_M]) + DH_A1_M * f


def project_attitude(position_m: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, float]:
    """The reachable attitude nearest ``quat_wxyz`` at ``position_m``, and the angle between.

    The tool axis (z) is rotated by the smallest rotation into the arm plane (vertical,
    through the joint-1 axis and the point); that same rotation carries the rest of the
    frame, so the roll about the tool axis is kept. Already-reachable attitudes come back
    unchanged with residual 0.
    """
    rotation = matrix_from_quat(quat_wxyz)
    approach = rotation[:, 2]
    radial = _radial_direction(position_m)
    if radial is None:  # on the joint-1 axis every vertical plane is available
        return quat_from_matrix(rotation), 0.0
    normal = np.cross(np.array([0.0, 0.0, 1.0]), radial)
    in_plane = approach - float(approach @ normal) * normal
    if np.linalg.norm(in_plane) < 1e-9:  # tool axis across the plane: tip it straight down
        in_plane = np.array([0.0, 0.0, -1.0])
    in_plane /= np.linalg.norm(in_plane)
    axis = np.cross(approach, in_plane)
    angle = float(np.arctan2(np.linalg.norm(axis), float(approach @ in_plane)))
    if angle < 1e-12:
        return quat_from_matrix(rotation), 0.0
    correction = pin.AngleAxis(angle, axis / np.linalg.norm(axis)).matrix()
    return quat_from_matrix(correction @ rotation), angle


def reach_problem(position_m: np.ndarray, quat_wxyz: np.ndarray) -> str | None:
    """Why no arm length can reach this (projected) pose, or None if lengths allow it.

    Joint 2 sits either in front of the joint-1 axis (arm facing the point) or behind it
    (joint 1 turned by pi, arm leaning back); the nearer of the two counts.
    """
    p = np.asarray(position_m, dtype=float)
    front = shoulder_in_base(p)
    shoulders = (front, 2 * np.array([*_AXIS_XY_M, SHOULDER_HEIGHT_M]) - front)
    distance = min(float(np.linalg.norm(p - s)) for s in shoulders)
    if distance > REACH_M:
        return f"point {distance:.3f} m from the shoulder, reach {REACH_M:.3f} m"
    wrist = p - DH_D5_M * matrix_from_quat(quat_wxyz)[:, 2]
    wrist_distance = min(float(np.linalg.norm(wrist - s)) for s in shoulders)
    if wrist_distance > WRIST_REACH_M:
        return (
            f"with this attitude the wrist would be {wrist_distance:.3f} m from the shoulder, "
            f"reach {WRIST_REACH_M:.3f} m"
        )
    return None


def _wrap_into_limits(angle_rad: float, joint: int) -> float:
    """``angle_rad`` shifted by whole turns into joint ``joint``'s range (clamped if none fits)."""
    for shift in (0.0, 2 * np.pi, -2 * np.pi):
        if _LOWER[joint] <= angle_rad + shift <= _UPPER[joint]:
            return angle_rad + shift
    return float(np.clip(angle_rad, _LOWER[joint], _UPPER[joint]))


class ArmIk:
    """LM IK on ``ee``; owns its Pinocchio data so it never disturbs the caller's."""

    def __init__(self, kinematics: ArmKinematics | None = None, config: IkConfig | None = None) -> None:
        self.kinematics = kinematics if kinematics is not None else ArmKinematics()
        self.config = config if config is not None else IkConfig()
        self._model = self.kinematics.model
        self._data = self._model.createData()
        self._frame_id = self._model.getFrameId(IK_FRAME)
        self._idx_v = np.array(
            [self._model.joints[self._model.getJointId(f"arm_joint_{i}")].idx_v for i in range(1, 6)]
        )
        base = self._model.getFrameId("base_link")
        pin.framesForwardKinematics(self._model, self._data, self.kinematics.full_q(np.zeros(5)))
        self._world_from_base = self._data.oMf[base].copy()  # the base is held fixed

    def solve(
        self,
        position_m: np.ndarray,
        quat_wxyz: np.ndarray,
        *,
        q_seed_rad: np.ndarray | None = None,
        restarts: bool = True,
    ) -> IkResult:
        """Joint angles putting ``ee`` at the pose (in the base frame), after ``project_attitude``.

        ``q_seed_rad`` is tried first (warm start); with ``restarts`` a fixed, deterministic
        set of seeds follows until one converges. The best attempt is returned either way.
        """
        position = np.asarray(position_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(position)) or not np.all(np.isfinite(quat_wxyz)):
            raise ValueError("IK target must be finite")
        quat, residual = project_attitude(position, quat_wxyz)
        target = self._world_from_base * pin.SE3(matrix_from_quat(quat), position)
        seeds = [] if q_seed_rad is None else [np.clip(np.asarray(q_seed_rad, float), _LOWER, _UPPER)]
        if restarts or not seeds:
            seeds += self._seeds(position, quat)
        if reach_problem(position, quat) is not None:
            seeds = seeds[:1]  # no arm length reaches it: one best-effort attempt is enough
        best: tuple[float, np.ndarray, float, float] | None = None
        for seed in seeds:
            q, pos_err, rot_err = self._lm(seed, target)
            cost = pos_err + self.config.orientation_weight_m_per_rad * rot_err
            if best is None or cost < best[0]:
                best = (cost, q, pos_err, rot_err)
            if pos_err <= self.config.position_tolerance_m and rot_err <= self.config.orientation_tolerance_rad:
                return IkResult(q, pos_err, rot_err, True, "", residual, quat)
        _, q, pos_err, rot_err = best
        return IkResult(q, pos_err, rot_err, False, self._why(position, quat, q, pos_err, rot_err), residual, quat)

    def _seeds(self, position: np.ndarray, quat: np.ndarray) -> list[np.ndarray]:
        """Closed-form planar seeds (both joint-1 branches x elbow up/down), then fixed shapes.

        The links of joints 2..4 lie in one vertical plane, so the wrist centre
        ``p - d5 * approach`` is a two-link problem; its exact solutions land LM inside the
        right basin, and LM then only polishes and enforces the limits.
        """
        radial = _radial_direction(position)
        phi = 0.0 if radial is None else float(np.arctan2(radial[1], radial[0]))
        approach = matrix_from_quat(quat)[:, 2]
        wrist = position - DH_D5_M * approach
        seeds, fallbacks = [], []
        for facing, shapes in ((phi, _FORWARD_SHAPES), (phi + np.pi, _BACKWARD_SHAPES)):
            f = np.array([np.cos(facing), np.sin(facing), 0.0])
            j1 = _wrap_into_limits(-facing, 0)  # joint 1 turns about -z: j1 = -facing
            dx, dz = float((wrist[:2] - _AXIS_XY_M) @ f[:2]) - DH_A1_M, float(wrist[2]) - SHOULDER_HEIGHT_M
            tool = float(np.arctan2(approach @ f, approach[2]))  # = j2 + j3 + j4
            cos_j3 = np.clip((dx * dx + dz * dz - DH_A2_M**2 - DH_A3_M**2) / (2 * DH_A2_M * DH_A3_M), -1.0, 1.0)
            for j3 in (np.arccos(cos_j3), -np.arccos(cos_j3)):
                j2 = np.arctan2(dx, dz) - np.arctan2(DH_A3_M * np.sin(j3), DH_A2_M + DH_A3_M * np.cos(j3))
                seeds.append(np.array([j1, j2, j3, tool - j2 - j3, 0.0]))
            fallbacks += [np.array([j1, *shape, 0.0]) for shape in shapes]
        out = []
        for q in seeds + fallbacks:
            q[1:4] = (q[1:4] + np.pi) % (2 * np.pi) - np.pi
            q[4] = _wrap_into_limits(self._roll_for(q, quat), 4)
            out.append(np.clip(q, _LOWER, _UPPER))
        return out

    def _roll_for(self, q: np.ndarray, quat: np.ndarray) -> float:
        """Joint 5 angle that best matches the target's roll, given joints 1..4 of ``q``."""
        q0 = q.copy()
        q0[4] = 0.0
        pin.framesForwardKinematics(self._model, self._data, self.kinematics.full_q(q0))
        x_now = (self._world_from_base.inverse() * self._data.oMf[self._frame_id]).rotation[:, 0]
        target = matrix_from_quat(quat)
        x_t, z_t = target[:, 0], target[:, 2]
        psi = float(np.arctan2(np.cross(x_now, x_t) @ z_t, x_now @ x_t))
        return -psi  # joint 5 turns about -z of the wrist

    def _error(self, q_arm: np.ndarray, target: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
        """Weighted error (6,) and its Jacobian (6, 5) at ``q_arm``, both in world axes."""
        q = self.kinematics.full_q(q_arm)
        jac = pin.computeFrameJacobian(
            self._model, self._data, q, self._frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )[:, self._idx_v]
        pin.updateFramePlacement(self._model, self._data, self._frame_id)
        now = self._data.oMf[self._frame_id]
        w = self.config.orientation_weight_m_per_rad
        err = np.concatenate([target.translation - now.translation, w * pin.log3(target.rotation @ now.rotation.T)])
        jac[3:] *= w
        return err, jac

    def _lm(self, q_start: np.ndarray, target: pin.SE3) -> tuple[np.ndarray, float, float]:
        cfg, w = self.config, self.config.orientation_weight_m_per_rad
        q = q_start.copy()
        err, jac = self._error(q, target)
        cost, lam = float(err @ err), cfg.lambda_init
        for _ in range(cfg.max_iterations):
            if (
                np.linalg.norm(err[:3]) <= cfg.position_tolerance_m
                and np.linalg.norm(err[3:]) / w <= cfg.orientation_tolerance_rad
            ):
                break
            jtj = jac.T @ jac
            damping = lam * (np.diag(np.diag(jtj)) + cfg.diagonal_floor * np.eye(5))
            q_try = np.clip(q + np.linalg.solve(jtj + damping, jac.T @ err), _LOWER, _UPPER)
            err_try, jac_try = self._error(q_try, target)
            cost_try = float(err_try @ err_try)
            if cost_try < cost:
                q, err, jac, cost, lam = q_try, err_try, jac_try, cost_try, max(lam / 3.0, 1e-9)
            else:
                lam *= 4.0
                if lam > 1e8:  # stuck (on a limit or a local minimum): let another seed try
                    break
        return q, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]) / w)

    def _why(self, position: np.ndarray, quat: np.ndarray, q: np.ndarray, pos_err: float, rot_err: float) -> str:
        reason = reach_problem(position, quat)
        if reason:
            return reason
        at_limit = [f"joint {j + 1}" for j in range(5) if min(q[j] - _LOWER[j], _UPPER[j] - q[j]) < 1e-3]
        limits = f"; {', '.join(at_limit)} at its limit" if at_limit else ""
        return (
            f"no joint solution within the limits: best is {1000 * pos_err:.1f} mm and "
            f"{np.degrees(rot_err):.1f} deg off{limits}"
        )
