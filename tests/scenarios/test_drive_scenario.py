"""``--scenario drive``: the person's pure parts (what the page sends for held keys, which
keys a person holds for a direction, the carrot on the path, the course at the start
heading), and the scenario itself, briefly, on easy clutter against both sites.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from common.messages import SimTruth
from tests.sites import farside
from local_site.scenarios.drive import (
    FOOTPRINT_HALF_M,
    carrot,
    course_grid,
    drive_command,
    goal_of,
    keys_towards,
)

LIMITS = {"max_linear_m_s": 0.8, "max_angular_rad_s": 1.0}


def test_drive_command_is_what_the_page_sends() -> None:
    assert drive_command(set(), 0.5, LIMITS) == {"type": "drive", "vx": 0.0, "vy": 0.0, "wz": 0.0}
    ahead = drive_command({"KeyW"}, 0.5, LIMITS)
    assert ahead["vx"] == pytest.approx(0.4) and ahead["vy"] == 0.0
    diagonal = drive_command({"KeyW", "KeyA"}, 0.5, LIMITS)  # the same speed, not 1.4 times it
    assert math.hypot(diagonal["vx"], diagonal["vy"]) == pytest.approx(0.4) and diagonal["vy"] > 0
    assert drive_command({"KeyE"}, 1.0, LIMITS)["wz"] == -1.0
    assert drive_command({"KeyW", "KeyS"}, 1.0, LIMITS)["vx"] == 0.0  # opposite keys cancel, as on the page


@pytest.mark.parametrize(
    ("angle_deg", "keys"),
    [(0, {"KeyW"}), (44, {"KeyW", "KeyA"}), (90, {"KeyA"}), (180, {"KeyS"}), (-90, {"KeyD"}), (-135, {"KeyS", "KeyD"})],
)
def test_keys_towards_the_nearest_of_eight(angle_deg: float, keys: set[str]) -> None:
    a = math.radians(angle_deg)
    assert keys_towards(np.array([math.cos(a), math.sin(a)]), 0.0, 0.05) == keys


def test_keys_turn_back_to_the_heading() -> None:
    assert "KeyE" in keys_towards(np.array([1.0, 0.0]), 0.2, 0.05)  # turned left: turn right
    assert "KeyQ" in keys_towards(np.array([1.0, 0.0]), -0.2, 0.05)


def test_carrot_runs_ahead_along_the_path() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    point, left = carrot(path, np.array([0.5, 0.1]), 0.2)
    assert np.allclose(point, [0.7, 0.0]) and left == pytest.approx(1.3)
    point, left = carrot(path, np.array([1.0, 0.95]), 0.2)
    assert np.allclose(point, [1.0, 1.0]) and left == 0.0


def _truth(boxes: list[tuple[str, float, float, float, float]]) -> SimTruth:
    poses = []
    for _name, x, y, _hx, _hy in boxes:
        m = np.eye(4)
        m[:2, 3] = (x, y)
        poses.append(m)
    return SimTruth(
        sim_time_s=0.0,
        base_pose=np.zeros(3),
        body_names=["object_red"],
        body_positions_m=np.array([[2.9, 0.3, 0.03]]),
        body_quats_wxyz=np.array([[1.0, 0, 0, 0]]),
        camera_names=[],
        world_from_cameras=np.zeros((0, 4, 4)),
        box_names=[b[0] for b in boxes],
        world_from_boxes=np.array(poses),
        box_half_sizes_m=np.array([[b[3], b[4], 0.1] for b in boxes]),
    )


def test_course_grows_obstacles_by_the_footprint() -> None:
    truth = _truth([("obstacle_0", 1.0, 0.0, 0.1, 0.2), ("obstacle_box_floor", 3.0, 0.0, 0.06, 0.06)])
    grid = course_grid(truth, margin_m=0.05)

    def occupied(x: float, y: float) -> bool:
        row, col = grid.cell_of(np.array([x, y]))[0]
        return bool(grid.cells[row, col])

    assert occupied(1.0 - 0.1 - FOOTPRINT_HALF_M[0] - 0.02, 0.0)  # the base's front would touch it
    assert not occupied(1.0 - 0.1 - FOOTPRINT_HALF_M[0] - 0.09, 0.0)
    assert occupied(1.0, 0.2 + FOOTPRINT_HALF_M[1] + 0.02) and not occupied(1.0, 0.2 + FOOTPRINT_HALF_M[1] + 0.09)
    assert occupied(2.9, 0.3)  # the bottle is kept clear of too
    assert np.allclose(goal_of(truth), [3.0 - 0.55, 0.0])


def test_drive_scenario_reaches_the_goal_on_easy_clutter(tmp_path: Path) -> None:
    """The whole scenario, both sites and the console for real: the person logs in, takes
    control, drives by key presses over the websocket and reaches the spot."""
    report_path = tmp_path / "drive.json"
    done = subprocess.run(
        farside(
            "demo",
            "--scenario",
            "drive",
            "--clutter",
            "easy",
            "--seed",
            "1",
            "--duration",
            "1",
            "--report",
            str(report_path),
            "--rerun",
            "off",
        ),
        capture_output=True,
        text=True,
        timeout=420,
    )
    assert report_path.exists(), done.stderr[-3000:]
    report = json.loads(report_path.read_text())
    assert report["scenario"] == "drive" and report["steps"].get("control") == "taken", report
    assert report["success"], report
    assert report["collisions"] == 0 and report["goal_error_m"] <= 0.15
    assert report["command_latency_ms"]["n"] > 5 and report["command_latency_ms"]["p50"] > 0
