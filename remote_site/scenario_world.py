"""The pick-and-place world (issue 4), generated from a seed by editing the scene with MjSpec.

A world spec string ``pick-place:<clutter>:<objects>:<seed>`` (e.g. ``pick-place:easy:3:7``)
is given to every remote service that loads the scene (driver and cameras), so all of them
build the very same model. What it does to the standard scene:

- removes the table, its workpiece, cubes and the fixed obstacles;
- places four flat cyan calibration markers on the floor at surveyed positions
  (``FLOOR_MARKERS_XY_M``; the local site's planner is configured with the same numbers);
- puts the ``overhead`` camera 3.2 m above the middle of the arena;
- at a seeded task site beyond the clutter: an open blue box and K coloured bottles
  (short cylinders) within the arm's top-down reach of one stand pose, beside the box
  ("three bottles within grasp range, an adjacent box", seed 003 Fig. 19);
- seeded orange obstacles between the start and the task site: easy = few, scattered,
  gaps >= 1.1 m; medium = more, gaps >= 0.8 m; hard = two staggered walls with 0.7 m gaps
  through them; between the walls, a corridor wide enough for the base to turn in
  (``HARD_CORRIDOR_M``: its 0.69 m diagonal, plus the map's and the planner's margins).

Obstacle and box geoms are named ``obstacle_*`` so the simulator counts robot contacts with
them (``YoubotSim.robot_obstacle_contacts``) and ground truth lists them as static boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

CLUTTER_LEVELS = ("easy", "medium", "hard")
OBJECT_COLOURS = {
    "red": (0.9, 0.1, 0.1),
    "yellow": (0.95, 0.85, 0.05),
    "green": (0.1, 0.8, 0.15),
    "magenta": (0.85, 0.1, 0.75),
}
OBSTACLE_RGBA = (1.0, 0.45, 0.0, 1.0)
BOX_RGBA = (0.15, 0.25, 0.75, 1.0)
MARKER_RGBA = (0.0, 0.85, 0.85, 1.0)
# Surveyed floor markers (world x, y): a deliberately uneven quad, so a camera pose fitted
# to them has one answer (a symmetric square would fit four rotations equally well).
FLOOR_MARKERS_XY_M = ((-0.5, -1.2), (3.0, -1.25), (3.1, 1.2), (-0.6, 1.0))
MARKER_RADIUS_M = 0.06
ARENA_M = (-0.8, -1.45, 3.5, 1.45)  # x_min, y_min, x_max, y_max
BOTTLE_RADIUS_M, BOTTLE_HALF_HEIGHT_M = 0.015, 0.03
BOX_OUTER_HALF_M, BOX_WALL_M, BOX_HEIGHT_M = 0.06, 0.008, 0.035
BOX_AHEAD_M = 0.39  # box centre ahead of the nominal stand pose
ARM_AXIS_AHEAD_M = 0.143
OVERHEAD_POS_M = (1.35, 0.0, 3.2)
HARD_PASSAGE_M = 0.7  # every gap in the hard walls
HARD_WALL_X_M, HARD_WALL_HALF_M = (0.75, 1.85), (0.08, 0.12)
HARD_CORRIDOR_M = HARD_WALL_X_M[1] - HARD_WALL_X_M[0] - 2 * HARD_WALL_HALF_M[1]  # the least: 0.86 m
OVERHEAD_FOVY_DEG = 62.0
# The box that --disturb obstacle drops into the route (remote_site/disturbances.py): in every
# pick-place world, so the driver and the cameras build the same model; parked on the floor
# far outside the arena and every camera's view until then.
DROPPED_OBSTACLE = "obstacle_dropped"
DROPPED_OBSTACLE_HALF_M = (0.12, 0.12, 0.15)
DROPPED_PARK_XY_M = (0.0, 40.0)
_REMOVED_BODIES = (
    "table",
    "workpiece",
    "object_red",
    "object_yellow",
    "object_green",
    "obstacle_1",
    "obstacle_2",
    "obstacle_3",
)


@dataclass(frozen=True)
class WorldSpec:
    clutter: str
    objects: int
    seed: int

    def __post_init__(self) -> None:
        if self.clutter not in CLUTTER_LEVELS:
            raise ValueError(f"clutter must be one of {CLUTTER_LEVELS}, got {self.clutter!r}")
        if not 1 <= self.objects <= len(OBJECT_COLOURS):
            raise ValueError(f"objects must be 1..{len(OBJECT_COLOURS)}, got {self.objects}")

    def text(self) -> str:
        return f"pick-place:{self.clutter}:{self.objects}:{self.seed}"


def parse_world(text: str) -> WorldSpec:
    parts = text.split(":")
    if len(parts) != 4 or parts[0] != "pick-place":
        raise ValueError(f"world {text!r}: expected pick-place:<clutter>:<objects>:<seed>")
    try:
        return WorldSpec(parts[1], int(parts[2]), int(parts[3]))
    except ValueError as exc:
        raise ValueError(f"world {text!r}: {exc}") from None


@dataclass(frozen=True)
class Layout:
    """What the generator placed (world frame); for tests and the scene only."""

    stand_pose: tuple[float, float, float]  # nominal (x, y, yaw) the objects are reachable from
    box_xy: tuple[float, float]
    objects_xy: tuple[tuple[float, float], ...]
    obstacles: tuple[tuple[float, float, float, float, float], ...]  # (x, y, hx, hy, hz)


def planar(pose: tuple[float, float, float], local_xy: tuple[float, float]) -> tuple[float, float]:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + c * local_xy[0] - s * local_xy[1], y + s * local_xy[0] + c * local_xy[1])


def bottle_spot_ok(
    p: tuple[float, float], others: list[tuple[float, float]], reach_m: tuple[float, float] = (0.20, 0.27)
) -> bool:
    """A bottle at ``p`` (in the stand pose's frame) is within the arm's top-down reach,
    ahead of the base's front edge with room for the map's growth, clear of the box and
    of the ``others``."""
    r = math.hypot(p[0] - ARM_AXIS_AHEAD_M, p[1])
    clear_box = (
        abs(p[0] - BOX_AHEAD_M) > BOX_OUTER_HALF_M + BOTTLE_RADIUS_M + 0.02
        or abs(p[1]) > BOX_OUTER_HALF_M + BOTTLE_RADIUS_M + 0.02
    )
    return (
        reach_m[0] <= r <= reach_m[1] and p[0] >= 0.35 and clear_box and all(math.dist(p, q) >= 0.065 for q in others)
    )


def _task_site(rng: np.random.Generator, k: int) -> tuple[tuple[float, float, float], list[tuple[float, float]]]:
    """Nominal stand pose and K bottle positions in its frame, all within top-down reach."""
    pose = (float(rng.uniform(2.45, 2.65)), float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.4, 0.4)))
    for _ in range(1000):
        local: list[tuple[float, float]] = []
        for _ in range(200):
            r, phi = rng.uniform(0.20, 0.27), math.radians(rng.uniform(15, 60)) * rng.choice((-1, 1))
            p = (ARM_AXIS_AHEAD_M + r * math.cos(phi), r * math.sin(phi))
            if bottle_spot_ok(p, local):
                local.append(p)
                if len(local) == k:
                    return pose, local
    raise RuntimeError("could not place the bottles")  # not reached for k <= 4


def gap_ok(a: tuple[float, ...], b: tuple[float, ...], gap_m: float) -> bool:
    """Axis-aligned boxes (x, y, hx, hy) at least ``gap_m`` apart along some axis."""
    return abs(a[0] - b[0]) - a[2] - b[2] >= gap_m or abs(a[1] - b[1]) - a[3] - b[3] >= gap_m


def _obstacles(rng: np.random.Generator, clutter: str) -> list[tuple[float, float, float, float, float]]:
    if clutter == "hard":  # two walls across the arena, each with two 0.7 m gaps, staggered
        out = []
        for x_row in HARD_WALL_X_M:
            hx = float(rng.uniform(*HARD_WALL_HALF_M))
            centres = sorted(rng.uniform(-0.95, 0.95, 2))
            while centres[1] - centres[0] < 1.2:
                centres = sorted(rng.uniform(-0.95, 0.95, 2))
            edges = [ARENA_M[1] - 0.3]
            for c in centres:
                edges += [c - HARD_PASSAGE_M / 2, c + HARD_PASSAGE_M / 2]
            edges.append(ARENA_M[3] + 0.3)
            for lo, hi in zip(edges[0::2], edges[1::2]):
                n = max(1, math.ceil((hi - lo) / 0.6))
                width = (hi - lo) / n
                for j in range(n):
                    out.append((x_row, lo + (j + 0.5) * width, hx, 0.5 * width, float(rng.uniform(0.12, 0.3))))
        return out
    count, gap = {"easy": (3, 1.1), "medium": (5, 0.8)}[clutter]
    out: list[tuple[float, float, float, float, float]] = []
    for _ in range(5000):
        cand = (
            float(rng.uniform(0.7, 2.0)),
            float(rng.uniform(-1.3, 1.3)),
            float(rng.uniform(0.1, 0.22)),
            float(rng.uniform(0.1, 0.3)),
            float(rng.uniform(0.12, 0.3)),
        )
        if all(gap_ok(cand, o, gap) for o in out):
            out.append(cand)
            if len(out) == count:
                break
    return out


def layout(world: WorldSpec) -> Layout:
    rng = np.random.default_rng(world.seed)
    pose, local = _task_site(rng, world.objects)
    obstacles = _obstacles(rng, world.clutter)
    return Layout(pose, planar(pose, (BOX_AHEAD_M, 0.0)), tuple(planar(pose, p) for p in local), tuple(obstacles))


def apply(spec: mujoco.MjSpec, world: WorldSpec) -> Layout:
    """Edit the standard scene into the pick-and-place world (in place)."""
    for name in _REMOVED_BODIES:
        body = spec.body(name)
        if body is not None:
            spec.delete(body)
    plan = layout(world)
    wb = spec.worldbody
    cam = spec.camera("overhead")
    cam.pos, cam.fovy = list(OVERHEAD_POS_M), OVERHEAD_FOVY_DEG
    for i, (x, y) in enumerate(FLOOR_MARKERS_XY_M):
        wb.add_geom(
            name=f"floor_marker_{i}",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            pos=[x, y, 0.001],
            size=[MARKER_RADIUS_M, 0.001, 0],
            rgba=list(MARKER_RGBA),
            contype=0,
            conaffinity=0,
        )
    for i, (x, y, hx, hy, hz) in enumerate(plan.obstacles):
        body = wb.add_body(name=f"obstacle_{i}", pos=[x, y, hz])
        body.add_geom(name=f"obstacle_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz], rgba=list(OBSTACLE_RGBA))
    bx, by = plan.box_xy
    yaw = plan.stand_pose[2]
    box = wb.add_body(name="box", pos=[bx, by, 0.0], quat=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    h, w, t = BOX_OUTER_HALF_M, BOX_HEIGHT_M / 2, BOX_WALL_M / 2
    box.add_geom(
        name="obstacle_box_floor", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, 0, t], size=[h, h, t], rgba=list(BOX_RGBA)
    )
    for k, (px, py, sx, sy) in enumerate(((h - t, 0, t, h), (-h + t, 0, t, h), (0, h - t, h, t), (0, -h + t, h, t))):
        box.add_geom(
            name=f"obstacle_box_wall_{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[px, py, w],
            size=[sx, sy, w],
            rgba=list(BOX_RGBA),
        )
    for (x, y), (colour, rgb) in zip(plan.objects_xy, OBJECT_COLOURS.items()):
        body = wb.add_body(name=f"object_{colour}", pos=[x, y, BOTTLE_HALF_HEIGHT_M + 0.0005])
        body.add_freejoint(name=f"object_{colour}_joint")
        body.add_geom(
            name=f"object_{colour}",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[BOTTLE_RADIUS_M, BOTTLE_HALF_HEIGHT_M, 0],
            mass=0.03,
            friction=[1.5, 0.02, 0.001],
            condim=4,
            rgba=[*rgb, 1.0],
        )
    hx, hy, hz = DROPPED_OBSTACLE_HALF_M
    dropped = wb.add_body(name=DROPPED_OBSTACLE, pos=[*DROPPED_PARK_XY_M, hz])
    dropped.add_freejoint(name=f"{DROPPED_OBSTACLE}_joint")
    dropped.add_geom(
        name=DROPPED_OBSTACLE, type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz], mass=5.0, rgba=list(OBSTACLE_RGBA)
    )
    return plan
