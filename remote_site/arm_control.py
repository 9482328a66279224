"""What the arm is allowed to do next: limit checks, the deadman, program timing.

Pure logic with no simulator, so the safety rules read in one place and test fast:
- every target is checked against joint position limits before it is accepted;
- the reference the joints follow moves no faster than the velocity limits;
- streaming targets older than the deadman timeout make the arm hold where it is;
- a program is a timed joint trajectory from the current position; it is accepted only
  if following it stays inside the limits.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

HOLD, STREAMING, PROGRAM, PAUSED = "hold", "streaming", "program", "paused"


@dataclass(frozen=True)
class ArmLimits:
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray

    def __post_init__(self) -> None:
        if not (np.all(self.lower_rad < self.upper_rad) and np.all(self.velocity_rad_s > 0)):
            raise ValueError("arm limits must have lower < upper and positive velocities")

    def position_violation(self, q_rad: np.ndarray) -> str | None:
        """Why a joint position is outside the limits, or None."""
        if np.shape(q_rad) != self.lower_rad.shape:
            return f"expected {self.lower_rad.shape[0]} joint values, got shape {np.shape(q_rad)}"
        for j, (q, lo, hi) in enumerate(zip(q_rad, self.lower_rad, self.upper_rad)):
            if not lo <= q <= hi:
                return f"joint {j + 1} target {q:.4f} rad is outside its limits [{lo:.4f}, {hi:.4f}]"
        return None


@dataclass
class Program:
    program_id: str
    times_s: np.ndarray  # from the start, first segment starts at the start position
    positions_rad: np.ndarray  # (N+1, dof): the start position, then the waypoints
    started_s: float

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def position_at(self, t_s: float) -> np.ndarray:
        """Linear interpolation in joint space; waypoints are reached at their times."""
        t = np.clip(t_s - self.started_s, 0.0, self.duration_s)
        return np.array(
            [np.interp(t, self.times_s, self.positions_rad[:, j]) for j in range(self.positions_rad.shape[1])]
        )


@dataclass
class ArmController:
    limits: ArmLimits
    deadman_s: float = 0.2
    mode: str = HOLD
    reference_rad: np.ndarray = field(default=None)  # what the joint servos are told
    goal_rad: np.ndarray = field(default=None)
    program: Program | None = None
    _last_target_s: float = -np.inf
    paused_at_s: float | None = None

    def reset(self, q_rad: np.ndarray) -> None:
        """Hold at the measured position (start-up)."""
        self.reference_rad = np.array(q_rad, dtype=float)
        self.goal_rad = self.reference_rad.copy()
        self.mode, self.program = HOLD, None

    # --- commands (each returns None when accepted, else the reason) ------------------

    def stream(self, q_rad: np.ndarray, now_s: float) -> str | None:
        if self.mode in (PROGRAM, PAUSED):
            return f"program {self.program.program_id} is running; stop it before streaming"
        reason = self.limits.position_violation(q_rad)
        if reason:
            return reason
        if self.mode != STREAMING:
            log.info("arm: %s -> streaming", self.mode)
        self.mode, self.goal_rad, self._last_target_s = STREAMING, np.array(q_rad, dtype=float), now_s
        return None

    def start_program(
        self, program_id: str, times_s: np.ndarray, positions_rad: np.ndarray, now_s: float
    ) -> str | None:
        for i, q in enumerate(positions_rad):
            reason = self.limits.position_violation(q)
            if reason:
                return f"waypoint {i}: {reason}"
        path = np.vstack([self.reference_rad, positions_rad])
        times = np.concatenate([[0.0], times_s])
        dt = np.diff(times)
        if dt[0] <= 0:
            if not np.allclose(path[0], path[1], atol=1e-3):
                return "the first waypoint is due at t=0 but the arm is not there; give it time to get there"
            path[1] = path[0]  # close enough: start from where the arm is, no jump
        dt = np.maximum(dt, 1e-9)
        speed = np.abs(np.diff(path, axis=0)) / dt[:, None]
        over = speed > self.limits.velocity_rad_s[None, :] * 1.001
        if np.any(over):
            seg, joint = map(int, np.argwhere(over)[0])
            return (
                f"segment {seg} needs {speed[seg, joint]:.3f} rad/s on joint {joint + 1}, "
                f"above its limit of {self.limits.velocity_rad_s[joint]:.3f} rad/s"
            )
        log.info("arm: %s -> program %s (%.2f s)", self.mode, program_id, times[-1])
        self.mode, self.program = PROGRAM, Program(program_id, times, path, now_s)
        return None

    def hold(self, why: str) -> Program | None:
        """Stop where the reference is now; returns the program that was aborted, if any."""
        aborted = self.program
        if self.mode != HOLD:
            log.info("arm: %s -> hold (%s)", self.mode, why)
        self.mode, self.program, self.goal_rad, self.paused_at_s = HOLD, None, self.reference_rad.copy(), None
        return aborted

    def pause(self, now_s: float, why: str) -> bool:
        """Hold a running program where it is, able to resume; a paused one stays paused
        (the operator may be reported silent twice: heartbeat and liveliness); anything else
        just holds. Returns True if a program was paused now."""
        if self.mode == PAUSED:
            return False
        if self.mode != PROGRAM:
            self.hold(why)
            return False
        log.info("arm: program %s paused (%s)", self.program.program_id, why)
        self.mode, self.paused_at_s, self.goal_rad = PAUSED, now_s, self.reference_rad.copy()
        return True

    def resume(self, now_s: float) -> bool:
        """Continue a paused program from where it stopped (its clock shifted by the pause)."""
        if self.mode != PAUSED:
            return False
        self.program.started_s += now_s - self.paused_at_s
        log.info("arm: program %s resumed after %.2f s", self.program.program_id, now_s - self.paused_at_s)
        self.mode, self.paused_at_s = PROGRAM, None
        return True

    # --- the servo tick --------------------------------------------------------------

    def update(self, now_s: float, dt_s: float) -> tuple[np.ndarray, Program | None]:
        """Advance the reference one tick. Returns it and the program that just finished."""
        finished = None
        if self.mode == STREAMING and now_s - self._last_target_s > self.deadman_s:
            self.hold(f"no target for {1000 * (now_s - self._last_target_s):.0f} ms")
        if self.mode == PROGRAM:
            self.goal_rad = self.program.position_at(now_s)
        max_step = self.limits.velocity_rad_s * dt_s
        self.reference_rad = self.reference_rad + np.clip(self.goal_rad - self.reference_rad, -max_step, max_step)
        self.reference_rad = np.clip(self.reference_rad, self.limits.lower_rad, self.limits.upper_rad)
        # Done when the time is up *and* the reference is at the end: when the physics loop
        # drops time (a loaded host), the velocity-limited reference lags the program's clock,
        # and a "done" before it arrived would have the next program start from the wrong angles.
        if (
            self.mode == PROGRAM
            and now_s - self.program.started_s >= self.program.duration_s
            and np.allclose(self.reference_rad, self.goal_rad, atol=1e-9)
        ):
            finished = self.program
            self.mode, self.program = HOLD, None
            log.info("arm: program %s done -> hold", finished.program_id)
        return self.reference_rad, finished

    def progress(self, now_s: float) -> float:
        if self.program is None:
            return 1.0
        return float(np.clip((now_s - self.program.started_s) / max(self.program.duration_s, 1e-9), 0.0, 1.0))
