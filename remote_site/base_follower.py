"""Holonomic route following for the mecanum base, as pure code (no clocks, no I/O).

A route is what the local planner checked: waypoints, the yaw the base holds on each
segment, and optionally a final yaw. The planner proved the footprint clear for exactly two
kinds of motion, translating at a fixed yaw along a segment and turning in place at a
waypoint, so the follower does only those: at each waypoint it comes to rest, turns the
short way to the next segment's yaw, then drives the segment (speed along it, a correction
across it, yaw held). Speeds ramp down as sqrt(2 a d) before each stop, with ``decel_share``
of the base's acceleration limit so the applied twist (``step_towards``) can follow.
It answers a twist in the base frame; the base service applies its limits on top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from remote_site.base_limits import BaseLimits


@dataclass(frozen=True)
class FollowerConfig:
    max_speed_m_s: float = 0.5  # below the 0.8 m/s limit: the planner's margins are in metres, not seconds
    max_turn_rad_s: float = 0.6
    decel_share: float = 0.7  # of the acceleration limits, when ramping down before a stop
    cross_track_gain_1_s: float = 2.0
    yaw_gain_1_s: float = 2.5
    position_tolerance_m: float = 0.008  # the arm's reach at the stand point has little to spare
    yaw_tolerance_rad: float = 0.008
    settle_speed_m_s: float = 0.03  # at rest enough to turn / finish

    def __post_init__(self) -> None:
        if min(self.max_speed_m_s, self.max_turn_rad_s, self.position_tolerance_m, self.yaw_tolerance_rad) <= 0:
            raise ValueError("follower speeds and tolerances must be positive")
        if not 0 < self.decel_share <= 1:
            raise ValueError("decel_share must be in (0, 1]")


MAX_ROUTE_COORD_M = 1000.0


def route_problem(waypoints_xy: np.ndarray, headings_rad: np.ndarray) -> str | None:
    """Why a route cannot be followed, or None."""
    p, h = np.asarray(waypoints_xy, float), np.asarray(headings_rad, float)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        return f"a route needs >= 2 waypoints (x, y), got shape {p.shape}"
    if h.shape != (len(p) - 1,):
        return f"a route of {len(p)} waypoints needs {len(p) - 1} segment headings, got {h.shape}"
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(h))):
        return "route values must be finite"
    if np.max(np.abs(p)) > MAX_ROUTE_COORD_M or np.max(np.abs(h)) > 4 * math.pi:
        # finite but absurd values would overflow the follower's arithmetic into NaN speeds
        return (
            f"route waypoints must be within {MAX_ROUTE_COORD_M:.0f} m of the odometry origin and headings within 4 pi"
        )
    return None


def _wrap(angle: float) -> float:
    return math.remainder(angle, math.tau)


class RouteFollower:
    """Follows one route; ``command(pose)`` per control tick until ``done``."""

    def __init__(
        self,
        waypoints_xy: np.ndarray,
        headings_rad: np.ndarray,
        *,
        goal_yaw_rad: float | None,
        config: FollowerConfig = FollowerConfig(),
        limits: BaseLimits = BaseLimits(),
    ) -> None:
        problem = route_problem(waypoints_xy, headings_rad)
        if problem:
            raise ValueError(problem)
        self.points = np.asarray(waypoints_xy, float).copy()
        self.headings = np.asarray(headings_rad, float).copy()
        self.goal_yaw = goal_yaw_rad
        self.config, self.limits = config, limits
        self.segment = 0  # the segment being turned onto or driven; len(headings) = the final turn
        self.turning = True
        self.done = False

    @property
    def remaining_m(self) -> float:
        if self.done:
            return 0.0
        legs = np.linalg.norm(np.diff(self.points[self.segment :], axis=0), axis=1)
        return float(legs.sum())

    def _target_yaw(self) -> float | None:
        if self.segment < len(self.headings):
            return float(self.headings[self.segment])
        return self.goal_yaw

    def command(self, pose: np.ndarray, speed_m_s: float = 0.0, turn_rad_s: float = 0.0) -> np.ndarray:
        """The base-frame (vx, vy, wz) for the base at world ``pose`` (x, y, yaw), given its
        current speed and turn rate (to know when it is at rest)."""
        if self.done:
            return np.zeros(3)
        cfg = self.config
        x, y, yaw = (float(v) for v in pose)
        at_rest = abs(speed_m_s) < cfg.settle_speed_m_s and abs(turn_rad_s) < 0.05
        if self.turning:
            anchor = self.points[self.segment]
            target = self._target_yaw()
            err = 0.0 if target is None else _wrap(target - yaw)
            if abs(err) < cfg.yaw_tolerance_rad and at_rest:
                if self.segment >= len(self.headings):
                    self.done = True
                    return np.zeros(3)
                self.turning = False
            else:
                hold = cfg.cross_track_gain_1_s * (anchor - np.array([x, y]))  # stay on the waypoint while turning
                return self._to_base(hold, self._turn_rate(err), yaw)
        a, b = self.points[self.segment], self.points[self.segment + 1]
        d = b - a
        length = float(np.linalg.norm(d))
        t = d / length if length > 1e-9 else np.zeros(2)
        rel = np.array([x, y]) - a
        along = float(rel @ t)
        across = rel - along * t
        remaining = length - along
        if remaining < cfg.position_tolerance_m and at_rest or length <= 1e-9:
            self.segment += 1
            self.turning = True
            return self.command(pose, speed_m_s, turn_rad_s)
        decel = cfg.decel_share * self.limits.max_linear_accel_m_s2
        speed = min(
            cfg.max_speed_m_s,
            self.limits.max_linear_m_s,
            math.sqrt(2.0 * decel * max(remaining, 0.0)),
            cfg.cross_track_gain_1_s * max(remaining, 0.0) + 0.02,
        )
        if remaining < 0:  # overshot: come back
            speed = cfg.cross_track_gain_1_s * remaining
        velocity = speed * t - cfg.cross_track_gain_1_s * across
        yaw_err = _wrap(float(self.headings[self.segment]) - yaw)
        return self._to_base(velocity, self._turn_rate(yaw_err), yaw)

    def _turn_rate(self, err: float) -> float:
        cfg = self.config
        decel = cfg.decel_share * self.limits.max_angular_accel_rad_s2
        rate = min(
            cfg.max_turn_rad_s,
            self.limits.max_angular_rad_s,
            math.sqrt(2.0 * decel * abs(err)),
            cfg.yaw_gain_1_s * abs(err),
        )
        return math.copysign(rate, err)

    def _to_base(self, velocity_world: np.ndarray, wz: float, yaw: float) -> np.ndarray:
        v = np.asarray(velocity_world, float)
        norm = float(np.hypot(*v))
        cap = min(self.config.max_speed_m_s, self.limits.max_linear_m_s)
        if norm > cap:
            v = v * (cap / norm)
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], wz])


@dataclass(frozen=True)
class RouteKeeperConfig:
    route_timeout_ms: float = 1000.0  # no refresh of the route for this long -> come to rest
    operator_grace_ms: float = 3000.0  # operator silent: at rest; back within this, the route resumes, else cancelled
    follower: FollowerConfig = FollowerConfig()

    def __post_init__(self) -> None:
        if self.route_timeout_ms <= 0:
            raise ValueError("route_timeout_ms must be positive")


class RouteKeeper:
    """The base service's route state: accepts, refreshes and cancels routes, and says what
    the follower wants each tick. Not thread-safe: the base service calls it under its lock.

    States: idle, following, stale (refreshes stopped: at rest until one comes), paused (the
    operator is silent: at rest; resumes if they are back within ``operator_grace_ms``, as a
    paused arm program does), done, cancelled (by the planner, a stop, manual cmd_vel or an
    operator gone too long; a cancelled id is never resumed, so a late refresh cannot
    restart the base)."""

    def __init__(self, config: RouteKeeperConfig = RouteKeeperConfig(), limits: BaseLimits = BaseLimits()) -> None:
        self.config, self.limits = config, limits
        self.route_id = ""
        self.state = "idle"
        self.reason = ""
        self.follower: RouteFollower | None = None
        self._refreshed_s = -math.inf
        self._paused_at_s: float | None = None
        self._ended: dict[str, str] = {}  # route id -> why it ended (done / cancelled ...)

    def follow(
        self,
        route_id: str,
        waypoints_xy: np.ndarray,
        headings_rad: np.ndarray,
        goal_yaw_rad: float | None,
        now_s: float,
        continues: str = "",
    ) -> tuple[bool, str]:
        """Start or refresh a route; (accepted, reason). ``continues``: the id of the active
        route this one re-expresses (the same waypoints, the planner's odometry correction
        changed): the follower keeps its segment and phase instead of starting over, so the
        base goes on where it is. Refused if that route is no longer active (it may have
        arrived: starting over would drive the base back)."""
        if route_id in self._ended:  # a refresh that crossed the end: harmless if it arrived, refused if cancelled
            ended = self._ended[route_id]
            return ended.startswith("done"), f"route {route_id} already ended: {ended}"
        if route_id == self.route_id and self.follower is not None:
            self._refreshed_s = now_s
            if self.state == "stale":  # (a paused route stays paused: only the operator's return resumes it)
                self.state, self.reason = "following", "refreshed again"
            return True, f"route {route_id} refreshed"
        problem = route_problem(waypoints_xy, headings_rad)
        if problem:
            return False, problem
        active = self.follower is not None and self.state in ("following", "stale", "paused")
        if continues and not (active and continues == self.route_id and len(waypoints_xy) == len(self.follower.points)):
            ended = self._ended.get(continues, "not the active route" if continues != self.route_id else self.state)
            return (
                False,
                f"route {route_id} continues route {continues}, which is not active ({ended}) or has other waypoints",
            )
        resumed = (self.follower.segment, self.follower.turning) if continues and self.follower is not None else None
        if self.follower is not None and self.state in ("following", "stale", "paused"):
            self._end(f"replaced by route {route_id}", "cancelled")
        self.follower = RouteFollower(
            waypoints_xy, headings_rad, goal_yaw_rad=goal_yaw_rad, config=self.config.follower, limits=self.limits
        )
        if resumed is not None:
            self.follower.segment, self.follower.turning = resumed
        self.route_id, self.state, self.reason, self._refreshed_s = route_id, "following", "", now_s
        return True, f"route {route_id} accepted: {len(waypoints_xy)} waypoints, {self.follower.remaining_m:.2f} m"

    def cancel(self, reason: str, route_id: str | None = None) -> bool:
        """Cancel the active route (if ``route_id`` is given, only that one); True if one was."""
        if route_id is not None and route_id != self.route_id:
            self._ended.setdefault(route_id, f"cancelled before it started: {reason}")
            return False
        if self.follower is None or self.state not in ("following", "stale", "paused"):
            return False
        self._end(reason, "cancelled")
        return True

    def operator(self, present: bool, now_s: float) -> str | None:
        """Tell the keeper whether the operator is there; returns a log line on a change."""
        active = self.follower is not None and self.state in ("following", "stale", "paused")
        if not active:
            return None
        if not present:
            if self._paused_at_s is None:
                self._paused_at_s, self.state, self.reason = now_s, "paused", "operator silent: at rest"
                return f"operator silent: route {self.route_id} paused"
            if now_s - self._paused_at_s > self.config.operator_grace_ms / 1000.0:
                self._end(f"operator gone for more than {self.config.operator_grace_ms:.0f} ms", "cancelled")
                return f"operator gone: route {self.route_id} cancelled"
            return None
        if self._paused_at_s is not None:
            self._paused_at_s, self.state, self.reason = None, "following", "operator back"
            self._refreshed_s = max(self._refreshed_s, now_s - self.config.route_timeout_ms / 2000.0)
            return f"operator back: route {self.route_id} resumes"
        return None

    def _end(self, reason: str, state: str) -> None:
        self._paused_at_s = None
        self._ended[self.route_id] = f"{state}: {reason}"
        while len(self._ended) > 256:
            self._ended.pop(next(iter(self._ended)))
        self.state, self.reason, self.follower = state, reason, None

    def twist(self, now_s: float, pose: np.ndarray, measured: np.ndarray) -> np.ndarray | None:
        """What the follower wants now, None when no route drives the base."""
        if self.follower is None or self.state not in ("following", "stale", "paused"):
            return None
        if self.state == "paused":
            return np.zeros(3)
        if now_s - self._refreshed_s > self.config.route_timeout_ms / 1000.0:
            if self.state != "stale":
                self.state = "stale"
                self.reason = f"no refresh for {1000 * (now_s - self._refreshed_s):.0f} ms: at rest"
            return np.zeros(3)
        out = self.follower.command(pose, float(np.hypot(measured[0], measured[1])), float(measured[2]))
        if self.follower.done:
            self._end("arrived", "done")
            return np.zeros(3)
        return out

    def status(self) -> dict[str, object]:
        f = self.follower
        return {
            "route_id": self.route_id,
            "state": self.state,
            "segment": f.segment if f else 0,
            "remaining_m": f.remaining_m if f else 0.0,
            "reason": self.reason,
        }
