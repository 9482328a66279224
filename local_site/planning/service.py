"""Mobile pick-and-place planning service (issue 4): the operator gives intent, this plans.

Listens:   camera/<camera>/* (overhead RGB-D, newest only), base/odom, base/route/status,
           perception/objects, perception/base_pose, perception/calibration (the overhead
           camera's, which perception owns), arm state (through RobotClient),
           planning/task (TaskRequest, query).
Does:      keeps a floor occupancy grid from the overhead camera, fused over its frames
           (floor_map.py, on perception's calibration of the camera); requests run on lanes
           off Zenoh's thread, one plan or edit at a time; on "plan": the stand point for the
           selected objects and the box (stand_point.py, ranked by clearance and reach, every
           pick and place target checked by IK from it; the task split over two stand points
           when no one serves all) and a route there (route.py, A* or Dijkstra, footprint headings); on
           "edit": re-plans through the operator's via points (nothing changes if that
           fails); on "confirm": sends the route to the remote base and refreshes it while
           it drives (route_drive.py), re-plans when the fresh grid blocks what is left of it, then picks
           and places each object (arm_task.py); on "cancel": cancels the route, stops.
           The base's pose is its odometry corrected by the camera's fits of the base
           (pose_correction.py); routes are planned in the world and sent in the odometry
           frame, and re-sent, re-expressed, when the correction moves while driving.
Publishes: planning/route (PlannedRoute, on change and 1 Hz), planning/status (TaskStatus,
           on change and 2 Hz).
Keeps:     the task (selection, stand points, routes, progress) in its journal
           (``state_dir``/<name>/task, task_journal.py), written before a plan, an edit or a
           confirm is answered and at each step of the task. A restored task that was running
           is held (arm held, base stopped) and resumed only on the operator's confirm
           (status ``awaiting_confirm``, the request in the status, the replies and the health).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from common.journal import service_journal
from common.messages import (
    BasePose,
    BaseRoute,
    FloorCalibration,
    ObjectList,
    Odometry,
    PlannedRoute,
    Reply,
    RouteStatus,
    TaskRequest,
    TaskStatus,
)
from common.node import NO_ANSWER, Node, new_request_id, wait_for
from common.robot_model import ArmKinematics
from common.service_main import run_service, start_workers
from common.transforms import invert, planar_pose, transform_points
from local_site.perception.calibration import OverheadCalibration
from local_site.planning.arm_task import ArmTask, ArmTaskConfig
from local_site.planning.floor_map import FloorFusion, FloorMapConfig, raw_floor_grid, robot_mask
from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.pick_fsm import PickConfig, PickState
from local_site.planning.pose_correction import PoseCorrection, PoseCorrectionConfig
from local_site.planning.route import Route, RouteEdit, RouteEditError, RouteError, min_clearance_m
from local_site.planning.route_drive import RouteDrive
from local_site.planning.stand_point import StandPoint, StandPointError
from local_site.planning.task_plan import (
    Item,
    Leg,
    TaskPlanConfig,
    clutter_grid,
    items_of,
    keep_off_items,
    leg_items,
    plan_legs,
    route_to,
)
from local_site.planning.task_journal import (
    AWAITING_CONFIRM,
    TASK_RECORD,
    TASK_VERSION,
    TaskProgress,
    awaiting_reason,
    task_from_record,
    task_record,
)
from local_site.rgbd_stream import RgbdStream
from local_site.robot_client import RobotClient
from local_site.teaching.ik import ArmIk


@dataclass(frozen=True)
class PlanningConfig:
    camera: str = "overhead"
    floor: FloorMapConfig = FloorMapConfig()
    map_fusion_weight: float = 0.35  # a frame's weight in the fused floor map (FloorFusion)
    verify_frames: int = 3  # overhead frames looked at to confirm what is in the box
    verify_timeout_s: float = 3.0  # for each (the camera runs at 2 fps)
    max_position_std_m: float = 0.01  # the largest perceived-position spread an item is grown by (x uncertainty_k)
    box_label: str = "box"
    plan: TaskPlanConfig = TaskPlanConfig()
    route_refresh_s: float = 0.4  # the base stops if refreshes stop (its route_timeout_ms)
    replan_check_s: float = 1.0
    drive_timeout_s: float = 240.0
    track_gate_m: float = 0.06  # a live object track farther than this from the planned position is not trusted (the objects stand >= 6.5 cm apart)
    lift_rise_m: float = 0.015  # after the ascent (7 cm up) a track this much higher was lifted (a track moves half
    # way to each detection, and the fingers hide part of the top face: it may read low)
    lift_check_timeout_s: float = 1.5  # wait for an overhead frame taken after the ascent (the camera runs at 2 fps)
    base_silent_s: float = 10.0  # route refreshes unanswered this long: the task fails
    max_resumes: int = 5  # routes the robot ended for this site's silence, resumed from where the base stands
    arm_pauses: int = 2  # an object the robot did not answer for before its grasp: tried again this often
    arm_pause_s: float = 3.0
    resume_wait_s: float = 1.0
    pose: PoseCorrectionConfig = PoseCorrectionConfig()  # odometry corrected by the camera's base fits
    arm: ArmTaskConfig = ArmTaskConfig()
    state_dir: str = ""  # the site's state directory (--state-dir); "" = nothing journaled


@dataclass
class Plan:
    plan_id: str
    object_ids: list[int]
    box_id: int
    algorithm: str
    stand: StandPoint
    route: Route
    items: list[Item] = field(default_factory=list)  # the objects and the box on the floor
    tops_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # as perceived when planned
    box_world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    via: list[tuple[float, float]] = field(default_factory=list)
    revision: int = 0
    legs: list[Leg] = field(default_factory=list)  # more than one: the task is split over stand points
    labels: list[str] = field(default_factory=list)  # of the objects, as perceived when planned
    box_yaw: float = 0.0


VERIFY_TOP_M, VERIFY_TOP_BAND_M = 0.068, 0.012  # a bottle standing in the box: its top at the floor (8 mm) + 6 cm
PLAN_OPS = ("plan", "edit")  # the long requests: on the planning lane
STANDING_DZ_M = 0.008  # a top this close to its height on the floor is standing (the median of its face's depths)


def rose_with_gripper(
    objects: ObjectList, track_id: int, planned_top: np.ndarray, *, hits_before: int, rise_m: float, gate_m: float
) -> bool | None:
    """From one object list taken after the ascent: True if the object's track is ``rise_m``
    above its planned top, False if it was seen again (more hits) still standing there,
    None if this list cannot tell (no such track, or only its coasting last position)."""
    if track_id not in objects.ids:
        return None
    k = objects.ids.index(track_id)
    top = objects.positions_in_world_m[k]
    if top[2] > planned_top[2] + rise_m:
        return True
    standing = np.linalg.norm(top[:2] - planned_top[:2]) < gate_m and abs(top[2] - planned_top[2]) < STANDING_DZ_M
    return False if objects.hits[k] > hits_before and standing else None


def starved_before_grasp(reason: str) -> bool:
    """Whether an arm failure is the robot not answering (or a program left running) while
    moving above the pick spot: before any grasp, so trying again is safe."""
    return reason.startswith(PickState.MOVE_ABOVE_PICK.value) and any(
        why in reason for why in (NO_ANSWER, "Timeout", "ended as running")
    )


def seen_in_box(
    objects: ObjectList,
    labels: list[str],
    box_xy: np.ndarray,
    box_yaw: float,
    inner_half_m: float,
    tolerance_m: float = 0.005,
) -> list[bool]:
    """Per label: does the overhead camera hold a track of it standing in the box (its top's
    centre within ``inner_half_m`` of the box centre, widened by ``tolerance_m``, at the height
    of a bottle standing on the box's floor)? A knocked-over bottle by its pick spot, one that
    missed the box or one leaning over a wall (its top higher or lower) is not."""
    c, s = math.cos(box_yaw), math.sin(box_yaw)
    out = []
    for label in labels:
        found = False
        for lab, p in zip(objects.labels, objects.positions_in_world_m):
            if lab != label:
                continue
            d = np.asarray(p[:2], float) - np.asarray(box_xy, float)[:2]
            local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            found |= bool(
                np.all(np.abs(local) <= inner_half_m + tolerance_m) and abs(p[2] - VERIFY_TOP_M) < VERIFY_TOP_BAND_M
            )
        out.append(found)
    return out


class PlanningService:
    def __init__(self, node: Node, config: PlanningConfig) -> None:
        self.node, self.config = node, config
        keys = node.keys
        self.robot = RobotClient(node)
        self.stream = RgbdStream(node, config.camera)
        self.kinematics = ArmKinematics()
        self.ik = ArmIk(self.kinematics)
        self.arm = ArmTask(self.robot, kinematics=self.kinematics, ik=self.ik, config=config.arm)
        self._lock = threading.Lock()
        self.grid: OccupancyGrid | None = None
        self.grid_count = 0
        self.fusion = FloorFusion(config.map_fusion_weight)  # only the map worker touches it
        self.objects: ObjectList | None = None
        self.route_status: RouteStatus | None = None
        self.plan: Plan | None = None
        self.status = TaskStatus(state="idle")
        self._task_stop = threading.Event()
        self._task: threading.Thread | None = None
        self.route_drive = RouteDrive(self)  # to the stand point: route_drive.py
        self.journal = service_journal(config.state_dir, node.name, logger=node.log)
        self.progress = TaskProgress()  # of self.plan, as journaled
        self.awaiting = ""  # a restored task waiting for the operator's confirm: what they are told
        self.correction = PoseCorrection(config.pose)
        node.subscribe(keys.base_odom, Odometry, self.correction.on_odom)
        node.subscribe(keys.perception_base_pose, BasePose, self._on_base_pose)
        node.subscribe(keys.perception_objects, ObjectList, lambda m: setattr(self, "objects", m))
        self.calibration = node.latest(keys.perception_calibration, FloorCalibration)
        node.subscribe(keys.base_route_status, RouteStatus, lambda m: setattr(self, "route_status", m))
        # Requests run off Zenoh's thread (a plan takes seconds): plans and edits on their lane,
        # confirm and cancel on a quick one. The planner has its own kinematics and IK
        # (Pinocchio data is not shared across threads; the task's arm uses self.ik).
        self.plan_ik = ArmIk(ArmKinematics())
        self._planning = ThreadPoolExecutor(max_workers=2, thread_name_prefix="plan")
        self._quick = ThreadPoolExecutor(max_workers=2, thread_name_prefix="plan-quick")
        self._plan_slot = threading.Lock()  # held by the one plan, edit or confirm running
        self._planning_now = ("", 0.0)  # (op, monotonic start) of it, for the refusal
        self._restore()
        node.serve(keys.planning_task, TaskRequest, self.on_task, lane=self._lane)
        self.route_out = node.publisher(keys.planning_route)
        self.status_out = node.publisher(keys.planning_status)

    # --- the world as seen -------------------------------------------------------------

    def odom_pose(self) -> np.ndarray:
        odom: Odometry | None = self.robot.odom
        return np.zeros(3) if odom is None else np.array([odom.x_m, odom.y_m, odom.yaw_rad])

    def pose(self) -> np.ndarray:
        """The base in the world: odometry through the camera's correction (identity without fits)."""
        return self.correction.world_pose(self.odom_pose())

    def _on_base_pose(self, msg: BasePose) -> None:
        why = self.correction.on_fit(msg)
        self.node.stats.update({f"base_pose_{k}": float(v) for k, v in self.correction.counts.items()})
        if why and msg.ok:  # a refused fit was logged by perception
            self.node.log.debug("camera base pose not used: %s", why)

    def map_worker(self, stop: threading.Event) -> None:
        cfg = self.config
        cal = self.overhead_calibration(stop)
        frame = None
        while not stop.is_set() and cal is not None:
            if frame is not None:
                at = self.correction.odom_at(frame.sim_time_s)  # where the base was when the frame was taken
                base = self.pose() if at is None else self.correction.world_pose(at)
                raw = raw_floor_grid(frame.rgb, frame.depth_m, frame.intrinsics, cal, cfg.floor)
                grid = self.fusion.update(raw, robot_mask(raw, base[:2], cfg.floor.robot_radius_m), cfg.floor)
                with self._lock:
                    self.grid, self.grid_count = grid, self.grid_count + 1
                self.node.stats["occupied_cells"] = float(grid.cells.sum())
                self.node.rerun.occupancy_grid(
                    grid.cells, resolution_m=grid.resolution_m, origin_m=grid.origin_xy_m, sim_time_s=frame.sim_time_s
                )
            frame = self.stream.next(timeout_s=1.0)
        self.stream.close()

    def overhead_calibration(self, stop: threading.Event) -> OverheadCalibration | None:
        """Perception's calibration of the overhead camera (it owns it), waited for; None on stop."""
        logged = False
        while not stop.is_set():
            msg = self.calibration.take(timeout_s=1.0)
            if msg is not None and msg.camera == self.config.camera:
                self.node.log.info("floor map on perception's overhead calibration (%.2f px rms)", msg.rms_px)
                return OverheadCalibration.from_message(msg)
            if not logged:
                self.node.log.info("waiting for perception's calibration of the %s camera", self.config.camera)
                logged = True
        return None

    def object_world(self, track_id: int) -> np.ndarray | None:
        objects = self.objects
        if objects is None or track_id not in objects.ids:
            return None
        return objects.positions_in_world_m[objects.ids.index(track_id)].copy()

    def position_std(self, objects: ObjectList, track_ids: list[int]) -> np.ndarray:
        """Each track's measured position spread, capped (a track just restarted by a jump has
        none yet; one that wobbles is not grown without bound): perception's uncertainty."""
        if len(objects.position_std_m) != len(objects.ids):
            return np.zeros(len(track_ids))
        std = np.array([objects.position_std_m[objects.ids.index(i)] for i in track_ids], float)
        return np.clip(np.nan_to_num(std, nan=0.0), 0.0, self.config.max_position_std_m)

    # --- durable state -------------------------------------------------------------------

    def _restore(self) -> None:
        """The journaled task: a plan not yet confirmed comes back planned (confirm runs it, as
        before); one that was running is held (arm held, base stopped) and waits for the
        operator's confirm; one that ended comes back as its final status."""
        restored = self.journal.restore(TASK_RECORD, version=TASK_VERSION, parse=task_from_record)
        if restored is None:
            return
        fields, progress = restored.body
        plan = Plan(**fields)
        self.plan, self.progress, age = plan, progress, restored.age_s()
        counts = dict(
            plan_id=plan.plan_id,
            objects_total=len(plan.object_ids),
            objects_placed=len(progress.placed),
            grasp_retries=progress.grasp_retries,
            replans=progress.replans,
            pose_corrections=progress.pose_corrections,
            path_length_m=plan.route.length_m,
        )
        if progress.state == "ended":
            reason = f"{progress.final_reason} (restored: journaled {age:.0f} s ago)"
            self.status = TaskStatus(state=progress.final_state or "done", reason=reason[:1024], **counts)
        elif progress.state == "planned":
            reason = f"restored plan (journaled {age:.0f} s ago): confirm plan {plan.plan_id} to run it"
            self.status = TaskStatus(state="planned", reason=reason, **counts)
        else:
            self.awaiting = awaiting_reason(plan.plan_id, progress, len(plan.object_ids), max(1, len(plan.legs)), age)
            self.status = TaskStatus(state=AWAITING_CONFIRM, reason=self.awaiting[:1024], **counts)
            # The robot may still be moving for the planner that died: hold it until the operator says.
            self.robot.stop("the planner restarted in the middle of a task; held until the operator confirms")
        self.node.log.warning("task %s: %s", plan.plan_id, self.status.reason)

    def _keep_task(self, plan: Plan, progress: TaskProgress) -> str:
        """Journal the task as it stands (before the request is answered, or at a step of the
        task): "" once it is on disk, else what the operator's reply should add."""
        with self._lock:
            body = task_record(plan, progress)
        if self.journal.write(TASK_RECORD, body, version=TASK_VERSION) or not self.journal.enabled:
            return ""
        return f"; NOT kept on disk, a restart would lose it: {self.journal.fault(TASK_RECORD)}"

    def _held_object(self) -> str:
        """Why a task cannot resume yet: the fingers hold something (an object was being
        carried when the task stopped; the next pick would open them where they are)."""
        arm, cfg = self.robot.arm_state, PickConfig()
        if arm is None or not cfg.closed_width_m < arm.gripper_width_m < cfg.open_width_m:
            return ""
        k = self.progress.picking
        return (
            f"not resumed: the gripper holds something ({1000 * arm.gripper_width_m:.0f} mm between the fingers"
            + (f"; object #{k} was being picked when the task stopped" if k >= 0 else "")
            + "): open the gripper over the box from the console, then confirm, or cancel"
        )

    def _report_health(self) -> None:
        self.journal.report(self.node.stats, self.node.notes)
        self.node.stats["task_awaiting_confirm"] = float(bool(self.awaiting))
        if self.awaiting:
            self.node.notes["task"] = self.awaiting[:250]
        else:
            self.node.notes.pop("task", None)

    # --- requests ----------------------------------------------------------------------

    def _lane(self, msg: TaskRequest) -> Executor:
        return self._planning if msg.op in PLAN_OPS else self._quick

    def on_task(self, msg: TaskRequest) -> Reply:
        """On a lane, off Zenoh's thread. Plans and edits (the long ones) hold the plan slot,
        one at a time; a second, and a confirm meanwhile, are refused "still planning", so a
        task never starts on a plan being replaced. Cancel never waits behind a plan."""
        handler = {"plan": self._plan, "edit": self._edit, "confirm": self._confirm, "cancel": self._cancel}[msg.op]
        if msg.op == "cancel":
            return handler(msg)
        if not self._plan_slot.acquire(blocking=False):
            op, started = self._planning_now
            return Reply(
                ok=False,
                reason=f"still planning (a {op} started {time.monotonic() - started:.1f} s ago); "
                "wait for its answer, then try again",
            )
        try:
            self._planning_now = (msg.op, time.monotonic())
            return handler(msg)  # a refusal is counted and logged by the node
        finally:
            self._plan_slot.release()

    def _busy(self) -> bool:
        return self._task is not None and self._task.is_alive()

    def _plan(self, msg: TaskRequest) -> Reply:
        if self._busy():
            return Reply(ok=False, reason="a task is running: cancel it first")
        with self._lock:
            grid = self.grid
        if grid is None:
            return Reply(ok=False, reason="no floor map yet (the overhead camera is not calibrated or not streaming)")
        objects = self.objects
        if objects is None:
            return Reply(ok=False, reason="no objects perceived yet")
        missing = [i for i in msg.object_ids if i not in objects.ids]
        if missing:
            return Reply(ok=False, reason=f"unknown object ids {missing}; perceived: {objects.ids}")
        box_id = msg.box_id
        if box_id not in objects.ids or objects.labels[objects.ids.index(box_id)] != self.config.box_label:
            boxes = [i for i, label in zip(objects.ids, objects.labels) if label == self.config.box_label]
            return Reply(
                ok=False, reason=f"box id {box_id} is not a perceived {self.config.box_label!r}; boxes: {boxes}"
            )
        if box_id in msg.object_ids:
            return Reply(ok=False, reason="the box cannot also be an object to pick")
        tops = np.array([self.object_world(i) for i in msg.object_ids])
        box = self.object_world(box_id)
        start = self.pose()
        k = objects.ids.index(box_id)
        box_yaw = float(objects.yaws_rad[k]) if len(objects.yaws_rad) == len(objects.ids) else 0.0
        spread = self.position_std(objects, [*msg.object_ids, box_id])
        items = items_of(tops, box, self.config.arm, box_yaw, spread, self.config.plan.uncertainty_k)
        began = time.monotonic()
        try:
            legs = plan_legs(
                grid,
                tops,
                box,
                start,
                algorithm=msg.algorithm,
                config=self.config.plan,
                arm=self.config.arm,
                ik=self.plan_ik,
                box_yaw_rad=box_yaw,
                uncertainty_m=spread,
            )
        except (StandPointError, RouteError) as exc:
            self.node.log.info("plan refused after %.1f s: %s", time.monotonic() - began, exc.reason)
            return Reply(ok=False, reason=f"infeasible selection ({exc.cause}): {exc.reason}")
        self.node.stats["last_plan_s"] = time.monotonic() - began
        self.node.log.info(
            "planned in %.1f s: %d stand point(s), items grown by %s m",
            time.monotonic() - began,
            len(legs),
            np.round(self.config.plan.uncertainty_k * spread, 4).tolist(),
        )
        stand, route = legs[0].stand, legs[0].route
        items = leg_items(items, legs[0])
        plan = Plan(
            new_request_id(),
            list(msg.object_ids),
            box_id,
            msg.algorithm,
            stand,
            route,
            items,
            tops,
            box,
            legs=legs,
            labels=[objects.labels[objects.ids.index(i)] for i in msg.object_ids],
            box_yaw=box_yaw,
        )
        split = (
            ""
            if len(legs) == 1
            else "; no stand point serves all objects: split into "
            + ", then ".join(
                f"objects {[msg.object_ids[i] for i in leg.objects]} from ({leg.stand.xy_m[0]:.2f}, {leg.stand.xy_m[1]:.2f})"
                for leg in legs
            )
        )
        with self._lock:
            old, self.plan = self.plan, plan
        # A new plan replaces a restored task the operator did not confirm (they chose to).
        dropped = f"; the restored task {old.plan_id} is dropped" if self.awaiting and old is not None else ""
        self.awaiting, self.progress = "", TaskProgress()
        unkept = self._keep_task(plan, self.progress)
        self._set_status(
            TaskStatus(
                plan_id=plan.plan_id, state="planned", objects_total=len(plan.object_ids), path_length_m=route.length_m
            )
        )
        self.publish_route()
        return Reply(
            ok=True,
            request_id=plan.plan_id,
            reason=f"stand at ({stand.xy_m[0]:.2f}, {stand.xy_m[1]:.2f}) facing {math.degrees(stand.heading_rad):.0f} deg; "
            f"route {route.length_m:.2f} m, {len(route.waypoints_xy)} waypoints ({msg.algorithm}){split}{dropped}{unkept}",
        )

    def _edit(self, msg: TaskRequest) -> Reply:
        if self._busy():
            return Reply(ok=False, reason="the route cannot be edited while the task runs")
        if self.awaiting:  # its route is planned again from where the base stands when it resumes
            return Reply(ok=False, reason=f"the route of a restored task cannot be edited: {self.awaiting}")
        with self._lock:
            plan, grid = self.plan, self.grid
        if plan is None or (msg.plan_id and msg.plan_id != plan.plan_id):
            return Reply(ok=False, reason=f"no plan {msg.plan_id or ''} to edit".replace("  ", " "))
        xy = None if msg.edit_op == "delete" else (float(msg.xy_m[0]), float(msg.xy_m[1]))
        try:
            via = RouteEdit(msg.edit_op, msg.index, xy).apply(plan.via)
            pose = self.pose()
            route = route_to(
                clutter_grid(grid, plan.items, self.config.plan),
                pose,
                plan.stand.xy_m,
                plan.stand.heading_rad,
                via,
                plan.algorithm,
                self.config.plan,
            )
            route = keep_off_items(route, grid, plan.items, pose, plan.stand.heading_rad, self.config.plan)
        except RouteEditError as exc:
            return Reply(ok=False, reason=str(exc))
        except RouteError as exc:
            return Reply(ok=False, reason=f"route not changed ({exc.cause}): {exc.reason}")
        with self._lock:
            plan.via, plan.route, plan.revision = via, route, plan.revision + 1
        unkept = self._keep_task(plan, self.progress)
        self.publish_route()
        return Reply(
            ok=True,
            request_id=plan.plan_id,
            reason=f"re-planned through {len(via)} via points: {route.length_m:.2f} m{unkept}",
        )

    def _confirm(self, msg: TaskRequest) -> Reply:
        if self._busy():
            return Reply(ok=False, reason="the task is already running")
        plan = self.plan
        if plan is None or msg.plan_id != plan.plan_id:
            pending = f"; {self.awaiting}" if self.awaiting else ""
            return Reply(ok=False, reason=f"no plan {msg.plan_id!r} to confirm (plan first){pending}"[:1024])
        progress = self.progress
        if progress.state == "ended" and progress.final_state == "done":  # never the same task twice
            return Reply(
                ok=False, reason=f"task {plan.plan_id} is done already ({progress.final_reason}); plan a new one"
            )
        # The operator's word on a restored task, or on one that stopped (failed, cancelled): on
        # from its journaled progress, what is placed left alone, what failed tried again.
        resumed = bool(self.awaiting) or progress.state == "ended"
        if resumed:
            with self._lock:
                mapped = self.grid is not None
            why = "" if mapped else "no floor map yet (the restarted planner is calibrating the overhead camera)"
            why = why or self._held_object()
            if why:
                return Reply(ok=False, reason=why)
            progress.resumes += 1
            progress.failed, progress.failures, progress.final_state, progress.final_reason = [], [], "", ""
            said = (
                f"resuming task {plan.plan_id}: {len(progress.placed)} of {len(plan.object_ids)} objects placed, "
                f"leg {progress.leg + 1}; " + ("picking from here" if progress.at_stand else "driving from here")
            )
        else:
            progress, said = TaskProgress(), "driving to the stand point"
        progress.state = "running"
        unkept = self._keep_task(plan, progress)  # on disk before the robot moves: a restart finds it running
        self.progress, self.awaiting = progress, ""
        self._task_stop = threading.Event()
        self._task = threading.Thread(
            target=self._run_task, args=(plan, self._task_stop, progress, resumed), name="task", daemon=True
        )
        self._task.start()
        return Reply(ok=True, request_id=plan.plan_id, reason=f"{said}{unkept}")

    def _cancel(self, msg: TaskRequest) -> Reply:
        dropped = bool(self.awaiting) and self.plan is not None and not self._busy()
        if dropped:  # the operator drops a restored task
            self.awaiting = ""
            self.progress.state, self.progress.final_state = "ended", "cancelled"
            self.progress.final_reason = "the restored task was cancelled by the operator"
            self._keep_task(self.plan, self.progress)
            self._set_status(
                TaskStatus(
                    plan_id=self.plan.plan_id,
                    state="cancelled",
                    objects_total=len(self.plan.object_ids),
                    objects_placed=len(self.progress.placed),
                    reason=self.progress.final_reason,
                )
            )
        self._task_stop.set()
        route_id = self.route_drive.route_id
        if route_id:
            self.node.request(self.node.keys.base_route, BaseRoute(route_id=route_id, op="cancel"), timeout_s=2.0)
        self.robot.stop("task cancelled by the operator")
        return Reply(
            ok=True,
            reason="cancelled"
            if self._busy()
            else "the restored task is dropped"
            if dropped
            else "nothing was running",
        )

    # --- the task ----------------------------------------------------------------------

    def _run_task(self, plan: Plan, stop: threading.Event, progress: TaskProgress, resumed: bool = False) -> None:
        """The confirmed task, from ``progress`` (journaled at each step): a resumed one skips the
        legs and objects already done and plans its route again from where the base stands."""
        status = TaskStatus(
            plan_id=plan.plan_id,
            state="driving",
            objects_total=len(plan.object_ids),
            path_length_m=plan.route.length_m,
            objects_placed=len(progress.placed),
            grasp_retries=progress.grasp_retries,
            replans=progress.replans,
            pose_corrections=progress.pose_corrections,
        )
        self._set_status(status)
        try:
            legs = plan.legs or [Leg(tuple(range(len(plan.object_ids))), plan.stand, plan.route)]
            failures: list[str] = list(progress.failures)
            for n, leg in enumerate(legs):
                if n < progress.leg:
                    continue
                # Route ids never repeat one the base has ended (it would answer "already ended").
                self.route_drive.route_tag = (
                    plan.plan_id + (f"-leg{n}" if n else "") + (f"-r{progress.resumes}" if resumed else "")
                )
                there = resumed and n == progress.leg and progress.at_stand
                if (n > 0 or resumed) and not there:  # the stand point, from here, on the map as it is now
                    why = self.route_drive.plan_leg(plan, leg, n)
                    if why:
                        self._finish(status, "failed", "; ".join([*failures, why]))
                        return
                if n != progress.leg:
                    progress.leg, progress.at_stand = n, False
                    self._keep_task(plan, progress)
                why = "" if there else self.route_drive.to_stand_point(plan, stop, status)
                if why:
                    self.node.request(
                        self.node.keys.base_route,
                        BaseRoute(route_id=self.route_drive.route_id, op="cancel"),
                        timeout_s=2.0,
                    )
                    self._finish(status, "cancelled" if stop.is_set() else "failed", "; ".join([*failures, why]))
                    return
                progress.at_stand = True
                progress.replans, progress.pose_corrections = status.replans, status.pose_corrections
                self._keep_task(plan, progress)
                later = [i for other in legs[n + 1 :] for i in other.objects if not progress.finished(i)]
                todo = [i for i in leg.objects if not progress.finished(i)]
                failures += self._pick_all(plan, stop, status, todo, later, progress)
                if stop.is_set():
                    break
            # What the camera sees is reported beside the planner's count, not instead of it:
            # a bottle the wall hides from the camera is still in the box.
            notes = self._verify(plan, status) if not stop.is_set() and status.objects_placed else []
            if stop.is_set():
                self._finish(status, "cancelled", "; ".join(failures) or "cancelled by the operator")
            elif failures:
                self._finish(status, "failed", "; ".join(failures + notes))
            else:
                self._finish(
                    status,
                    "done",
                    f"placed {status.objects_placed} objects"
                    + ("" if len(legs) == 1 else f" from {len(legs)} stand points")
                    + f"; the camera sees {status.objects_verified} in the box"
                    + "".join(f"; {n}" for n in notes),
                )
        except Exception as exc:  # a bug must not leave the base driving or the status stuck
            self.node.log.exception("task failed")
            self._finish(status, "failed", f"internal error: {exc}")
            self.robot.stop("planning task crashed")

    def _pick_all(
        self,
        plan: Plan,
        stop: threading.Event,
        status: TaskStatus,
        indices: list[int],
        later: list[int],
        progress: TaskProgress,
    ) -> list[str]:
        """Pick and place the objects ``indices`` (into the selection) from where the base
        stands (``later``: those left for other stand points); why each one failed. Each
        object's start and outcome is journaled (``progress``)."""
        if not wait_for(
            lambda: self.robot.odom is not None and abs(self.robot.odom.vx_m_s) + abs(self.robot.odom.vy_m_s) < 0.01,
            5.0,
        ):
            self.node.log.warning("the base is not at rest; picking anyway")
        status.state = "picking"
        self._set_status(status)
        failures = []
        box_world = plan.box_world  # the box does not move; its track may (the blue wrist marker passes over it)
        for at, index in enumerate(indices):
            track_id = plan.object_ids[index]
            if stop.is_set():
                break
            base_from_world = invert(planar_pose(*self.pose()))
            top = self.current_top(plan, index)
            others = [
                transform_points(base_from_world, self.current_top(plan, k)[None])[0]
                for k in [*indices[at + 1 :], *later]
            ]

            def seen(k: int = index) -> np.ndarray | None:
                return transform_points(invert(planar_pose(*self.pose())), self.current_top(plan, k)[None])[0]

            progress.picking = index
            self._keep_task(plan, progress)

            for attempt in range(1 + self.config.arm_pauses):
                outcome = self.arm.pick_and_place(
                    transform_points(base_from_world, top[None])[0],
                    transform_points(base_from_world, box_world[None])[0],
                    index,
                    others,
                    seen_top_in_base=seen,
                    lifted=lambda k=index: self.lifted(plan, k),
                    stop=stop,
                )
                # A starved host: the robot did not answer before anything was grasped. Pause
                # and try the object again rather than fail it (nothing is held, so nothing drops).
                if outcome.ok or not starved_before_grasp(outcome.reason) or attempt == self.config.arm_pauses:
                    break
                self.node.log.warning(
                    "object %d: %s; pausing %.0f s, then again (%d of %d)",
                    track_id,
                    outcome.reason,
                    self.config.arm_pause_s,
                    attempt + 1,
                    self.config.arm_pauses,
                )
                if stop.wait(self.config.arm_pause_s):
                    break
                base_from_world = invert(planar_pose(*self.pose()))
            self.node.log.info(
                "object %d: top %s, box %s (base frame): %s; %s",
                track_id,
                np.round(transform_points(base_from_world, top[None])[0], 3).tolist(),
                np.round(transform_points(base_from_world, box_world[None])[0], 3).tolist(),
                "placed" if outcome.ok else outcome.reason,
                " > ".join(f"{b}" for _, b, _ in outcome.history),
            )
            status.grasp_retries += outcome.grasp_retries
            if outcome.ok:
                status.objects_placed += 1
                progress.placed.append(index)
            elif not stop.is_set():  # cancelled mid-pick is not a failure of the object
                failures.append(f"object {track_id}: {outcome.reason}")
                progress.failed.append(index)
                progress.failures.append(failures[-1])
                self.node.log.warning("object %d not placed: %s", track_id, outcome.reason)
            else:
                failures.append(f"object {track_id}: {outcome.reason}")
            progress.picking, progress.grasp_retries = -1, status.grasp_retries
            self._keep_task(plan, progress)
            self._set_status(status)
        return failures

    def _verify(self, plan: Plan, status: TaskStatus) -> list[str]:
        """Once the arm is clear of the box: which objects the overhead camera sees in it
        (status.objects_verified); why each placed one is not confirmed."""
        base_from_world = invert(planar_pose(*self.pose()))
        why = self.arm.clear_view(transform_points(base_from_world, plan.box_world[None])[0], [])
        if why:
            self.node.log.warning("the arm could not clear the camera's view of the box: %s", why)
        arm = self.robot.arm_state
        since_s = arm.sim_time_s if arm is not None else -math.inf
        # where a standing bottle's centre can be: inside the walls by its radius (hard seed 0:
        # one leaning over a wall, 3.7 cm outside, read as inside with the walls alone)
        inner = self.config.arm.box_half_m - self.config.arm.box_wall_m - self.config.arm.object_radius_m
        seen = [False] * len(plan.labels)
        for _ in range(
            self.config.verify_frames
        ):  # a frame taken after the arm moved clear; one more if any is missing
            if not wait_for(
                lambda: self.objects is not None and self.objects.frame_sim_time_s > since_s,
                self.config.verify_timeout_s,
                period_s=0.05,
            ):
                break
            now = self.objects
            seen = [a or b for a, b in zip(seen, seen_in_box(now, plan.labels, plan.box_world, plan.box_yaw, inner))]
            since_s = now.frame_sim_time_s
            if all(seen):
                break
        status.objects_verified = sum(seen)
        self._set_status(status)
        self.node.log.info(
            "the overhead camera sees %d of %d objects in the box: %s",
            status.objects_verified,
            len(seen),
            dict(zip(plan.labels, seen)),
        )
        if status.objects_verified >= status.objects_placed:
            return []
        return [
            f"object {i} ({label}): placed, but the camera does not see it in the box"
            for i, label, ok in zip(plan.object_ids, plan.labels, seen)
            if not ok
        ]

    def lifted(self, plan: Plan, index: int) -> bool | None:
        """After the ascent: did the object rise with the gripper, as the overhead camera sees
        it? True if its track is seen well above where it stood, False only if two frames
        taken after the ascent both see it (new hits) still standing there: the fingers
        stopped on something, so one frame's doubt must not make the arm drop what it holds.
        None if it cannot tell (hidden under the gripper, or no new frame)."""
        track_id, planned = plan.object_ids[index], plan.tops_world[index]
        arm = self.robot.arm_state
        since_s = arm.sim_time_s if arm is not None else -math.inf  # the ascent has ended by then
        verdict: bool | None = None
        for _ in range(2):
            before = self.objects
            hits = before.hits[before.ids.index(track_id)] if before is not None and track_id in before.ids else 0
            if not wait_for(
                lambda: self.objects is not None and self.objects.frame_sim_time_s > since_s,
                self.config.lift_check_timeout_s,
                period_s=0.05,
            ):
                return None
            now = self.objects
            verdict = rose_with_gripper(
                now,
                track_id,
                planned,
                hits_before=hits,
                rise_m=self.config.lift_rise_m,
                gate_m=self.config.track_gate_m,
            )
            if verdict is not False:
                return verdict
            since_s = now.frame_sim_time_s
        return verdict

    def current_top(self, plan: Plan, index: int) -> np.ndarray:
        """Object ``index``'s top: where its live track is if that is still where the object
        stood when planned (nudged a little at most, and on the floor), else where it stood."""
        planned = plan.tops_world[index]
        live = self.object_world(plan.object_ids[index])
        near = live is not None and np.linalg.norm(live[:2] - planned[:2]) < self.config.track_gate_m and live[2] < 0.1
        # Its height as measured when planned: with the robot beside it, the arm hides part
        # of its top face and the live reading may be centimetres low (the descent would
        # then be aimed into the floor); a bottle standing on the floor keeps its height.
        return np.array([live[0], live[1], planned[2]]) if near else planned

    def _finish(self, status: TaskStatus, state: str, reason: str) -> None:
        status.state, status.reason = state, reason
        plan, progress = self.plan, self.progress
        if plan is not None and plan.plan_id == status.plan_id and progress.state == "running":
            progress.state, progress.final_state, progress.final_reason = "ended", state, reason[:1024]
            self._keep_task(plan, progress)
        self._set_status(status)
        self.node.log.info("task %s: %s (%s)", status.plan_id, state, reason)

    # --- publishing --------------------------------------------------------------------

    def _set_status(self, status: TaskStatus) -> None:
        self.status = TaskStatus(
            **{
                k: getattr(status, k)
                for k in (
                    "plan_id",
                    "state",
                    "objects_total",
                    "objects_placed",
                    "grasp_retries",
                    "replans",
                    "path_length_m",
                    "reason",
                    "pose_corrections",
                    "objects_verified",
                )
            }
        )
        self.status_out.put(self.status)

    def publish_route(self) -> None:
        with self._lock:
            plan, grid = self.plan, self.grid
        if plan is None:
            return
        r = plan.route
        clearance = min_clearance_m(grid, r.waypoints_xy) if grid is not None else 0.0
        self.route_out.put(
            PlannedRoute(
                plan_id=plan.plan_id,
                algorithm=plan.algorithm,
                waypoints_xy_m=r.waypoints_xy,
                headings_rad=r.headings_rad,
                via_xy_m=np.array(plan.via, float).reshape(-1, 2),
                stand_xy_m=plan.stand.xy_m,
                stand_yaw_rad=plan.stand.heading_rad,
                length_m=r.length_m,
                min_clearance_m=clearance,
                revision=plan.revision,
            )
        )
        self.node.rerun.base_route(r.waypoints_xy)
        self.node.rerun.stand_point(float(plan.stand.xy_m[0]), float(plan.stand.xy_m[1]), float(plan.stand.heading_rad))

    def publish_worker(self, stop: threading.Event) -> None:
        tick = 0
        while not stop.wait(0.5):
            tick += 1
            self.status_out.put(self.status)
            self._report_health()
            if tick % 2 == 0:
                self.publish_route()

    def run(self, stop: threading.Event) -> None:
        join = start_workers(stop, self.map_worker, self.publish_worker)
        join()
        self._task_stop.set()
        self.close()

    def close(self) -> None:
        """Take no more requests; one still queued on a lane is dropped (its asker times out)."""
        for lane in (self._planning, self._quick):
            lane.shutdown(wait=False, cancel_futures=True)


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, PlanningService, config_type=PlanningConfig, default_name="planning", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
