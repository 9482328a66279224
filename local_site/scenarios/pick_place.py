"""``farside demo --scenario pick-place``: mobile pick-and-place through clutter (issue 4).

The simulated operator does what a console user would, through the same Zenoh messages:
waits for the perceived objects, selects every bottle and the box (TaskRequest "plan"),
looks at the planned route, inserts a via point and deletes it again (route edits,
re-planned each time), confirms, and waits for the task to end. Scoring uses ground truth
(sim/truth), which only scenarios and tests read: objects inside the box, the base
footprint's least distance to any obstacle along the driven path, robot-obstacle contacts,
the driven path length, and the simulated time from confirmation to the end.
"""

from __future__ import annotations

import math
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.messages import (
    ArmState,
    BasePose,
    ObjectList,
    Odometry,
    PlannedRoute,
    Reply,
    ServiceHealth,
    SimTruth,
    TaskRequest,
    TaskStatus,
)
from common.node import NO_ANSWER, Node
from common.transforms import invert, planar_of, transform_points, wrap_angle
from local_site.planning.item_clearance import Prism, floor_distance_m, floor_prism
from local_site.scenarios.runner import Pace, run_scenario

REMOTE = ("driver", "base", "camera_overhead")
LOCAL = ("perception", "planning")
FOOTPRINT_M = (0.58, 0.38)
STILL_PLANNING = "still planning"  # the planner's refusal while it works on an earlier request
BOX_INNER_HALF_M = 0.042  # what the world generator builds (the operator knows the box)
DROPPED_OBSTACLE = "obstacle_dropped"  # the box --disturb obstacle drops, as the truth names it


@dataclass(frozen=True)
class PickPlaceConfig:
    report_path: str = ""
    clutter: str = "easy"
    objects: int = 3
    algorithm: str = "astar"
    seed: int = 0
    startup_timeout_s: float = 120.0
    perception_timeout_s: float = 60.0
    task_timeout_s: float = 600.0
    edit_route: bool = True  # exercise the route edits (insert a via point, delete it) before confirming
    plan_attempts: int = 3  # a selection refused as infeasible is planned again on newer maps, this many times in all
    disturb: tuple[str, ...] = ()  # what the demo disturbs the world with (slip: the remote base's odometry drifts)


def obstacle_prisms(truth: SimTruth, keep: Callable[[str], bool]) -> list[Prism]:
    """The static boxes whose name ``keep`` accepts, as floor prisms."""
    out = []
    for name, world_from_box, half in zip(truth.box_names, truth.world_from_boxes, truth.box_half_sizes_m):
        if keep(name):
            x, y, yaw = planar_of(world_from_box)
            out.append(floor_prism(x, y, yaw, half[0], half[1]))
    return out


def clearance_along(poses: np.ndarray, obstacles: list[Prism]) -> float:
    """Least footprint-to-obstacle distance over the base poses (x, y, yaw); inf without obstacles."""
    best = math.inf
    for x, y, yaw in poses:
        foot = floor_prism(x, y, yaw, FOOTPRINT_M[0] / 2, FOOTPRINT_M[1] / 2)
        for obstacle in obstacles:
            best = min(best, floor_distance_m(foot, obstacle))
    return best


def camera_pose_errors(fits: list[BasePose], truth: np.ndarray, max_gap_s: float = 0.05) -> dict[str, Any]:
    """The camera's fits of the base against the true pose at each fit's frame time (rows of
    ``truth``: t, x, y, yaw, in time order); fits with no truth sample within ``max_gap_s``
    are left out. Median and worst position and yaw errors, and how many fits were scored."""
    if not fits or len(truth) == 0:
        return {}
    truth = truth[np.argsort(truth[:, 0], kind="stable")]
    times = truth[:, 0]
    pos, yaw = [], []
    for fit in fits:
        k = int(np.clip(np.searchsorted(times, fit.sim_time_s), 1, len(times) - 1))
        k = k if abs(times[k] - fit.sim_time_s) < abs(times[k - 1] - fit.sim_time_s) else k - 1
        if abs(times[k] - fit.sim_time_s) <= max_gap_s:
            pos.append(math.hypot(fit.x_m - truth[k, 1], fit.y_m - truth[k, 2]))
            yaw.append(math.degrees(abs(wrap_angle(fit.yaw_rad - truth[k, 3]))))
    if not pos:
        return {"camera_pose_fits": len(fits), "camera_pose_fits_scored": 0}
    return {
        "camera_pose_fits": len(fits),
        "camera_pose_fits_scored": len(pos),
        "camera_pose_error_m": round(float(np.median(pos)), 4),
        "camera_pose_error_max_m": round(float(max(pos)), 4),
        "camera_pose_yaw_error_deg": round(float(np.median(yaw)), 3),
        "camera_pose_yaw_error_max_deg": round(float(max(yaw)), 3),
    }


def stand_point_feasible_truth(truth: SimTruth, algorithm: str = "astar") -> tuple[bool, str]:
    """Whether the selection (every object, the box) is feasible in the true world: the
    planner's own search (task_plan.py) on a map made from the true obstacles and the true
    object and box positions, no perception. A refusal of a truth-feasible selection is a
    planner (or perception) failure, not the world's. (feasible, the plan or the reason)"""
    from local_site.planning.arm_task import ArmTaskConfig  # the planner, only for this score
    from local_site.planning.floor_map import FloorMapConfig
    from local_site.planning.occupancy import OccupancyGrid
    from local_site.planning.route import RouteError
    from local_site.planning.stand_point import StandPointError
    from local_site.planning.task_plan import TaskPlanConfig, plan_task
    from local_site.teaching.ik import ArmIk

    floor = FloorMapConfig()
    boxes = []
    for name, world_from_box, half in zip(truth.box_names, truth.world_from_boxes, truth.box_half_sizes_m):
        if name.startswith("obstacle_") and not name.startswith("obstacle_box"):
            x, y, yaw = planar_of(world_from_box)
            boxes.append((name, (x, y), (half[0], half[1]), yaw))
    grid = OccupancyGrid.from_boxes(boxes, floor.extent_m, floor.resolution_m).inflate(floor.grow_m)
    k = truth.box_names.index("obstacle_box_floor")
    bx, by, byaw = planar_of(truth.world_from_boxes[k])
    tops = np.array(
        [
            [p[0], p[1], 2 * p[2]]
            for name, p in zip(truth.body_names, truth.body_positions_m)
            if name.startswith("object_")
        ]
    )
    try:
        stand, _ = plan_task(
            grid,
            tops,
            np.array([bx, by, 0.035]),
            np.asarray(truth.base_pose, float),
            algorithm=algorithm,
            config=TaskPlanConfig(),
            arm=ArmTaskConfig(),
            ik=ArmIk(),
            box_yaw_rad=byaw,
        )
    except (StandPointError, RouteError) as exc:
        return False, f"{exc.cause}: {exc.reason}"
    return True, f"stand at ({stand.xy_m[0]:.2f}, {stand.xy_m[1]:.2f}, {stand.heading_rad:.2f} rad)"


def objects_in_box(truth: SimTruth) -> dict[str, tuple[bool, list[float]]]:
    """Per object body: inside the box (centre within the inner walls, below the rim + its
    height), and where it is in the box's frame."""
    i = truth.box_names.index("obstacle_box_floor")
    box_from_world = invert(truth.world_from_boxes[i])
    out = {}
    for name, p in zip(truth.body_names, truth.body_positions_m):
        if name.startswith("object_"):
            local = transform_points(box_from_world, p[None])[0]
            inside = bool(abs(local[0]) < BOX_INNER_HALF_M and abs(local[1]) < BOX_INNER_HALF_M and local[2] < 0.08)
            out[name] = (inside, [round(float(v), 3) for v in local])
    return out


@dataclass
class PickPlace:
    node: Node
    config: PickPlaceConfig
    pace: Pace
    steps: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        keys = self.node.keys
        self.alive: set[str] = set()
        self.objects: ObjectList | None = None
        self.route: PlannedRoute | None = None
        self.status: TaskStatus | None = None
        self.arm: ArmState | None = None
        self.truth: SimTruth | None = None
        self.samples: list[SimTruth] = []
        self._recording = threading.Event()
        self.node.watch_liveliness(keys.alive_pattern("*"), self._on_alive)
        self.node.subscribe(keys.perception_objects, ObjectList, lambda m: setattr(self, "objects", m))
        self.node.subscribe(keys.planning_route, PlannedRoute, lambda m: setattr(self, "route", m))
        self.node.subscribe(keys.planning_status, TaskStatus, lambda m: setattr(self, "status", m))
        self.node.subscribe(keys.arm_state, ArmState, lambda m: setattr(self, "arm", m))
        self.node.subscribe(keys.sim_truth, SimTruth, self._on_truth)
        self.odom: Odometry | None = None
        self.node.subscribe(keys.base_odom, Odometry, lambda m: setattr(self, "odom", m))
        self.camera_fits: deque[BasePose] = deque(maxlen=2000)  # the good camera fits of the base
        self.truth_poses: deque[tuple[float, float, float, float]] = deque(
            maxlen=60_000
        )  # (t, x, y, yaw), to score them
        self.node.subscribe(keys.perception_base_pose, BasePose, self._on_base_pose)
        self.disturbances: dict[str, str] = {}
        self.node.subscribe(keys.health("remote", "driver"), ServiceHealth, self._on_driver_health)

    def _on_driver_health(self, msg: ServiceHealth) -> None:
        self.disturbances.update({k: v for k, v in msg.notes.items() if k.startswith("disturb_")})

    def _on_alive(self, key: str, up: bool) -> None:
        name = "/".join(key.split("/")[-2:])
        (self.alive.add if up else self.alive.discard)(name)

    def _on_base_pose(self, msg: BasePose) -> None:
        if msg.ok:
            self.camera_fits.append(msg)

    def _on_truth(self, msg: SimTruth) -> None:
        self.truth = msg
        self.truth_poses.append((msg.sim_time_s, *map(float, msg.base_pose)))
        if self._recording.is_set():
            self.samples.append(msg)

    def request(self, **fields: Any):
        # A plan searches many stand points: on a loaded host it may take tens of seconds.
        reply = self.node.request(self.node.keys.planning_task, TaskRequest(**fields), timeout_s=60.0)
        self.pace.check()
        return reply

    def edit(self, plan_id: str, vias_after: int, **fields: Any):
        """A route edit, sent again if it got no answer (a busy host's session may drop for a
        moment) unless the published route shows it was applied: a person would look at the
        route and click again, never apply one edit twice."""
        reply = self.request(op="edit", plan_id=plan_id, **fields)
        for _ in range(5):
            # No answer, or the planner is still on an earlier request (this edit's lost one, maybe)
            if not (reply.reason.startswith(NO_ANSWER) or STILL_PLANNING in reply.reason):
                break
            self.node.log.warning("route edit %s: %s; asking again", fields.get("edit_op"), reply.reason)
            if self.pace.wait_for(
                lambda: (
                    self.route is not None and self.route.plan_id == plan_id and len(self.route.via_xy_m) == vias_after
                ),
                10.0,
            ):
                return Reply(ok=True, reason=f"applied (the route shows {vias_after} via points); its reply was lost")
            reply = self.request(op="edit", plan_id=plan_id, **fields)
        return reply

    def fail(self, stage: str, reason: str) -> dict[str, Any]:
        self.node.log.error("pick-place: %s failed: %s", stage, reason)
        self.steps["failed_stage"], self.steps["reason"] = stage, reason
        return self.report(success=False)

    # --- the operator ------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        cfg = self.config
        wanted = {f"remote/{s}" for s in REMOTE} | {f"local/{s}" for s in LOCAL}
        if not self.pace.wait_for(
            lambda: wanted <= self.alive and self.arm is not None and self.truth is not None,
            cfg.startup_timeout_s,
            period_s=0.1,
        ):
            return self.fail("startup", f"missing: {sorted(wanted - self.alive)}")

        def perceived() -> bool:
            o = self.objects
            if o is None:
                return False
            seen = [h for label, h in zip(o.labels, o.hits) if label != "box" and h >= 2]
            return len(seen) >= cfg.objects and any(label == "box" for label in o.labels)

        self.pace.stage = "perception"
        if not self.pace.wait_for(perceived, cfg.perception_timeout_s, period_s=0.2):
            return self.fail("perception", f"objects seen: {self.objects.labels if self.objects else 'none'}")
        o = self.objects
        picks = [i for i, label in zip(o.ids, o.labels) if label != "box"]
        box = next(i for i, label in zip(o.ids, o.labels) if label == "box")
        self.steps["selected"] = {"objects": picks, "box": box, "labels": [o.labels[o.ids.index(i)] for i in picks]}

        self.pace.stage = "planning"
        reply = None
        infeasible: list[str] = []
        for _ in range(60):  # the floor map may not be ready in the first seconds
            reply = self.request(op="plan", object_ids=picks, box_id=box, algorithm=cfg.algorithm)
            # still starting up, or a plan whose answer was lost is still running
            retry = ("no floor map yet", "no objects perceived yet", NO_ANSWER, STILL_PLANNING)
            # Refused on this map: the map is remade from every overhead frame, and depth
            # noise can close a tight spot for a frame; a person would press "plan" again.
            if not reply.ok and reply.reason.startswith("infeasible") and len(infeasible) < cfg.plan_attempts - 1:
                infeasible.append(reply.reason)
                self.pace.sleep(1.0)
                continue
            if reply.ok or not any(r in reply.reason for r in retry):
                break
            self.pace.sleep(1.0)
        self.steps["plan"] = reply.reason
        self.steps["plan_refused_before"] = infeasible
        self.plan_refusals = len(infeasible) + (0 if reply.ok else int(reply.reason.startswith("infeasible")))
        self.feasible_truth = stand_point_feasible_truth(self.truth, cfg.algorithm)
        if not reply.ok:
            return self.fail("plan", reply.reason)
        plan_id = reply.request_id
        if not self.pace.wait_for(lambda: self.route is not None and self.route.plan_id == plan_id, 10.0):
            return self.fail("plan", "the planned route was not published")
        self.steps["planned_length_m"] = round(self.route.length_m, 3)
        if cfg.edit_route:
            self.pace.stage = "route_edit"
            error = self.edit_route(plan_id)
            if error:
                return self.fail("route_edit", error)

        self.pace.stage = "task"  # driving, picking and placing
        self.start_sim_s = self.arm.sim_time_s
        self._recording.set()
        reply = self.request(op="confirm", plan_id=plan_id)
        for _ in range(10):  # the planner still on an edit whose answer was lost: wait for it, then confirm
            if reply.ok or STILL_PLANNING not in reply.reason:
                break
            self.pace.sleep(2.0)
            reply = self.request(op="confirm", plan_id=plan_id)
        if not reply.ok:
            return self.fail("confirm", reply.reason)
        ended = self.pace.wait_for(
            lambda: (
                self.status is not None
                and self.status.plan_id == plan_id
                and self.status.state in ("done", "failed", "cancelled")
            ),
            cfg.task_timeout_s,
            period_s=0.2,
        )
        self.end_sim_s = self.arm.sim_time_s
        self.pace.sleep(1.5)  # let the last object settle in the box
        self._recording.clear()
        if not ended:
            self.request(op="cancel")
            return self.fail(
                "task", f"not finished after {cfg.task_timeout_s:.0f} s: {self.status.state if self.status else '?'}"
            )
        self.steps["task"] = f"{self.status.state}: {self.status.reason}"
        return self.report(success=self.status.state == "done")

    def edit_route(self, plan_id: str) -> str:
        """Insert a via point on the route, then delete it (seed 003 4.6.2). A via point can be
        refused with its reason (the route through it would come too close to something), as
        a person would see in the console: then the operator tries the next leg's middle."""
        pts = self.route.waypoints_xy_m
        refusals = []
        for a, b in zip(pts[:-1], pts[1:]):
            mid = a + 0.5 * (b - a)
            reply = self.edit(plan_id, 1, edit_op="insert", index=0, xy_m=np.array(mid))
            if reply.ok:
                break
            if not reply.reason:
                return "an insert was refused without a reason"
            refusals.append(reply.reason)
        self.steps["edit_insert"] = reply.reason
        self.steps["edit_insert_refused"] = refusals
        if reply.ok:
            reply = self.edit(plan_id, 0, edit_op="delete", index=0)
            self.steps["edit_delete"] = reply.reason
            if not reply.ok and (reply.reason.startswith(NO_ANSWER) or not reply.reason):
                return f"delete refused: {reply.reason or 'without a reason'}"
            # Refused with a reason (the map changed since: the route without the via point
            # no longer passes): the route through the via point stands, and is confirmed.
        bad = self.request(op="edit", plan_id=plan_id, edit_op="delete", index=5)  # no such via point: must be refused
        for _ in range(10):  # refused for being busy is not the refusal this checks
            if STILL_PLANNING not in bad.reason:
                break
            self.pace.sleep(2.0)
            bad = self.request(op="edit", plan_id=plan_id, edit_op="delete", index=5)
        self.steps["edit_bad_refused"] = not bad.ok
        return "" if not bad.ok else "a delete of a missing via point was accepted"

    # --- scoring -----------------------------------------------------------------------

    def report_so_far(self) -> dict[str, Any]:
        return self.report(success=False)

    def report(self, *, success: bool) -> dict[str, Any]:
        cfg = self.config
        status = self.status
        out: dict[str, Any] = {
            "success": False,
            "clutter": cfg.clutter,
            "objects_total": cfg.objects,
            "algorithm": cfg.algorithm,
            "disturb": list(cfg.disturb),
            "disturbances": dict(self.disturbances),  # what the remote site did (its driver's health notes)
            "steps": self.steps,
        }
        final = self.truth
        if final is not None:
            placed = objects_in_box(final)
            out["objects_placed"] = sum(inside for inside, _ in placed.values())
            out["objects_in_box"] = {name: inside for name, (inside, _) in placed.items()}
            out["objects_in_box_frame_m"] = {name: where for name, (_, where) in placed.items()}
        samples = self.samples
        if samples:
            poses = np.array([s.base_pose for s in samples])
            # The clutter as it stood at the start, and a dropped box (--disturb obstacle) where it
            # came to rest: it lands ahead of the base, so the poses before it land are farther.
            dropped = obstacle_prisms(samples[-1], lambda n: n == DROPPED_OBSTACLE) if "obstacle" in cfg.disturb else []
            clutter = obstacle_prisms(
                samples[0],
                lambda n: n.startswith("obstacle_") and not n.startswith("obstacle_box") and n != DROPPED_OBSTACLE,
            )
            out["min_clearance_m"] = round(clearance_along(poses, clutter + dropped), 4)
            if dropped:  # the dropped box alone: was it the one touched?
                out["min_clearance_dropped_m"] = round(clearance_along(poses, dropped), 4)
            out["min_box_clearance_m"] = round(
                clearance_along(poses, obstacle_prisms(samples[0], lambda n: n.startswith("obstacle_box"))), 4
            )
            out["collisions"] = int(sum(1 for s in samples if s.robot_obstacle_contacts > 0))
            out["path_length_m"] = round(float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum()), 3)
        if final is not None and self.odom is not None:  # how far odometry drifted from the truth
            o = self.odom
            out["odometry_error_m"] = round(float(np.hypot(o.x_m - final.base_pose[0], o.y_m - final.base_pose[1])), 4)
            out["odometry_yaw_error_deg"] = round(
                math.degrees(abs(math.remainder(o.yaw_rad - final.base_pose[2], math.tau))), 3
            )
        out.update(camera_pose_errors(list(self.camera_fits), np.array(self.truth_poses).reshape(-1, 4)))
        if hasattr(self, "feasible_truth"):
            out["plan_refusals"] = self.plan_refusals
            out["stand_point_feasible_truth"], out["stand_point_truth"] = self.feasible_truth
        if hasattr(self, "end_sim_s"):
            out["task_time_s"] = round(self.end_sim_s - self.start_sim_s, 2)
        if status is not None:
            out.update(
                replans=status.replans,
                pose_corrections=status.pose_corrections,
                grasp_retries=status.grasp_retries,
                task_state=status.state,
                objects_placed_reported=status.objects_placed,
                verified_placed=status.objects_verified,
            )
        out["success"] = bool(success and out.get("objects_placed", 0) == cfg.objects and out.get("collisions", 1) == 0)
        return out


def main(argv: list[str] | None = None) -> int:
    return run_scenario(argv, config_type=PickPlaceConfig, scenario=PickPlace, name="scenario_pick_place")


if __name__ == "__main__":
    sys.exit(main())
