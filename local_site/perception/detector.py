"""Object detection in one RGB-D frame, behind a small interface.

``Detector.detect(frame, world_from_camera)`` returns ``Detection``s: a class label, the
object's top-surface centre in the world frame, and its pixel area. The one implementation
here segments by colour (HSV ranges per label, OpenCV) and lifts each blob with the depth
image; a learned detector can implement the same protocol later (no weights can be
downloaded on these machines).

Where an object is: the centre of its top face (``top_centre_in_world``). Taking the top
face, not all points, keeps the sides a slanted view shows from pulling the centre towards
the camera.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from common.camera_model import PinholeIntrinsics, back_project_many
from common.transforms import transform_points

HsvRange = tuple[Sequence[int], Sequence[int]]


@dataclass(frozen=True)
class Detection:
    label: str
    position_in_world_m: np.ndarray  # (3,) centre of the top face
    pixels: int
    centre_px: tuple[float, float]
    yaw_rad: float = 0.0  # of the blob's outline on the floor, mod pi/2 (OpenCV minAreaRect)


def outline_yaw(
    uv: np.ndarray, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, world_from_camera: np.ndarray
) -> float:
    """Yaw (mod pi/2) of the least rectangle around the blob's points on the floor."""
    z = depth_m[uv[:, 1], uv[:, 0]].astype(float)
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 5:
        return 0.0
    xy = transform_points(world_from_camera, back_project_many(intrinsics, uv[ok].astype(float), z[ok]))[:, :2]
    (_, _), (_, _), angle_deg = cv2.minAreaRect(xy.astype(np.float32))
    return float(np.radians(angle_deg) % (np.pi / 2))


class Detector(Protocol):
    def detect(
        self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, world_from_camera: np.ndarray
    ) -> list[Detection]: ...


def colour_mask(rgb: np.ndarray, ranges: Sequence[HsvRange], *, hsv: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels inside any inclusive OpenCV HSV range (H 0..179); pass ``hsv``
    (the image already converted) to convert once for several masks."""
    if hsv is None:
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    mask = np.zeros(rgb.shape[:2], np.uint8)
    for lo, hi in ranges:
        mask |= cv2.inRange(hsv, np.asarray(lo, np.uint8), np.asarray(hi, np.uint8))
    return mask > 0


def blobs(mask: np.ndarray, min_pixels: int, max_pixels: int) -> list[np.ndarray]:
    """Pixel coordinates (N, 2) (u, v) of each 8-connected blob within the size bounds."""
    m = mask.astype(np.uint8)
    bx, by, bw, bh = cv2.boundingRect(m)  # label only the part of the image with mask pixels
    if bw == 0 or bh == 0:
        return []
    count, labels, stats, _ = cv2.connectedComponentsWithStats(m[by : by + bh, bx : bx + bw], connectivity=8)
    stats[:, cv2.CC_STAT_LEFT] += bx
    stats[:, cv2.CC_STAT_TOP] += by
    out = []
    for k in range(1, count):
        if min_pixels <= stats[k, cv2.CC_STAT_AREA] <= max_pixels:
            x0, y0, w, h = (
                int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
            )
            v, u = np.nonzero(labels[y0 - by : y0 - by + h, x0 - bx : x0 - bx + w] == k)  # in its bounding box only
            out.append(np.stack((u + x0, v + y0), axis=1))
    return out


def top_centre_in_world(
    uv: np.ndarray,
    brightness: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    world_from_camera: np.ndarray,
    top_share: float,
) -> np.ndarray | None:
    """Centre of the blob's top face in the world, or None without enough valid depth.

    The top face is chosen by colour, not depth: lit from above it is the brightest part
    of the blob (within ``top_share`` of the brightest pixel). Choosing the highest depth
    points instead would pick the readings noise made too short, which lie towards the
    camera. Its height is the median of those pixels' lifted depths; its centre is the
    mean of their rays cut at that height."""
    z = depth_m[uv[:, 1], uv[:, 0]].astype(float)
    value = brightness[uv[:, 1], uv[:, 0]].astype(float)
    face = (value >= top_share * value.max()) & np.isfinite(z) & (z > 0)
    if face.sum() < 3:
        return None
    points = transform_points(world_from_camera, back_project_many(intrinsics, uv[face].astype(float), z[face]))
    height = float(np.median(points[:, 2]))
    origin = world_from_camera[:3, 3]
    rays = points - origin
    scale = (height - origin[2]) / rays[:, 2]
    return np.append((origin[:2] + rays[:, :2] * scale[:, None]).mean(axis=0), height)


@dataclass(frozen=True)
class ColourDepthDetector:
    """Colour segmentation + depth: one label per HSV range set."""

    classes: Mapping[str, Sequence[HsvRange]]
    min_pixels: int = 6
    max_pixels: int = 20_000
    top_share: float = 0.9  # of the blob's brightest value: its top face
    max_height_m: float = 0.15  # higher blobs are on the robot (its blue wrist marker), not on the floor
    flat_labels: tuple[str, ...] = ("box",)  # low, open things: every pixel is their top (no face to pick)
    labels: tuple[str, ...] = field(init=False, default=())

    def __post_init__(self) -> None:
        if not self.classes:
            raise ValueError("the detector needs at least one class")
        object.__setattr__(self, "labels", tuple(self.classes))

    def detect(
        self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, world_from_camera: np.ndarray
    ) -> list[Detection]:
        out = []
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        for label, ranges in self.classes.items():
            for uv in blobs(colour_mask(rgb, ranges, hsv=hsv), self.min_pixels, self.max_pixels):
                share = 0.0 if label in self.flat_labels else self.top_share
                centre = top_centre_in_world(uv, hsv[..., 2], depth_m, intrinsics, world_from_camera, share)
                if centre is not None and centre[2] <= self.max_height_m:
                    c = uv.mean(axis=0)
                    yaw = outline_yaw(uv, depth_m, intrinsics, world_from_camera) if label in self.flat_labels else 0.0
                    out.append(Detection(label, centre, len(uv), (float(c[0]), float(c[1])), yaw))
        return out
