"""What the teaching service journals (common/journal.py), as records and back.

``path`` (v1): the taught path as the operator last had it acknowledged, with its revision
and speed scale; ``imu_calibration`` (v1): the handheld device's yaw offset (Q of eq. 8).
Reading a record back checks it as strictly as a path file (shapes, finite numbers, unit
quaternions, the point limit): a record that fails is kept aside by the journal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from local_site.teaching.program_io import SavedPath
from local_site.teaching.taught_path import TaughtPath, TaughtPoint

PATH_RECORD, PATH_VERSION = "path", 1
IMU_RECORD, IMU_VERSION = "imu_calibration", 1


def path_record(path: TaughtPath, speed_scale: float) -> dict[str, Any]:
    return {
        "revision": path.revision,
        "speed_scale": float(speed_scale),
        "positions_m": path.positions_m,
        "quats_wxyz": path.quats_wxyz,
        "residuals_deg": path.residuals_deg,
        "cameras": [p.camera for p in path.points],
        "pixels": np.array([p.pixel for p in path.points], dtype=float).reshape(-1, 2),
    }


def path_from_record(body: Any) -> tuple[TaughtPath, float]:
    """The path and speed scale in a ``path`` record; ValueError/KeyError/TypeError if it is not one."""
    revision, cameras = body["revision"], body["cameras"]
    if not isinstance(revision, int) or revision < 0 or not isinstance(cameras, list):
        raise ValueError("bad revision or camera list")
    n = len(body["positions_m"])
    if n == 0:  # an empty path (cleared): nothing to check point by point
        return TaughtPath((), revision), float(body["speed_scale"])
    saved = SavedPath(body["positions_m"], body["quats_wxyz"], float(body["speed_scale"]))  # its strict checks
    residuals = np.asarray(body["residuals_deg"], dtype=float).reshape(n)
    pixels = np.asarray(body["pixels"], dtype=float).reshape(n, 2)
    if len(cameras) != n or not all(isinstance(c, str) for c in cameras):
        raise ValueError("one camera name per point is needed")
    points = tuple(
        TaughtPoint(
            position_m=p, quat_wxyz=q, attitude_residual_deg=float(r), camera=c, pixel=(float(px[0]), float(px[1]))
        )
        for p, q, r, c, px in zip(saved.positions_m, saved.quats_wxyz, residuals, cameras, pixels)
    )
    return TaughtPath(points, revision), saved.speed_scale


def imu_record(yaw_offset_wxyz: np.ndarray) -> dict[str, Any]:
    return {"yaw_offset_wxyz": np.asarray(yaw_offset_wxyz, dtype=float)}


def imu_from_record(body: Any) -> np.ndarray:
    q = np.asarray(body["yaw_offset_wxyz"], dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-6:
        raise ValueError(f"the yaw offset {q.tolist()} is not a unit quaternion")
    return q
