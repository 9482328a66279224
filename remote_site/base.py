"""youBot base service.

Listens:   base/cmd_vel (Twist, streaming), base/wheel/state (WheelState from the simulator),
           stop (StopRequest, query), control/state (ControlState, from the driver).
Does:      obeys cmd_vel only from the control holder while one holds it (others refused
           with who holds it, counted); clamps a cmd_vel beyond the speed limits to them
           (counted; NaN/inf refused) and keeps the applied twist inside the acceleration
           limits; a cmd_vel older than the timeout, or a stop, brings the base to rest
           (decelerating within the limit); turns the twist into mecanum wheel speeds;
           integrates odometry from the wheel encoders.
Publishes: base/wheel/cmd (WheelCommand) and base/odom (Odometry), at ``rate_hz``.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.control_lease import command_refusal
from common.messages import (
    BaseRoute,
    ControlState,
    Odometry,
    Reply,
    RouteStatus,
    StopRequest,
    Twist,
    WheelCommand,
    WheelState,
)
from common.heartbeat import OperatorWatch
from common.node import Node
from common.service_main import run_service
from remote_site.base_follower import RouteKeeper, RouteKeeperConfig
from remote_site.base_limits import BaseLimits, step_towards
from remote_site.mecanum import MecanumGeometry


@dataclass(frozen=True)
class BaseConfig:
    rate_hz: float = 100.0
    cmd_vel_timeout_ms: float = 250.0
    operator_timeout_ms: float = 200.0  # no operator heartbeat for this long → decelerate to rest
    limits: BaseLimits = BaseLimits()
    geometry: MecanumGeometry = MecanumGeometry()
    route: RouteKeeperConfig = RouteKeeperConfig()  # the route follower (base/route)
    route_status_hz: float = 10.0
    # Odometry errors, for exercising the camera correction in simulation (a real base's
    # odometry drifts; the simulated wheels do not slip): the integrated twist is scaled by
    # 1 + odometry_scale_error (a wheel radius off by that share) and the yaw rate biased.
    # The wheel commands and the measured twist in base/odom are not affected.
    odometry_scale_error: float = 0.0
    odometry_yaw_bias_rad_s: float = 0.0
    # The driver's control/state older than this says nothing: the lease is taken as free
    # (the driver holds the lease and also drives the wheels: without it nothing moves).
    control_state_stale_ms: float = 1000.0

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.cmd_vel_timeout_ms <= 0:
            raise ValueError("rate_hz and cmd_vel_timeout_ms must be positive")
        if not -0.5 < self.odometry_scale_error < 0.5 or abs(self.odometry_yaw_bias_rad_s) > 0.5:
            raise ValueError("odometry_scale_error must be in (-0.5, 0.5) and |odometry_yaw_bias_rad_s| <= 0.5")


def integrate_odometry(
    odom: np.ndarray, twist: np.ndarray, dt_s: float, *, scale_error: float = 0.0, yaw_bias_rad_s: float = 0.0
) -> np.ndarray:
    """The odometry pose (x, y, yaw) after moving at the base-frame ``twist`` for ``dt_s``
    (midpoint heading), with the configured errors: twist x (1 + scale_error), yaw rate + bias."""
    vx, vy, wz = np.asarray(twist, float) * (1.0 + scale_error)
    wz += yaw_bias_rad_s if np.max(np.abs(twist)) > 1e-3 else 0.0  # a bias while moving, not a creep at rest
    yaw = odom[2] + 0.5 * wz * dt_s
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.asarray(odom, float) + np.array([c * vx - s * vy, s * vx + c * vy, wz]) * dt_s
    out[2] = math.atan2(math.sin(out[2]), math.cos(out[2]))
    return out


class BaseService:
    def __init__(self, node: Node, config: BaseConfig) -> None:
        self.node, self.config = node, config
        self._lock = threading.Lock()
        self._wanted = np.zeros(3)
        self._wanted_at_s = -math.inf
        self._applied = np.zeros(3)
        self._odom = np.zeros(3)  # x, y, yaw in the odometry frame
        self._measured = np.zeros(3)
        self._last_wheel_sim_s: float | None = None
        self._sim_time_s = 0.0
        self._stale_logged = True
        self._wanted_from = ""  # the holder the cmd_vel in force came under
        self._wanted_stamp_ns = 0  # and its stamp, in odometry: when each command took effect
        self._control_holder, self._control_at_s = "", -math.inf
        self.clamped = self.control_refused = 0
        self._clamp_logged = False
        keys = node.keys
        self.operator = OperatorWatch(node, timeout_ms=config.operator_timeout_ms)
        self.routes = RouteKeeper(config.route, config.limits)
        self._status_every = max(1, round(config.rate_hz / config.route_status_hz))
        self._ticks = 0
        node.serve(keys.base_route, BaseRoute, self.on_route)
        self.route_status_out = node.publisher(keys.base_route_status)
        node.subscribe(keys.base_cmd_vel, Twist, self.on_cmd_vel)
        node.subscribe(keys.base_wheel_state, WheelState, self.on_wheel_state)
        node.subscribe(keys.control_state, ControlState, self.on_control_state)
        node.serve(keys.stop, StopRequest, self.on_stop)
        self.wheel_out = node.publisher(keys.base_wheel_cmd)
        self.odom_out = node.publisher(keys.base_odom)  # state: the control link

    # --- inputs ----------------------------------------------------------------------

    def on_cmd_vel(self, msg: Twist) -> None:
        key, twist = self.node.keys.base_cmd_vel, np.array([msg.vx_m_s, msg.vy_m_s, msg.wz_rad_s])
        if not np.all(np.isfinite(twist)):  # fail closed (the decoder refuses these already)
            self.node.rejections.add(key, f"twist {list(twist)} is not finite", cause="nan")
            return
        now = time.monotonic()
        with self._lock:
            refused = command_refusal(self._holder(now), msg.holder)
            if refused:
                self.control_refused += 1
        if refused:
            self.node.rejections.add(key, refused, cause="control")
            return
        twist, clamped = self.config.limits.clamp(twist)
        if clamped:  # a real base drives at its limit and says so (odometry's commanded twist)
            self.clamped += 1
            if not self._clamp_logged:
                self.node.log.warning("cmd_vel clamped to the limits: %s (further ones counted, not logged)", clamped)
                self._clamp_logged = True
        with self._lock:
            self._wanted, self._wanted_at_s, self._wanted_from = twist, now, msg.holder
            self._wanted_stamp_ns = msg.stamp_ns
            if self.routes.cancel("manual cmd_vel took over"):
                self.node.log.warning("cmd_vel while following route %s: route cancelled", self.routes.route_id)

    def on_control_state(self, msg: ControlState) -> None:
        with self._lock:
            self._control_holder, self._control_at_s = msg.holder, time.monotonic()
            taken = msg.holder and msg.holder != self._wanted_from and np.any(self._wanted)
            if taken:  # the cmd_vel in force is not the holder's: it stops driving now, not at its timeout
                self._wanted, self._wanted_at_s = np.zeros(3), -math.inf
        if taken:
            self.node.log.warning(
                "control held by %s: the cmd_vel of %s no longer drives",
                msg.holder,
                self._wanted_from or "a client without control",
            )

    def _holder(self, now: float) -> str:
        """Who holds control ("" = free, or unknown: no fresh control/state); call under the lock."""
        fresh = now - self._control_at_s <= self.config.control_state_stale_ms / 1000.0
        return self._control_holder if fresh else ""

    def on_route(self, msg: BaseRoute) -> Reply:
        with self._lock:
            if msg.op == "cancel":
                cancelled = self.routes.cancel("cancelled by the planner", msg.route_id)
                return Reply(
                    ok=True,
                    request_id=msg.route_id,
                    reason=f"route {msg.route_id} cancelled" if cancelled else f"route {msg.route_id} not active",
                )
            ok, reason = self.routes.follow(
                msg.route_id,
                msg.waypoints_xy_m,
                msg.headings_rad,
                msg.goal_yaw_rad if msg.has_goal_yaw else None,
                time.monotonic(),
                continues=msg.continues,
            )
        return Reply(ok=ok, request_id=msg.route_id, reason=reason)  # a refusal is counted by the node

    def on_stop(self, msg: StopRequest) -> Reply:
        with self._lock:
            self._wanted, self._wanted_at_s = np.zeros(3), -math.inf
            self.routes.cancel("stop requested")
        self.node.log.info("stop requested (%s): base decelerating to rest", msg.reason or "no reason given")
        return Reply(ok=True, reason="base stopping")

    def on_wheel_state(self, msg: WheelState) -> None:
        twist = self.config.geometry.twist(msg.wheel_rad_s)
        with self._lock:
            if self._last_wheel_sim_s is not None:
                dt = max(0.0, msg.sim_time_s - self._last_wheel_sim_s)
                self._odom = integrate_odometry(
                    self._odom,
                    twist,
                    dt,
                    scale_error=self.config.odometry_scale_error,
                    yaw_bias_rad_s=self.config.odometry_yaw_bias_rad_s,
                )
            self._last_wheel_sim_s, self._sim_time_s, self._measured = msg.sim_time_s, msg.sim_time_s, twist

    # --- the control tick ------------------------------------------------------------

    def tick(self, dt_s: float) -> None:
        now = time.monotonic()
        with self._lock:
            stale = now - self._wanted_at_s > self.config.cmd_vel_timeout_ms / 1000.0
            present = self.operator.update(now)
            if present is False:  # the operator is gone: stop, whatever was asked
                self._wanted, self._wanted_at_s, stale = np.zeros(3), -math.inf, True
            change = self.routes.operator(present is not False, now)  # a route pauses, resumes or is cancelled
            if change:
                self.node.log.warning(change)
            wanted = np.zeros(3) if stale else self._wanted
            route_twist = self.routes.twist(now, self._odom, self._measured) if stale else None
            if route_twist is not None:
                wanted = route_twist
            self._ticks += 1
            route_status = self.routes.status() if self._ticks % self._status_every == 0 else None
            if stale and not self._stale_logged and np.any(self._wanted):
                self.node.log.warning("cmd_vel stale for %.0f ms: stopping the base", 1000 * (now - self._wanted_at_s))
            self._stale_logged = stale
            self._applied = step_towards(self._applied, wanted, dt_s, self.config.limits)
            applied, odom, measured, sim_time_s = (
                self._applied.copy(),
                self._odom.copy(),
                self._measured,
                self._sim_time_s,
            )
            cmd_vel_stamp_ns = self._wanted_stamp_ns
            if self._ticks % self._status_every == 0:
                self.node.stats.update(
                    {"cmd_vel_clamped": float(self.clamped), "control_refused": float(self.control_refused)}
                )
        self.wheel_out.put(WheelCommand(wheel_rad_s=self.config.geometry.wheel_speeds(*applied)))
        odometry = Odometry(
            sim_time_s=sim_time_s,
            x_m=odom[0],
            y_m=odom[1],
            yaw_rad=odom[2],
            vx_m_s=measured[0],
            vy_m_s=measured[1],
            wz_rad_s=measured[2],
            commanded=applied,
            cmd_vel_stamp_ns=cmd_vel_stamp_ns,
        )
        self.odom_out.put(odometry)
        if route_status is not None:
            self.route_status_out.put(RouteStatus(**route_status))
        self.node.rerun.odometry(odometry)

    def run(self, stop: threading.Event) -> None:
        period_s = 1.0 / self.config.rate_hz
        next_s = time.monotonic()
        while not stop.is_set():
            self.tick(period_s)
            next_s += period_s
            stop.wait(max(0.0, next_s - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, BaseService, config_type=BaseConfig, default_name="base", default_site="remote")


if __name__ == "__main__":
    sys.exit(main())
