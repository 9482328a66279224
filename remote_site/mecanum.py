"""Mecanum wheel kinematics of the youBot base (the standard model; seed 002 §3.1).

Wheel order: front-left, front-right, rear-left, rear-right. Base frame: x forward, y left.
Positive wheel speed drives that wheel's contact point forward. With wheel radius r and
lx, ly the half wheelbase and half track:

    w_fl = (vx - vy - (lx + ly) wz) / r      w_fr = (vx + vy + (lx + ly) wz) / r
    w_rl = (vx + vy - (lx + ly) wz) / r      w_rr = (vx - vy + (lx + ly) wz) / r
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MecanumGeometry:
    wheel_radius_m: float = 0.0475
    half_wheelbase_m: float = 0.228
    half_track_m: float = 0.158

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) and v > 0 for v in (self.wheel_radius_m, self.half_wheelbase_m, self.half_track_m)):
            raise ValueError("mecanum geometry must be positive")

    @property
    def _matrix(self) -> np.ndarray:
        k = self.half_wheelbase_m + self.half_track_m
        return np.array([[1.0, -1.0, -k], [1.0, 1.0, k], [1.0, 1.0, -k], [1.0, -1.0, k]]) / self.wheel_radius_m

    def wheel_speeds(self, vx_m_s: float, vy_m_s: float, wz_rad_s: float) -> np.ndarray:
        """Inverse kinematics: body twist → the four wheel speeds (rad/s)."""
        return self._matrix @ np.array([vx_m_s, vy_m_s, wz_rad_s], dtype=float)

    def twist(self, wheel_rad_s: np.ndarray) -> np.ndarray:
        """Forward kinematics: four wheel speeds → body twist (vx, vy, wz), least squares."""
        return np.linalg.pinv(self._matrix) @ np.asarray(wheel_rad_s, dtype=float)
