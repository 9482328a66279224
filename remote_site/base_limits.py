"""The youBot base's safety envelope as one pure function: speed and acceleration limits.

Plain code on purpose: it decides what the base is allowed to do next, so it must be
readable in one screen and testable without a simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BaseLimits:
    max_linear_m_s: float = 0.8  # youBot limits, seed 002 §4.2
    max_linear_accel_m_s2: float = 0.5
    max_angular_rad_s: float = 1.0
    max_angular_accel_rad_s2: float = 1.0

    def __post_init__(self) -> None:
        values = (
            self.max_linear_m_s,
            self.max_linear_accel_m_s2,
            self.max_angular_rad_s,
            self.max_angular_accel_rad_s2,
        )
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError("base limits must be positive")

    def violation(self, twist: np.ndarray) -> str | None:
        """Why a commanded (vx, vy, wz) is outside the limits, or None if it is inside."""
        if not np.all(np.isfinite(twist)):  # fail closed
            return f"twist {list(twist)} is not finite"
        linear = float(np.hypot(twist[0], twist[1]))
        if linear > self.max_linear_m_s * 1.001:
            return f"linear speed {linear:.3f} m/s exceeds the limit of {self.max_linear_m_s} m/s"
        if abs(twist[2]) > self.max_angular_rad_s * 1.001:
            return f"angular speed {abs(twist[2]):.3f} rad/s exceeds the limit of {self.max_angular_rad_s} rad/s"
        return None

    def clamp(self, twist: np.ndarray) -> tuple[np.ndarray, str | None]:
        """``twist`` inside the speed limits (the linear part scaled as a vector, so its
        direction is kept) and, if it had to be clamped, why; a finite twist is expected."""
        reason = self.violation(twist)
        out = np.array(twist, dtype=float)
        linear = np.hypot(out[0], out[1])
        if linear > self.max_linear_m_s:
            out[:2] *= self.max_linear_m_s / linear
        out[2] = np.clip(out[2], -self.max_angular_rad_s, self.max_angular_rad_s)
        return out, reason


def step_towards(current: np.ndarray, wanted: np.ndarray, dt_s: float, limits: BaseLimits) -> np.ndarray:
    """The next applied twist: ``wanted`` clipped to the speed limits, reached no faster than
    the acceleration limits allow (linear part as a vector, so direction is kept)."""
    wanted, _ = limits.clamp(wanted)
    out = np.array(current, dtype=float)
    delta = wanted[:2] - out[:2]
    max_step = limits.max_linear_accel_m_s2 * dt_s
    norm = np.hypot(delta[0], delta[1])
    out[:2] += delta if norm <= max_step else delta * (max_step / norm)
    out[2] += np.clip(
        wanted[2] - out[2], -limits.max_angular_accel_rad_s2 * dt_s, limits.max_angular_accel_rad_s2 * dt_s
    )
    return out
