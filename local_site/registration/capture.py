"""One registration stop: wait until the arm is still, then pair what the cameras see with FK.

The pairing is by sim time, so it cannot mix up moments: a frame counts only if it was
rendered after the arm settled, and its base-frame marker position is the forward
kinematics of the arm state measured at that frame's own sim time (and that state must
itself be still). Several frames are averaged per stop to beat the depth noise.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.messages import ArmState
from common.robot_model import ArmKinematics
from local_site.registration.marker import MarkerConfig, MarkerError, find_marker
from local_site.rgbd_stream import RgbdFrame

# Arm states are published every 10 ms; a frame's state must be this close in sim time.
_MAX_STATE_GAP_S = 0.011
# Frames whose marker lies this far from the median of the stop's frames are dropped.
_FRAME_OUTLIER_M = 0.003


class FrameSource(Protocol):
    def next(self, timeout_s: float = 1.0) -> RgbdFrame | None: ...


class CaptureConfig(Protocol):
    settle_tolerance_rad: float
    settle_velocity_rad_s: float
    settle_hold_s: float
    settle_timeout_s: float
    frames_per_stop: int
    min_frames_per_stop: int
    frame_timeout_s: float
    marker: MarkerConfig


class StopFailed(RuntimeError):
    """The arm never came to rest at a stop."""


@dataclass
class StopCapture:
    index: int
    q_rad: np.ndarray  # the commanded stop
    in_base_m: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> marker from FK
    in_camera_m: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> marker seen
    failures: dict[str, str] = field(default_factory=dict)  # camera -> why it has no pair


class ArmHistory:
    """The last few seconds of arm states, appended from Zenoh's thread, read from the run's."""

    def __init__(self, maxlen: int = 1000) -> None:  # 10 s at 100 Hz
        self._states: collections.deque[ArmState] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def append(self, state: ArmState) -> None:
        with self._lock:
            self._states.append(state)

    def latest(self) -> ArmState | None:
        with self._lock:
            return self._states[-1] if self._states else None

    def at(self, sim_time_s: float) -> ArmState | None:
        """The state published closest to ``sim_time_s``, if one is within one period."""
        with self._lock:
            recent = list(self._states)[-300:]  # the last ~3 s are plenty
        if not recent:
            return None
        best = min(recent, key=lambda s: abs(s.sim_time_s - sim_time_s))
        return best if abs(best.sim_time_s - sim_time_s) <= _MAX_STATE_GAP_S else None


def _still(state: ArmState, q_rad: np.ndarray | None, config: CaptureConfig) -> bool:
    near = q_rad is None or float(np.max(np.abs(state.position_rad - q_rad))) < config.settle_tolerance_rad
    return near and float(np.max(np.abs(state.velocity_rad_s))) < config.settle_velocity_rad_s


def wait_still(arm_history: ArmHistory, q_rad: np.ndarray, config: CaptureConfig, stop: threading.Event) -> float:
    """Sim time at which the arm has been at ``q_rad`` and still for ``settle_hold_s``."""
    deadline = time.monotonic() + config.settle_timeout_s
    still_since_s: float | None = None
    while time.monotonic() < deadline and not stop.is_set():
        state = arm_history.latest()
        if state is not None and _still(state, q_rad, config):
            still_since_s = state.sim_time_s if still_since_s is None else still_since_s
            if state.sim_time_s - still_since_s >= config.settle_hold_s:
                return state.sim_time_s
        elif state is not None:
            still_since_s = None
        time.sleep(0.01)
    if stop.is_set():
        raise StopFailed("the registration service is shutting down")
    raise StopFailed(f"the arm was not still at its stop within {config.settle_timeout_s} s")


def _consistent(points: np.ndarray) -> np.ndarray:
    """Mask of the detections within _FRAME_OUTLIER_M of the stop's median detection."""
    close = np.linalg.norm(points - np.median(points, axis=0), axis=1) <= _FRAME_OUTLIER_M
    return close if close.any() else np.ones(len(points), dtype=bool)


def _capture_camera(
    capture: StopCapture,
    camera: str,
    source: FrameSource,
    *,
    settled_s: float,
    kin: ArmKinematics,
    arm_history: ArmHistory,
    config: CaptureConfig,
    stop: threading.Event,
) -> None:
    in_base, in_camera = [], []
    problems: collections.Counter[str] = collections.Counter()
    deadline = time.monotonic() + config.frame_timeout_s
    while len(in_camera) + sum(problems.values()) < config.frames_per_stop and time.monotonic() < deadline:
        if stop.is_set():
            return
        frame = source.next(timeout_s=max(0.01, deadline - time.monotonic()))
        if frame is None or frame.sim_time_s <= settled_s:
            continue  # rendered before the arm was known to be still
        state = arm_history.at(frame.sim_time_s)
        if state is None or not _still(state, None, config):
            problems["arm moving (or no arm state) at the frame's time"] += 1
            continue
        try:
            detection = find_marker(frame.rgb, frame.depth_m, frame.intrinsics, config.marker)
        except MarkerError as exc:
            problems[f"{exc.cause}: {exc}"] += 1
            continue
        in_camera.append(detection.centre_in_camera_m)
        in_base.append(kin.marker_in_base(state.position_rad))
    if len(in_camera) >= config.min_frames_per_stop:
        keep = _consistent(np.array(in_camera))  # same frames on both sides: pairs stay pairs
        capture.in_base_m[camera] = np.array(in_base)[keep].mean(axis=0)
        capture.in_camera_m[camera] = np.array(in_camera)[keep].mean(axis=0)
        return
    seen = len(in_camera) + sum(problems.values())
    why = (
        problems.most_common(1)[0][0]
        if problems
        else f"no frame after the arm settled within {config.frame_timeout_s} s"
    )
    capture.failures[camera] = f"marker measured in {len(in_camera)} of {seen} frames ({why})"


def capture_stop(
    index: int,
    q_rad: np.ndarray,
    *,
    sources: dict[str, FrameSource],
    kin: ArmKinematics,
    arm_history: ArmHistory,
    config: CaptureConfig,
    stop: threading.Event,
) -> StopCapture:
    """Wait until the arm rests at ``q_rad``, then measure the marker in every camera."""
    settled_s = wait_still(arm_history, q_rad, config, stop)
    capture = StopCapture(index=index, q_rad=np.asarray(q_rad, dtype=float).copy())
    for camera, source in sources.items():
        _capture_camera(
            capture, camera, source, settled_s=settled_s, kin=kin, arm_history=arm_history, config=config, stop=stop
        )
    return capture
