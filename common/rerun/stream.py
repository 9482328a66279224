"""The Rerun side of one farside process: a recording handle behind a bounded buffer.

Every service gets one ``RerunLog`` (``node.rerun``). Its methods only enqueue; a worker
thread builds the archetypes and hands them to the SDK, so logging never stalls a service.
The buffer is bounded: when it is full the oldest item is dropped and counted (the count
shows in the service's health stats). Each item carries its own time, the sim time of the
frame or state and the wall-clock stamp of the message, never the time it was logged.
With mode ``off`` nothing is started and rerun is never imported: every call returns at once.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.camera_model import PinholeIntrinsics
from common.messages import ArmState, CameraInfo, Odometry, RegistrationResult
from common.rerun.spec import RerunSpec

log = logging.getLogger("farside.rerun")

FLUSH_PERIOD_S = 1.0
FLUSH_TIMEOUT_S = 1.5


@dataclass(frozen=True)
class RerunRates:
    """How often each kind of data is logged at most (the streams run faster)."""

    # Each logged item costs its process ~0.4-0.6 ms of CPU plus the SDK's encoding: at these
    # rates the whole run spends a few % of a core on Rerun (measured; see common/rerun/README.md).
    image_hz: float = 5.0  # colour and depth: the JPEG + 160x120 depth each
    state_hz: float = 10.0  # arm pose (the links, batched per shape type), odometry
    cloud_hz: float = 1.0  # depth point cloud in the base frame
    depth_stride: int = 4  # depth logged downsampled by this


@dataclass
class _Item:
    kind: str  # a method of common.rerun.scene.Scene
    args: tuple[Any, ...]
    sim_time_s: float | None
    stamp_ns: int | None


class RerunLog:
    """Non-blocking, bounded logging into the shared recording. Close it (or ``with``) to flush."""

    def __init__(
        self,
        spec: RerunSpec,
        *,
        process: str = "",
        queue_size: int = 512,
        rates: RerunRates = RerunRates(),
        strict: bool = False,
        start: bool = True,
    ) -> None:
        self.spec, self.process, self.rates, self.strict = spec, process, rates, strict
        self.enabled = spec.enabled
        self._queue: collections.deque[_Item] = collections.deque(maxlen=max(1, queue_size))
        self._cond = threading.Condition()
        self._next_s: dict[str, float] = {}
        self._closed = False
        self._closed_s = self._drain_s = 0.0
        self._scene: Any = None  # common.rerun.scene.Scene, once open
        self.submitted = self.dropped = self.logged = self.errors = 0
        self._worker: threading.Thread | None = None
        self.path: Path | None = None  # the file this process writes, in save mode
        if self.enabled and start:
            self._open()
        if self.enabled and start:
            self._worker = threading.Thread(target=self._run, name=f"rerun-{process or 'log'}", daemon=True)
            self._worker.start()

    @classmethod
    def off(cls) -> RerunLog:
        return cls(RerunSpec())

    # --- what services log (each returns at once) ----------------------------------------

    def camera_info(self, info: CameraInfo) -> None:
        """The pinhole of a camera; logged once (static)."""
        if self._due(f"info/{info.camera}", 0.0, once=True):
            self._put(_Item("camera_info", (info, self.rates.depth_stride), None, None))

    def camera_frame(
        self, camera: str, jpeg: bytes | None, depth_mm: np.ndarray | None, *, sim_time_s: float, capture_ns: int
    ) -> None:
        """Colour as the JPEG we already have (None: the colour goes as video, ``camera_video``);
        depth downsampled (16-bit mm), None when the frame went without depth (the depth runs
        at its own, lower rate)."""
        if (jpeg is not None or depth_mm is not None) and self._due(f"frame/{camera}", self.rates.image_hz):
            self._put(_Item("camera_frame", (camera, jpeg, depth_mm, self.rates.depth_stride), sim_time_s, capture_ns))

    def camera_video(self, camera: str, sample: bytes, keyframe: bool, *, sim_time_s: float, capture_ns: int) -> None:
        """One H.264 access unit as sent, never thinned (a picture refers to those before it);
        the viewer decodes it. One dropped from a full buffer spoils the video until the next keyframe."""
        if self.enabled:
            self._put(_Item("camera_video", (camera, sample, keyframe), sim_time_s, capture_ns))

    def arm_state(self, msg: ArmState) -> None:
        """Joints as time series, the robot's links posed in 3D, and the executed tool path."""
        if self._due("arm", self.rates.state_hz):
            self._put(_Item("arm_state", (msg,), msg.sim_time_s, msg.stamp_ns or time.time_ns()))

    def odometry(self, msg: Odometry) -> None:
        """The base pose on the floor."""
        if self._due("odom", self.rates.state_hz):
            self._put(_Item("odometry", (msg,), msg.sim_time_s, msg.stamp_ns or time.time_ns()))

    def scalars(
        self, group: str, values: dict[str, float], *, sim_time_s: float | None = None, stamp_ns: int | None = None
    ) -> None:
        """Time series ``stats/<group>/<name>`` (latency, fps, loss, round trip, link...)."""
        if self.enabled:
            self._put(_Item("scalars", (group, dict(values)), sim_time_s, stamp_ns or time.time_ns()))

    def registration(self, result: RegistrationResult, *, world_from_base: np.ndarray | None = None) -> None:
        """The camera's pose (once registered), the marker pairs and their residuals."""
        if self.enabled:
            self._put(
                _Item(
                    "registration",
                    (result, world_from_base),
                    result.sim_time_s or None,
                    result.stamp_ns or time.time_ns(),
                )
            )

    def taught_path(
        self,
        taught_in_base_m: np.ndarray,
        planned_in_base_m: np.ndarray | None = None,
        *,
        sim_time_s: float | None = None,
    ) -> None:
        if self.enabled:
            planned = None if planned_in_base_m is None else np.array(planned_in_base_m)
            self._put(_Item("taught_path", (np.array(taught_in_base_m), planned), sim_time_s, time.time_ns()))

    def preview(self, camera: str, jpeg: bytes, *, sim_time_s: float, capture_ns: int) -> None:
        """The AR preview image (already a JPEG)."""
        if self._due(f"preview/{camera}", self.rates.image_hz):
            self._put(_Item("preview", (camera, jpeg), sim_time_s, capture_ns))

    def point_cloud(
        self,
        camera: str,
        depth_m: np.ndarray,
        intrinsics: PinholeIntrinsics,
        base_from_camera: np.ndarray,
        *,
        sim_time_s: float,
        capture_ns: int,
    ) -> None:
        """The depth as points in the base frame (computed on the worker)."""
        if self._due(f"cloud/{camera}", self.rates.cloud_hz):
            args = (camera, depth_m, intrinsics, np.array(base_from_camera), self.rates.depth_stride)
            self._put(_Item("point_cloud", args, sim_time_s, capture_ns))

    # For the mobile-manipulation work: the map and the base's plan, in the odometry frame.
    def occupancy_grid(
        self,
        occupied: np.ndarray,
        *,
        resolution_m: float,
        origin_m: tuple[float, float],
        sim_time_s: float | None = None,
    ) -> None:
        """(H, W) bool/uint8 grid, row = y, column = x, cell (0, 0) at ``origin_m``."""
        if self.enabled:
            args = (np.array(occupied), float(resolution_m), tuple(origin_m))
            self._put(_Item("occupancy_grid", args, sim_time_s, time.time_ns()))

    def stand_point(self, x_m: float, y_m: float, yaw_rad: float, *, sim_time_s: float | None = None) -> None:
        if self.enabled:
            self._put(_Item("stand_point", (float(x_m), float(y_m), float(yaw_rad)), sim_time_s, time.time_ns()))

    def base_route(self, waypoints_m: np.ndarray, *, sim_time_s: float | None = None) -> None:
        """(N, 2) or (N, 3) route waypoints on the floor."""
        if self.enabled:
            self._put(_Item("base_route", (np.array(waypoints_m),), sim_time_s, time.time_ns()))

    def blueprint(self, cameras: tuple[str, ...]) -> None:
        """Send the layout (launchers only, once)."""
        if self.enabled:
            self._put(_Item("blueprint", (tuple(cameras),), None, None))

    # --- health --------------------------------------------------------------------------

    def stats(self) -> dict[str, float]:
        if not self.enabled:
            return {}
        return {
            "rerun_dropped": float(self.dropped),
            "rerun_logged": float(self.logged),
            "rerun_queued": float(len(self._queue)),
            "rerun_errors": float(self.errors),
        }

    # --- the buffer ----------------------------------------------------------------------

    def _due(self, key: str, rate_hz: float, *, once: bool = False) -> bool:
        """Rate gate per stream: a stream faster than its rate is thinned before queueing."""
        if not self.enabled:
            return False
        now = time.monotonic()
        with self._cond:
            nxt = self._next_s.get(key, -1.0)
            if now < nxt or (once and nxt >= 0):
                return False
            if once:
                self._next_s[key] = float("inf")
            else:  # on schedule: keep the cadence; late: restart from now (no burst to catch up)
                period = 1.0 / rate_hz
                self._next_s[key] = (nxt if now - nxt < period else now) + period
            return True

    def _put(self, item: _Item) -> None:
        with self._cond:
            if self._closed:
                return
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1  # the deque drops its oldest on append
            self._queue.append(item)
            self.submitted += 1
            self._cond.notify()

    def _take(self) -> _Item | None:
        """The next item; None when closed and drained, or when the drain budget is spent."""
        with self._cond:
            while not self._queue and not self._closed:
                self._cond.wait(0.5)
            if self._closed and time.monotonic() > self._closed_s + self._drain_s:
                self.dropped += len(self._queue)  # stopping: what is left is lost, and counted
                self._queue.clear()
            return self._queue.popleft() if self._queue else None

    # --- the worker ----------------------------------------------------------------------

    def _open(self) -> None:
        """Import rerun and open the sink in the constructor, before the service runs: on the
        worker, this start-up work (~0.5 s of CPU) competed for the GIL with the physics loop."""
        from common.rerun.scene import Scene, open_recording  # rerun is imported only here

        try:
            rec, self.path = open_recording(self.spec, process=self.process, strict=self.strict)
        except Exception as exc:  # a bad path or URL must not take the service down
            log.error("rerun: cannot open the recording (%s): logging disabled for %s", exc, self.process)
            self.enabled = False
            return
        self._scene = Scene(rec)

    def _run(self) -> None:
        scene = self._scene
        rec = scene.rec
        first_error = True
        next_flush_s = time.monotonic() + FLUSH_PERIOD_S
        while True:
            item = self._take()
            if item is None:
                break
            if time.monotonic() >= next_flush_s:  # start a flush, do not wait: a killed process loses ~1 s
                next_flush_s = time.monotonic() + FLUSH_PERIOD_S
                rec.flush(timeout_sec=0)
            try:
                scene.apply(item.kind, item.args, sim_time_s=item.sim_time_s, stamp_ns=item.stamp_ns)
                self.logged += 1
            except Exception:
                self.errors += 1
                if first_error:  # logged once; the rest counted
                    log.exception("rerun: logging %s failed (further failures counted)", item.kind)
                    first_error = False
        try:
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            rec.disconnect()
        except (RuntimeError, TimeoutError) as exc:  # e.g. the viewer never came: what was queued for it is lost
            log.warning("rerun: could not flush the recording of %s: %s", self.process, exc)

    def close(self, drain_s: float = 1.5) -> None:
        """Log what is queued for up to ``drain_s`` (the rest is dropped), flush, close the
        recording. Bounded, so a stopping service stays within its supervisor's grace period."""
        with self._cond:
            self._closed, self._closed_s, self._drain_s = True, time.monotonic(), drain_s
            self._cond.notify_all()
        if self._worker is not None:
            timeout_s = drain_s + FLUSH_TIMEOUT_S + 1.0
            self._worker.join(timeout_s)
            if self._worker.is_alive():
                log.warning("rerun: %d items still queued after %.0f s; the rest is lost", len(self._queue), timeout_s)

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rerun_log_for(spec: RerunSpec, *, site: str, name: str, **kwargs: Any) -> RerunLog:
    """A service's RerunLog; its part file (save mode) is named after the process."""
    return RerunLog(spec, process=f"{site}-{name}-{os.getpid()}", **kwargs)
