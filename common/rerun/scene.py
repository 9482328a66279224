"""What each logged item becomes in Rerun (runs on the RerunLog worker thread only).

Time: every item is stamped on two timelines of its own, ``sim_time`` (the sim time of the
frame or state) and ``stamp`` (the message's wall-clock stamp); Rerun's own log time and
tick are turned off so nothing is placed by when it happened to be logged.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from common.camera_model import PinholeIntrinsics, depth_to_points
from common.messages import ArmState, CameraInfo, Odometry, RegistrationResult
from common.rerun import entities as ent
from common.rerun.blueprint import farside_blueprint
from common.rerun.spec import APPLICATION_ID, RerunSpec
from common.transforms import planar_pose, transform_points

SIM_TIME, STAMP = "sim_time", "stamp"
EXECUTED_MAX_POINTS = 5000


def open_recording(spec: RerunSpec, *, process: str, strict: bool = False) -> tuple[rr.RecordingStream, Path | None]:
    """A recording stream on the shared id with its sink: a file of its own (save) or a gRPC URL."""
    if strict:
        rr.set_strict_mode(True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=spec.recording_id or None, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    path = None
    if spec.mode == "save":
        path = Path(spec.target)
        if path.is_dir():  # a launcher's parts directory: one file per process
            path = path / f"{process or 'process'}.rrd"
        rec.save(path)
    elif spec.mode == "connect":
        rec.connect_grpc(spec.target)
    else:
        raise ValueError(f"a service logs with save or connect, not {spec.mode!r} (the launcher resolves it)")
    return rec, path


def _rgb(hexcode: int) -> list[int]:
    return [(hexcode >> 16) & 255, (hexcode >> 8) & 255, hexcode & 255]


class Scene:
    """Turns items into archetypes on one recording; keeps what must persist between items."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._robot = None  # loaded on the first arm state (Pinocchio), in this thread
        self._executed: list[np.ndarray] = []
        self._executed_program = ""
        self._video_streams: set[str] = set()  # cameras whose VideoStream codec is logged

    def apply(self, kind: str, args: tuple[Any, ...], *, sim_time_s: float | None, stamp_ns: int | None) -> None:
        rec = self.rec
        rec.reset_time()
        if sim_time_s is not None:
            rec.set_time(SIM_TIME, duration=float(sim_time_s))
        if stamp_ns:
            rec.set_time(STAMP, timestamp=np.datetime64(int(stamp_ns), "ns"))
        getattr(self, kind)(*args)

    # --- cameras -------------------------------------------------------------------------

    def camera_info(self, info: CameraInfo, stride: int) -> None:
        # Colour at full resolution; depth on the grid it is logged at (every stride-th pixel).
        for path, s in ((ent.camera_color(info.camera), 1), (ent.camera_depth(info.camera), stride)):
            # Cast to float: a numpy focal length is dropped by non-strict Rerun (LIBRARY-FACTS).
            self.rec.log(
                path,
                rr.Pinhole(
                    focal_length=[float(info.fx) / s, float(info.fy) / s],
                    principal_point=[float(info.cx) / s, float(info.cy) / s],
                    width=-(-int(info.width) // s),
                    height=-(-int(info.height) // s),
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.3,
                ),
                static=True,
            )

    def camera_frame(self, camera: str, jpeg: bytes | None, depth_mm: np.ndarray | None, stride: int) -> None:
        if jpeg is not None:
            self.rec.log(ent.camera_color(camera), rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        if depth_mm is None:
            return
        small = np.ascontiguousarray(depth_mm[::stride, ::stride])
        self.rec.log(ent.camera_depth(camera), rr.DepthImage(small, meter=1000.0, colormap="turbo"))

    def camera_video(self, camera: str, sample: bytes, keyframe: bool) -> None:
        path = ent.camera_color(camera)
        if camera not in self._video_streams:  # the codec once, static, as Rerun asks
            self.rec.log(path, rr.VideoStream(codec=rr.VideoCodec.H264), static=True)
            self._video_streams.add(camera)
        self.rec.log(path, rr.VideoStream.from_fields(sample=sample, is_keyframe=keyframe))

    def preview(self, camera: str, jpeg: bytes) -> None:
        self.rec.log(ent.preview(camera), rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

    def point_cloud(
        self, camera: str, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, base_from_camera: np.ndarray, stride: int
    ) -> None:
        points = transform_points(base_from_camera, depth_to_points(intrinsics, depth_m, stride=stride))
        z = points[:, 2] if len(points) else np.zeros(0)
        shade = np.clip((z - z.min()) / max(float(np.ptp(z)), 1e-6), 0, 1) if len(z) else z
        colors = np.stack([255 * shade, 120 + 100 * (1 - shade), 255 * (1 - shade)], axis=1).astype(np.uint8)
        self.rec.log(ent.point_cloud(camera), rr.Points3D(points, colors=colors, radii=0.002))

    # --- the robot -----------------------------------------------------------------------

    def arm_state(self, msg: ArmState) -> None:
        rec = self.rec
        if self._robot is None:
            from common.rerun.robot import RobotShapes

            self._robot = RobotShapes()
            for path, shape in self._robot.shapes().items():
                rec.log(path, shape, static=True)
            for path, poses in self._robot.poses(msg.position_rad, arm=False).items():
                rec.log(path, poses, static=True)
        for path, poses in self._robot.poses(msg.position_rad, arm=True).items():
            rec.log(path, poses)
        rec.log(ent.stat("arm", "position_rad"), rr.Scalars(np.asarray(msg.position_rad, dtype=float)))
        rec.log(ent.stat("arm", "gripper_width_m"), rr.Scalars(float(msg.gripper_width_m)))
        self._track_executed(msg)

    def _track_executed(self, msg: ArmState) -> None:
        """The tool's path while a program runs: the executed path, next to the planned one."""
        if msg.mode != "program":
            return
        if msg.program_id != self._executed_program:
            self._executed, self._executed_program = [], msg.program_id
        self._executed.append(np.asarray(msg.ee_position_in_base_m, dtype=float))
        self._executed = self._executed[-EXECUTED_MAX_POINTS:]
        if len(self._executed) > 1:
            self.rec.log(
                ent.EXECUTED,
                rr.LineStrips3D(
                    [np.array(self._executed)],
                    colors=[_rgb(0x33DD55)],
                    radii=0.002,
                    labels=[f"executed {msg.program_id}"],
                ),
            )

    def odometry(self, msg: Odometry) -> None:
        world_from_base = planar_pose(msg.x_m, msg.y_m, msg.yaw_rad)
        self.rec.log(ent.BASE, rr.Transform3D(translation=world_from_base[:3, 3], mat3x3=world_from_base[:3, :3]))
        self.rec.log(ent.stat("base", "pose"), rr.Scalars([float(msg.x_m), float(msg.y_m), float(msg.yaw_rad)]))

    # --- local site ----------------------------------------------------------------------

    def scalars(self, group: str, values: dict[str, float]) -> None:
        for name, value in values.items():
            if value is not None and math.isfinite(value):
                self.rec.log(ent.stat(group, name), rr.Scalars(float(value)))

    def registration(self, result: RegistrationResult, world_from_base: np.ndarray | None) -> None:
        rec, cam = self.rec, result.camera
        if result.ok:
            world_from_camera = (np.eye(4) if world_from_base is None else world_from_base) @ result.base_from_camera
            rec.log(
                ent.camera(cam), rr.Transform3D(translation=world_from_camera[:3, 3], mat3x3=world_from_camera[:3, :3])
            )
        inliers = np.asarray(result.inliers, dtype=bool)
        colors = [_rgb(0x2277FF) if ok else _rgb(0xFF3333) for ok in inliers] if len(inliers) else None
        labels = [str(i) for i in range(len(result.marker_in_base_m))]
        rec.log(
            f"{ent.markers(cam)}/from_kinematics",
            rr.Points3D(result.marker_in_base_m, radii=0.006, colors=colors, labels=labels),
        )
        if result.ok and len(result.marker_in_camera_m):  # where the camera saw them, through the fitted pose
            seen = transform_points(result.base_from_camera, result.marker_in_camera_m)
            rec.log(
                f"{ent.markers(cam)}/from_camera", rr.Points3D(seen, radii=0.004, colors=[_rgb(0xFFAA00)] * len(seen))
            )
            rec.log(
                f"{ent.markers(cam)}/residuals",
                rr.LineStrips3D(np.stack([result.marker_in_base_m, seen], axis=1), colors=[_rgb(0xFF3333)]),
            )
        if len(result.residuals_mm):
            rec.log(
                ent.stat("registration", cam, "residual_mm"), rr.BarChart(np.asarray(result.residuals_mm, dtype=float))
            )
        rec.log(ent.stat("registration", cam, "rms_mm"), rr.Scalars(float(result.rms_mm)))
        rec.log(f"log/registration/{cam}", rr.TextLog(result.reason, level="INFO" if result.ok else "WARN"))

    def taught_path(self, taught: np.ndarray, planned: np.ndarray | None) -> None:
        taught = taught.reshape(-1, 3)
        self.rec.log(
            ent.TAUGHT,
            rr.Points3D(
                taught, radii=0.005, colors=[_rgb(0xFF3C3C)] * len(taught), labels=[str(i) for i in range(len(taught))]
            ),
        )
        if len(taught) > 1:
            self.rec.log(f"{ent.TAUGHT}/polyline", rr.LineStrips3D([taught], colors=[_rgb(0xFF3C3C)], radii=0.001))
        if planned is not None and len(planned) > 1:
            self.rec.log(ent.PLANNED, rr.LineStrips3D([planned.reshape(-1, 3)], colors=[_rgb(0xFFC800)], radii=0.0015))

    # --- mobile manipulation -------------------------------------------------------------

    def occupancy_grid(self, occupied: np.ndarray, resolution_m: float, origin_m: tuple[float, float]) -> None:
        rows, cols = np.nonzero(occupied)
        centres = np.column_stack(
            [
                origin_m[0] + (cols + 0.5) * resolution_m,
                origin_m[1] + (rows + 0.5) * resolution_m,
                np.full(len(rows), 0.005),
            ]
        )
        half = [resolution_m / 2, resolution_m / 2, 0.005]
        self.rec.log(
            ent.OCCUPANCY,
            rr.Boxes3D(
                centers=centres,
                half_sizes=[half] * len(centres),
                colors=[[90, 90, 90]] * len(centres),
                fill_mode="solid",
            ),
        )

    def stand_point(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        tip = [x_m + 0.15 * math.cos(yaw_rad), y_m + 0.15 * math.sin(yaw_rad), 0.01]
        self.rec.log(
            ent.STAND_POINT,
            rr.Arrows3D(
                origins=[[x_m, y_m, 0.01]],
                vectors=[np.subtract(tip, [x_m, y_m, 0.01])],
                colors=[_rgb(0xAA44FF)],
                labels=["stand point"],
            ),
        )

    def base_route(self, waypoints: np.ndarray) -> None:
        xy = waypoints.reshape(len(waypoints), -1)[:, :2]
        route = np.column_stack([xy, np.full(len(xy), 0.01)])
        self.rec.log(ent.ROUTE, rr.LineStrips3D([route], colors=[_rgb(0x00CCCC)], radii=0.004))

    # --- layout --------------------------------------------------------------------------

    def blueprint(self, cameras: tuple[str, ...]) -> None:
        self.rec.send_blueprint(farside_blueprint(cameras), make_active=True, make_default=True)
