"""Driving the base to a stand point on a planned route, for the planning service.

The route goes to the base in its odometry frame and is refreshed while it drives (the base
stops a route nobody refreshes). On the way: a route the newest floor map blocks is planned
again from where the base stands (when no re-plan avoids an obstacle on the segment the
base drives, the base stops and the next few maps are tried; then the drive fails with the
reason; one further on is driven towards while later maps may clear it); a route the camera's correction of the odometry has moved
is re-sent under an id that continues the old one; a route the robot ended because this
site's heartbeat lapsed (a starved host) is resumed from here, a few times, not failed.
Route ids are ``<tag>-<k>`` and never repeat one the base has ended.
"""

from __future__ import annotations

import math
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from common.messages import BaseRoute, Reply, TaskStatus
from common.node import NO_ANSWER, wait_for
from common.transforms import invert_planar
from local_site.planning.pose_correction import route_in_odom
from local_site.planning.route import Route, RouteError
from local_site.planning.task_plan import Leg, blocked_ahead, clutter_grid, items_of, leg_items, replan_from

if TYPE_CHECKING:
    from local_site.planning.service import Plan, PlanningService

OPERATOR_GONE = "operator gone"  # how the robot says it ended a route for this site's silence


class NoWayAround(Exception):
    """A new obstacle on the segment the base drives, and no route around it from here."""


class RouteDrive:
    """The drive of one planning service (``svc``: its map, pose, status and Node)."""

    def __init__(self, svc: PlanningService) -> None:
        self.svc = svc
        self.route_id = ""  # the route the base is (or was last) following
        self.route_tag = ""  # a resumed task's or a later leg's tag, so that ids never repeat

    def send(
        self, route_id: str, route: Route, goal_yaw: float, world_from_odom: np.ndarray, continues: str = ""
    ) -> Reply:
        """Send (or refresh) a world route, re-expressed in the base's odometry frame."""
        points, headings, yaw = route_in_odom(
            invert_planar(world_from_odom), route.waypoints_xy, route.headings_rad, goal_yaw
        )
        msg = BaseRoute(
            route_id=route_id,
            waypoints_xy_m=points,
            headings_rad=headings,
            has_goal_yaw=True,
            goal_yaw_rad=yaw,
            ttl_ms=2000.0,
            continues=continues,
        )
        return self.svc.node.request(self.svc.node.keys.base_route, msg, timeout_s=2.0)

    def to_stand_point(self, plan: Plan, stop: threading.Event, status: TaskStatus) -> str:
        """Drive to the stand point; "" when there, else why not."""
        cfg = self.svc.config
        route, goal_yaw, k = plan.route, plan.stand.heading_rad, 0
        route_id = self.route_id = f"{self.route_tag or plan.plan_id}-{k}"
        sent_with = self.svc.correction.world_from_odom  # the odometry correction the route was sent with
        for _ in range(3):  # the first send may meet a busy link: retry a silence, never a refusal
            reply = self.send(route_id, route, goal_yaw, sent_with)
            if reply.ok or not reply.reason.startswith(NO_ANSWER):
                break
        if not reply.ok:
            return f"the base refused the route: {reply.reason}"
        self.svc.node.log.info(
            "route %s sent with the odometry correction (%.3f, %.3f, %.2f deg)",
            route_id,
            sent_with[0],
            sent_with[1],
            math.degrees(sent_with[2]),
        )
        deadline, answered = time.monotonic() + cfg.drive_timeout_s, time.monotonic()
        last_check, checked_grid = time.monotonic(), self.svc.grid_count
        resumes = 0
        while not stop.wait(cfg.route_refresh_s):
            rs = self.svc.route_status
            ended = ""
            if rs is not None and rs.route_id == route_id:
                if rs.state == "done":
                    self.svc.node.log.info(
                        "at the stand point; camera fits of the base: %s", self.svc.correction.counts
                    )
                    return ""
                if rs.state == "cancelled":
                    ended = f"the base cancelled the route: {rs.reason}"
            if time.monotonic() > deadline:
                return f"not at the stand point after {cfg.drive_timeout_s:.0f} s"
            if not ended:
                reply = self.send(route_id, route, goal_yaw, sent_with)  # the refresh that keeps the base going
                if reply.ok:
                    answered = time.monotonic()
                elif not reply.reason.startswith(NO_ANSWER):
                    ended = f"the base refused the route: {reply.reason}"
            if ended:
                # A starved host: the robot lost this site's heartbeat for seconds and ended the
                # route. Pause and resume (a new route from where the base stands), not fail.
                if OPERATOR_GONE not in ended or resumes >= cfg.max_resumes:
                    return ended
                resumes += 1
                self.svc.node.log.warning("%s: resuming from here (%d of %d)", ended, resumes, cfg.max_resumes)
                if stop.wait(cfg.resume_wait_s):
                    break
                try:
                    with self.svc._lock:
                        full = self.svc.grid
                    route = replan_from(
                        full, self.svc.pose(), plan.stand.xy_m, goal_yaw, plan.items, plan.algorithm, cfg.plan
                    )
                except RouteError as exc:
                    return f"{ended}; no route from where the base stands: {exc.reason}"
                k += 1
                route_id = self.route_id = f"{self.route_tag or plan.plan_id}-{k}"
                with self.svc._lock:
                    plan.route, plan.revision = route, plan.revision + 1
                self.svc.publish_route()
                sent_with = self.svc.correction.world_from_odom
                reply = self.send(route_id, route, goal_yaw, sent_with)
                answered = time.monotonic()
                if not reply.ok and not reply.reason.startswith(NO_ANSWER) and OPERATOR_GONE not in reply.reason:
                    return f"the base refused the resumed route: {reply.reason}"
                continue
            elif (
                time.monotonic() - answered > cfg.base_silent_s
            ):  # one lost refresh is not the end: the base rests meanwhile
                return f"the base has not answered for {cfg.base_silent_s:.0f} s"
            if time.monotonic() - last_check >= cfg.replan_check_s and self.svc.grid_count != checked_grid:
                last_check, checked_grid = time.monotonic(), self.svc.grid_count
                seg = rs.segment if rs is not None and rs.route_id == route_id else 0
                try:
                    new = self.replan_if_blocked(route, seg, plan)
                except NoWayAround as blocked:
                    # Stop short of it rather than drive on: the base rests once its route is
                    # cancelled; then a few newer maps may show a way around (or that it was noise).
                    self.svc.node.request(
                        self.svc.node.keys.base_route, BaseRoute(route_id=route_id, op="cancel"), timeout_s=2.0
                    )
                    new = self.replan_while_stopped(plan, stop)
                    if new is None:
                        return f"{blocked}; the base stopped, and no way around it appeared"
                if new is not None:
                    k += 1
                    self.svc.node.request(
                        self.svc.node.keys.base_route, BaseRoute(route_id=route_id, op="cancel"), timeout_s=2.0
                    )
                    route, route_id = new, f"{self.route_tag or plan.plan_id}-{k}"
                    self.route_id = route_id
                    status.replans += 1
                    status.path_length_m = float(new.length_m)
                    with self.svc._lock:
                        plan.route, plan.revision = new, plan.revision + 1
                    self.svc.publish_route()
                    self.svc._set_status(status)
                    sent_with = self.svc.correction.world_from_odom
                    reply = self.send(route_id, route, goal_yaw, sent_with)
                    if not reply.ok:
                        return f"the base refused the re-planned route: {reply.reason}"
                    continue
            if (
                rs is not None
                and rs.route_id == route_id
                and self.svc.correction.needs_resend(sent_with, self.svc.odom_pose())
            ):
                k, sent_with = self.resend_corrected(plan, route, goal_yaw, route_id, k, status, sent_with)
                route_id = self.route_id
        return "cancelled by the operator"

    def resend_corrected(
        self,
        plan: Plan,
        route: Route,
        goal_yaw: float,
        route_id: str,
        k: int,
        status: TaskStatus,
        sent_with: np.ndarray,
    ) -> tuple[int, np.ndarray]:
        """The camera moved the odometry correction: the same world route, re-expressed, under
        a new id that continues the old one (the base keeps its progress). (k, correction sent
        with); unchanged if the base refused (the old route ended meanwhile: its status says how)."""
        now = self.svc.correction.world_from_odom
        new_id = f"{self.route_tag or plan.plan_id}-{k + 1}"
        reply = self.send(new_id, route, goal_yaw, now, continues=route_id)
        if not reply.ok:
            self.svc.node.log.info("pose correction not sent: %s", reply.reason)
            return k, sent_with
        self.route_id = new_id
        status.pose_corrections += 1
        self.svc.node.stats["pose_corrections"] = float(status.pose_corrections)
        self.svc._set_status(status)
        self.svc.node.log.info(
            "odometry correction now (%.3f, %.3f, %.2f deg): route re-sent as %s (camera fits: %s)",
            now[0],
            now[1],
            math.degrees(now[2]),
            new_id,
            self.svc.correction.counts,
        )
        return k + 1, now

    def replan_if_blocked(self, route: Route, segment: int, plan: Plan) -> Route | None:
        """A new route from here if the newest grid blocks what is left of the current one."""
        with self.svc._lock:
            grid = clutter_grid(self.svc.grid, plan.items, self.svc.config.plan)
        pose = self.svc.pose()
        hit = blocked_ahead(grid, route, segment, pose, plan.stand.heading_rad, self.svc.config.plan)
        if hit is None:
            return None
        self.svc.node.log.warning("new obstacle on the route near (%.2f, %.2f): re-planning", hit[0], hit[1])
        try:
            with self.svc._lock:
                full = self.svc.grid
            return replan_from(
                full, pose, plan.stand.xy_m, plan.stand.heading_rad, plan.items, plan.algorithm, self.svc.config.plan
            )
        except RouteError as exc:
            # The hit is where the first blocked motion ends: the base's own turn (here) or
            # the segment it drives now (its end): then it would run into the obstacle.
            ends = (pose[:2], route.waypoints_xy[min(segment + 1, len(route.waypoints_xy) - 1)])
            if any(math.dist(hit[:2], end) < 1e-3 for end in ends):
                raise NoWayAround(
                    f"an obstacle appeared on the segment the base drives (towards ({hit[0]:.2f}, {hit[1]:.2f})), "
                    f"with no way around it from here ({exc.reason})"
                ) from None
            self.svc.node.log.warning("re-plan failed (%s); keeping the route for now", exc.reason)
            return None

    def replan_while_stopped(self, plan: Plan, stop: threading.Event, maps: int = 5) -> Route | None:
        """A route from where the base stands, tried on each of the next few floor maps."""
        for _ in range(maps):
            seen = self.svc.grid_count
            if not wait_for(lambda: self.svc.grid_count != seen or stop.is_set(), 5.0) or stop.is_set():
                return None
            try:
                with self.svc._lock:
                    full = self.svc.grid
                return replan_from(
                    full,
                    self.svc.pose(),
                    plan.stand.xy_m,
                    plan.stand.heading_rad,
                    plan.items,
                    plan.algorithm,
                    self.svc.config.plan,
                )
            except RouteError as exc:
                self.svc.node.log.warning("stopped before an obstacle: still no route (%s)", exc.reason)
        return None

    def plan_leg(self, plan: Plan, leg: Leg, n: int) -> str:
        """Plan the route to leg ``n``'s stand point from where the base is; "" or why not."""
        with self.svc._lock:
            grid = self.svc.grid
        items = leg_items(
            items_of(plan.tops_world, plan.box_world, self.svc.config.arm, plan.items[-1][2] if plan.items else 0.0),
            leg,
        )
        try:
            route = replan_from(
                grid,
                self.svc.pose(),
                leg.stand.xy_m,
                leg.stand.heading_rad,
                items,
                plan.algorithm,
                self.svc.config.plan,
            )
        except RouteError as exc:
            return f"no route to stand point {n + 1}: {exc.reason}"
        with self.svc._lock:
            plan.stand, plan.route, plan.items, plan.revision = leg.stand, route, items, plan.revision + 1
        self.svc.publish_route()
        self.svc.node.log.info(
            "leg %d: to (%.2f, %.2f) for objects %s",
            n + 1,
            leg.stand.xy_m[0],
            leg.stand.xy_m[1],
            [plan.object_ids[i] for i in leg.objects],
        )
        return ""
