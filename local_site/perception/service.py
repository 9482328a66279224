"""Perception service: objects seen by the overhead RGB-D camera, tracked, published.

Listens:   camera/<camera>/{color,depth,info} (newest only), base/odom.
Does:      calibrates the camera once from the surveyed floor markers (retrying on each
           frame until it fits; the one calibration of the overhead camera), then per frame: colour + depth detection, tracking with
           stable ids; the base's pose fitted in the depth (base_pose.py), searched near
           the odometry pose moved by the last good fit's correction.
Publishes: perception/objects (ObjectList: ids, labels, world and base positions), per frame;
           perception/base_pose (BasePose, ok or refused with the reason), per frame;
           perception/calibration (FloorCalibration), every 2 s once calibrated (planning
           builds its floor map on it).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from common.messages import BasePose, ObjectList, Odometry
from common.node import Node
from common.service_main import run_service
from common.transforms import compose_planar, invert, planar_pose, transform_points
from local_site.perception.base_pose import BasePoseConfig, base_pose_from_depth, world_from_odom_of
from local_site.perception.calibration import CalibrationError, OverheadCalibration, calibrate
from local_site.perception.detector import ColourDepthDetector
from local_site.perception.tracker import Tracker
from local_site.rgbd_stream import RgbdStream

Ranges = tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...]
# OpenCV HSV (H 0..179); red wraps around 0.
DEFAULT_CLASSES: dict[str, list] = {
    "red": [[[0, 120, 70], [6, 255, 255]], [[174, 120, 70], [179, 255, 255]]],
    "yellow": [[[22, 120, 70], [34, 255, 255]]],
    "green": [[[45, 120, 70], [75, 255, 255]]],
    "magenta": [[[140, 120, 70], [165, 255, 255]]],
    "box": [[[105, 120, 60], [125, 255, 255]]],
}
CALIBRATION_REPEAT_S = 2.0
MARKERS_XY_M = ((-0.5, -1.2), (3.0, -1.25), (3.1, 1.2), (-0.6, 1.0))  # as surveyed on the remote site
MARKER_HSV: Ranges = (((80, 150, 100), (100, 255, 255)),)


@dataclass(frozen=True)
class PerceptionConfig:
    camera: str = "overhead"
    classes: dict[str, list] = field(default_factory=lambda: dict(DEFAULT_CLASSES))
    markers_xy_m: tuple[tuple[float, float], ...] = MARKERS_XY_M
    marker_hsv: Ranges = MARKER_HSV
    gate_m: float = 0.08
    max_misses: int = 30
    base_pose: BasePoseConfig = BasePoseConfig()

    def __post_init__(self) -> None:
        if len(self.markers_xy_m) < 4:
            raise ValueError("the overhead calibration needs >= 4 surveyed floor markers")


def calibrate_from_stream(
    node: Node, stream: RgbdStream, config: PerceptionConfig, stop: threading.Event
) -> tuple[OverheadCalibration | None, object]:
    """Frames until the markers fit (or stop); (calibration, last frame). Logs the first failure once."""
    logged = False
    while not stop.is_set():
        frame = stream.next(timeout_s=1.0)
        if frame is None:
            continue
        try:
            cal = calibrate(frame.rgb, frame.intrinsics, config.markers_xy_m, config.marker_hsv)
        except CalibrationError as exc:
            if not logged:
                node.log.warning("overhead calibration: %s; retrying on each frame", exc)
                logged = True
            continue
        node.log.info(
            "overhead camera calibrated from %d floor markers: %.2f px rms, camera at (%.3f, %.3f, %.3f)",
            len(config.markers_xy_m),
            cal.rms_px,
            *cal.world_from_camera[:3, 3],
        )
        return cal, frame
    return None, None


class PerceptionService:
    def __init__(self, node: Node, config: PerceptionConfig) -> None:
        self.node, self.config = node, config
        self.stream = RgbdStream(node, config.camera)
        self.detector = ColourDepthDetector({k: [tuple(map(tuple, r)) for r in v] for k, v in config.classes.items()})
        self.tracker = Tracker(gate_m=config.gate_m, max_misses=config.max_misses)
        self.odom = node.latest(node.keys.base_odom, Odometry)
        self._pose = np.zeros(3)
        self._world_from_odom = np.zeros(3)  # from the last good base fit: where to search next
        self.out = node.publisher(node.keys.perception_objects)
        self.base_out = node.publisher(node.keys.perception_base_pose)
        self.calibration_out = node.publisher(node.keys.perception_calibration)
        self.fits = {"ok": 0, "refused": 0}
        self._last_fit_ok = True
        self._have_odom = False

    def run(self, stop: threading.Event) -> None:
        cal, frame = calibrate_from_stream(self.node, self.stream, self.config, stop)
        published_s = -math.inf
        while not stop.is_set() and cal is not None:
            if time.monotonic() - published_s >= CALIBRATION_REPEAT_S:  # for whoever joins later
                self.calibration_out.put(cal.to_message(self.config.camera))
                published_s = time.monotonic()
            if frame is not None:
                self.process(frame, cal)
            frame = self.stream.next(timeout_s=1.0)
        self.stream.close()

    def process(self, frame, cal: OverheadCalibration) -> None:  # frame: RgbdFrame
        odom = self.odom.take()
        if odom is not None:
            self._pose, self._have_odom = np.array([odom.x_m, odom.y_m, odom.yaw_rad]), True
        detections = self.detector.detect(frame.rgb, frame.depth_m, frame.intrinsics, cal.world_from_camera)
        tracks = self.tracker.update(detections)
        world = np.array([t.position_in_world_m for t in tracks]).reshape(-1, 3)
        base = transform_points(invert(planar_pose(*self._pose)), world) if len(world) else world
        self.node.stats.update({"detections": float(len(detections)), "tracks": float(len(tracks))})
        self.out.put(
            ObjectList(
                camera=self.config.camera,
                frame_sim_time_s=frame.sim_time_s,
                ids=[t.id for t in tracks],
                labels=[t.label for t in tracks],
                positions_in_world_m=world,
                positions_in_base_m=base,
                hits=[t.hits for t in tracks],
                yaws_rad=np.array([t.yaw_rad for t in tracks], float),
                position_std_m=np.array([t.std_m for t in tracks], float),
            )
        )
        if self._have_odom:  # without odometry there is no prediction to search near
            self.base_pose(frame, cal)

    def base_pose(self, frame, cal: OverheadCalibration) -> None:
        """Fit and publish the base's pose. The odometry pose used is the newest, not the one
        at the frame's time: the search radius (0.6 m) covers the motion between them, and
        the planner pairs the fit with the odometry at the frame time itself."""
        predicted = compose_planar(self._world_from_odom, self._pose)
        fit = base_pose_from_depth(
            frame.depth_m, frame.intrinsics, cal.world_from_camera, predicted, self.config.base_pose
        )
        if fit.ok:
            self._world_from_odom = world_from_odom_of(fit.pose, self._pose)
            self.fits["ok"] += 1
        else:
            self.fits["refused"] += 1
            if self._last_fit_ok:  # log when the fits start failing, not every frame
                self.node.log.info("base pose fit refused: %s", fit.reason)
        self._last_fit_ok = fit.ok
        self.node.stats.update(
            {"base_fits_ok": float(self.fits["ok"]), "base_fits_refused": float(self.fits["refused"])}
        )
        self.base_out.put(
            BasePose(
                camera=self.config.camera,
                sim_time_s=frame.sim_time_s,
                ok=fit.ok,
                x_m=fit.x_m,
                y_m=fit.y_m,
                yaw_rad=fit.yaw_rad,
                length_m=fit.length_m,
                width_m=fit.width_m,
                fill=min(fit.fill, 1.5),
                reason=fit.reason[:512],
            )
        )


def main(argv: list[str] | None = None) -> int:
    return run_service(
        argv, PerceptionService, config_type=PerceptionConfig, default_name="perception", default_site="local"
    )


if __name__ == "__main__":
    sys.exit(main())
