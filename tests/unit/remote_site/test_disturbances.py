"""Issue 15: the world changes under the planner once the base drives, seeded: an object
slides a few cm where the arm still reaches it, a box lands on the route ahead of the base."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from remote_site.disturbances import Disturbances, stand_frame
from remote_site.driver import DriverConfig
from remote_site.scenario_world import (
    DROPPED_OBSTACLE,
    DROPPED_PARK_XY_M,
    bottle_spot_ok,
    gap_ok,
    layout,
    parse_world,
)
from remote_site.sim import YoubotSim
from remote_site.world import load_scene

LOG = logging.getLogger("test")


def world(text: str, kinds: tuple[str, ...], seed: int) -> tuple[YoubotSim, Disturbances]:
    sim = YoubotSim(load_scene(world=text), timestep_s=0.002)
    return sim, Disturbances(sim, layout(parse_world(text)), kinds, seed, LOG, notes={})


def body_xy(sim: YoubotSim, name: str) -> np.ndarray:
    positions, _ = sim.free_body_poses()
    return positions[sim.free_bodies.index(name)][:2]


def drive(sim: YoubotSim, d: Disturbances, steps: int, vx: float = 0.3) -> None:
    for _ in range(steps):
        sim.base_velocity(np.array([vx, 0.0, 0.0]))
        sim.step()
        d.update()


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_nothing_moves_until_the_base_drives_then_one_object_slides_where_the_arm_reaches(seed: int) -> None:
    text = f"pick-place:medium:3:{seed}"
    sim, d = world(text, ("nudge",), seed)
    plan = layout(parse_world(text))
    names = [n for n in sim.free_bodies if n.startswith("object_")]
    before = {n: body_xy(sim, n) for n in names}
    drive(sim, d, 200, vx=0.0)
    assert d.done == {} and all(np.allclose(body_xy(sim, n), before[n], atol=1e-3) for n in names)
    drive(sim, d, 200)
    moved = {n: float(np.linalg.norm(body_xy(sim, n) - before[n])) for n in names}
    assert sum(m > 0.02 for m in moved.values()) == 1, moved
    name = max(moved, key=moved.get)
    assert 0.025 <= moved[name] <= 0.05, moved
    local = stand_frame(plan.stand_pose, tuple(body_xy(sim, name)))
    others = [stand_frame(plan.stand_pose, tuple(before[n])) for n in names if n != name]
    assert bottle_spot_ok(local, others, reach_m=(0.185, 0.285))
    assert name in d.notes["disturb_nudge"]
    drive(sim, d, 200)  # once only
    assert np.linalg.norm(body_xy(sim, name) - before[name]) == pytest.approx(moved[name], abs=0.005)


@pytest.mark.parametrize("clutter", ["easy", "medium", "hard"])
def test_the_box_lands_ahead_of_the_base_clear_of_the_clutter_and_counts_as_an_obstacle(clutter: str) -> None:
    text = f"pick-place:{clutter}:3:1"
    sim, d = world(text, ("obstacle",), 1)
    plan = layout(parse_world(text))
    assert np.allclose(body_xy(sim, DROPPED_OBSTACLE), DROPPED_PARK_XY_M, atol=0.01)  # parked far away
    drive(sim, d, 100)
    at = body_xy(sim, DROPPED_OBSTACLE)
    base = sim.base_pose[:2]
    to_stand = np.array(plan.stand_pose[:2]) - base
    along = float(np.dot(at - base, to_stand / np.linalg.norm(to_stand)))
    assert 1.4 <= along <= 1.9, (at, base)
    assert np.linalg.norm(at - np.array(plan.stand_pose[:2])) >= 0.7
    assert all(gap_ok((at[0], at[1], 0.12 * 1.5, 0.12 * 1.5), o[:4], 0.04) for o in plan.obstacles)
    drive(sim, d, 500, vx=0.0)  # it rests where it landed
    assert np.linalg.norm(body_xy(sim, DROPPED_OBSTACLE) - at) < 0.01
    assert DROPPED_OBSTACLE in sim.static_box_names  # the truth lists it: clearances count it


def test_the_same_seed_disturbs_the_same_way_and_bad_kinds_are_refused() -> None:
    runs = []
    for _ in range(2):
        sim, d = world("pick-place:easy:3:4", ("nudge", "obstacle"), 4)
        drive(sim, d, 100)
        runs.append(dict(d.done))
    assert runs[0] == runs[1] and set(runs[0]) == {"nudge", "obstacle"}
    with pytest.raises(ValueError, match="unknown"):
        world("pick-place:easy:3:4", ("earthquake",), 4)
    with pytest.raises(ValueError, match="generated world"):
        DriverConfig(disturb=("nudge",))
