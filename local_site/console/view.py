"""What the console knows from Zenoh, as one JSON-ready snapshot for the page.

Listens: teach/path, registration/camera/<cam>, camera/<cam>/info, arm/state,
arm/program/status and base/odom (through RobotClient), health/** (every service's
ServiceHealth, the monitor's stream figures among them), the liveliness tokens under
alive/, and the mobile pick-and-place: perception/objects, planning/route, planning/status.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from common.camera_model import PinholeIntrinsics, project
from common.keys import parse_alive_key
from common.messages import (
    CameraInfo,
    ObjectList,
    PlannedRoute,
    RegistrationResult,
    ServiceHealth,
    TaskStatus,
    TaughtPath,
)
from common.node import Node
from common.transforms import invert, planar_pose, transform_points
from local_site.robot_client import RobotClient

MONITOR = "local/monitor"


class ConsoleView:
    def __init__(self, node: Node, robot: RobotClient, *, cameras: tuple[str, ...], health_stale_s: float) -> None:
        self.node, self.robot, self.cameras, self.health_stale_s = node, robot, cameras, health_stale_s
        self._lock = threading.Lock()
        self.path: TaughtPath | None = None
        self.intrinsics: dict[str, PinholeIntrinsics] = {}
        self.registration: dict[str, RegistrationResult] = {}
        # Where the base stood (odometry) when each camera's registration arrived: the base
        # stands still while it registers, so base_from_camera then is odom_from_camera.
        self.registered_at: dict[str, np.ndarray] = {}
        self.health: dict[str, tuple[ServiceHealth, float]] = {}  # "site/service" -> (newest, monotonic arrival)
        self.alive: set[str] = set()
        self.objects: ObjectList | None = None
        self.route: PlannedRoute | None = None
        self.task: TaskStatus | None = None
        keys = node.keys
        node.subscribe(keys.perception_objects, ObjectList, lambda m: setattr(self, "objects", m))
        node.subscribe(keys.planning_route, PlannedRoute, lambda m: setattr(self, "route", m))
        node.subscribe(keys.planning_status, TaskStatus, lambda m: setattr(self, "task", m))
        node.subscribe(keys.teach_path, TaughtPath, self._on_path)
        for cam in cameras:
            node.subscribe(keys.camera_info(cam), CameraInfo, self._on_info)
            node.subscribe(keys.registration(cam), RegistrationResult, self._on_registration)
        node.subscribe(f"{keys.root}/health/**", ServiceHealth, self._on_health)
        node.watch_liveliness(keys.alive_pattern("*"), self._on_alive)

    # --- inputs --------------------------------------------------------------------------

    def _on_path(self, msg: TaughtPath) -> None:
        with self._lock:
            if self.path is None or msg.revision >= self.path.revision or msg.stamp_ns > self.path.stamp_ns:
                self.path = msg

    def _on_info(self, msg: CameraInfo) -> None:
        with self._lock:
            self.intrinsics[msg.camera] = PinholeIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy)

    def _on_registration(self, msg: RegistrationResult) -> None:
        odom = self.robot.odom
        with self._lock:
            known = self.registration.get(msg.camera)
            if known is None or known.stamp_ns != msg.stamp_ns or msg.camera not in self.registered_at:
                self.registered_at[msg.camera] = (
                    np.zeros(3) if odom is None else np.array([odom.x_m, odom.y_m, odom.yaw_rad])
                )
            self.registration[msg.camera] = msg

    def _on_health(self, msg: ServiceHealth) -> None:
        with self._lock:
            self.health[f"{msg.site}/{msg.service}"] = (msg, time.monotonic())

    def _on_alive(self, key: str, up: bool) -> None:
        name = "/".join(parse_alive_key(key))
        with self._lock:
            (self.alive.add if up else self.alive.discard)(name)

    # --- the snapshot --------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            path, intrinsics = self.path, dict(self.intrinsics)
            registration, health, alive = dict(self.registration), dict(self.health), sorted(self.alive)
        return {
            "type": "state",
            "cameras": {cam: self._camera(cam, intrinsics.get(cam), registration.get(cam)) for cam in self.cameras},
            "path": self._path(path, intrinsics, registration),
            "alive": alive,
            "services": self._services(health, alive),
            "link": self._link(health),
            "arm": self._arm(),
            "task": self._task(intrinsics, registration),
        }

    def base_from_camera(self, cam: str, registration: dict[str, RegistrationResult]) -> np.ndarray | None:
        result = registration.get(cam)
        return result.base_from_camera if result is not None and result.ok else None

    @staticmethod
    def _camera(cam: str, intr: PinholeIntrinsics | None, result: RegistrationResult | None) -> dict[str, Any]:
        out: dict[str, Any] = {"width": intr.width if intr else None, "height": intr.height if intr else None}
        if result is not None:
            out["registration"] = {
                "ok": result.ok,
                "reason": result.reason,
                "rms_mm": _finite(result.rms_mm),
                "stamp_ms": result.stamp_ns / 1e6,
                "translation_m": np.round(result.base_from_camera[:3, 3], 4).tolist(),
            }
        return out

    def _path(
        self,
        path: TaughtPath | None,
        intrinsics: dict[str, PinholeIntrinsics],
        registration: dict[str, RegistrationResult],
    ) -> dict[str, Any] | None:
        if path is None:
            return None
        pixels = self._pixels(path.positions_m, intrinsics, registration)
        points = [
            {
                "index": i,
                "xyz_mm": np.round(1000 * p, 1).tolist(),
                "residual_deg": _finite(r),
                "pixels": {cam: px[i] for cam, px in pixels.items()},
            }
            for i, (p, r) in enumerate(zip(path.positions_m, path.attitude_residual_deg))
        ]
        return {"revision": path.revision, "status": path.status, "speed_scale": path.speed_scale, "points": points}

    def pixels_from_odom(self, points_in_odom_m: np.ndarray) -> dict[str, list]:
        """Where odometry-frame points (e.g. a predicted base and arm) are in each registered
        camera's image: through the camera's registration and the base pose it was made at."""
        with self._lock:
            intrinsics, registration, at = dict(self.intrinsics), dict(self.registration), dict(self.registered_at)
        odom_from = {cam: planar_pose(*at[cam]) for cam in at}
        return self._pixels(points_in_odom_m, intrinsics, registration, odom_from)

    def _pixels(
        self,
        points_m: np.ndarray,
        intrinsics: dict[str, PinholeIntrinsics],
        registration: dict[str, RegistrationResult],
        frame_from_base: dict[str, np.ndarray] | None = None,
    ) -> dict[str, list]:
        """Where base-frame points (or, with ``frame_from_base`` per camera, points in that
        frame) are in each registered camera's image (None: behind it)."""
        pixels: dict[str, list] = {}
        for cam in self.cameras:
            intr, pose = intrinsics.get(cam), self.base_from_camera(cam, registration)
            if frame_from_base is not None and pose is not None:
                pose = frame_from_base[cam] @ pose if cam in frame_from_base else None
            if intr is None or pose is None or not len(points_m):
                continue
            uv = project(intr, transform_points(invert(pose), points_m))
            pixels[cam] = [
                None if not np.all(np.isfinite(p)) else [round(float(p[0]), 2), round(float(p[1]), 2)] for p in uv
            ]
        return pixels

    def _task(
        self, intrinsics: dict[str, PinholeIntrinsics], registration: dict[str, RegistrationResult]
    ) -> dict[str, Any]:
        """The tracked objects (in the image and on the floor), the planned route, the task's progress."""
        objects, route, task, odom = self.objects, self.route, self.task, self.robot.odom
        out: dict[str, Any] = {
            "objects": [],
            "route": None,
            "status": None,
            "base": None if odom is None else [round(odom.x_m, 4), round(odom.y_m, 4), round(odom.yaw_rad, 4)],
        }
        if objects is not None:
            pixels = self._pixels(objects.positions_in_base_m, intrinsics, registration)
            out["objects"] = [
                {
                    "id": i,
                    "label": label,
                    "hits": hits,
                    "world_xy_m": np.round(objects.positions_in_world_m[k, :2], 4).tolist(),
                    "base_xyz_mm": np.round(1000 * objects.positions_in_base_m[k], 1).tolist(),
                    "pixels": {cam: px[k] for cam, px in pixels.items()},
                }
                for k, (i, label, hits) in enumerate(zip(objects.ids, objects.labels, objects.hits))
            ]
        if route is not None:
            out["route"] = {
                "plan_id": route.plan_id,
                "algorithm": route.algorithm,
                "revision": route.revision,
                "waypoints_xy_m": np.round(route.waypoints_xy_m, 4).tolist(),
                "via_xy_m": np.round(route.via_xy_m, 4).tolist(),
                "stand_xy_m": np.round(route.stand_xy_m, 4).tolist(),
                "stand_yaw_rad": route.stand_yaw_rad,
                "length_m": round(route.length_m, 3),
                "min_clearance_m": round(route.min_clearance_m, 3),
            }
        if task is not None:
            out["status"] = {
                "plan_id": task.plan_id,
                "state": task.state,
                "objects_total": task.objects_total,
                "objects_placed": task.objects_placed,
                "replans": task.replans,
                "reason": task.reason,
            }
        return out

    def _services(self, health: dict[str, tuple[ServiceHealth, float]], alive: list[str]) -> list[dict[str, Any]]:
        now = time.monotonic()
        out = []
        for name in sorted(set(health) | set(alive)):
            msg, at = health.get(name, (None, None))
            out.append(
                {
                    "name": name,
                    "alive": name in alive,
                    "health_age_s": None if at is None else round(now - at, 1),
                    "stale": at is None or now - at > self.health_stale_s,
                    "rejected": dict(msg.rejected) if msg else {},
                    "notes": dict(msg.notes) if msg else {},  # reasons in words: a journal fault, a task to confirm
                }
            )
        return out

    def _link(self, health: dict[str, tuple[ServiceHealth, float]]) -> dict[str, Any]:
        """The monitor's stream figures (rate, latency, frames lost, staleness) per camera."""
        monitor = health.get(MONITOR)
        stats = monitor[0].stats if monitor else {}
        cams = {}
        for cam in self.cameras:
            prefix = f"camera/{cam}/"
            cams[cam] = {k[len(prefix) :]: round(v, 2) for k, v in stats.items() if k.startswith(prefix)}
        return {
            "cameras": cams,
            "arm_state_hz": round(stats.get("arm_state_hz", 0.0), 1),
            "monitor": MONITOR if monitor else None,
        }

    def _arm(self) -> dict[str, Any]:
        state = self.robot.arm_state
        status = sorted(list(self.robot.program_status.values()), key=lambda s: s.stamp_ns)[-1:]  # copied at once
        out: dict[str, Any] = {"mode": None}
        if state is not None:
            out = {
                "mode": state.mode,
                "program_id": state.program_id,
                "age_ms": round((time.time_ns() - state.stamp_ns) / 1e6, 1),
                "speed_rad_s": round(float(np.max(np.abs(state.velocity_rad_s))), 4),
                "position_rad": np.round(state.position_rad, 3).tolist(),
                "gripper_width_m": round(state.gripper_width_m, 4),
            }
        if status:
            s = status[0]
            out["program"] = {
                "id": s.program_id,
                "state": s.state,
                "progress": round(s.progress, 3),
                "reason": s.reason,
            }
        return out


def _finite(x: float) -> float | None:
    return round(float(x), 3) if np.isfinite(x) else None
