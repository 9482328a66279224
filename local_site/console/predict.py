"""The predictive display of time-delayed teleoperation (Bejczy et al. 1990): where the robot
will be once the commands already sent take effect.

One model, used by the console (which draws it over the delayed video, predictive.py) and
by the drive scenario's simulated person (who steers by it). The base: the newest odometry
that came back over the link, played forward through the cmd_vels sent since the one it
reports in force (``Odometry.cmd_vel_stamp_ns``), each taking effect one command delay after
it was sent, reached within the base's acceleration limits. The command delay is measured
from the same odometry: its stamp minus the stamp of the cmd_vel it first applies.

Pure maths and a small thread-safe record of what was sent and heard; no I/O.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.messages import Odometry
from common.robot_model import ArmKinematics
from common.stats import Window
from common.transforms import planar_pose, transform_points

ACCEL_M_S2, ANGULAR_ACCEL_RAD_S2 = 0.5, 1.0  # the base's envelope (remote_site/base_limits.py), as its manual states
FOOTPRINT_HALF_M = (0.29, 0.19)  # the youBot base, 0.58 x 0.38 m
# The arm drawn as its chain: the mount, each link's origin, the tool (frames of the shared model).
ARM_FRAMES = ("arm_base", "arm_link_2", "arm_link_3", "arm_link_4", "arm_link_5", "ee")
SENT_KEPT = 400  # 20 s of cmd_vels at 20 Hz: far longer than any link's delay
REST_S = 0.8 / ACCEL_M_S2 + 0.1  # the longest stop from the base's top speed (its 1 rad/s turn stops sooner)


def predict_pose(
    pose: np.ndarray,
    applied: np.ndarray,
    sent: list[tuple[float, np.ndarray]],
    from_s: float,
    to_s: float,
    delay_s: float,
    dt_s: float = 0.01,
) -> np.ndarray:
    """Where the base will be at ``to_s``: from ``pose`` (x, y, yaw) and the twist it applied
    at ``from_s`` (its odometry's time), playing forward the commands ``sent`` (send time,
    base-frame twist; oldest first), each taking effect ``delay_s`` after it was sent,
    reached within the base's acceleration limits."""
    x, y, yaw = (float(v) for v in pose)
    v = np.array(applied, float)
    t = from_s
    k = 0
    wanted = np.array(applied, float)
    while t < to_s:
        while k < len(sent) and sent[k][0] + delay_s <= t:
            wanted = sent[k][1]
            k += 1
        dv = wanted[:2] - v[:2]
        n = float(np.hypot(*dv))
        step = ACCEL_M_S2 * dt_s
        v[:2] += dv if n <= step else dv * (step / n)
        v[2] += float(np.clip(wanted[2] - v[2], -ANGULAR_ACCEL_RAD_S2 * dt_s, ANGULAR_ACCEL_RAD_S2 * dt_s))
        c, s_ = math.cos(yaw), math.sin(yaw)
        x, y, yaw = x + (c * v[0] - s_ * v[1]) * dt_s, y + (s_ * v[0] + c * v[1]) * dt_s, yaw + v[2] * dt_s
        t += dt_s
    return np.array([x, y, yaw])


@dataclass(frozen=True)
class BasePrediction:
    seen: np.ndarray  # (x, y, yaw) odometry frame: the newest odometry, as late as the link makes it
    predicted: np.ndarray  # (x, y, yaw) odometry frame: once a command sent now takes effect
    rest: np.ndarray  # (x, y, yaw) odometry frame: where it comes to rest if a stop is sent now
    seen_age_s: float  # how old the odometry is (its stamp to now)
    command_delay_s: float  # a command's one-way delay used (sent -> applied at the base)
    pending: int  # commands sent that the odometry does not show applied yet


class BasePredictor:
    """What this client sent on base/cmd_vel and what the base's odometry says back."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sent: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=SENT_KEPT)
        self._odom: Odometry | None = None
        self._applied_stamp_ns = 0
        self.command_delay_ms = Window(50)  # one way, sent -> first base tick applying it

    def sent(self, sent_s: float, twist: Sequence[float]) -> None:
        """A cmd_vel this client sent at ``sent_s`` (wall clock, s), as (vx, vy, wz)."""
        with self._lock:
            self._sent.append((sent_s, np.asarray(twist, float)))

    def on_odom(self, msg: Odometry) -> None:
        with self._lock:
            self._odom = msg
            stamp = msg.cmd_vel_stamp_ns
            if stamp and stamp != self._applied_stamp_ns:  # the first tick applying this cmd_vel
                self._applied_stamp_ns = stamp
                if self._sent and self._sent[0][0] * 1e9 <= stamp:  # one of ours
                    self.command_delay_ms.add(max(0.0, (msg.stamp_ns - stamp) / 1e6))

    def delay_s(self) -> float | None:
        """The measured one-way command delay (median of the recent ones), or None."""
        (p50,) = self.command_delay_ms.percentiles(50)
        return p50 / 1000.0 if math.isfinite(p50) else None

    def predict(self, now_s: float, *, delay_s: float | None = None) -> BasePrediction | None:
        """Where the base will be once a command sent at ``now_s`` (wall clock) takes effect;
        None before any odometry. ``delay_s`` overrides the measured command delay."""
        with self._lock:
            odom = self._odom
            if odom is None:
                return None
            odom_s = odom.stamp_ns / 1e9
            # What the odometry shows in force is applied; later ones are still on the way.
            applied_s = odom.cmd_vel_stamp_ns / 1e9
            in_force = [c for c in self._sent if c[0] <= applied_s][-1:]
            pending = [c for c in self._sent if c[0] > applied_s]
        if delay_s is None:
            delay_s = self.delay_s()
        if delay_s is None:  # nothing measured yet: a command is at least as late as the state
            delay_s = max(0.0, now_s - odom_s)
        seen = np.array([odom.x_m, odom.y_m, odom.yaw_rad])
        if not pending and not np.any(odom.commanded) and not (in_force and np.any(in_force[0][1])):
            return BasePrediction(seen, seen, seen, now_s - odom_s, delay_s, 0)  # at rest, told to stay
        plan = [(odom_s - delay_s - 1e-6, in_force[0][1])] if in_force else []
        predicted = predict_pose(seen, odom.commanded, plan + pending, odom_s, now_s + delay_s, delay_s)
        stop = [(max(now_s, pending[-1][0] if pending else now_s), np.zeros(3))]
        rest = predict_pose(seen, odom.commanded, plan + pending + stop, odom_s, now_s + delay_s + REST_S, delay_s)
        return BasePrediction(seen, predicted, rest, now_s - odom_s, delay_s, len(pending))


def footprint_in_odom(pose: Sequence[float]) -> np.ndarray:
    """(4, 3) the base's footprint corners on the floor (odometry frame) at ``pose``."""
    hx, hy = FOOTPRINT_HALF_M
    corners = np.array([[hx, hy, 0.0], [hx, -hy, 0.0], [-hx, -hy, 0.0], [-hx, hy, 0.0]])
    return transform_points(planar_pose(*pose), corners)


def arm_in_odom(kinematics: ArmKinematics, q_rad: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    """(len(ARM_FRAMES), 3) the arm's chain, mount to tool, at joints ``q_rad`` on a base at ``pose``."""
    in_base = np.array([kinematics.frame_in_base(q_rad, f)[:3, 3] for f in ARM_FRAMES])
    return transform_points(planar_pose(*pose), in_base)
