"""The base's distance to the task's own items (objects and the box), exact, by coal.

The floor map's 3 cm cells cannot judge the items: the generator (and a person) stands the
base with the bottles ~4.5 cm ahead of its front edge, and a cell that a square touches at
all is whole-occupied, so a grid check of the base against them refuses the very pose the
objects were placed for. The items are few: their outlines (squares at their perceived
positions, grown by the perception's measured uncertainty) against the footprint rectangle
are checked as floor prisms, pose by pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import coal
import numpy as np

from common.transforms import planar_pose

TALL_M = 10.0  # footprint and items as tall prisms: their distance is the distance on the floor
Prism = tuple[coal.Box, coal.Transform3s]


def floor_prism(x: float, y: float, yaw: float, half_x: float, half_y: float) -> Prism:
    return coal.Box(2 * half_x, 2 * half_y, TALL_M), coal.Transform3s(
        planar_pose(x, y, yaw)[:3, :3], np.array([x, y, 0.0])
    )


def floor_distance_m(a: Prism, b: Prism) -> float:
    """Least distance between two prisms (negative when they overlap), by coal."""
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    return float(coal.distance(a[0], a[1], b[0], b[1], request, result))


def clearance_to(
    poses: Sequence[Sequence[float]], prisms: Sequence[Prism], footprint_m: tuple[float, float], *, near_m: float = 1.0
) -> tuple[float, int]:
    """(least footprint-to-prism distance over the (x, y, yaw) poses, index of that pose);
    (inf, -1) without prisms. Poses farther than ``near_m`` from every prism are skipped."""
    best, where = math.inf, -1
    if not prisms:
        return best, where
    centres = np.array([p[1].getTranslation()[:2] for p in prisms])
    reach = near_m + 0.5 * math.hypot(*footprint_m)
    for k, (x, y, yaw) in enumerate(poses):
        near = np.linalg.norm(centres - (x, y), axis=1) < reach
        if not near.any():
            continue
        foot = floor_prism(x, y, yaw, 0.5 * footprint_m[0], 0.5 * footprint_m[1])
        for j in np.flatnonzero(near):
            d = floor_distance_m(foot, prisms[j])
            if d < best:
                best, where = d, k
    return best, where
