"""The taught path as a value: every edit builds a new path or fails, never half-applies.

That is what keeps the point list uncorrupted when a click is bad: the service computes
the new path completely and only then swaps it in.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

# Default attitude of a taught point before attitude teaching: the tool pointing straight
# down (approach axis = -z of the base), fingers opening along the base's y axis.
TOOL_DOWN_WXYZ = np.array([0.0, 0.70710678, 0.70710678, 0.0])
MAX_POINTS = 200


class PathEditError(ValueError):
    """An edit that cannot be applied; the path is unchanged."""


@dataclass(frozen=True)
class TaughtPoint:
    position_m: np.ndarray  # in the base frame
    quat_wxyz: np.ndarray = field(default_factory=lambda: TOOL_DOWN_WXYZ.copy())
    attitude_residual_deg: float = 0.0
    camera: str = ""  # where it was clicked, for the record
    pixel: tuple[float, float] = (float("nan"), float("nan"))


@dataclass(frozen=True)
class TaughtPath:
    points: tuple[TaughtPoint, ...] = ()
    revision: int = 0

    def __len__(self) -> int:
        return len(self.points)

    @property
    def positions_m(self) -> np.ndarray:
        return np.array([p.position_m for p in self.points]).reshape(-1, 3)

    @property
    def quats_wxyz(self) -> np.ndarray:
        return np.array([p.quat_wxyz for p in self.points]).reshape(-1, 4)

    @property
    def residuals_deg(self) -> np.ndarray:
        return np.array([p.attitude_residual_deg for p in self.points], dtype=float)

    def _with(self, points: list[TaughtPoint]) -> TaughtPath:
        return TaughtPath(tuple(points), self.revision + 1)

    def check_index(self, index: int, *, allow_end: bool = False) -> int:
        limit = len(self.points) + (1 if allow_end else 0)
        if not 0 <= index < limit:
            raise PathEditError(f"index {index} is out of range: the path has {len(self.points)} points")
        return index

    def add(self, point: TaughtPoint) -> TaughtPath:
        return self.insert(len(self.points), point)

    def insert(self, index: int, point: TaughtPoint) -> TaughtPath:
        if len(self.points) >= MAX_POINTS:
            raise PathEditError(f"the path already has the maximum of {MAX_POINTS} points")
        points = list(self.points)
        points.insert(self.check_index(index, allow_end=True), point)
        return self._with(points)

    def move(self, index: int, point: TaughtPoint) -> TaughtPath:
        points = list(self.points)
        points[self.check_index(index)] = point
        return self._with(points)

    def delete(self, index: int) -> TaughtPath:
        points = list(self.points)
        del points[self.check_index(index)]
        return self._with(points)

    def reorder(self, order: list[int]) -> TaughtPath:
        if sorted(order) != list(range(len(self.points))):
            raise PathEditError(f"order {order} is not a permutation of 0..{len(self.points) - 1}")
        return self._with([self.points[i] for i in order])

    def clear(self) -> TaughtPath:
        return self._with([])

    def with_attitudes(self, quats_wxyz: np.ndarray, residuals_deg: np.ndarray) -> TaughtPath:
        if len(quats_wxyz) != len(self.points) or len(residuals_deg) != len(self.points):
            raise PathEditError("one attitude per taught point is needed")
        return self._with(
            [
                replace(p, quat_wxyz=np.asarray(q, float), attitude_residual_deg=float(r))
                for p, q, r in zip(self.points, quats_wxyz, residuals_deg)
            ]
        )
