"""The base's world pose: odometry corrected by the overhead camera's fits of the base.

The base follows its routes by odometry, which drifts; the planner plans in the world
(the overhead camera's frame, fixed by the floor markers). ``world_from_odom`` (planar,
identity until a camera fit arrives) links the two: each good fit of the base
(perception/base_pose) is paired with the odometry pose at the same simulated time (a
short history of base/odom, as a frame is older than the newest odometry) and moves the
correction a little (``update_world_from_odom``: low-pass, outliers gated). Routes are
re-expressed in the odometry frame when sent; the planner re-sends the rest of a route
when the correction has moved enough since it was sent. Without fits (other scenes, the
base hidden) nothing changes: the correction stays the identity.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.messages import BasePose, Odometry
from common.transforms import compose_planar, invert_planar, planar_pose, transform_points, wrap_angle
from local_site.perception.base_pose import CorrectionConfig, update_world_from_odom, world_from_odom_of


@dataclass(frozen=True)
class PoseCorrectionConfig:
    correction: CorrectionConfig = CorrectionConfig()
    history_s: float = 5.0  # of odometry kept to pair with a frame's time
    max_pair_gap_s: float = 0.05  # an odometry sample farther than this from the frame's time cannot pair with it
    resend_m: float = 0.02  # the correction moved this much since a route was sent: send it again, re-expressed
    resend_rad: float = math.radians(1.0)
    reset_after: int = 3  # this many fits in a row gated, but agreeing with each other: the correction was wrong
    reset_agree_m: float = 0.05  # how well they must agree (consecutive frames differ by the drift between them)
    reset_agree_rad: float = math.radians(3.0)


def route_in_odom(
    odom_from_world: np.ndarray, waypoints_xy: np.ndarray, headings_rad: np.ndarray, goal_yaw_rad: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """A world route (waypoints, segment headings, goal yaw) in the odometry frame."""
    wp = np.asarray(waypoints_xy, float).reshape(-1, 2)
    pts = transform_points(planar_pose(*odom_from_world), np.hstack((wp, np.zeros((len(wp), 1)))))[:, :2]
    turn = float(odom_from_world[2])
    headings = np.array([wrap_angle(h + turn) for h in np.asarray(headings_rad, float).reshape(-1)])
    return pts, headings, wrap_angle(goal_yaw_rad + turn)


def moved(a: np.ndarray, b: np.ndarray, odom_pose: np.ndarray) -> tuple[float, float]:
    """(metres, radians) the base at ``odom_pose`` moves in the world from correction a to b."""
    d = compose_planar(invert_planar(compose_planar(a, odom_pose)), compose_planar(b, odom_pose))
    return float(np.hypot(d[0], d[1])), abs(float(d[2]))


class PoseCorrection:
    """Thread-safe: base/odom and perception/base_pose callbacks feed it, the planner reads it."""

    def __init__(self, config: PoseCorrectionConfig = PoseCorrectionConfig()) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._times: deque[float] = deque()
        self._poses: deque[np.ndarray] = deque()
        self._world_from_odom = np.zeros(3)
        self.counts = {"fits": 0, "used": 0, "gated": 0, "unpaired": 0, "refused": 0, "resets": 0}
        self._gated: list[np.ndarray] = []  # the corrections implied by the fits gated in a row

    @property
    def world_from_odom(self) -> np.ndarray:
        with self._lock:
            return self._world_from_odom.copy()

    def on_odom(self, msg: Odometry) -> None:
        with self._lock:
            if self._times and msg.sim_time_s < self._times[-1]:  # the simulator restarted: the old history is void
                self._times.clear()
                self._poses.clear()
            self._times.append(msg.sim_time_s)
            self._poses.append(np.array([msg.x_m, msg.y_m, msg.yaw_rad]))
            while self._times and self._times[0] < msg.sim_time_s - self.config.history_s:
                self._times.popleft()
                self._poses.popleft()

    def odom_at(self, sim_time_s: float) -> np.ndarray | None:
        """The odometry pose nearest ``sim_time_s``, None if none is within ``max_pair_gap_s``."""
        with self._lock:
            times = list(self._times)
            if not times:
                return None
            i = bisect.bisect_left(times, sim_time_s)
            best = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - sim_time_s))
            if abs(times[best] - sim_time_s) > self.config.max_pair_gap_s:
                return None
            return self._poses[best].copy()

    def on_fit(self, msg: BasePose) -> str:
        """Use one camera fit; "" if it moved the correction, else why not."""
        self.counts["fits"] += 1
        if not msg.ok:
            self.counts["refused"] += 1
            return f"refused by perception: {msg.reason}"
        odom = self.odom_at(msg.sim_time_s)
        if odom is None:
            self.counts["unpaired"] += 1
            return f"no odometry within {self.config.max_pair_gap_s:.2f} s of the frame at {msg.sim_time_s:.2f} s"
        fit = (msg.x_m, msg.y_m, msg.yaw_rad)
        with self._lock:
            new, why = update_world_from_odom(self._world_from_odom, fit, odom, self.config.correction)
            self._world_from_odom = new
            if why:
                why = self._reset_if_consistent(world_from_odom_of(fit, odom), odom, why)
            else:
                self._gated.clear()
        self.counts["gated" if why else "used"] += 1
        return why

    def _reset_if_consistent(self, implied: np.ndarray, odom: np.ndarray, why: str) -> str:
        """A gate protects against a bad frame, not against a correction that is itself wrong
        (an odometry origin elsewhere than assumed, a drift faster than the filter follows):
        ``reset_after`` gated fits in a row that agree with each other replace the correction.
        "" if this fit did, else ``why``. (Under the lock.)"""
        cfg = self.config
        agree = all(
            m <= cfg.reset_agree_m and rad <= cfg.reset_agree_rad
            for m, rad in (moved(g, implied, odom) for g in self._gated)
        )
        self._gated = [*self._gated, implied] if agree else [implied]
        if len(self._gated) < self.config.reset_after:
            return why
        self._world_from_odom, self._gated = implied.copy(), []
        self.counts["resets"] += 1
        return ""

    def world_pose(self, odom_pose: np.ndarray) -> np.ndarray:
        """The base's world (x, y, yaw) from its odometry pose."""
        return compose_planar(self.world_from_odom, odom_pose)

    def needs_resend(self, sent_with: np.ndarray, odom_pose: np.ndarray) -> bool:
        """Has the correction moved the base (at ``odom_pose``) enough, since a route was sent
        with ``sent_with``, to send that route again?"""
        m, rad = moved(sent_with, self.world_from_odom, odom_pose)
        return m > self.config.resend_m or rad > self.config.resend_rad
