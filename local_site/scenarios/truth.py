"""Ground truth for scenario operators and scoring (never for services)."""

from __future__ import annotations

import threading

import numpy as np

from common.camera_model import PinholeIntrinsics, intrinsics_from_fovy
from common.messages import SimTruth
from common.node import Node, wait_for
from common.transforms import invert, planar_pose


class TruthView:
    """The newest SimTruth, with the frames scoring needs."""

    def __init__(self, node: Node) -> None:
        self._lock = threading.Lock()
        self.latest: SimTruth | None = None
        node.subscribe(node.keys.sim_truth, SimTruth, self._on_truth)

    def _on_truth(self, msg: SimTruth) -> None:
        with self._lock:
            self.latest = msg

    def wait(self, timeout_s: float = 10.0) -> SimTruth:
        if not wait_for(lambda: self.latest is not None, timeout_s):
            raise TimeoutError("no ground truth from the simulator")
        return self.latest

    def world_from_base(self) -> np.ndarray:
        x, y, yaw = self.wait().base_pose
        return planar_pose(x, y, yaw)

    def base_from_camera(self, camera: str) -> np.ndarray:
        truth = self.wait()
        world_from_camera = truth.world_from_cameras[truth.camera_names.index(camera)]
        return invert(self.world_from_base()) @ world_from_camera

    def intrinsics(self, camera: str, width: int, height: int) -> PinholeIntrinsics:
        """The camera's true intrinsics (the render's), whatever its CameraInfo reports."""
        truth = self.wait()
        return intrinsics_from_fovy(width, height, float(truth.camera_fovy_deg[truth.camera_names.index(camera)]))

    def box_in_base(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(base_from_box 4x4, half sizes) of a static box of the world."""
        truth = self.wait()
        i = truth.box_names.index(name)
        return invert(self.world_from_base()) @ truth.world_from_boxes[i], truth.box_half_sizes_m[i]
