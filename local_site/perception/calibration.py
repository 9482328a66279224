"""The overhead camera's calibration from four surveyed floor markers (seed 004 III-C).

The markers' pixels (colour blobs) are matched to their surveyed floor positions by trying
every assignment with OpenCV's planar pose solver (IPPE) and keeping the one that
reprojects best: a mirrored or shuffled assignment cannot be fitted by a real camera, and
the surveyed quad is uneven, so one assignment wins clearly. The same correspondences give
``floor_from_image`` (homography, for the HSV floor map) and ``world_from_camera`` (for
lifting depth to the world).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from common.camera_model import PinholeIntrinsics
from common.messages import FloorCalibration
from local_site.perception.detector import HsvRange, blobs, colour_mask
from local_site.planning.homography import floor_homography


class CalibrationError(Exception):
    """The markers were not found or do not fit; the message says which."""


@dataclass(frozen=True, eq=False)
class OverheadCalibration:
    world_from_camera: np.ndarray  # 4x4, OpenCV camera axes
    floor_from_image: np.ndarray  # 3x3 homography pixels -> floor metres
    rms_px: float
    marker_px: np.ndarray  # (4, 2), in the order of the surveyed markers

    def to_message(self, camera: str) -> FloorCalibration:
        return FloorCalibration(
            camera=camera,
            world_from_camera=self.world_from_camera,
            floor_from_image=self.floor_from_image,
            rms_px=self.rms_px,
            marker_px=self.marker_px,
        )

    @classmethod
    def from_message(cls, msg: FloorCalibration) -> OverheadCalibration:
        return cls(msg.world_from_camera, msg.floor_from_image, msg.rms_px, msg.marker_px)


def marker_pixels(
    rgb: np.ndarray, hsv_ranges: Sequence[HsvRange], *, min_pixels: int = 20, max_pixels: int = 20_000
) -> np.ndarray:
    """(M, 2) centroids of the marker-coloured blobs."""
    found = blobs(colour_mask(rgb, hsv_ranges), min_pixels, max_pixels)
    return np.array([b.mean(axis=0) for b in found]).reshape(-1, 2)


def calibrate(
    rgb: np.ndarray,
    intrinsics: PinholeIntrinsics,
    markers_xy_m: Sequence[Sequence[float]],
    hsv_ranges: Sequence[HsvRange],
    *,
    max_rms_px: float = 2.0,
) -> OverheadCalibration:
    floor = np.asarray(markers_xy_m, float).reshape(-1, 2)
    seen = marker_pixels(rgb, hsv_ranges)
    if len(seen) != len(floor):
        raise CalibrationError(f"found {len(seen)} floor markers in the image, expected {len(floor)}")
    object_points = np.hstack((floor, np.zeros((len(floor), 1))))
    best: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
    for order in itertools.permutations(range(len(seen))):
        px = seen[list(order)]
        ok, rvec, tvec = cv2.solvePnP(object_points, px, intrinsics.K, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        reproj, _ = cv2.projectPoints(object_points, rvec, tvec, intrinsics.K, None)
        rms = float(np.sqrt(np.mean(np.sum((reproj.reshape(-1, 2) - px) ** 2, axis=1))))
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3], camera_from_world[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        world_from_camera = np.linalg.inv(camera_from_world)
        if world_from_camera[2, 3] <= 0:  # a camera under the floor is a mirrored fit
            continue
        if best is None or rms < best[0]:
            best = (rms, world_from_camera, px, camera_from_world)
    if best is None or best[0] > max_rms_px:
        raise CalibrationError(
            f"the floor markers fit no camera pose within {max_rms_px} px"
            + ("" if best is None else f" (best {best[0]:.2f} px)")
        )
    rms, world_from_camera, px, _ = best
    return OverheadCalibration(world_from_camera, floor_homography(px, floor), rms, px)
