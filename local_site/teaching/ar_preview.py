"""AR preview: the virtual robot, taught points and planned path drawn into a camera image.

The virtual robot is the shared robot description (common/robot/youbot.xml) posed by
Pinocchio and seen through the registered camera (``base_from_camera`` and the camera's
intrinsics). Each visual geom is a convex primitive, so the convex hull of its projected
surface samples is its exact silhouette: no GL context is needed at the local site and
any pinhole model works. When the virtual joints equal the real ones and the registration
is right, the silhouette covers the robot in the image.
"""

from __future__ import annotations

import cv2
import numpy as np
import pinocchio as pin

from common.camera_model import PinholeIntrinsics, project
from common.robot_model import ARM_JOINTS, ROBOT_MJCF
from common.transforms import invert, transform_points

_RING = np.stack(
    [np.cos(np.linspace(0, 2 * np.pi, 16, endpoint=False)), np.sin(np.linspace(0, 2 * np.pi, 16, endpoint=False))],
    axis=1,
)


def _sphere_samples(radius: float, centre_z: float = 0.0) -> np.ndarray:
    pts = []
    for elev in np.linspace(-np.pi / 2, np.pi / 2, 7):
        ring = _RING * np.cos(elev) * radius
        pts.append(np.column_stack([ring, np.full(len(ring), np.sin(elev) * radius + centre_z)]))
    return np.vstack(pts)


def _surface_samples(shape: object) -> np.ndarray | None:
    """Points on a coal primitive's surface, in the geom frame (None for unsupported shapes)."""
    name = type(shape).__name__
    if name == "Box":
        hx, hy, hz = shape.halfSide
        return np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    if name == "Cylinder":
        ring = _RING * shape.radius
        return np.vstack([np.column_stack([ring, np.full(16, z)]) for z in (-shape.halfLength, shape.halfLength)])
    if name == "Capsule":
        return np.vstack([_sphere_samples(shape.radius, z) for z in (-shape.halfLength, shape.halfLength)])
    if name == "Sphere":
        return _sphere_samples(shape.radius)
    return None


class RobotOverlay:
    """Draws the virtual robot at any arm configuration into an image."""

    def __init__(self) -> None:
        models = pin.buildModelsFromMJCF(str(ROBOT_MJCF))
        self.model, self.visual = models[0], models[2]
        self.data, self.visual_data = self.model.createData(), pin.GeometryData(self.visual)
        self._arm_idx_q = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINTS])
        self._samples = [
            (i, pts)
            for i, g in enumerate(self.visual.geometryObjects)
            if (pts := _surface_samples(g.geometry)) is not None
        ]

    def silhouettes(
        self, q_arm_rad: np.ndarray, intrinsics: PinholeIntrinsics, base_from_camera: np.ndarray
    ) -> list[np.ndarray]:
        """One convex polygon (K, 2) of pixel coordinates per visible geom."""
        q = pin.neutral(self.model)
        q[self._arm_idx_q] = q_arm_rad
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.visual, self.visual_data)
        camera_from_base = invert(base_from_camera)
        polygons = []
        for i, pts in self._samples:
            in_camera = transform_points(camera_from_base @ self.visual_data.oMg[i].homogeneous, pts)
            if np.any(in_camera[:, 2] <= 0.05):  # behind or too close to the camera: skip
                continue
            uv = project(intrinsics, in_camera).astype(np.float32)
            polygons.append(cv2.convexHull(uv).reshape(-1, 2))
        return polygons

    def draw(
        self,
        rgb: np.ndarray,
        q_arm_rad: np.ndarray,
        intrinsics: PinholeIntrinsics,
        base_from_camera: np.ndarray,
        *,
        color_rgb: tuple[int, int, int] = (0, 220, 255),
        alpha: float = 0.45,
    ) -> np.ndarray:
        """A copy of ``rgb`` with the virtual robot blended in and outlined."""
        layer = rgb.copy()
        polygons = [
            np.round(p * 16).astype(np.int32) for p in self.silhouettes(q_arm_rad, intrinsics, base_from_camera)
        ]
        for poly in polygons:  # sub-pixel vertices: 4 fractional bits
            cv2.fillConvexPoly(layer, poly, color_rgb, lineType=cv2.LINE_AA, shift=4)
        out = cv2.addWeighted(layer, alpha, rgb, 1.0 - alpha, 0.0)
        cv2.polylines(out, polygons, True, color_rgb, 1, cv2.LINE_AA, shift=4)
        return out


def draw_path(
    rgb: np.ndarray,
    intrinsics: PinholeIntrinsics,
    base_from_camera: np.ndarray,
    *,
    taught_in_base: np.ndarray,
    planned_in_base: np.ndarray | None = None,
) -> np.ndarray:
    """Taught points (numbered circles) and the planned end-effector path, drawn in place."""
    camera_from_base = invert(base_from_camera)

    def pixels(points: np.ndarray) -> np.ndarray:
        cam = transform_points(camera_from_base, np.asarray(points, float).reshape(-1, 3))
        return np.round(project(intrinsics, cam)).astype(np.int32)

    if planned_in_base is not None and len(planned_in_base) > 1:
        cv2.polylines(rgb, [pixels(planned_in_base)], False, (255, 200, 0), 2, cv2.LINE_AA)
    for i, (u, v) in enumerate(pixels(taught_in_base) if len(taught_in_base) else []):
        cv2.circle(rgb, (int(u), int(v)), 5, (255, 60, 60), 2, cv2.LINE_AA)
        cv2.putText(
            rgb, str(i), (int(u) + 6, int(v) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 60, 60), 1, cv2.LINE_AA
        )
    return rgb
