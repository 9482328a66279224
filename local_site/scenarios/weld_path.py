"""``farside demo --scenario weld-path``: the AR teleoperation paper's workflow, end to end.

The simulated operator registers the camera, clicks along two top edges of the workpiece
a few pixels inside its top face (finding the true corners through the true camera, as a
careful person would see them, with seeded ±1 px click noise), teaches the attitude with
the simulated handheld IMU (tilts about x and y, speed changed by button), simulates the
program, runs it on the remote arm, and scores every stage against ground truth.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.camera_model import project
from common.messages import (
    ArmState,
    CameraInfo,
    ImuAttitude,
    PathEdit,
    RegistrationRequest,
    RegistrationResult,
    TaughtPath,
    TeachCommand,
)
from common.node import Node
from common.processes import start_child, stop_process
from common.transforms import invert, pose_from_pos_quat, rotation_angle_rad, transform_points
from local_site.robot_client import RobotClient
from local_site.scenarios.runner import Pace, run_scenario
from local_site.scenarios.scoring import (
    box_top_corners,
    distance_to_polyline_m,
    inset_polygon_px,
    pixel_ray_on_plane,
    plane_distances_m,
    pose_errors,
    stats,
    stats_mm,
)
from local_site.scenarios.truth import TruthView
from local_site.teaching.tool import tip_from_ee

REMOTE = ("driver", "base", "camera_main")
LOCAL = ("monitor", "registration", "teaching", "imu_bridge")


@dataclass(frozen=True)
class WeldPathConfig:
    report_path: str = ""
    camera: str = "main"
    workpiece: str = "workpiece"
    inset_px: float = 4.0  # from both edges at each corner
    click_noise_px: float = 1.0
    points_per_edge: int = 2  # segments per edge: corner, midpoint, corner, ...
    imu_target: str = "udpout:127.0.0.1:14550"
    device_yaw_deg: float = 40.0  # where the device's own north happens to be
    seed: int = 0
    startup_timeout_s: float = 90.0
    registration_timeout_s: float = 240.0
    teaching_timeout_s: float = 120.0


def imu_script(yaw_deg: float) -> list[dict[str, Any]]:
    """Level for calibration, then tilts about x and y (paper Fig. 10), faster then slower."""
    level = [0.0, 0.0, yaw_deg]
    return [
        {"t": 0.0, "rpy_deg": level, "buttons": []},
        {"t": 2.0, "rpy_deg": level},
        {"t": 3.5, "rpy_deg": [8.0, 0.0, yaw_deg]},
        {"t": 4.0, "buttons": ["faster"]},
        {"t": 4.2, "buttons": []},
        {"t": 5.0, "rpy_deg": [0.0, 10.0, yaw_deg]},
        {"t": 6.5, "rpy_deg": [-8.0, 0.0, yaw_deg]},
        {"t": 7.0, "buttons": ["slower"]},
        {"t": 7.2, "buttons": []},
        {"t": 8.0, "rpy_deg": [0.0, -10.0, yaw_deg]},
        {"t": 10.0, "rpy_deg": level},
    ]


@dataclass
class WeldPath:
    node: Node
    config: WeldPathConfig
    pace: Pace
    steps: dict[str, Any] = field(default_factory=dict)
    durations: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        keys = self.node.keys
        self.truth = TruthView(self.node)
        self.robot = RobotClient(self.node, stop=self.pace.stop)
        self.alive: set[str] = set()
        self.infos: dict[str, CameraInfo] = {}
        self.registrations: dict[str, RegistrationResult] = {}
        self.path: TaughtPath | None = None
        self.imu: ImuAttitude | None = None
        self.executed: list[ArmState] = []
        self._recording = threading.Event()
        self.node.watch_liveliness(keys.alive_pattern("*"), self._on_alive)
        self.node.subscribe(
            keys.camera_info(self.config.camera), CameraInfo, lambda m: self.infos.__setitem__(m.camera, m)
        )
        self.node.subscribe(
            keys.registration(self.config.camera),
            RegistrationResult,
            lambda m: self.registrations.__setitem__(m.camera, m),
        )
        self.node.subscribe(keys.teach_path, TaughtPath, lambda m: setattr(self, "path", m))
        self.node.subscribe(keys.arm_state, ArmState, self._on_arm_state)
        self.node.subscribe(keys.imu_attitude, ImuAttitude, lambda m: setattr(self, "imu", m))
        self.rng = np.random.default_rng(self.config.seed)

    def _on_alive(self, key: str, up: bool) -> None:
        name = "/".join(key.split("/")[-2:])
        (self.alive.add if up else self.alive.discard)(name)

    def _on_arm_state(self, msg: ArmState) -> None:
        if self._recording.is_set():
            self.executed.append(msg)

    def _timed(self, name: str, t0: float) -> None:
        self.durations[name] = round(time.monotonic() - t0, 2)

    def fail(self, stage: str, reason: str) -> dict[str, Any]:
        self.node.log.error("weld-path: %s failed: %s", stage, reason)
        self.steps["failed_stage"], self.steps["reason"] = stage, reason
        return self.report(success=False)

    # --- the workflow ----------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        cam = self.config.camera
        wanted = {f"remote/{s}" for s in REMOTE} | {f"local/{s}" for s in LOCAL}
        if not self.pace.wait_for(
            lambda: wanted <= self.alive and cam in self.infos and self.robot.arm_state is not None,
            self.config.startup_timeout_s,
        ):
            return self.fail("startup", f"missing: {sorted(wanted - self.alive)}")
        self.truth.wait()

        self.pace.stage = "registration"
        t0 = time.monotonic()
        requested_ns = time.time_ns()
        reply = self.node.request(self.node.keys.registration_run, RegistrationRequest(cameras=[cam]), timeout_s=10.0)
        self.pace.check()
        if not reply.ok:
            return self.fail("registration", reply.reason)
        if not self.pace.wait_for(
            lambda: cam in self.registrations and self.registrations[cam].stamp_ns > requested_ns,
            self.config.registration_timeout_s,
            period_s=0.2,
        ):
            return self.fail("registration", "no result in time")
        self._timed("registration", t0)
        registration = self.registrations[cam]
        if not registration.ok:
            return self.fail("registration", registration.reason)

        self.pace.stage = "position_teaching"
        t0 = time.monotonic()
        clicks, truth_points = self.click_plan()
        for u, v in clicks:
            reply = self.node.request(
                self.node.keys.teach_edit, PathEdit(op="add", camera=cam, u=u, v=v), timeout_s=5.0
            )
            self.pace.check()
            if not reply.ok:
                return self.fail("teaching", f"click ({u:.1f}, {v:.1f}) refused: {reply.reason}")
        if not self.pace.wait_for(lambda: self.path is not None and len(self.path.positions_m) == len(clicks), 5.0):
            return self.fail("teaching", "the taught path did not arrive")
        taught = self.path.positions_m.copy()
        self._timed("position_teaching", t0)

        self.pace.stage = "attitude_teaching"
        t0 = time.monotonic()
        outcome = self.teach_attitude()
        if outcome:
            return self.fail("attitude_teaching", outcome)
        self._timed("attitude_teaching", t0)

        t0 = time.monotonic()
        for command in ("simulate", "execute"):
            self.pace.stage = {"simulate": "simulation", "execute": "execution"}[command]
            reply = self.node.request(self.node.keys.teach_command, TeachCommand(command=command), timeout_s=30.0)
            self.pace.check()
            self.steps[command] = reply.reason
            if not reply.ok:
                return self.fail(command, reply.reason)
            if command == "simulate":
                self._timed("simulation", t0)
                t0 = time.monotonic()
                self._recording.set()
        status = self.robot.wait_program(reply.request_id, 300.0)
        self._recording.clear()
        self.pace.check()
        self._timed("execution", t0)
        if status is None or status.state != "done":
            return self.fail("execution", f"program ended as {status.state if status else 'nothing'}")
        return self.report(success=True, registration=registration, taught=taught, truth_points=truth_points)

    def click_plan(self) -> tuple[list[tuple[float, float]], np.ndarray]:
        """Pixels along two top edges of the workpiece, a few pixels inside its top face,
        and the true surface point under each (the ray through the true camera)."""
        cfg, info = self.config, self.infos[self.config.camera]
        intr = self.truth.intrinsics(cfg.camera, info.width, info.height)  # not what the camera reports: the truth
        base_from_camera = self.truth.base_from_camera(cfg.camera)
        base_from_box, half = self.truth.box_in_base(cfg.workpiece)
        corners = box_top_corners(base_from_box, half)
        px = project(intr, transform_points(invert(base_from_camera), corners))
        inset = inset_polygon_px(px, cfg.inset_px)
        seam = [inset[0]]
        for a, b in ((inset[0], inset[1]), (inset[1], inset[2])):  # two edges, as a welder traces them
            seam += [a + (b - a) * k / cfg.points_per_edge for k in range(1, cfg.points_per_edge + 1)]
        clicks = [tuple(p + self.rng.uniform(-cfg.click_noise_px, cfg.click_noise_px, 2)) for p in seam]
        normal, on_plane = base_from_box[:3, 2], corners[0]
        truth = np.array([pixel_ray_on_plane(intr, base_from_camera, u, v, on_plane, normal) for u, v in clicks])
        return [(float(u), float(v)) for u, v in clicks], truth

    def teach_attitude(self) -> str:
        """Run the simulated handheld device (real MAVLink over UDP) and teach with it."""
        script = json.dumps(imu_script(self.config.device_yaw_deg))
        # Dies with this process even if it is killed (and with this thread, which waits for it here).
        device = start_child(
            [
                sys.executable,
                "-m",
                "local_site.devices.sim_imu",
                "--target",
                self.config.imu_target,
                "--script",
                script,
                "--rate-hz",
                "100",
            ]
        )
        try:
            # The device is level for its first two seconds: calibrate then.
            if not self.pace.wait_for(lambda: self.imu is not None and not self.imu.stale, 10.0):
                return "the simulated handheld device sent nothing the bridge accepted"
            reply = self.node.request(
                self.node.keys.teach_command, TeachCommand(command="calibrate_imu"), timeout_s=5.0
            )
            self.pace.check()
            self.steps["calibrate_imu"] = reply.reason
            if not reply.ok:
                return reply.reason
            reply = self.node.request(
                self.node.keys.teach_command, TeachCommand(command="teach_attitude"), timeout_s=5.0
            )
            self.pace.check()
            if not reply.ok:
                return reply.reason
            done = self.pace.wait_for(
                lambda: self.path is not None and self.path.status.startswith("attitude taught"),
                self.config.teaching_timeout_s,
                period_s=0.1,
            )
            self.steps["attitude_teaching"] = self.path.status if self.path else ""
            return "" if done else f"attitude teaching did not finish: {self.steps['attitude_teaching']}"
        finally:
            stop_process(device, name="simulated IMU", timeout_s=2.0)

    # --- scoring ---------------------------------------------------------------------------

    def report_so_far(self) -> dict[str, Any]:
        return self.report(success=False)

    def report(
        self,
        *,
        success: bool,
        registration: RegistrationResult | None = None,
        taught: np.ndarray | None = None,
        truth_points: np.ndarray | None = None,
    ) -> dict[str, Any]:
        cfg = self.config
        out: dict[str, Any] = {
            "success": success,
            "registration": {},
            "steps": self.steps,
            "durations_s": self.durations,
        }
        for cam, result in self.registrations.items():
            if result.ok:
                t_mm, r_deg = pose_errors(result.base_from_camera, self.truth.base_from_camera(cam))
                out["registration"][cam] = {
                    "translation_error_mm": round(t_mm, 3),
                    "rotation_error_deg": round(r_deg, 4),
                    "rms_mm": round(result.rms_mm, 3),
                    "points": int(np.sum(result.inliers)),
                }
        if taught is None:
            return out
        base_from_box, half = self.truth.box_in_base(cfg.workpiece)
        top = box_top_corners(base_from_box, half)
        out["teaching"] = {
            "points": len(taught),
            "point_error_mm": stats_mm(np.linalg.norm(taught - truth_points, axis=1)),
            "plane_error_mm": stats_mm(plane_distances_m(taught, top[0], base_from_box[:3, 2])),
        }
        tips = np.array(
            [tip_from_ee(pose_from_pos_quat(s.ee_position_in_base_m, s.ee_quat_in_base_wxyz)) for s in self.executed]
        )
        # Score the seam itself: from the sample nearest the first taught point to the one nearest the last.
        first = int(np.argmin(np.linalg.norm(tips - taught[0], axis=1)))
        last = first + int(np.argmin(np.linalg.norm(tips[first:] - taught[-1], axis=1)))
        seam = tips[first : last + 1]
        # The executed attitude at each taught point: the sample passing nearest to it.
        nearest = [first + int(np.argmin(np.linalg.norm(seam - p, axis=1))) for p in taught]
        attitude_error = [
            math.degrees(
                rotation_angle_rad(
                    pose_from_pos_quat(np.zeros(3), q),
                    pose_from_pos_quat(np.zeros(3), self.executed[k].ee_quat_in_base_wxyz),
                )
            )
            for q, k in zip(self.path.quats_wxyz, nearest)
        ]
        out["execution"] = {
            "samples": len(seam),
            "path_deviation_mm": stats_mm(distance_to_polyline_m(seam, taught)),
            "orientation_residual_deg": stats(self.path.attitude_residual_deg),
            "attitude_tracking_deg": stats(attitude_error),
        }
        sane = out["teaching"]["point_error_mm"]["max"] < 10 and out["execution"]["path_deviation_mm"]["max"] < 10
        out["success"] = success and sane
        return out


def main(argv: list[str] | None = None) -> int:
    return run_scenario(argv, config_type=WeldPathConfig, scenario=WeldPath, name="scenario_weld_path")


if __name__ == "__main__":
    sys.exit(main())
