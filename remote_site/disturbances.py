"""Disturbances of the pick-and-place world while a task runs (issue 15), seeded.

The world changes under the planner as a real site does, once the base first moves (the
operator has confirmed a plan by then):

- ``nudge``: one object (seeded) slides 3-4.5 cm in a seeded direction, staying where the
  arm can still reach it from the generator's stand pose, clear of the box and the others.
  Perception must see it move; the planner must pick it where it is, not where it was.
- ``obstacle``: a box (``scenario_world.DROPPED_OBSTACLE``, parked far outside the arena
  until then) lands 1.5-1.8 m ahead of the base on its way to the stand point (about 4 s
  at the base's ramp and 0.5 m/s: the overhead camera sends 2 frames a second), clear of
  the clutter, 0.6 m from the objects and the box and 0.75 m from the stand point (the
  route is to change, not the task); the planner must see it in the floor map and re-plan
  the route around it, or stop the base short of it.

The driver runs this after each physics step: a few comparisons until the base moves.
What happened is logged once and put in the driver's health notes.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from remote_site.scenario_world import (
    DROPPED_OBSTACLE,
    DROPPED_OBSTACLE_HALF_M,
    Layout,
    OBJECT_COLOURS,
    bottle_spot_ok,
    gap_ok,
    planar,
)
from remote_site.sim import YoubotSim

KINDS = ("nudge", "obstacle")
MOVING_M_S = 0.05  # the base counts as driving above this


def stand_frame(stand_pose: tuple[float, float, float], world_xy: tuple[float, float]) -> tuple[float, float]:
    """A world point in the stand pose's frame (the inverse of ``scenario_world.planar``)."""
    x, y, yaw = stand_pose
    dx, dy = world_xy[0] - x, world_xy[1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * dx + s * dy, -s * dx + c * dy)


class Disturbances:
    def __init__(
        self,
        sim: YoubotSim,
        layout: Layout,
        kinds: tuple[str, ...],
        seed: int,
        log: logging.Logger,
        notes: dict[str, str] | None = None,
    ) -> None:
        unknown = sorted(set(kinds) - set(KINDS))
        if unknown:
            raise ValueError(f"disturb: unknown {unknown}; known: {list(KINDS)}")
        self.sim, self.layout, self.log = sim, layout, log
        self.pending = [k for k in KINDS if k in kinds]
        self.rng = np.random.default_rng([seed, 15])
        self.done: dict[str, str] = {}  # kind -> what was done (or why not)
        self.notes = notes if notes is not None else {}  # the health's notes, in words

    def update(self) -> None:
        if not self.pending or math.hypot(*self.sim.base_twist[:2]) < MOVING_M_S:
            return
        for kind in self.pending:
            self.done[kind] = self.nudge() if kind == "nudge" else self.drop_obstacle()
            self.log.warning("disturbance %s: %s", kind, self.done[kind])
            self.notes[f"disturb_{kind}"] = self.done[kind]
        self.pending = []

    # --- the disturbances --------------------------------------------------------------

    def nudge(self) -> str:
        names = [f"object_{c}" for c in OBJECT_COLOURS][: len(self.layout.objects_xy)]
        stand = self.layout.stand_pose
        local = [stand_frame(stand, p) for p in self.layout.objects_xy]  # where the generator put them
        for index in self.rng.permutation(len(names)):  # a seeded one, or the next that has room
            others = local[:index] + local[index + 1 :]
            for _ in range(300):
                angle, step = self.rng.uniform(-math.pi, math.pi), self.rng.uniform(0.03, 0.045)
                to = (local[index][0] + step * math.cos(angle), local[index][1] + step * math.sin(angle))
                if bottle_spot_ok(to, others, reach_m=(0.19, 0.28)):  # where the generator could have put it
                    x, y = planar(stand, to)
                    self.sim.place_free_body(names[index], (x, y, None))
                    return f"{names[index]} moved {step * 100:.1f} cm to ({x:.3f}, {y:.3f})"
        return "no object moved: none has a place within reach, clear of the box and the others"

    def drop_obstacle(self) -> str:
        base = self.sim.base_pose
        stand = np.array(self.layout.stand_pose[:2])
        ahead = stand - base[:2]
        distance = float(np.linalg.norm(ahead))
        if distance < 2.4:
            return f"not dropped: the base is {distance:.2f} m from its stand point (needs 2.4 m to re-plan)"
        ahead /= distance
        side = np.array([-ahead[1], ahead[0]])
        hx, hy, hz = DROPPED_OBSTACLE_HALF_M
        for _ in range(200):
            at = base[:2] + self.rng.uniform(1.5, 1.8) * ahead + self.rng.uniform(-0.2, 0.2) * side
            extent = (at[0], at[1], hx * 1.5, hy * 1.5)  # its footprint at any yaw, inside this square
            clear = all(gap_ok(extent, o[:4], 0.05) for o in self.layout.obstacles)
            far = min(np.linalg.norm(at - np.array(p)) for p in (*self.layout.objects_xy, self.layout.box_xy))
            # not on the stand point: the route is to change, not the task
            if clear and far > 0.6 and np.linalg.norm(at - stand) >= 0.75:
                yaw = math.atan2(ahead[1], ahead[0])
                self.sim.place_free_body(DROPPED_OBSTACLE, (at[0], at[1], hz + 0.002), yaw_rad=yaw)
                return f"a {2 * hx:.2f} x {2 * hy:.2f} m box dropped at ({at[0]:.2f}, {at[1]:.2f}) ahead of the base"
        return "not dropped: no clear place ahead of the base"
