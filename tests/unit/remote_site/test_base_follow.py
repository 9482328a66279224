"""The remote base's route follower: it reaches the goal, stays on the segments, turns only
in place, keeps within the speed and acceleration limits, and stops when the route goes
stale, is cancelled or replaced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remote_site.base_follower import FollowerConfig, RouteFollower, RouteKeeper, RouteKeeperConfig, route_problem
from remote_site.base_limits import BaseLimits, step_towards

LIMITS = BaseLimits()
DT_S = 0.01


def simulate(follower: RouteFollower, *, start: np.ndarray, max_s: float = 120.0) -> dict[str, object]:
    """A kinematic base: the follower's twist through the real limiter, integrated."""
    pose, applied = np.array(start, float), np.zeros(3)
    poses, speeds, accels, turning_moves = [pose.copy()], [], [], []
    t = 0.0
    while not follower.done and t < max_s:
        wanted = follower.command(pose, float(np.hypot(*applied[:2])), float(applied[2]))
        new = step_towards(applied, wanted, DT_S, LIMITS)
        accels.append(float(np.hypot(*(new[:2] - applied[:2]))) / DT_S)
        applied = new
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + np.array([c * applied[0] - s * applied[1], s * applied[0] + c * applied[1], applied[2]]) * DT_S
        poses.append(pose.copy())
        speeds.append(float(np.hypot(*applied[:2])))
        if abs(applied[2]) > 0.05:
            turning_moves.append(float(np.hypot(*applied[:2])))
        t += DT_S
    return {"poses": np.array(poses), "speeds": speeds, "accels": accels, "time_s": t, "turning_speeds": turning_moves}


def distance_to_polyline(p: np.ndarray, pts: np.ndarray) -> float:
    best = math.inf
    for a, b in zip(pts[:-1], pts[1:]):
        d = b - a
        s = np.clip(float((p - a) @ d) / float(d @ d), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(p - (a + s * d))))
    return best


def test_follows_a_route_with_headings_to_the_goal_pose() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [2.5, 1.2]])
    headings = np.array([0.0, math.pi / 2, 0.3])  # drive forward, then sideways-free yaw, then ahead
    f = RouteFollower(pts, headings, goal_yaw_rad=1.0)
    run = simulate(f, start=np.zeros(3))
    assert f.done
    end = run["poses"][-1]
    assert np.linalg.norm(end[:2] - pts[-1]) < 0.03
    assert abs(math.remainder(end[2] - 1.0, math.tau)) < 0.03
    assert max(distance_to_polyline(p[:2], pts) for p in run["poses"]) < 0.03  # no corner cutting
    assert max(run["speeds"]) <= min(FollowerConfig().max_speed_m_s, LIMITS.max_linear_m_s) + 1e-9
    assert max(run["accels"]) <= LIMITS.max_linear_accel_m_s2 + 1e-6


def test_turns_happen_in_place() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0]])
    f = RouteFollower(pts, np.array([0.0, -math.pi / 2]), goal_yaw_rad=None)
    run = simulate(f, start=np.zeros(3))
    assert f.done
    assert max(run["turning_speeds"], default=0.0) < 0.06  # rotating only while (nearly) at rest


def test_drives_sideways_when_the_heading_says_so() -> None:
    pts = np.array([[0.0, 0.0], [0.0, 1.0]])
    f = RouteFollower(pts, np.array([0.0]), goal_yaw_rad=None)  # hold yaw 0 while going +y: a crab
    run = simulate(f, start=np.zeros(3))
    assert f.done
    assert np.max(np.abs(run["poses"][:, 2])) < 0.02
    assert np.linalg.norm(run["poses"][-1][:2] - pts[-1]) < 0.03


def test_corrects_a_start_off_the_route() -> None:
    pts = np.array([[0.0, 0.0], [2.0, 0.0]])
    f = RouteFollower(pts, np.array([0.0]), goal_yaw_rad=0.0)
    run = simulate(f, start=np.array([0.05, 0.08, 0.2]))
    assert f.done
    assert np.linalg.norm(run["poses"][-1][:2] - pts[-1]) < 0.03


@pytest.mark.parametrize(
    "pts, headings, why",
    [
        (np.zeros((1, 2)), np.zeros(0), "2 waypoints"),
        (np.zeros((3, 2)), np.zeros(1), "segment headings"),
        (np.array([[0.0, 0.0], [np.nan, 1.0]]), np.zeros(1), "finite"),
        (np.array([[0.0, 0.0], [1e300, 1.0]]), np.zeros(1), "within 1000 m"),  # finite, but would overflow into NaN
        (np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([1e9]), "headings within"),
    ],
)
def test_bad_routes_are_refused_with_the_reason(pts: np.ndarray, headings: np.ndarray, why: str) -> None:
    assert why in route_problem(pts, headings)
    with pytest.raises(ValueError, match=why):
        RouteFollower(pts, headings, goal_yaw_rad=None)


def keeper() -> RouteKeeper:
    return RouteKeeper(RouteKeeperConfig(route_timeout_ms=500.0))


PTS, HEADINGS = np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([0.0])


def test_a_route_without_refreshes_goes_stale_and_rests_until_refreshed() -> None:
    k = keeper()
    ok, _ = k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    assert ok
    assert np.any(k.twist(0.1, np.array([0.5, 0.0, 0.0]), np.zeros(3)))  # driving
    assert not np.any(k.twist(0.7, np.array([0.5, 0.0, 0.0]), np.zeros(3)))  # 0.6 s without a refresh
    assert k.state == "stale"
    ok, reason = k.follow("r1", PTS, HEADINGS, None, now_s=0.8)
    assert ok and "refreshed" in reason
    assert k.state == "following"
    assert np.any(k.twist(0.85, np.array([0.5, 0.0, 0.0]), np.zeros(3)))


def test_a_cancelled_route_never_restarts() -> None:
    k = keeper()
    k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    assert k.cancel("stop requested")
    assert k.twist(0.1, np.zeros(3), np.zeros(3)) is None and k.state == "cancelled"
    ok, reason = k.follow("r1", PTS, HEADINGS, None, now_s=0.2)  # a late refresh of the cancelled id
    assert not ok and "already ended" in reason
    assert k.twist(0.3, np.zeros(3), np.zeros(3)) is None


def test_a_new_route_replaces_the_old_one_and_the_old_id_is_dead() -> None:
    k = keeper()
    k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    ok, _ = k.follow("r2", np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([0.0]), None, now_s=0.1)
    assert ok and k.route_id == "r2"
    assert not k.follow("r1", PTS, HEADINGS, None, now_s=0.2)[0]


def test_arriving_ends_the_route_as_done() -> None:
    k = keeper()
    k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    assert not np.any(k.twist(0.1, np.array([2.0, 0.0, 0.0]), np.zeros(3)))
    assert k.state == "done" and k.status()["route_id"] == "r1"
    ok, reason = k.follow("r1", PTS, HEADINGS, None, now_s=0.2)  # a refresh that crossed the arrival
    assert ok and "already ended: done" in reason
    assert not np.any(k.twist(0.3, np.array([2.0, 0.0, 0.0]), np.zeros(3)))  # and nothing restarts


def test_a_silent_operator_pauses_the_route_and_it_resumes_within_the_grace() -> None:
    k = RouteKeeper(RouteKeeperConfig(route_timeout_ms=500.0, operator_grace_ms=3000.0))
    k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    assert "paused" in k.operator(False, 0.1)
    assert not np.any(k.twist(0.15, np.array([0.5, 0.0, 0.0]), np.zeros(3))) and k.state == "paused"
    k.follow("r1", PTS, HEADINGS, None, now_s=0.2)  # refreshes alone do not resume it
    assert k.state == "paused"
    assert "resumes" in k.operator(True, 1.0)
    k.follow("r1", PTS, HEADINGS, None, now_s=1.0)
    assert np.any(k.twist(1.05, np.array([0.5, 0.0, 0.0]), np.zeros(3)))


def test_an_operator_gone_beyond_the_grace_cancels_the_route() -> None:
    k = RouteKeeper(RouteKeeperConfig(operator_grace_ms=3000.0))
    k.follow("r1", PTS, HEADINGS, None, now_s=0.0)
    k.operator(False, 0.1)
    assert "cancelled" in k.operator(False, 3.2)
    assert k.state == "cancelled"
    assert k.operator(True, 3.3) is None
    assert k.twist(3.4, np.zeros(3), np.zeros(3)) is None


def test_a_continuing_route_keeps_the_progress_and_is_refused_once_the_old_one_ended() -> None:
    k = keeper()
    pts, headings = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), np.array([0.0, math.pi / 2])
    k.follow("r1", pts, headings, None, now_s=0.0)
    k.twist(0.05, np.array([0.0, 0.0, 0.0]), np.zeros(3))  # on its heading at rest: starts segment 0
    k.twist(0.1, np.array([1.0, 0.0, 0.0]), np.zeros(3))  # at waypoint 1 at rest: turning there
    assert k.follower.segment == 1 and k.follower.turning
    shifted = pts + np.array([0.03, -0.02])  # the same route after the odometry correction moved
    ok, reason = k.follow("r2", shifted, headings, None, now_s=0.2, continues="r1")
    assert ok, reason
    assert k.route_id == "r2" and k.follower.segment == 1 and k.follower.turning  # not back to the start
    np.testing.assert_allclose(k.follower.points, shifted)
    assert not k.follow("r1", pts, headings, None, now_s=0.3)[0]  # the old id is dead
    ok, reason = k.follow("r3", shifted, headings, None, now_s=0.3, continues="r9")
    assert not ok and "not active" in reason
    k.cancel("stop requested")
    ok, reason = k.follow("r4", shifted, headings, None, now_s=0.4, continues="r2")
    assert not ok and "not active" in reason and k.follower is None  # nothing restarts from the first waypoint
