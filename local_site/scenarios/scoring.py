"""Scoring maths for the scenarios: exact surface points, plane and path errors."""

from __future__ import annotations

import numpy as np

from common.camera_model import PinholeIntrinsics, back_project
from common.transforms import rotation_angle_rad, transform_points


def box_top_corners(base_from_box: np.ndarray, half_sizes_m: np.ndarray) -> np.ndarray:
    """The four corners (4, 3) of a box's top face (+z of the box), in order around the face."""
    hx, hy, hz = half_sizes_m
    local = np.array([[-hx, -hy, hz], [hx, -hy, hz], [hx, hy, hz], [-hx, hy, hz]])
    return transform_points(base_from_box, local)


def inset_polygon_px(corners_px: np.ndarray, inset_px: float) -> np.ndarray:
    """Each corner of a convex image polygon moved inside so it is ``inset_px`` from both of
    its edges (along the corner's bisector): how far inside a careful person clicks."""
    out = []
    n = len(corners_px)
    for i, c in enumerate(corners_px):
        a = corners_px[i - 1] - c
        b = corners_px[(i + 1) % n] - c
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        half_angle = 0.5 * np.arccos(np.clip(a @ b, -1.0, 1.0))
        bisector = (a + b) / np.linalg.norm(a + b)
        out.append(c + bisector * inset_px / np.sin(half_angle))
    return np.array(out)


def pixel_ray_on_plane(
    intr: PinholeIntrinsics,
    base_from_camera: np.ndarray,
    u: float,
    v: float,
    plane_point: np.ndarray,
    plane_normal: np.ndarray,
) -> np.ndarray:
    """Where the ray through pixel (u, v) meets a plane: the true surface point under a click."""
    origin = base_from_camera[:3, 3]
    direction = base_from_camera[:3, :3] @ back_project(intr, u, v, 1.0)
    t = float(np.dot(plane_point - origin, plane_normal) / np.dot(direction, plane_normal))
    return origin + t * direction


def plane_distances_m(points: np.ndarray, plane_point: np.ndarray, plane_normal: np.ndarray) -> np.ndarray:
    n = plane_normal / np.linalg.norm(plane_normal)
    return np.abs((np.asarray(points) - plane_point) @ n)


def distance_to_polyline_m(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Each point's distance to the nearest segment of a polyline."""
    points, polyline = np.asarray(points, float), np.asarray(polyline, float)
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(np.einsum("nsk,sk->ns", points[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, 1), 1e-12), 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - nearest, axis=2), axis=1)


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) between two poses."""
    return float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) * 1000), float(
        np.degrees(rotation_angle_rad(estimate, truth))
    )


def stats(values: np.ndarray) -> dict[str, float | None]:
    """Mean and max, as the reports give them."""
    v = np.asarray(values, float)
    return (
        {"mean": round(float(np.mean(v)), 3), "max": round(float(np.max(v)), 3)}
        if v.size
        else {"mean": None, "max": None}
    )


def stats_mm(values_m: np.ndarray) -> dict[str, float | None]:
    return stats(np.asarray(values_m, float) * 1000)
