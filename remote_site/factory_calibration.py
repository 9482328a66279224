"""The intrinsics a real camera reports: its factory calibration, not the truth.

A real RGB-D camera publishes intrinsics measured once at the factory, off from its true
optics by that calibration's error. The render knows the truth exactly; handing it to the
local site would make every accuracy figure too good (issue #14). So a camera can publish
intrinsics off by a seeded factory error of the size such calibrations have: focal lengths
within ±0.3 % and the principal point within ±2 px (the spread of factory values against
re-calibration reported for the Kinect v1 by Smisek et al., ICCV workshops 2011, and for
the RealSense D400 by Intel's "Self-calibration for depth cameras" whitepaper, 2019).
Ground truth stays with the render and the scoring.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.messages import CameraInfo

FOCAL_ERROR_FRACTION = 0.003
PRINCIPAL_POINT_ERROR_PX = 2.0


def factory_intrinsics(truth: CameraInfo, *, seed: int) -> CameraInfo:
    """``truth`` as this device's factory calibration reports it (the same for a seed)."""
    rng = np.random.default_rng([seed, 0xCA1])  # its own stream: the noise seeds stay as they were
    fx, fy = 1 + rng.uniform(-FOCAL_ERROR_FRACTION, FOCAL_ERROR_FRACTION, 2)
    dx, dy = rng.uniform(-PRINCIPAL_POINT_ERROR_PX, PRINCIPAL_POINT_ERROR_PX, 2)
    return replace(truth, fx=truth.fx * fx, fy=truth.fy * fy, cx=truth.cx + dx, cy=truth.cy + dy)
