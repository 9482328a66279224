"""The generated pick-and-place world: seeded, the same in every process, the clutter levels
as specified, and refused with the reason when the spec is bad."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from remote_site import scenario_world as sw
from remote_site.sim import YoubotSim
from remote_site.world import load_scene


def test_the_same_spec_builds_the_same_world_and_another_seed_another() -> None:
    a, b = (load_scene(world="pick-place:medium:3:5") for _ in range(2))
    assert a.nbody == b.nbody and np.array_equal(a.body_pos, b.body_pos) and np.array_equal(a.geom_size, b.geom_size)
    assert sw.layout(sw.WorldSpec("medium", 3, 5)) != sw.layout(sw.WorldSpec("medium", 3, 6))


def test_the_world_has_the_objects_the_box_the_obstacles_and_the_markers() -> None:
    spec = sw.WorldSpec("easy", 3, 1)
    sim = YoubotSim(load_scene(world=spec.text()), timestep_s=0.002)
    assert sim.free_bodies == ("object_red", "object_yellow", "object_green", sw.DROPPED_OBSTACLE)  # parked
    names = sim.static_box_names
    assert sum(n.startswith("obstacle_box") for n in names) == 5  # floor and four walls
    assert sum(n.startswith("obstacle_") and not n.startswith("obstacle_box") for n in names) == 1 + len(
        sw.layout(spec).obstacles
    )
    for _ in range(300):  # everything rests where it was put, the robot touches nothing
        sim.step()
    positions, _ = sim.free_body_poses()
    assert np.allclose(positions[:3, :2], sw.layout(spec).objects_xy, atol=1e-3)
    assert np.allclose(positions[3, :2], sw.DROPPED_PARK_XY_M, atol=1e-3)
    assert sim.robot_obstacle_contacts() == 0


def _gap(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return max(abs(a[0] - b[0]) - a[2] - b[2], abs(a[1] - b[1]) - a[3] - b[3])


@pytest.mark.parametrize("clutter, least_gap_m, min_count", [("easy", 1.1, 2), ("medium", 0.8, 2)])
def test_scattered_levels_keep_their_gaps(clutter: str, least_gap_m: float, min_count: int) -> None:
    for seed in range(20):
        obstacles = sw.layout(sw.WorldSpec(clutter, 3, seed)).obstacles
        assert len(obstacles) >= min_count
        assert all(_gap(a, b) >= least_gap_m - 1e-9 for a, b in itertools.combinations(obstacles, 2))


def test_hard_is_two_walls_with_0_7_m_passages() -> None:
    for seed in range(20):
        obstacles = sw.layout(sw.WorldSpec("hard", 3, seed)).obstacles
        for x_row in sorted({o[0] for o in obstacles}):
            row = sorted((o for o in obstacles if o[0] == x_row), key=lambda o: o[1])
            gaps = [b[1] - b[3] - (a[1] + a[3]) for a, b in zip(row[:-1], row[1:])]
            passages = [g for g in gaps if g > 1e-6]
            assert len(passages) == 2 and all(math.isclose(g, 0.7, abs_tol=1e-6) for g in passages)
        rows = sorted({o[0] for o in obstacles})
        near_face = min(o[0] - o[2] for o in obstacles if o[0] == rows[1])
        far_face = max(o[0] + o[2] for o in obstacles if o[0] == rows[0])
        assert near_face - far_face >= sw.HARD_CORRIDOR_M - 1e-9 > 0.69 + 0.12  # the base can turn between the walls


def test_objects_are_within_reach_of_the_nominal_stand_pose_and_apart() -> None:
    for clutter, seed in itertools.product(sw.CLUTTER_LEVELS, range(10)):
        lay = sw.layout(sw.WorldSpec(clutter, 3, seed))
        x, y, yaw = lay.stand_pose
        c, s = math.cos(yaw), math.sin(yaw)
        for ox, oy in lay.objects_xy:
            local = np.array([c * (ox - x) + s * (oy - y), -s * (ox - x) + c * (oy - y)])
            assert np.linalg.norm(local - [sw.ARM_AXIS_AHEAD_M, 0.0]) <= 0.27 + 1e-9
            assert local[0] >= 0.35
        assert min(math.dist(a, b) for a, b in itertools.combinations(lay.objects_xy, 2)) >= 0.065


@pytest.mark.parametrize(
    "text, why",
    [
        ("pick-place:easy:3", "expected pick-place"),
        ("pick-place:extreme:3:1", "clutter must be one of"),
        ("pick-place:easy:9:1", "objects must be 1..4"),
        ("pick-place:easy:x:1", "invalid literal"),
    ],
)
def test_bad_world_specs_are_refused_with_the_reason(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        load_scene(world=text)
