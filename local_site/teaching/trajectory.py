"""Taught poses -> a timed, checked joint trajectory the remote driver will accept.

1. Densify: between taught poses, straight Cartesian lines with slerped attitudes, one
   sample every ``step_m`` (or ``step_rad`` of tool rotation); each sample is solved by IK
   warm-started from the previous one, so the tool follows the line and the arm never
   switches configuration mid-segment (a jump is reported, not executed).
2. Lead-in: a joint-space move from the arm's current angles to the first taught pose,
   sampled finely so it is timed and collision-checked like the rest.
3. Timing: the driver interpolates linearly between waypoints, so each segment has one
   joint velocity. Path speed is bounded by the operator's Cartesian speed
   (``cartesian_speed_m_s * speed_scale``) and by every joint's velocity limit (times
   ``velocity_margin``); a forward/backward pass limits the path acceleration so joints
   stay under ``acceleration_limit_rad_s2`` (trapezoid-like profile, at rest at every
   taught pose), then waypoints whose finite-difference acceleration is still too high
   (curvature in joint space) are slowed until none is.
4. Checks: joint limits, IK convergence everywhere, configuration jumps, collisions (coal,
   arm vs world and non-adjacent links). Any problem blocks ``to_joint_trajectory``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from common.messages import JointTrajectory
from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S, ArmKinematics
from common.transforms import matrix_from_quat, rotation_angle_rad
from local_site.teaching.collision import CollisionChecker
from local_site.teaching.ik import ArmIk

# Conservative joint accelerations for program execution (the youBot's geared joints do
# far more; these keep the simulated servos' tracking error small).
ARM_ACCELERATION_LIMIT_RAD_S2: np.ndarray = np.array([2.0, 2.0, 2.5, 3.0, 3.0])
ARM_ACCELERATION_LIMIT_RAD_S2.setflags(write=False)
MAX_WAYPOINTS = 10_000  # JointTrajectory.time_from_start_s holds at most this many


class PlanError(ValueError):
    """A program that must not be sent (it has problems), or unusable planner inputs."""


@dataclass(frozen=True)
class PlannerConfig:
    cartesian_speed_m_s: float = 0.05  # at speed_scale 1
    cartesian_accel_m_s2: float = 0.25
    rotation_radius_m: float = 0.1  # 1 rad of tool rotation counts as 0.1 m of path
    step_m: float = 0.005
    step_rad: float = 0.05
    lead_in_step_rad: float = 0.01
    lead_in_speed_m_s: float = 0.1  # tool speed cap during the lead-in, at speed_scale 1
    velocity_margin: float = 0.9
    acceleration_limit_rad_s2: tuple[float, ...] = tuple(ARM_ACCELERATION_LIMIT_RAD_S2)
    max_speed_scale: float = 4.0
    max_joint_jump_rad: float = 0.25  # per dense step; more means a configuration switch

    def __post_init__(self) -> None:
        positive = (
            "cartesian_speed_m_s",
            "cartesian_accel_m_s2",
            "rotation_radius_m",
            "step_m",
            "step_rad",
            "lead_in_step_rad",
            "lead_in_speed_m_s",
            "max_speed_scale",
            "max_joint_jump_rad",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.velocity_margin <= 1:
            raise ValueError(f"velocity_margin must be in (0, 1], got {self.velocity_margin}")
        if len(self.acceleration_limit_rad_s2) != 5 or min(self.acceleration_limit_rad_s2) <= 0:
            raise ValueError("acceleration_limit_rad_s2 needs 5 positive values")


@dataclass(frozen=True)
class PlannedProgram:
    times_s: np.ndarray  # (N,), times_s[0] = 0 at the start angles
    q_rad: np.ndarray  # (N, 5), q_rad[0] = the start angles
    ee_path_in_base: np.ndarray  # (N, 3)
    attitude_residual_deg: np.ndarray  # (M,) per taught point: requested vs reachable
    taught_index: np.ndarray  # (M,) waypoint index of each taught pose
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def to_joint_trajectory(self, program_id: str) -> JointTrajectory:
        """The program for the driver: waypoints after the start, the first one due at t > 0."""
        if self.problems:
            raise PlanError("program has problems: " + "; ".join(self.problems))
        if len(self.times_s) < 2:
            raise PlanError("program has no motion")
        if len(self.times_s) - 1 > MAX_WAYPOINTS:
            raise PlanError(f"{len(self.times_s) - 1} waypoints exceed the message limit of {MAX_WAYPOINTS}")
        return JointTrajectory(
            program_id=program_id, time_from_start_s=self.times_s[1:].copy(), position_rad=self.q_rad[1:].copy()
        )


def joint_accelerations_rad_s2(times_s: np.ndarray, q_rad: np.ndarray) -> np.ndarray:
    """(N, 5) finite-difference accelerations at the waypoints of a linearly interpolated
    program that starts and ends at rest: velocity change over the mean adjacent duration."""
    dt = np.diff(times_s)
    v = np.diff(q_rad, axis=0) / dt[:, None]
    v_ext = np.vstack([np.zeros(5), v, np.zeros(5)])
    dt_ext = np.concatenate([[0.0], dt, [0.0]])
    return np.diff(v_ext, axis=0) / (0.5 * (dt_ext[:-1] + dt_ext[1:]))[:, None]


def time_path(
    q_rad: np.ndarray,
    ds_m: np.ndarray,
    speed_cap_m_s: np.ndarray,
    stops: np.ndarray,
    *,
    config: PlannerConfig,
    check_budget: Callable[[str], None] = lambda _done: None,
) -> tuple[np.ndarray, bool]:
    """Waypoint times for a path with segment lengths ``ds_m`` (path metric); see module doc.
    ``check_budget`` is called each pass and may raise to stop a plan that takes too long.

    Returns (times (N,), whether the acceleration limit could be met everywhere).
    """
    vmax = ARM_VELOCITY_LIMIT_RAD_S * config.velocity_margin
    amax = np.asarray(config.acceleration_limit_rad_s2)
    dq = np.abs(np.diff(q_rad, axis=0)) + 1e-12
    ds = np.maximum(ds_m, 1e-9)
    cap = np.minimum(speed_cap_m_s, np.min(vmax * ds[:, None] / dq, axis=1))  # path speed per segment
    alpha = np.minimum(config.cartesian_accel_m_s2, 0.9 * np.min(amax * ds[:, None] / dq, axis=1))
    bound = np.minimum(np.concatenate([[0.0], cap]), np.concatenate([cap, [0.0]]))
    bound[stops] = 0.0
    for iteration in range(300):
        check_budget(f"timing pass {iteration + 1}")
        w = bound.copy()
        for k in range(len(ds)):  # forward: accelerate no faster than alpha
            w[k + 1] = min(w[k + 1], np.sqrt(w[k] ** 2 + 2 * alpha[k] * ds[k]))
        for k in range(len(ds) - 1, -1, -1):  # backward: decelerate no faster than alpha
            w[k] = min(w[k], np.sqrt(w[k + 1] ** 2 + 2 * alpha[k] * ds[k]))
        dt = np.maximum(2 * ds / np.maximum(w[:-1] + w[1:], 1e-12), ds / cap)
        times = np.concatenate([[0.0], np.cumsum(dt)])
        over = np.any(np.abs(joint_accelerations_rad_s2(times, q_rad)) > amax, axis=1)
        if not over.any():
            return times, True
        # Slow the waypoints around each violation (curvature in joint space at speed).
        hit = over | np.roll(over, 1) | np.roll(over, -1)
        bound[hit] *= 0.8
        alpha[over[:-1] | over[1:]] *= 0.8  # at rest the only lever is the path acceleration
    return times, False


def _slerp(q0_wxyz: np.ndarray, q1_wxyz: np.ndarray, s: float) -> np.ndarray:
    a, b = pin.Quaternion(*q0_wxyz), pin.Quaternion(*q1_wxyz)
    out = a.slerp(s, b)
    return np.array([out.w, out.x, out.y, out.z])


class TrajectoryPlanner:
    """Builds ``PlannedProgram``s; holds the IK solver and the collision model (built once)."""

    def __init__(
        self,
        *,
        kinematics: ArmKinematics,
        ik: ArmIk,
        collisions: CollisionChecker | None,
        config: PlannerConfig | None = None,
    ) -> None:
        self.kinematics, self.ik, self.collisions = kinematics, ik, collisions
        self.config = config if config is not None else PlannerConfig()
        self._deadline: float | None = None  # of the plan in progress (one at a time per planner)
        self._budget_s: float | None = None

    def plan(
        self,
        positions_m: np.ndarray,
        quats_wxyz: np.ndarray,
        *,
        start_q_rad: np.ndarray,
        speed_scale: float = 1.0,
        budget_s: float | None = None,
    ) -> PlannedProgram:
        """Plan the program; with ``budget_s``, a plan that takes longer raises PlanError
        (checked per IK sample and per collision check: a hopeless path cannot hold a worker)."""
        cfg = self.config
        self._deadline = None if budget_s is None else time.monotonic() + budget_s
        self._budget_s = budget_s
        positions = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        quats = np.asarray(quats_wxyz, dtype=float).reshape(-1, 4)
        start = np.asarray(start_q_rad, dtype=float).reshape(5)
        if len(positions) == 0 or len(quats) != len(positions):
            raise PlanError(f"need >= 1 taught pose with one attitude each, got {len(positions)} / {len(quats)}")
        if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(quats)) and np.all(np.isfinite(start))):
            raise PlanError("taught poses and start angles must be finite")
        if not 0 < speed_scale <= cfg.max_speed_scale:
            raise PlanError(f"speed_scale must be in (0, {cfg.max_speed_scale}], got {speed_scale}")
        problems: list[str] = []
        if np.any(start < ARM_LIMITS_RAD[:, 0]) or np.any(start > ARM_LIMITS_RAD[:, 1]):
            problems.append(f"start angles {np.round(start, 3).tolist()} are outside the joint limits")

        targets, segment, taught_sample = self._dense_targets(positions, quats)
        q_path, residual_deg = self._solve(targets, segment, taught_sample, start, problems)
        lead = self._lead_in(start, q_path[0])
        q_all = np.vstack([lead, q_path])
        taught_index = taught_sample + len(lead)
        poses = [self.kinematics.frame_in_base(q) for q in q_all]
        ee = np.array([p[:3, 3] for p in poses])
        ds = np.array(
            [
                max(np.linalg.norm(b[:3, 3] - a[:3, 3]), cfg.rotation_radius_m * rotation_angle_rad(a, b))
                for a, b in zip(poses[:-1], poses[1:])
            ]
        )
        speed_cap = np.full(len(ds), cfg.cartesian_speed_m_s * speed_scale)
        speed_cap[: len(lead)] = cfg.lead_in_speed_m_s * speed_scale
        if self.collisions is not None:
            problems += self._collision_problems(q_all, len(lead), segment)
        if len(q_all) < 2:
            return PlannedProgram(np.zeros(1), q_all, ee, residual_deg, taught_index, problems)
        times, accel_ok = time_path(q_all, ds, speed_cap, taught_index, config=cfg, check_budget=self._check_budget)
        if not accel_ok:
            problems.append("could not time the path within the joint acceleration limits")
        return PlannedProgram(times, q_all, ee, residual_deg, taught_index, problems)

    def _dense_targets(self, positions: np.ndarray, quats: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
        """Cartesian samples: (position, quat) list, segment index per sample, taught sample indices."""
        cfg = self.config
        targets, segment, taught = [(positions[0], quats[0])], [-1], [0]
        for i in range(len(positions) - 1):
            p0, p1, q0, q1 = positions[i], positions[i + 1], quats[i], quats[i + 1]
            angle = float(np.linalg.norm(pin.log3(matrix_from_quat(q0).T @ matrix_from_quat(q1))))
            n = int(np.ceil(max(np.linalg.norm(p1 - p0) / cfg.step_m, angle / cfg.step_rad)))
            for j in range(1, n + 1):
                s = j / n
                targets.append((p0 + s * (p1 - p0), _slerp(q0, q1, s)))
                segment.append(i)
            taught.append(len(targets) - 1)  # a repeated pose (n = 0) shares the previous sample
        return targets, np.array(segment), np.array(taught)

    def _solve(
        self, targets: list, segment: np.ndarray, taught_sample: np.ndarray, start: np.ndarray, problems: list[str]
    ) -> tuple[np.ndarray, np.ndarray]:
        """IK along the samples, warm-started; failures reported per taught point and per segment."""
        q_prev, out, residual_rad, failed = start, [], [], {}
        taught_set = set(taught_sample.tolist())
        for k, (position, quat) in enumerate(targets):
            self._check_budget(f"{k} of {len(targets)} path samples solved")
            result = self.ik.solve(position, quat, q_seed_rad=q_prev, restarts=(k == 0))
            lost = k > 0 and not result.converged and (k - 1) not in failed
            if lost or (not result.converged and k in taught_set):  # warm start lost: try the restarts
                result = self.ik.solve(position, quat, q_seed_rad=q_prev, restarts=True)
                jump = float(np.max(np.abs(result.q_rad - q_prev)))
                if result.converged and jump > self.config.max_joint_jump_rad:
                    failed[k] = f"the arm would have to switch configuration ({jump:.2f} rad jump)"
            if not result.converged:
                failed[k] = result.reason
            residual_rad.append(result.attitude_residual_rad)
            out.append(result.q_rad)
            q_prev = result.q_rad
        for i, k in enumerate(taught_sample):
            if k in failed:
                problems.append(f"taught point {i + 1}: {failed[k]}")
        reported: set[int] = set()
        for k, reason in sorted(failed.items()):
            if k not in taught_set and segment[k] not in reported:
                reported.add(segment[k])
                problems.append(f"segment {segment[k] + 1}->{segment[k] + 2}: {reason}")
        return np.array(out), np.degrees(np.array(residual_rad)[taught_sample])

    def _check_budget(self, done: str) -> None:
        if self._deadline is not None and time.monotonic() > self._deadline:
            raise PlanError(
                f"planning stopped at its budget of {self._budget_s:g} s ({done}): "
                "shorten the path or move its points closer together"
            )

    def _lead_in(self, start: np.ndarray, first: np.ndarray) -> np.ndarray:
        """Joint-space samples from the start angles up to (not including) the first pose."""
        n = int(np.ceil(np.max(np.abs(first - start)) / self.config.lead_in_step_rad))
        return np.array([start + (first - start) * j / n for j in range(n)]) if n > 0 else np.zeros((0, 5))

    def _collision_problems(self, q_all: np.ndarray, n_lead: int, segment: np.ndarray) -> list[str]:
        out: dict[str, set[str]] = {}
        for k, q in enumerate(q_all):
            self._check_budget(f"{k} of {len(q_all)} waypoints checked for collisions")
            hits = self.collisions.collisions(q)
            if hits:
                seg = -2 if k < n_lead else segment[k - n_lead]
                where = "lead-in" if seg == -2 else ("taught point 1" if seg == -1 else f"segment {seg + 1}->{seg + 2}")
                out.setdefault(where, set()).update(hits)
        return [f"collision on the {where}: {', '.join(sorted(hits))}" for where, hits in out.items()]
