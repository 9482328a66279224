"""The pick-place scenario's scoring against ground truth: footprint clearance and the
camera's fits of the base, each fit against the true pose at its own frame time."""

from __future__ import annotations

import math

import numpy as np

from common.messages import BasePose
from local_site.planning.item_clearance import floor_prism
from local_site.scenarios.pick_place import FOOTPRINT_M, camera_pose_errors, clearance_along
from local_site.scenarios.sweep import summarise


def _fit(t: float, x: float, y: float, yaw: float = 0.0) -> BasePose:
    return BasePose(camera="overhead", sim_time_s=t, ok=True, x_m=x, y_m=y, yaw_rad=yaw)


def test_each_fit_is_scored_against_the_truth_at_its_own_time_and_stale_ones_are_left_out() -> None:
    t = np.arange(0.0, 10.0, 0.01)
    truth = np.stack((t, 0.1 * t, np.zeros_like(t), np.zeros_like(t)), axis=1)  # driving along x at 0.1 m/s
    fits = [
        _fit(2.0, 0.203, 0.0),
        _fit(5.0, 0.5, 0.004, math.radians(1.0)),
        _fit(30.0, 0.0, 0.0),
    ]  # the last: no truth then
    out = camera_pose_errors(fits, truth[::-1])  # order of arrival does not matter
    assert out["camera_pose_fits"] == 3 and out["camera_pose_fits_scored"] == 2
    assert math.isclose(out["camera_pose_error_max_m"], 0.004, abs_tol=1e-6)
    assert math.isclose(out["camera_pose_yaw_error_max_deg"], 1.0, abs_tol=1e-3)
    assert camera_pose_errors([], truth) == {}


def test_clearance_is_the_least_footprint_to_obstacle_distance_along_the_path() -> None:
    wall = floor_prism(1.0, 0.0, 0.0, 0.1, 1.0)  # its near face at x = 0.9
    poses = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.5, 0.0, math.pi / 2]])
    # facing the wall the footprint reaches x = 0.4 + 0.29; turned sideways, 0.5 + 0.19
    assert math.isclose(clearance_along(poses, [wall]), 0.9 - (0.4 + FOOTPRINT_M[0] / 2), abs_tol=1e-6)
    assert clearance_along(poses, []) == math.inf


def test_the_sweep_summary_counts_successes_and_names_each_failure_with_its_stage() -> None:
    ok = {
        "success": True,
        "seed": 0,
        "objects_total": 3,
        "objects_placed": 3,
        "collisions": 0,
        "min_clearance_m": 0.2,
        "task_time_s": 50.0,
        "path_length_m": 2.5,
        "replans": 1,
        "grasp_retries": 0,
        "verified_placed": 2,  # the camera saw one fewer than the truth
        "plan_refusals": 0,
        "stand_point_feasible_truth": True,
    }
    failed = {
        "success": False,
        "seed": 1,
        "objects_total": 3,
        "objects_placed": 0,
        "steps": {"failed_stage": "plan"},
        "plan_refusals": 1,
        "stand_point_feasible_truth": True,  # a planner failure (issue 19)
    }
    lost = {"success": False, "seed": 2, "error": "no report after 900 s"}
    s = summarise([ok, failed, lost])
    assert (s["runs"], s["success"], s["objects_placed"], s["objects_total"]) == (3, 1, 3, 6)
    assert s["min_clearance_m"] == 0.2 and s["task_time_s_mean"] == 50.0 and s["path_length_m_mean"] == 2.5
    assert s["failed"] == {"1": "plan", "2": "no report after 900 s"}
    assert (s["plan_refusals"], s["refusals_of_feasible"], s["verified_differs"]) == (1, 1, 1)
