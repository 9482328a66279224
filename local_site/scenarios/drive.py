"""``farside demo --scenario drive``: a person drives the base through the clutter by hand (issue 13).

The simulated person uses the console exactly as the page does: it logs in, opens the
page's websocket, takes control, and holds and releases the drive keys, sending what
static/teleop.js sends (the held keys' twist at once on every change, then every 50 ms
while held, all zero on release, a heartbeat every 250 ms). It knows the course as a
person watching the overhead camera would (the obstacles and the box, from ground truth
once at the start), picks a way through it, and steers by the odometry the robot sends
back: over the link, so as late as the video. The base keeps its start heading (the
mecanum base strafes), so the way is planned for the footprint at that heading.

Scored against ground truth (sim/truth): reached the marked spot in front of the box,
robot-obstacle contacts, time from the first key to arrival, the driven path. The command
latency is measured per key change: from the input event (the message leaving the "page")
to the base's first control tick that applies the command it became (base/odom carries the
stamp of the cmd_vel in force), on one host's clock.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

from common.messages import BasePose, Odometry, ServiceHealth, SimTruth
from common.node import Node
from common.transforms import planar_of
from local_site.console.predict import FOOTPRINT_HALF_M, BasePredictor
from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.pose_correction import PoseCorrection
from local_site.planning.route import RouteError, plan_route
from local_site.scenarios.runner import Pace, run_scenario

REMOTE = ("driver", "base")
LOCAL = ("console",)
ARENA_M = (-0.8, -1.45, 3.5, 1.45)  # remote_site/scenario_world.py ARENA_M: the course the person sees
BOTTLE_HALF_M = 0.02
GOAL_BEFORE_BOX_M = 0.55  # the marked spot: the base's centre this far before the box, on the box's axis
STREAM_S, HEARTBEAT_S = 0.05, 0.25  # static/teleop.js STREAM_MS, HEARTBEAT_MS
# The keys a person holds for a direction in the base frame (static/teleop.js DRIVE_KEYS).
DRIVE_KEYS = {
    "KeyW": (1, 0, 0),
    "KeyS": (-1, 0, 0),
    "KeyA": (0, 1, 0),
    "KeyD": (0, -1, 0),
    "KeyQ": (0, 0, 1),
    "KeyE": (0, 0, -1),
}


@dataclass(frozen=True)
class DriveConfig:
    report_path: str = ""
    clutter: str = "easy"
    seed: int = 0
    console_token_file: str = ""  # the console's login token (the demo writes it)
    startup_timeout_s: float = 120.0
    drive_timeout_s: float = 240.0
    goal_tolerance_m: float = 0.15
    margin_m: float = 0.07  # the person keeps this far from the obstacles (around the footprint)
    speed_scale: float = 0.45  # the page's speed slider, cruising
    slow_scale: float = 0.2  # near the goal and where it is tight
    lookahead_m: float = 0.2
    heading_tolerance_rad: float = 0.05  # beyond this the person turns back (Q/E)
    predict: bool = True  # steer by the predicted pose (the commands sent, played forward), not the late odometry

    def __post_init__(self) -> None:
        if not 0 < self.slow_scale <= self.speed_scale <= 1:
            raise ValueError("need 0 < slow_scale <= speed_scale <= 1")


def drive_command(held: set[str], scale: float, limits: dict[str, float]) -> dict[str, Any]:
    """What the page sends for the held keys (static/teleop.js driveCommand)."""
    total = np.zeros(3)
    for code in held:
        total += DRIVE_KEYS[code]
    norm = max(1.0, math.hypot(total[0], total[1]))  # a diagonal at the same speed
    linear = scale * limits["max_linear_m_s"]
    return {
        "type": "drive",
        "vx": total[0] / norm * linear,
        "vy": total[1] / norm * linear,
        "wz": float(np.sign(total[2])) * scale * limits["max_angular_rad_s"],
    }


def keys_towards(direction_in_base: np.ndarray, yaw_error_rad: float, tolerance_rad: float) -> set[str]:
    """The keys a person holds to go ``direction`` (x forward, y left): the nearest of the
    eight W/A/S/D combinations, and Q/E to turn back to the heading."""
    held: set[str] = set()
    angle = math.atan2(direction_in_base[1], direction_in_base[0])
    octant = round(angle / (math.pi / 4)) % 8  # 0 = ahead, 2 = left, 4 = back, 6 = right
    if octant in (7, 0, 1):
        held.add("KeyW")
    if octant in (3, 4, 5):
        held.add("KeyS")
    if octant in (1, 2, 3):
        held.add("KeyA")
    if octant in (5, 6, 7):
        held.add("KeyD")
    if yaw_error_rad > tolerance_rad:
        held.add("KeyE")  # turned left of the heading: turn right
    elif yaw_error_rad < -tolerance_rad:
        held.add("KeyQ")
    return held


def course_grid(truth: SimTruth, margin_m: float, resolution_m: float = 0.02) -> OccupancyGrid:
    """Where the base's centre may be at its start heading: each obstacle (and the box) grown
    by the footprint's half sizes and the margin (the footprint is axis-aligned at yaw 0)."""
    boxes = []
    for name, world_from_box, half in zip(truth.box_names, truth.world_from_boxes, truth.box_half_sizes_m):
        if name.startswith("obstacle_"):
            x, y, yaw = planar_of(world_from_box)
            # the rotated box's axis-aligned bounds, then grown by the footprint
            hx = abs(math.cos(yaw)) * half[0] + abs(math.sin(yaw)) * half[1]
            hy = abs(math.sin(yaw)) * half[0] + abs(math.cos(yaw)) * half[1]
            boxes.append(
                (name, (x, y), (hx + FOOTPRINT_HALF_M[0] + margin_m, hy + FOOTPRINT_HALF_M[1] + margin_m), 0.0)
            )
    for name, p in zip(truth.body_names, truth.body_positions_m):  # the bottles: not to be knocked over
        if name.startswith("object_"):
            boxes.append(
                (
                    name,
                    (p[0], p[1]),
                    (BOTTLE_HALF_M + FOOTPRINT_HALF_M[0] + margin_m, BOTTLE_HALF_M + FOOTPRINT_HALF_M[1] + margin_m),
                    0.0,
                )
            )
    return OccupancyGrid.from_boxes(boxes, ARENA_M, resolution_m)


def goal_of(truth: SimTruth) -> np.ndarray:
    """The marked spot in front of the box (world x, y)."""
    x, y, yaw = planar_of(truth.world_from_boxes[truth.box_names.index("obstacle_box_floor")])
    return np.array([x - GOAL_BEFORE_BOX_M * math.cos(yaw), y - GOAL_BEFORE_BOX_M * math.sin(yaw)])


def carrot(path: np.ndarray, xy: np.ndarray, lookahead_m: float) -> tuple[np.ndarray, float]:
    """The point ``lookahead_m`` further along the polyline than the point nearest ``xy``,
    and the path's length left from there."""
    a, b = path[:-1], path[1:]
    ab = b - a
    lengths = np.linalg.norm(ab, axis=1)
    t = np.clip(np.einsum("sk,sk->s", xy - a, ab) / np.maximum(lengths**2, 1e-12), 0, 1)
    nearest = a + t[:, None] * ab
    s = int(np.argmin(np.linalg.norm(nearest - xy, axis=1)))
    along = float(np.sum(lengths[:s]) + t[s] * lengths[s]) + lookahead_m
    cumulative = np.concatenate(([0.0], np.cumsum(lengths)))
    total = float(cumulative[-1])
    if along >= total:
        return path[-1], 0.0
    k = int(np.searchsorted(cumulative, along, side="right") - 1)
    f = (along - cumulative[k]) / max(lengths[k], 1e-12)
    return path[k] + f * ab[k], total - along


@dataclass
class Drive:
    node: Node
    config: DriveConfig
    pace: Pace
    steps: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        keys = self.node.keys
        self.alive: set[str] = set()
        self.truth: SimTruth | None = None
        self.odom: Odometry | None = None
        self.console_port: int | None = None
        self.samples: list[SimTruth] = []
        self.latency_ms: list[float] = []
        self._events: list[int] = []  # input events (time.time_ns) still waiting for their command to apply
        self.predictor = BasePredictor()  # the drive messages sent and the odometry back: the prediction
        # The base as the overhead camera shows it (perception's fits), correcting the odometry's
        # drift as the planner does: the person watches the picture, not only the numbers.
        self.correction = PoseCorrection()
        self._lock = threading.Lock()
        self._recording = threading.Event()
        self.node.watch_liveliness(keys.alive_pattern("*"), self._on_alive)
        self.node.subscribe(keys.sim_truth, SimTruth, self._on_truth)
        self.node.subscribe(keys.base_odom, Odometry, self._on_odom)
        self.node.subscribe(keys.perception_base_pose, BasePose, self.correction.on_fit)
        self.node.subscribe(keys.health("local", "console"), ServiceHealth, self._on_console_health)

    def _on_alive(self, key: str, up: bool) -> None:
        name = "/".join(key.split("/")[-2:])
        (self.alive.add if up else self.alive.discard)(name)

    def _on_truth(self, msg: SimTruth) -> None:
        self.truth = msg
        if self._recording.is_set():
            self.samples.append(msg)

    def _on_console_health(self, msg: ServiceHealth) -> None:
        if msg.stats.get("http_listening") == 1.0:
            self.console_port = int(msg.stats["http_port"])

    def _on_odom(self, msg: Odometry) -> None:
        """An input event's command is applied at the first base tick whose cmd_vel was sent after it."""
        self.odom = msg
        self.predictor.on_odom(msg)
        self.correction.on_odom(msg)
        with self._lock:
            while self._events and msg.cmd_vel_stamp_ns >= self._events[0]:
                self.latency_ms.append((msg.stamp_ns - self._events.pop(0)) / 1e6)

    def fail(self, stage: str, reason: str) -> dict[str, Any]:
        self.node.log.error("drive: %s failed: %s", stage, reason)
        self.steps["failed_stage"], self.steps["reason"] = stage, reason
        return self.report(success=False)

    # --- the person ----------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        cfg = self.config
        wanted = {f"remote/{s}" for s in REMOTE} | {f"local/{s}" for s in LOCAL}
        if not self.pace.wait_for(
            lambda: (
                wanted <= self.alive
                and self.truth is not None
                and self.odom is not None
                and self.console_port is not None
            ),
            cfg.startup_timeout_s,
            period_s=0.1,
        ):
            return self.fail("startup", f"missing: {sorted(wanted - self.alive)}, console port {self.console_port}")
        self.pace.stage = "planning"
        truth = self.truth
        self.start_pose = np.array(truth.base_pose, float)
        self.odom_at_start = np.array([self.odom.x_m, self.odom.y_m, self.odom.yaw_rad])
        self.goal = goal_of(truth)
        try:
            route = plan_route(
                course_grid(truth, cfg.margin_m),
                self.start_pose[:2],
                self.goal,
                robot_radius_m=0.0,
                footprint_m=None,
                clearance_weight=4.0,
                clearance_falloff_m=0.3,
            )
        except RouteError as exc:
            return self.fail("planning", f"no way through the course at margin {cfg.margin_m} m: {exc.reason}")
        self.path = route.waypoints_xy
        self.steps["planned_length_m"] = round(route.length_m, 3)
        self.steps["goal_xy_m"] = [round(float(v), 3) for v in self.goal]
        self.pace.stage = "driving"
        return asyncio.run(self._drive())

    def in_world(self, odom_pose: np.ndarray) -> np.ndarray:
        """An odometry-frame pose (x, y, yaw) in the world, as the person sees the course: by
        the camera's fits of the base once one was used, else from where the base started."""
        if self.correction.counts["used"] or self.correction.counts["resets"]:
            return self.correction.world_pose(np.asarray(odom_pose, float))
        d = np.asarray(odom_pose[:2], float) - self.odom_at_start[:2]
        turn = self.start_pose[2] - self.odom_at_start[2]
        c, s = math.cos(turn), math.sin(turn)
        return np.array(
            [self.start_pose[0] + c * d[0] - s * d[1], self.start_pose[1] + s * d[0] + c * d[1], odom_pose[2] + turn]
        )

    def _at_rest(self) -> bool:
        """The odometry shows the base standing, told to stand, with nothing more on the way."""
        p = self.predictor.predict(time.time())
        return p is not None and p.pending == 0 and not np.any(self.odom.commanded)

    def _seen(self) -> np.ndarray:
        o = self.odom
        return self.in_world(np.array([o.x_m, o.y_m, o.yaw_rad]))

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """The pose the person steers by, and where the base would come to rest if it let go
        now: the seen odometry (as late as the link makes it) for both or, with ``predict``,
        where the drive messages already sent will have put the base once a command sent now
        takes effect, and its stop from there (the predictive display the page draws, predict.py)."""
        if not self.config.predict:
            seen = self._seen()
            return seen, seen
        with self._lock:  # the page's own latency (input event -> applied), not the console's
            delay_s = float(np.median(self.latency_ms[-20:])) / 1000 if self.latency_ms else None
        p = self.predictor.predict(time.time(), delay_s=delay_s)
        return self.in_world(p.predicted), self.in_world(p.rest)

    async def _drive(self) -> dict[str, Any]:
        cfg = self.config
        url = f"http://127.0.0.1:{self.console_port}/"
        token = Path(cfg.console_token_file).read_text().strip()
        jar = aiohttp.CookieJar(unsafe=True)  # the session cookie of a console on 127.0.0.1
        async with aiohttp.ClientSession(cookie_jar=jar) as http:
            async with http.get(url, params={"token": token}, allow_redirects=False) as login:
                if login.status != 303:
                    return self.fail("login", f"the console answered {login.status} to the login URL")
            async with http.ws_connect(url + "ws", origin=url.rstrip("/")) as ws:
                page = _Page(ws)
                tasks = [asyncio.create_task(page.read()), asyncio.create_task(page.heartbeats())]
                try:
                    return await self._with_page(page)
                finally:
                    for task in tasks:
                        task.cancel()

    async def _with_page(self, page: _Page) -> dict[str, Any]:
        cfg = self.config
        if not await page.wait(lambda: page.limits is not None and page.control is not None, 20.0, self.pace):
            return self.fail("console", "no hello or state from the console")
        await page.send({"type": "control", "op": "take"})
        if not await page.wait(lambda: page.control.get("mine") and page.control.get("robot_granted"), 20.0, self.pace):
            return self.fail("control", f"control not granted: {page.control} {page.answers[-3:]}")
        self.steps["control"] = "taken"
        self._recording.set()
        self.start_s = time.monotonic()
        held: set[str] = set()
        scale = cfg.speed_scale
        last_stream = 0.0
        reached = False
        while time.monotonic() - self.start_s < cfg.drive_timeout_s:
            self.pace.check()
            pose, rest = self.poses()
            to_goal = float(np.linalg.norm(self.goal - pose[:2]))
            stops_at = float(np.linalg.norm(self.goal - rest[:2]))  # letting go now, it stops this far off
            # Let go, it waits for the base to stop and looks again: a stream stalled on the link
            # stops the base early (its own stale-cmd_vel stop), and then it drives on.
            if stops_at < cfg.goal_tolerance_m * 0.5 and not held and self._at_rest():
                reached = True
                self.steps["let_go"] = {"rest_xy_m": _xy(rest), "seen_xy_m": _xy(self._seen())}
                break
            target, left_m = carrot(self.path, pose[:2], cfg.lookahead_m)
            d = target - pose[:2]
            c, s = math.cos(-pose[2]), math.sin(-pose[2])
            direction = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
            yaw_error = math.remainder(pose[2] - self.start_pose[2], math.tau)
            want = (
                keys_towards(direction, yaw_error, cfg.heading_tolerance_rad)
                if stops_at >= cfg.goal_tolerance_m * 0.5
                else set()
            )
            want_scale = cfg.slow_scale if to_goal < 0.5 or self._tight(pose) else cfg.speed_scale
            now = time.monotonic()
            if want != held or want_scale != scale:  # a key down or up: sent at once, and timed
                held, scale = want, want_scale
                with self._lock:
                    self._events.append(time.time_ns())
                await self._send_drive(page, held, scale)
                last_stream = now
            elif held and now - last_stream >= STREAM_S:  # held: the page repeats it every 50 ms
                await self._send_drive(page, held, scale)
                last_stream = now
            await asyncio.sleep(0.01)
        if held:
            await self._send_drive(page, set(), scale)
        self.drive_time_s = time.monotonic() - self.start_s
        await asyncio.sleep(1.5)  # the base comes to rest (its final pose is scored); the page stays in control
        self._recording.clear()
        self.steps["seen_at_rest_xy_m"] = _xy(self._seen())  # odometry (corrected): against the truth's final pose
        self.steps["camera_fits"] = dict(self.correction.counts)
        await page.send({"type": "control", "op": "release"})
        self.steps["refusals"] = [a for a in page.answers if not a.get("ok")][:5]
        if not reached:
            return self.fail("driving", f"not at the goal after {cfg.drive_timeout_s:.0f} s")
        return self.report(success=True)

    async def _send_drive(self, page: _Page, held: set[str], scale: float) -> None:
        command = drive_command(held, scale, page.limits)
        self.predictor.sent(time.time(), (command["vx"], command["vy"], command["wz"]))
        await page.send(command)

    def _tight(self, pose: np.ndarray) -> bool:
        """Slow where the course is narrow: within 0.12 m of the grown obstacles."""
        grid = getattr(self, "_grid", None)
        if grid is None:
            grid = self._grid = course_grid(self.truth, self.config.margin_m)
            self._distance = grid.distance_m(edge_occupied=False)
        row, col = grid.cell_of(pose[:2])[0]
        h, w = grid.shape
        return not (0 <= row < h and 0 <= col < w) or float(self._distance[row, col]) < 0.12

    # --- scoring -------------------------------------------------------------------------

    def report_so_far(self) -> dict[str, Any]:
        return self.report(success=False)

    def report(self, *, success: bool) -> dict[str, Any]:
        cfg = self.config
        out: dict[str, Any] = {"success": False, "clutter": cfg.clutter, "predict": cfg.predict, "steps": self.steps}
        samples = list(self.samples)
        if samples:
            poses = np.array([s.base_pose for s in samples])
            out["collisions"] = int(sum(1 for s in samples if s.robot_obstacle_contacts > 0))
            out["path_length_m"] = round(float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum()), 3)
            final = samples[-1].base_pose
            out["goal_error_m"] = round(float(np.linalg.norm(final[:2] - self.goal)), 3)
            out["final_pose"] = [round(float(v), 3) for v in final]
        if hasattr(self, "drive_time_s"):
            out["time_s"] = round(self.drive_time_s, 2)
        with self._lock:
            latency = np.array(self.latency_ms)
        out["command_latency_ms"] = (
            {
                "p50": round(float(np.percentile(latency, 50)), 2),
                "p99": round(float(np.percentile(latency, 99)), 2),
                "max": round(float(latency.max()), 2),
                "n": int(latency.size),
            }
            if latency.size
            else {"n": 0}
        )
        out["success"] = bool(
            success and out.get("collisions", 1) == 0 and out.get("goal_error_m", math.inf) <= cfg.goal_tolerance_m
        )
        return out


def _xy(pose: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in pose[:2]]


class _Page:
    """The websocket as the page holds it: what the console said last."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.limits: dict[str, float] | None = None
        self.control: dict[str, Any] | None = None
        self.answers: list[dict[str, Any]] = []
        self._ids = 0

    async def send(self, request: dict[str, Any]) -> None:
        self._ids += 1
        await self.ws.send_str(json.dumps({**request, "id": str(self._ids)}))

    async def heartbeats(self) -> None:
        """The page's heartbeat while it is visible (static/teleop.js): it keeps the lease."""
        while True:
            await self.send({"type": "control", "op": "heartbeat", "sent_ms": time.monotonic() * 1000})
            await asyncio.sleep(HEARTBEAT_S)

    async def read(self) -> None:
        async for msg in self.ws:
            if msg.type != aiohttp.WSMsgType.TEXT:
                continue  # frames of a watched camera: this person steers by odometry
            data = json.loads(msg.data)
            if data.get("type") == "hello":
                self.limits = data["teleop"]
            elif data.get("type") == "reply":
                self.answers.append(
                    {
                        "kind": data.get("kind"),
                        "ok": data.get("ok"),
                        "reason": " | ".join(r.get("reason", "") for r in data.get("replies", [])),
                    }
                )
                del self.answers[:-50]
            elif "control" in data:
                self.control = data["control"]

    async def wait(self, predicate: Any, timeout_s: float, pace: Pace) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            pace.check()
            if predicate():
                return True
            await asyncio.sleep(0.05)
        return bool(predicate())


def main(argv: list[str] | None = None) -> int:
    return run_scenario(argv, config_type=DriveConfig, scenario=Drive, name="scenario_drive")


if __name__ == "__main__":
    sys.exit(main())
