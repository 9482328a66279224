"""Teaching service: the operator programs the remote arm from the local site.

Listens:   teach/edit (PathEdit, query), teach/command (TeachCommand, query), each handled
           off Zenoh's thread: edits and quick commands on one lane, planning (simulate,
           execute) on another, one plan at a time within ``plan_budget_s``, so a Save or
           an edit never waits behind a plan, and neither do the frames;
           camera/<cam>/{color,depth,info} (newest frames, decoded at ``pump_rate_hz``),
           registration/camera/<cam> (the camera poses), arm/state, imu/attitude, imu/buttons.
Does:      a click (camera, u, v) → a point in the base frame (depth window, fused over the
           last frames, through the registered camera pose), checked for reach; edits the
           taught path without ever half-applying, and checks every point that enters
           it, by click or from a file, the same way (``_accept``); attitude teaching with
           the handheld device (handheld.py); plans the program
           (IK, timing, limits, collisions) and sends it with an idempotent id.
Publishes: teach/path (TaughtPath) on every change and each second; teach/preview/<cam>
           (ColorFrame): the AR preview: virtual robot, taught points, planned path.
Keeps:     the path and the IMU calibration in its journal (``state_dir``/<name>/), written
           before an edit is acknowledged and restored at start (``durable``); a journal
           that cannot be written is said in the edit's reply and the health, and the
           service goes on from memory.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.image_codec import encode_color_jpeg
from common.journal import service_journal
from common.messages import (
    ColorFrame,
    ImuAttitude,
    ImuButtons,
    PathEdit,
    RegistrationResult,
    Reply,
    TeachCommand,
)
from common.messages import TaughtPath as TaughtPathMsg
from common.messages import encode
from common.node import Node, new_request_id
from common.paths import user_data_dir
from common.robot_model import ArmKinematics
from common.service_main import run_service, start_workers
from local_site.rgbd_stream import RgbdFrame, RgbdStream
from local_site.robot_client import RobotClient
from local_site.teaching import durable, program_io
from local_site.teaching.ar_preview import RobotOverlay, draw_path
from local_site.teaching.handheld import HandheldTeaching
from local_site.teaching.collision import CollisionChecker, workcell_obstacles
from local_site.teaching.ik import ArmIk
from local_site.teaching.pixel_to_base import ClickError, fuse_points, point_from_click, reach_violation
from local_site.teaching.reach import nearest_reachable
from local_site.teaching.taught_path import MAX_POINTS, PathEditError, TaughtPath, TaughtPoint
from local_site.teaching.tool import WELD_REFERENCE_WXYZ, ee_pose_for_tip, tip_from_ee
from local_site.teaching.trajectory import PlanError, PlannedProgram, TrajectoryPlanner


@dataclass(frozen=True)
class WorkcellBox:
    """A static box the arm must not hit, as the operator's site knows the workcell."""

    name: str
    center_m: tuple[float, ...]
    half_size_m: tuple[float, ...]


@dataclass(frozen=True)
class TeachingConfig:
    cameras: tuple[str, ...] = ("main",)
    preview_camera: str = "main"
    frames_per_click: int = 8  # depth frames fused per click (the newest ones)
    pump_rate_hz: float = 10.0
    preview_rate_hz: float = 10.0
    teach_speed_m_s: float = 0.03  # virtual robot speed along the path during attitude teaching
    speed_step: float = 1.25  # faster/slower buttons multiply/divide the speed
    workcell: tuple[WorkcellBox, ...] = ()
    files_dir: str = ""  # save/load names are relative to this; "" = the user's farside data dir, teaching/
    plan_budget_s: float = 5.0  # a path that cannot be planned in this long is refused with the reason
    state_dir: str = ""  # the site's state directory (--state-dir); "" = nothing journaled

    def __post_init__(self) -> None:
        if self.frames_per_click < 1 or self.pump_rate_hz <= 0 or self.preview_rate_hz <= 0:
            raise ValueError("frames_per_click >= 1 and positive rates are required")
        if self.plan_budget_s <= 0:
            raise ValueError("plan_budget_s must be positive")
        if self.preview_camera not in self.cameras:
            raise ValueError(f"preview_camera {self.preview_camera!r} is not one of {self.cameras}")


PLAN_COMMANDS = ("simulate", "execute")  # the long ones: run on the planning lane, one at a time
FILE_SUFFIXES = {"save": ".json", "load": ".json", "export_xml": ".xml", "import_xml": ".xml"}


@dataclass
class CameraView:
    """What the service knows of one camera: its newest frames and its registered pose."""

    stream: RgbdStream
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=8))
    base_from_camera: np.ndarray | None = None


MAX_FILE_NAME_BYTES = 255  # NAME_MAX of Linux file systems: a longer name is refused, not an OSError


class TeachingService(HandheldTeaching):
    def __init__(self, node: Node, config: TeachingConfig) -> None:
        self.node, self.config = node, config
        keys = node.keys
        self._lock = threading.RLock()
        self.path = TaughtPath()
        self.speed_scale = 1.0
        self.planned: PlannedProgram | None = None
        self.planned_tips = np.zeros((0, 3))
        self.executing = ""  # id of the last program sent, whose progress the status shows
        self.status = "ready"
        self.yaw_offset: np.ndarray | None = None  # Q of eq. 8, after calibration
        self.imu: ImuAttitude | None = None
        self._virtual_q: np.ndarray | None = None  # shown in the preview instead of the real arm
        self._teaching = threading.Event()
        self._paused = threading.Event()
        self.views = {
            cam: CameraView(RgbdStream(node, cam), collections.deque(maxlen=config.frames_per_click))
            for cam in config.cameras
        }
        self.kinematics = ArmKinematics()
        self.ik = ArmIk(self.kinematics)
        obstacles = workcell_obstacles([(b.name, b.center_m, b.half_size_m) for b in config.workcell])
        # The planner runs on its own lane, beside edits and the preview: Pinocchio data is not
        # shared across threads, so it has kinematics and IK of its own.
        plan_kinematics = ArmKinematics()
        self.planner = TrajectoryPlanner(
            kinematics=plan_kinematics,
            ik=ArmIk(plan_kinematics),
            collisions=CollisionChecker(plan_kinematics, obstacles, finger_opening_m=0.0),
        )
        self.overlay = RobotOverlay()
        self.robot = RobotClient(node)
        self.files_dir = Path(config.files_dir or user_data_dir() / "teaching").resolve()
        self.files_dir.mkdir(parents=True, exist_ok=True)
        self._quick = ThreadPoolExecutor(max_workers=2, thread_name_prefix="teach-quick")
        self._planning = ThreadPoolExecutor(max_workers=2, thread_name_prefix="teach-plan")
        self._plan_slot = threading.Lock()  # held by the one plan running
        self._plan_running = ("", 0.0)  # (command, monotonic start) of that plan, for the refusal
        self.journal = service_journal(config.state_dir, node.name, logger=node.log)
        self._restore()
        for cam in config.cameras:
            node.subscribe(keys.registration(cam), RegistrationResult, self.on_registration)
        node.subscribe(keys.imu_attitude, ImuAttitude, self.on_imu)
        node.subscribe(keys.imu_buttons, ImuButtons, self.on_buttons)
        node.serve(keys.teach_edit, PathEdit, self.on_edit, lane=lambda _msg: self._quick)
        node.serve(keys.teach_command, TeachCommand, self.on_command, lane=self._lane)
        self.path_out = node.publisher(keys.teach_path)
        self.preview_out = node.publisher(keys.teach_preview(config.preview_camera))

    # --- inputs ------------------------------------------------------------------------

    def on_registration(self, msg: RegistrationResult) -> None:
        if msg.ok and msg.camera in self.views:
            self.views[msg.camera].base_from_camera = msg.base_from_camera.copy()

    # --- editing the path ----------------------------------------------------------------

    def on_edit(self, msg: PathEdit) -> Reply:
        try:
            with self._lock:
                if self._teaching.is_set():
                    raise PathEditError("attitude teaching is running; wait for it to finish")
                new, what = self._apply(msg)
                self._accept(new)
                unkept = self._keep_path()
        except (PathEditError, ClickError) as exc:
            return Reply(ok=False, reason=str(exc))
        self.publish_path()
        return Reply(ok=True, reason=what + unkept)

    def _apply(self, msg: PathEdit) -> tuple[TaughtPath, str]:
        if msg.op in ("add", "insert", "move"):
            if msg.op != "add":  # a bad index is refused before any image work
                self.path.check_index(msg.index, allow_end=msg.op == "insert")
            point = self.point_at_click(msg.camera, msg.u, msg.v)
            where = {"add": len(self.path), "insert": msg.index, "move": msg.index}[msg.op]
            new = self.path.add(point) if msg.op == "add" else getattr(self.path, msg.op)(msg.index, point)
            x, y, z = 1000 * point.position_m
            return new, f"{msg.op} point {where} at ({x:.1f}, {y:.1f}, {z:.1f}) mm in the base frame"
        if msg.op == "delete":
            return self.path.delete(msg.index), f"deleted point {msg.index}"
        if msg.op == "reorder":
            return self.path.reorder(list(msg.order)), f"reordered to {list(msg.order)}"
        return self.path.clear(), "cleared the path"

    def point_at_click(self, camera: str, u: float, v: float) -> TaughtPoint:
        """The surface point under a click, fused over the camera's newest depth frames."""
        view = self.views.get(camera)
        if view is None:
            raise PathEditError(f"unknown camera {camera!r}; known: {sorted(self.views)}")
        if view.base_from_camera is None:
            raise PathEditError(f"camera {camera!r} is not registered yet; run the registration first")
        frames = list(view.recent)
        if not frames:
            raise PathEditError(f"no frames from camera {camera!r} yet")
        estimates = [
            point_from_click(f.depth_m, f.intrinsics, view.base_from_camera, u, v, camera=camera) for f in frames
        ]
        point = fuse_points(estimates).point_in_base_m
        reason = reach_violation(point)
        attitude = (
            None if reason else nearest_reachable(self.ik, point, WELD_REFERENCE_WXYZ, q_seed_rad=self._current_q())
        )
        if attitude is None:
            reason = reason or "no tool attitude reaches it"
            raise PathEditError(
                f"point at ({', '.join(f'{1000 * c:.0f}' for c in point)}) mm is out of reach: {reason}"
            )
        return TaughtPoint(
            position_m=point,
            quat_wxyz=attitude.quat_wxyz,
            attitude_residual_deg=attitude.residual_deg,
            camera=camera,
            pixel=(float(u), float(v)),
        )

    def _accept(self, new: TaughtPath) -> None:
        """Make ``new`` the path, if it passes the checks every way in shares (click, edit,
        load, import): the point limit, reach and workspace, and a published path that fits
        its message, so the console always shows the path that would run. Call under the lock."""
        if len(new) > MAX_POINTS:
            raise PathEditError(f"a path holds at most {MAX_POINTS} points, this one has {len(new)}")
        for i, point in enumerate(new.points):
            reason = reach_violation(point.position_m)
            if reason:
                x, y, z = 1000 * np.asarray(point.position_m, float)
                raise PathEditError(f"point {i} at ({x:.0f}, {y:.0f}, {z:.0f}) mm is out of reach: {reason}")
        size = len(encode(self._path_message(new)))
        if size > TaughtPathMsg.MAX_BYTES:
            raise PathEditError(f"the path would publish as {size} bytes, over its limit of {TaughtPathMsg.MAX_BYTES}")
        self.path, self.planned = new, None

    # --- durable state -------------------------------------------------------------------

    def _keep_path(self) -> str:
        """Journal the path as it stands (call under the lock, before acknowledging the
        change): "" once it is on disk, else what the operator's reply should add."""
        if (
            self.journal.write(
                durable.PATH_RECORD, durable.path_record(self.path, self.speed_scale), version=durable.PATH_VERSION
            )
            or not self.journal.enabled
        ):
            return ""
        return f"; NOT kept on disk, a restart would lose it: {self.journal.fault(durable.PATH_RECORD)}"

    def _restore(self) -> None:
        """The path and calibration the journal holds, through the checks every path gets."""

        def checked(body: object) -> tuple[TaughtPath, float]:
            path, speed_scale = durable.path_from_record(body)
            self._accept(path)  # PathEditError is a ValueError: the journal keeps such a record aside
            return path, speed_scale

        with self._lock:
            restored = self.journal.restore(durable.PATH_RECORD, version=durable.PATH_VERSION, parse=checked)
            if restored is not None:
                self.speed_scale = restored.body[1]
                self.node.log.info(
                    "restored the taught path: %d points, revision %d, journaled %.0f s ago",
                    len(self.path),
                    self.path.revision,
                    restored.age_s(),
                )
        calibration = self.journal.restore(
            durable.IMU_RECORD, version=durable.IMU_VERSION, parse=durable.imu_from_record
        )
        if calibration is not None:
            self.yaw_offset = calibration.body
            self.node.log.info("restored the IMU calibration, journaled %.0f s ago", calibration.age_s())

    # --- commands ------------------------------------------------------------------------

    def _lane(self, msg: TeachCommand) -> Executor:
        return self._planning if msg.command in PLAN_COMMANDS else self._quick

    def on_command(self, msg: TeachCommand) -> Reply:
        handler = getattr(self, f"cmd_{msg.command}")
        try:
            if msg.command not in PLAN_COMMANDS:
                return handler(msg)
            if not self._plan_slot.acquire(blocking=False):  # one plan at a time: a second is refused, not queued
                command, started = self._plan_running
                return Reply(
                    ok=False,
                    reason=f"a {command} is still planning (started {time.monotonic() - started:.1f} s"
                    " ago); wait for its answer, then try again",
                )
            try:
                self._plan_running = (msg.command, time.monotonic())
                return handler(msg)
            finally:
                self._plan_slot.release()
        except (PlanError, PathEditError, program_io.ProgramFileError, ValueError) as exc:
            return Reply(ok=False, reason=str(exc))

    def cmd_simulate(self, msg: TeachCommand) -> Reply:
        planned, _ = self._plan(msg.revision)
        return Reply(ok=True, reason=f"program ok: {len(planned.times_s)} waypoints, {planned.duration_s:.1f} s")

    def cmd_execute(self, msg: TeachCommand) -> Reply:
        planned, revision = self._plan(msg.revision)
        # One id per execute: the request and any retry of it carry it, so the driver runs
        # it at most once; a later execute is a new intent and gets a new id.
        program_id = f"teach-{revision}-{new_request_id()}"
        gripper = self.robot.gripper("close")  # the closed fingers are the tool: checked closed, run closed
        if not gripper.ok:
            return Reply(ok=False, reason=f"could not close the gripper: {gripper.reason}")
        pid, reply = self.robot.run_program(planned.times_s[1:], planned.q_rad[1:], program_id=program_id)
        if reply.ok:
            self.executing = pid
        return Reply(ok=reply.ok, reason=reply.reason, request_id=pid)

    def cmd_save(self, msg: TeachCommand) -> Reply:
        file = self._file_to_write(msg)
        program_io.save_json(file, self._saved())
        return Reply(ok=True, reason=f"saved {len(self.path)} points to {file}")

    def cmd_export_xml(self, msg: TeachCommand) -> Reply:
        file = self._file_to_write(msg)
        program_io.export_xml(file, self._saved())
        return Reply(ok=True, reason=f"exported {len(self.path)} points to {file}")

    def cmd_load(self, msg: TeachCommand) -> Reply:
        return self._replace_path(program_io.load_json(self._file(msg)), self._file(msg))

    def cmd_import_xml(self, msg: TeachCommand) -> Reply:
        return self._replace_path(program_io.import_xml(self._file(msg)), self._file(msg))

    def _file(self, msg: TeachCommand) -> Path:
        """``msg.path`` inside the teaching files directory, with the command's suffix:
        whoever reaches this service may not read or write anything else."""
        if not msg.path:
            raise PathEditError("give a file path")
        path = (self.files_dir / msg.path).resolve()
        if not path.is_relative_to(self.files_dir):
            raise PathEditError(f"{msg.path!r} is outside the teaching files directory {self.files_dir}")
        suffix = FILE_SUFFIXES[msg.command]
        if path.suffix != suffix:
            raise PathEditError(f"{msg.command} takes a {suffix} file name, got {msg.path!r}")
        if any(len(part.encode()) > MAX_FILE_NAME_BYTES for part in path.relative_to(self.files_dir).parts):
            raise PathEditError(f"a file name is at most {MAX_FILE_NAME_BYTES} bytes, got {msg.path[:40]!r}...")
        return path

    def _file_to_write(self, msg: TeachCommand) -> Path:
        """Like ``_file``; an existing file is replaced only if it is a path file (or ``overwrite``)."""
        path = self._file(msg)
        if path.exists() and not msg.overwrite and not program_io.is_path_file(path):
            raise PathEditError(f"{path} exists and is not a path file; send overwrite to replace it")
        return path

    def _saved(self) -> program_io.SavedPath:
        if not len(self.path):
            raise PathEditError("the path is empty")
        return program_io.SavedPath(self.path.positions_m, self.path.quats_wxyz, self.speed_scale)

    def _replace_path(self, saved: program_io.SavedPath, file: Path) -> Reply:
        with self._lock:
            if self._teaching.is_set():
                raise PathEditError("attitude teaching is running")
            points = [TaughtPoint(position_m=p, quat_wxyz=q) for p, q in zip(saved.positions_m, saved.quats_wxyz)]
            self._accept(TaughtPath(tuple(points), self.path.revision + 1))
            self.speed_scale = saved.speed_scale
            unkept = self._keep_path()
        self.publish_path()
        return Reply(ok=True, reason=f"loaded {len(points)} points from {file}{unkept}")

    # --- attitude teaching and planning --------------------------------------------------

    def _plan(self, seen_revision: int = -1) -> tuple[PlannedProgram, int]:
        """Plan the path as it stands, if it is the revision the operator saw (-1: any);
        returns the program and the revision it was planned from."""
        with self._lock:
            if len(self.path) == 0:
                raise PathEditError("the path is empty")
            revision, tips, quats = self.path.revision, self.path.positions_m, self.path.quats_wxyz
        if seen_revision >= 0 and seen_revision != revision:
            raise PathEditError(
                f"the path changed since it was shown (revision {seen_revision}, now {revision});"
                " look at it again, then send the command again"
            )
        self.status = f"planning {len(tips)} points (budget {self.config.plan_budget_s:g} s)"
        self.publish_path()
        ee = [ee_pose_for_tip(p, q) for p, q in zip(tips, quats)]
        try:
            planned = self.planner.plan(
                np.array([e[0] for e in ee]),
                np.array([e[1] for e in ee]),
                start_q_rad=self._current_q(),
                speed_scale=self.speed_scale,
                budget_s=self.config.plan_budget_s,
            )
            if not planned.ok:
                more = f" (and {len(planned.problems) - 3} more)" if len(planned.problems) > 3 else ""
                raise PlanError("the program was not sent: " + "; ".join(planned.problems[:3]) + more)
        except PlanError as exc:
            self.status = f"not planned: {exc}"[:1000]
            self.publish_path()
            raise
        with self._lock:
            if self.path.revision == revision:  # an edit during the plan leaves the new path unplanned
                self.planned = planned
                self.planned_tips = np.array(
                    [tip_from_ee(self.planner.kinematics.frame_in_base(q)) for q in planned.q_rad]
                )
        self.status = f"planned: {len(planned.times_s)} waypoints, {planned.duration_s:.1f} s"
        self.publish_path()
        return planned, revision

    def _current_q(self) -> np.ndarray:
        state = self.robot.arm_state
        if state is None:
            raise PathEditError("no arm state from the robot yet")
        return state.position_rad.copy()

    # --- outputs -------------------------------------------------------------------------

    def publish_path(self) -> None:
        progress = self.robot.program_status.get(self.executing) if self.executing else None
        if progress is not None:
            self.status = f"program {progress.program_id}: {progress.state} {100 * progress.progress:.0f} %" + (
                f" ({progress.reason})" if progress.reason else ""
            )
            if progress.state != "running":
                self.executing = ""
        with self._lock:
            path = self.path
        self.path_out.put(self._path_message(path))
        self.node.rerun.taught_path(path.positions_m, self.planned_tips if self.planned is not None else None)

    def _path_message(self, path: TaughtPath) -> TaughtPathMsg:
        return TaughtPathMsg(
            revision=path.revision,
            positions_m=path.positions_m,
            quats_wxyz=path.quats_wxyz,
            attitude_residual_deg=path.residuals_deg,
            speed_scale=self.speed_scale,
            status=self.status[:1000],
        )

    def pump(self, stop: threading.Event) -> None:
        """Decode the newest frames of every camera (at most ``pump_rate_hz``); draw the preview."""
        period = 1.0 / self.config.pump_rate_hz
        next_preview = 0.0
        while not stop.is_set():
            t0 = time.monotonic()
            for cam, view in self.views.items():
                frame = view.stream.next(timeout_s=0.0 if len(self.views) > 1 else period)
                if frame is not None:
                    view.recent.append(frame)
                    if view.base_from_camera is not None:  # the cloud in the base frame (thinned to ~1 Hz)
                        self.node.rerun.point_cloud(
                            cam,
                            frame.depth_m,
                            frame.intrinsics,
                            view.base_from_camera,
                            sim_time_s=frame.sim_time_s,
                            capture_ns=frame.capture_ns,
                        )
                    if cam == self.config.preview_camera and t0 >= next_preview:
                        next_preview = t0 + 1.0 / self.config.preview_rate_hz
                        self.publish_preview(frame, view)
            stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def publish_preview(self, frame: RgbdFrame, view: CameraView) -> None:
        if view.base_from_camera is None or self.robot.arm_state is None:
            return  # nothing to overlay without a registered camera pose
        q = self._virtual_q if self._virtual_q is not None else self.robot.arm_state.position_rad
        image = self.overlay.draw(frame.rgb, q, frame.intrinsics, view.base_from_camera)
        draw_path(
            image,
            frame.intrinsics,
            view.base_from_camera,
            taught_in_base=self.path.positions_m,
            planned_in_base=self.planned_tips if self.planned is not None else None,
        )
        jpeg = encode_color_jpeg(image)
        self.preview_out.put(
            ColorFrame(
                camera=frame.camera,
                frame_index=frame.frame_index,
                sim_time_s=frame.sim_time_s,
                capture_ns=frame.capture_ns,
                jpeg=jpeg,
            )
        )
        self.node.rerun.preview(frame.camera, jpeg, sim_time_s=frame.sim_time_s, capture_ns=frame.capture_ns)

    def run(self, stop: threading.Event) -> None:
        join = start_workers(stop, self.pump)
        while not stop.wait(1.0):
            self.publish_path()
            self.node.stats.update(
                {
                    "points": float(len(self.path)),
                    "speed_scale": self.speed_scale,
                    "revision": float(self.path.revision),
                    "imu_calibrated": float(self.yaw_offset is not None),
                }
            )
            if self.yaw_offset is not None:
                self.node.stats["imu_yaw_offset_deg"] = self._yaw_deg()
            self.journal.report(self.node.stats, self.node.notes)
        self.close()
        join()

    def close(self, *, wait: bool = False) -> None:
        """Take no more requests: a new one is answered "stopping" by the Node; one still
        queued on a lane is dropped, and its asker hears nothing (a request times out)."""
        for lane in (self._quick, self._planning):
            lane.shutdown(wait=wait, cancel_futures=True)


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, TeachingService, config_type=TeachingConfig, default_name="teaching", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
