"""Online AR registration service (paper §3.1): where each camera is in the robot base frame.

Listens:   registration/run (RegistrationRequest, query), arm/state, arm/program/status,
           base/odom, camera/<cam>/{color,depth,info} for each configured camera.
Does:      on a request, moves the arm (one program per stop) through the corners of
           horizontal squares at ``heights_m``; at each stop waits until the arm is still,
           then takes ``frames_per_stop`` frames rendered after that moment, finds the marker
           in each, and pairs its camera-frame centre with the base-frame marker position from
           forward kinematics of the arm state measured at that frame's sim time. Fits
           base_from_camera by least squares with outlier rejection, returns the arm to
           where it started, and publishes one result per camera.
Publishes: registration/camera/<cam> (RegistrationResult), when a run ends and again every
           ``republish_period_s`` so late joiners get the last one.

Reply protocol: a run takes ~15-20 s, so the query is answered at once: ok=True "started"
with the run id in ``request_id``, or ok=False with why (busy, unknown camera, no arm
state, arm in a program, no clear path from the arm's pose to the stops). The outcome
arrives later on registration/camera/<cam>: a result belongs to the run if its
``stamp_ns`` is later than the request was sent (republished results keep their original
stamp) and its ``reason`` starts with "run <id>:". ok=False results say why (marker not
seen, poor fit, arm stopped, base moved, ...); their base_from_camera is the identity.

Durable state: every ok result is journaled per camera (``state_dir``/<name>/camera_<cam>)
and restored at start, published at once as ok=False "restored ... journaled N s ago, not
yet re-checked", so nothing uses it yet. Whenever the arm is still (and no run is going)
the service looks, without moving the arm, for the marker at the arm's pose: where the
restored pose puts it against where forward kinematics does. Within ``inlier_threshold_mm``
the restored result is republished ok=True, marked with its age; further off, ok=False
with the distance (the camera or the base moved: run the registration again). A new run of
a camera replaces its restored result either way.

Never reads sim/truth.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from common.errors import WireError
from common.journal import Restored, service_journal
from common.messages import ArmState, RegistrationRequest, RegistrationResult, Reply, decode, encode
from common.node import Node, new_request_id
from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S, ArmKinematics
from common.service_main import run_service, start_workers
from common.transforms import planar_pose
from local_site.registration.capture import ArmHistory, StopCapture, StopFailed, capture_stop
from local_site.registration.marker import MarkerConfig
from local_site.registration.solve import PoorFitError, RigidFit, SolveError, fit_rigid
from local_site.registration.stops import TableClearance, path_violation, plan_stops, square_corners
from local_site.rgbd_stream import RgbdStream
from local_site.robot_client import RobotClient

JOINT_LIMIT_TOLERANCE_RAD = 0.05  # a measured position past a joint limit by more than this is not trusted


@dataclass(frozen=True)
class RegistrationConfig:
    cameras: tuple[str, ...] = ("main",)
    square_centre_m: tuple[float, float] = (0.33, 0.0)  # base frame x, y
    square_side_m: float = 0.12
    heights_m: tuple[float, ...] = (0.35, 0.50)  # one square per height, marker centre z
    wrist_pitch_rad: float = 0.75  # gripper tilted forward-up, away from the table
    speed_fraction: float = 0.7  # of the joint velocity limits
    min_move_s: float = 0.5
    settle_tolerance_rad: float = 0.002
    settle_velocity_rad_s: float = 0.002
    settle_hold_s: float = 0.1  # sim time the arm must stay still before frames count
    frames_per_stop: int = 6
    min_frames_per_stop: int = 3
    inlier_threshold_mm: float = 5.0
    min_inliers: int = 4
    max_rms_mm: float = 3.0
    max_base_motion_mm: float = 2.0  # the base must not move while we register
    move_timeout_s: float = 15.0  # beyond the program's own duration
    settle_timeout_s: float = 5.0
    frame_timeout_s: float = 3.0
    republish_period_s: float = 2.0
    recheck_period_s: float = 1.0  # how often a restored result not yet re-checked is looked at again
    state_dir: str = ""  # the site's state directory (--state-dir); "" = nothing journaled
    marker: MarkerConfig = field(default_factory=MarkerConfig)
    clearance: TableClearance = field(default_factory=TableClearance)

    def __post_init__(self) -> None:
        if not self.cameras or len(self.heights_m) < 2:
            raise ValueError("need at least one camera and two heights (squares)")
        if not 0 < self.speed_fraction <= 1 or self.square_side_m <= 0:
            raise ValueError("speed_fraction must be in (0, 1] and square_side_m positive")
        if not 1 <= self.min_frames_per_stop <= self.frames_per_stop or self.min_inliers < 4:
            raise ValueError("need 1 <= min_frames_per_stop <= frames_per_stop and min_inliers >= 4")


class RunFailed(RuntimeError):
    """The run stopped before the fit; the message says why and goes to every result."""


class RegistrationService:
    def __init__(self, node: Node, config: RegistrationConfig) -> None:
        self.node, self.config = node, config
        self.kin = ArmKinematics()
        targets = square_corners(
            centre_xy_m=config.square_centre_m, side_m=config.square_side_m, heights_m=config.heights_m
        )
        # Planned once, up front: a layout the arm cannot reach fails the service's start.
        self.stops_rad = plan_stops(
            self.kin, targets, wrist_pitch_rad=config.wrist_pitch_rad, clearance=config.clearance
        )
        self.robot = RobotClient(node)
        self.arm_history = ArmHistory()
        node.subscribe(node.keys.arm_state, ArmState, self.arm_history.append)
        self.streams = {cam: RgbdStream(node, cam) for cam in config.cameras}
        self.result_out = {cam: node.publisher(node.keys.registration(cam)) for cam in config.cameras}
        self.last_results: dict[str, RegistrationResult] = {}
        self._lock = threading.Lock()
        self._pending: tuple[str, list[str]] | None = None
        self._running: str | None = None
        self._wake = threading.Event()
        self.runs = 0
        self.journal = service_journal(config.state_dir, node.name, logger=node.log)
        self.unchecked: dict[str, Restored] = {}  # camera -> its restored result (body), not yet re-checked
        self._next_recheck_s = 0.0
        self._restore()
        node.serve(node.keys.registration_run, RegistrationRequest, self.on_request)
        node.log.info("ready: %d stops for cameras %s", len(self.stops_rad), list(config.cameras))

    # --- requests (Zenoh thread) -------------------------------------------------------

    def on_request(self, msg: RegistrationRequest) -> Reply:
        busy = self._busy_reason()
        if busy:
            return Reply(ok=False, reason=busy)
        cameras = list(msg.cameras) or list(self.config.cameras)
        unknown = sorted(set(cameras) - set(self.config.cameras))
        if unknown:
            return Reply(
                ok=False, reason=f"unknown cameras {unknown}; this service registers {list(self.config.cameras)}"
            )
        state = self.robot.arm_state
        if state is None:
            return Reply(ok=False, reason="no arm state from the robot yet")
        if state.mode == "program":
            return Reply(ok=False, reason=f"the arm is running program {state.program_id}; try again when it is done")
        tol = JOINT_LIMIT_TOLERANCE_RAD
        outside = [
            i + 1
            for i, (q, (lo, hi)) in enumerate(zip(state.position_rad, ARM_LIMITS_RAD))
            if not lo - tol <= q <= hi + tol
        ]  # also keeps the path check below bounded
        if outside:
            return Reply(
                ok=False,
                reason=f"the arm state puts joints {outside} outside their limits; no registration run from there",
            )
        try:
            self._approach_and_retreat(state.position_rad)  # refuse now rather than in the result
        except RunFailed as exc:
            return Reply(ok=False, reason=str(exc))
        with self._lock:
            busy = self._busy_reason()
            if busy:  # another request got in while we checked
                return Reply(ok=False, reason=busy)
            run_id = new_request_id()
            self._pending = (run_id, cameras)
        self._wake.set()
        keys = [self.node.keys.registration(c) for c in cameras]
        return Reply(
            ok=True,
            request_id=run_id,
            reason=f"registration run {run_id} started: {len(self.stops_rad)} stops; results on {keys}",
        )

    def _busy_reason(self) -> str | None:
        run = self._running or (self._pending[0] if self._pending else None)
        return f"busy: registration run {run} is in progress" if run else None

    # --- the run (worker thread) -------------------------------------------------------

    def run_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self._wake.wait(0.2):
                if self.unchecked and time.monotonic() >= self._next_recheck_s:
                    self._next_recheck_s = time.monotonic() + self.config.recheck_period_s
                    self.recheck(stop)
                continue
            self._wake.clear()
            with self._lock:
                pending, self._pending = self._pending, None
                self._running = pending[0] if pending else None
            if pending is None:
                continue
            try:
                self.register(*pending, stop=stop)
            finally:
                with self._lock:
                    self._running = None

    def register(self, run_id: str, cameras: list[str], *, stop: threading.Event) -> None:
        log = self.node.log
        log.info("run %s: registering %s", run_id, cameras)
        t0 = time.monotonic()
        self.runs += 1
        captures: list[StopCapture] = []
        try:
            start_q = self.robot.arm_state.position_rad.copy()
            odom_start = self._base_pose()
            approach, retreat = self._approach_and_retreat(start_q)
            sources = {cam: self.streams[cam] for cam in cameras}
            for q in approach:
                self._move(q, stop)
            for i, q in enumerate(self.stops_rad):
                self._move(q, stop)
                captures.append(
                    capture_stop(
                        i, q, sources=sources, kin=self.kin, arm_history=self.arm_history, config=self.config, stop=stop
                    )
                )
            for q in retreat:
                self._move(q, stop)
            self._check_base(odom_start)
        except (RunFailed, StopFailed) as exc:
            log.warning("run %s failed: %s", run_id, exc)
            for cam in cameras:
                self.unchecked.pop(cam, None)  # this run replaces what was restored
                self._publish(cam, self._failed(cam, f"run {run_id}: {exc}"))
            return
        for cam in cameras:
            self.unchecked.pop(cam, None)
            self._publish(cam, self._solve(run_id, cam, captures), keep=True)
        log.info("run %s done in %.1f s", run_id, time.monotonic() - t0)

    def _approach_and_retreat(self, start_q: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Poses before the first stop and after the last: straight there and back, or via
        the arm pointing up if the straight way passes too close to the table."""
        direct = np.vstack([start_q, self.stops_rad, start_q])
        if path_violation(self.kin, direct, self.config.clearance) is None:
            return [], [start_q]
        up = np.array([start_q[0], 0.0, 0.0, 0.0, start_q[4]])
        reason = path_violation(self.kin, np.vstack([start_q, up, self.stops_rad, up, start_q]), self.config.clearance)
        if reason:
            raise RunFailed(f"no clear path from the arm's pose to the registration stops: {reason}")
        return [up], [up, start_q]

    def _move(self, q: np.ndarray, stop: threading.Event) -> None:
        """One program from the current reference to ``q``, waited for until it is done."""
        cfg = self.config
        travel_rad = np.abs(q - self.robot.arm_state.target_rad)
        duration_s = max(cfg.min_move_s, float(np.max(travel_rad / (cfg.speed_fraction * ARM_VELOCITY_LIMIT_RAD_S))))
        pid, reply = self.robot.run_program(np.array([duration_s]), q[None, :])
        if not reply.ok:
            raise RunFailed(f"the driver refused the move: {reply.reason}")
        deadline = time.monotonic() + duration_s + cfg.move_timeout_s
        status = None
        # A program the driver paused (the operator's heartbeat lapsed: a starved host, a
        # link's hiccup) resumes where it stopped if the operator is back within the driver's
        # grace, else the driver aborts it: wait it out, the deadline moved by the pause.
        while time.monotonic() < deadline and (status is None or status.state in ("running", "paused")):
            if stop.is_set():
                raise RunFailed("the registration service is shutting down; the arm finishes its current move")
            t0 = time.monotonic()
            status = self.robot.wait_program(pid, 0.1)
            if status is not None and status.state == "paused":
                deadline += time.monotonic() - t0
        if status is None or status.state != "done":
            raise RunFailed(
                f"arm program {pid} {status.state if status else 'did not finish'}"
                f"{': ' + status.reason if status and status.reason else ''}; the arm is left where it is"
            )

    def _base_pose(self) -> np.ndarray | None:
        odom = self.robot.odom
        return None if odom is None else np.array([odom.x_m, odom.y_m, odom.yaw_rad])

    def _check_base(self, start: np.ndarray | None) -> None:
        end = self._base_pose()
        if start is None or end is None:
            return  # no base service: nothing can move it
        moved_mm = 1000 * (float(np.hypot(*(end[:2] - start[:2]))) + 0.5 * abs(end[2] - start[2]))
        if moved_mm > self.config.max_base_motion_mm:
            raise RunFailed(f"the base moved {moved_mm:.1f} mm during registration")

    # --- results -----------------------------------------------------------------------

    def _solve(self, run_id: str, camera: str, captures: list[StopCapture]) -> RegistrationResult:
        cfg = self.config
        seen = [c for c in captures if camera in c.in_camera_m]
        missed = [f"stop {c.index}: {c.failures[camera]}" for c in captures if camera in c.failures]
        in_base = np.array([c.in_base_m[camera] for c in seen]).reshape(-1, 3)
        in_camera = np.array([c.in_camera_m[camera] for c in seen]).reshape(-1, 3)
        head = f"run {run_id}: marker seen at {len(seen)} of {len(captures)} stops"
        try:
            fit = fit_rigid(
                in_camera,
                in_base,
                inlier_threshold_m=cfg.inlier_threshold_mm / 1000,
                min_inliers=cfg.min_inliers,
                max_rms_m=cfg.max_rms_mm / 1000,
            )
        except PoorFitError as exc:
            return self._failed(camera, f"{head}; {exc}", in_base=in_base, in_camera=in_camera, fit=exc.fit)
        except SolveError as exc:
            return self._failed(
                camera,
                f"{head}; {exc}" + (f" ({'; '.join(missed)})" if missed else ""),
                in_base=in_base,
                in_camera=in_camera,
            )
        reason = f"{head}, {int(fit.inliers.sum())} inliers, rms {1000 * fit.rms_m:.2f} mm"
        return RegistrationResult(
            camera=camera,
            ok=True,
            reason=reason[:1024],
            base_from_camera=fit.a_from_b,
            marker_in_base_m=in_base,
            marker_in_camera_m=in_camera,
            residuals_mm=1000 * fit.residuals_m,
            inliers=fit.inliers,
            rms_mm=1000 * fit.rms_m,
            sim_time_s=self._sim_time_s(),
        )

    def _failed(
        self,
        camera: str,
        reason: str,
        *,
        in_base: np.ndarray | None = None,
        in_camera: np.ndarray | None = None,
        fit: RigidFit | None = None,
    ) -> RegistrationResult:
        """A refusal: the pairs and residuals we have (if any), and the identity as the pose."""
        in_base = np.zeros((0, 3)) if in_base is None else in_base
        n = len(in_base)
        return RegistrationResult(
            camera=camera,
            ok=False,
            reason=reason[:1024],
            base_from_camera=np.eye(4),
            marker_in_base_m=in_base,
            marker_in_camera_m=np.zeros((0, 3)) if in_camera is None else in_camera,
            residuals_mm=np.zeros(n) if fit is None else 1000 * fit.residuals_m,
            inliers=np.zeros(n, dtype=bool) if fit is None else fit.inliers,
            rms_mm=0.0 if fit is None else 1000 * fit.rms_m,
            sim_time_s=self._sim_time_s(),
        )

    def _sim_time_s(self) -> float:
        latest = self.arm_history.latest()
        return latest.sim_time_s if latest else 0.0

    def _publish(self, camera: str, result: RegistrationResult, *, keep: bool = False) -> None:
        """Publish (and with ``keep``, journal an ok result first, so what is published survives)."""
        if (
            keep
            and result.ok
            and not self.journal.write(_record(camera), {"result": encode(result)}, version=1)
            and self.journal.enabled
        ):
            result.reason = f"{result.reason}; NOT kept on disk: {self.journal.fault(_record(camera))}"[:1024]
        (self.node.log.info if result.ok else self.node.log.warning)("%s: %s", camera, result.reason)
        with self._lock:
            self.last_results[camera] = result
        self.result_out[camera].put(result)
        pose = self._base_pose()  # the camera in the odometry frame, as the base stood when it was measured
        self.node.rerun.registration(result, world_from_base=None if pose is None else planar_pose(*pose))
        self.node.stats.update(
            {"runs": float(self.runs), f"{camera}/ok": float(result.ok), f"{camera}/rms_mm": result.rms_mm}
        )
        self.journal.report(self.node.stats, self.node.notes)

    # --- durable state -------------------------------------------------------------------

    def _restore(self) -> None:
        for camera in self.config.cameras:
            restored = self.journal.restore(_record(camera), version=1, parse=_result_from_record)
            if restored is None or restored.body.camera != camera:
                continue
            self.unchecked[camera] = restored
            self._publish(
                camera,
                self._failed(
                    camera,
                    f"restored {restored.body.reason} (journaled "
                    f"{restored.age_s():.0f} s ago); not yet re-checked against "
                    "the arm, so not used",
                ),
            )
        self.journal.report(self.node.stats, self.node.notes)

    def recheck(self, stop: threading.Event) -> None:
        """Look for the marker at the arm's pose, without moving it, and compare where each
        restored pose puts it with where forward kinematics does."""
        state = self.arm_history.latest()
        cfg = self.config
        if (
            state is None
            or state.mode == "program"
            or np.max(np.abs(state.velocity_rad_s)) >= cfg.settle_velocity_rad_s
        ):
            return  # the arm is busy or moving: look again later
        cameras = list(self.unchecked)
        try:
            capture = capture_stop(
                -1,
                state.position_rad,
                sources={c: self.streams[c] for c in cameras},
                kin=self.kin,
                arm_history=self.arm_history,
                config=cfg,
                stop=stop,
            )
        except StopFailed:
            return
        for camera in cameras:
            restored = self.unchecked[camera].body
            if camera not in capture.in_camera_m:
                continue  # the marker is not in view from here; the result stays unused
            predicted = (
                restored.base_from_camera[:3, :3] @ capture.in_camera_m[camera] + restored.base_from_camera[:3, 3]
            )
            off_mm = 1000 * float(np.linalg.norm(predicted - capture.in_base_m[camera]))
            age = f"restored {restored.reason} (journaled {self.unchecked[camera].age_s():.0f} s ago)"
            del self.unchecked[camera]
            if off_mm <= cfg.inlier_threshold_mm:
                restored.stamp_ns = 0  # a new result: stamped when published
                restored.reason = (
                    f"{age}; re-checked against the arm: the marker is {off_mm:.1f} mm from where it puts it"[:1024]
                )
                self._publish(camera, restored)
            else:
                self._publish(
                    camera,
                    self._failed(
                        camera,
                        f"{age} failed its re-check: the marker is {off_mm:.1f} mm "
                        f"from where it puts it (over {cfg.inlier_threshold_mm:g} mm); "
                        "the camera or the base moved: run the registration again",
                    ),
                )

    def republish_loop(self, stop: threading.Event) -> None:
        while not stop.wait(self.config.republish_period_s):
            with self._lock:
                results = list(self.last_results.items())
            for camera, result in results:
                self.result_out[camera].put(result)  # same stamp_ns: recognisably the old result

    def run(self, stop: threading.Event) -> None:
        join = start_workers(stop, self.run_loop, self.republish_loop)
        stop.wait()
        join()
        for stream in self.streams.values():
            stream.close()


def _record(camera: str) -> str:
    return f"camera_{camera}"


def _result_from_record(body: object) -> RegistrationResult:
    """The journaled result, checked as the wire checks it; an ok one only."""
    try:
        result = decode(body["result"], RegistrationResult)  # type: ignore[index]
    except WireError as exc:
        raise ValueError(str(exc)) from None
    if not result.ok:
        raise ValueError("a journaled registration must be an ok one")
    return result


def main(argv: list[str] | None = None) -> int:
    return run_service(
        argv, RegistrationService, config_type=RegistrationConfig, default_name="registration", default_site="local"
    )


if __name__ == "__main__":
    sys.exit(main())
