"""The demo's scripted check: drive the remote robot as an operator would, and report.

Moves the arm through poses by program and by streaming, opens and closes the gripper,
drives the base around a square and back, then reads what the monitor measured about the
streams and what the driver says about its real-time factor. Writes one JSON report.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.keys import parse_alive_key
from common.messages import ServiceHealth
from common.node import Node
from common.robot_model import GRIPPER_OPEN_M
from common.stats import Window
from local_site.robot_client import RobotClient
from local_site.scenarios.runner import Pace, run_scenario

POSES_RAD = np.array([
    [0.6, 0.3, 0.5, 0.4, 0.5],
    [-0.6, 0.2, 0.7, 0.3, -0.5],
    [0.0, -0.2, 0.4, 0.6, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0],
])  # fmt: skip


@dataclass(frozen=True)
class CheckConfig:
    report_path: str = ""
    remote_services: tuple[str, ...] = ("driver", "base", "camera_main")
    local_services: tuple[str, ...] = ("monitor",)
    cameras: tuple[str, ...] = ("main",)
    startup_timeout_s: float = 60.0
    square_side_m: float = 0.4
    base_speed_m_s: float = 0.3
    rtt_samples: int = 50


@dataclass
class Check:
    """Each step appends to ``steps``; a failed step keeps going so the report says all."""

    node: Node
    config: CheckConfig
    pace: Pace
    robot: RobotClient = None
    steps: dict[str, dict[str, Any]] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    health: dict[str, ServiceHealth] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.robot = RobotClient(self.node, stop=self.pace.stop)
        self.node.watch_liveliness(self.node.keys.alive_pattern("*"), self._on_alive)
        self.node.subscribe(f"{self.node.keys.root}/health/**", ServiceHealth, self._on_health)

    def _on_alive(self, key: str, alive: bool) -> None:
        name = "/".join(parse_alive_key(key))
        (self.alive.add if alive else self.alive.discard)(name)

    def _on_health(self, msg: ServiceHealth) -> None:
        self.health[f"{msg.site}/{msg.service}"] = msg

    def step(self, name: str, ok: bool, **details: Any) -> bool:
        self.steps[name] = {"ok": bool(ok), **details}
        self.node.log.info("check %-18s %s %s", name, "ok" if ok else "FAILED", details or "")
        return ok

    # --- the steps -------------------------------------------------------------------

    def wait_for_sites(self) -> bool:
        wanted = {f"remote/{s}" for s in self.config.remote_services} | {
            f"local/{s}" for s in self.config.local_services
        }
        up = self.pace.wait_for(lambda: wanted <= self.alive, self.config.startup_timeout_s)
        state = self.robot.wait_arm_state(10.0)
        frames = self.pace.wait_for(
            lambda: all(self._stat("local/monitor", f"camera/{c}/frames") > 0 for c in self.config.cameras), 30.0
        )
        return self.step("sites_up", up and state is not None and frames, missing=sorted(wanted - self.alive))

    def arm_by_program(self) -> bool:
        ok, errors = True, []
        for pose in POSES_RAD:
            start = self.robot.arm_state.position_rad
            duration_s = max(1.0, float(np.max(np.abs(pose - start))) / 0.5)
            pid, reply = self.robot.run_program(np.array([duration_s]), pose[None, :])
            status = self.robot.wait_program(pid, duration_s + 5.0) if reply.ok else None
            settled = self.robot.wait_settled(pose, tolerance_rad=0.01, timeout_s=3.0)
            error = float(np.max(np.abs(self.robot.arm_state.position_rad - pose)))
            errors.append(round(error, 5))
            self.pace.check()
            ok &= reply.ok and status is not None and status.state == "done" and settled
        return self.step("arm_program", ok, max_error_rad=errors)

    def arm_by_streaming(self) -> bool:
        start = self.robot.arm_state.position_rad.copy()
        t0 = time.monotonic()
        worst, followed = 0.0, 0
        while (t := time.monotonic() - t0) < 3.0:
            target = start + np.array([0.3, 0.15, 0.2, 0.1, 0.4]) * math.sin(math.pi * t / 1.5)
            self.robot.stream_target(target)
            self.pace.sleep(0.02)
            state = self.robot.arm_state
            if t > 0.5:  # tracking error includes the link latency times the joint speed
                worst = max(worst, float(np.max(np.abs(state.position_rad - target))))
                followed += state.mode == "streaming"
        # Stop streaming: the deadman must put the arm on hold.
        held = self.pace.wait_for(lambda: self.robot.arm_state.mode == "hold", 1.0)
        ok = held and followed > 0 and worst < 0.1
        return self.step("arm_streaming", ok, max_tracking_error_rad=round(worst, 4), deadman_hold=held)

    def gripper(self) -> bool:
        results = {}
        for command, target in (("close", 0.0), ("open", 2 * GRIPPER_OPEN_M)):
            reply = self.robot.gripper(command)
            reached = self.pace.wait_for(lambda: abs(self.robot.arm_state.gripper_width_m - target) < 0.002, 3.0)
            results[command] = {
                "accepted": reply.ok,
                "width_m": round(self.robot.arm_state.gripper_width_m, 4),
                "reached": reached,
            }
        return self.step("gripper", all(r["accepted"] and r["reached"] for r in results.values()), **results)

    def base_square(self) -> bool:
        odom0 = self.robot.odom
        if odom0 is None:
            return self.step("base_square", False, reason="no odometry")
        side, v = self.config.square_side_m, self.config.base_speed_m_s
        legs = [(-v, 0.0), (0.0, v), (v, 0.0), (0.0, -v)]  # backwards first: the table is in front
        corners = []
        for vx, vy in legs:
            self._drive(vx, vy, side)
            corners.append((round(self.robot.odom.x_m, 3), round(self.robot.odom.y_m, 3)))
        self.pace.wait_for(lambda: abs(self.robot.odom.vx_m_s) + abs(self.robot.odom.vy_m_s) < 0.01, 3.0)
        back = math.hypot(self.robot.odom.x_m - odom0.x_m, self.robot.odom.y_m - odom0.y_m)
        far = max(math.hypot(x - odom0.x_m, y - odom0.y_m) for x, y in corners)
        return self.step(
            "base_square",
            back < 0.05 and far > 0.7 * side * math.sqrt(2),
            return_error_m=round(back, 4),
            corners=corners,
        )

    def _drive(self, vx: float, vy: float, distance_m: float) -> None:
        """Stream cmd_vel until the odometry has covered the leg less the braking distance,
        then zeros until the base is at rest. Closed on the odometry, not the clock: a
        starved host's pauses (the base stops a stale cmd_vel) make a leg longer in time,
        not shorter in distance."""
        accel = 0.5  # the base's limiter
        speed = math.hypot(vx, vy)
        braking_m = speed**2 / (2 * accel)
        x0, y0 = self.robot.odom.x_m, self.robot.odom.y_m
        deadline = time.monotonic() + 3 * distance_m / speed + 10.0

        def moved() -> float:
            return math.hypot(self.robot.odom.x_m - x0, self.robot.odom.y_m - y0)

        while time.monotonic() < deadline and moved() < distance_m - braking_m:
            self.robot.cmd_vel(vx, vy, 0.0)
            self.pace.sleep(0.03)
        rest_by = time.monotonic() + speed / accel + 3.0
        while time.monotonic() < rest_by and abs(self.robot.odom.vx_m_s) + abs(self.robot.odom.vy_m_s) > 0.005:
            self.robot.cmd_vel(0.0, 0.0, 0.0)
            self.pace.sleep(0.03)

    def command_rtt(self) -> dict[str, float]:
        rtt = Window()
        for _ in range(self.config.rtt_samples):
            here = self.robot.arm_state.position_rad
            t0 = time.perf_counter()
            _pid, reply = self.robot.run_program(np.array([0.2]), here[None, :])
            rtt.add((time.perf_counter() - t0) * 1000.0)
            if not reply.ok:
                self.step("command_rtt", False, reason=reply.reason)
                break
            self.pace.sleep(0.01)
        self.robot.stop("demo check done")
        return rtt.summary()

    def bad_input_survives(self) -> bool:
        """A NaN target and an out-of-limit program are refused, and nothing moves."""
        before = self.robot.arm_state.position_rad.copy()
        _pid, reply = self.robot.run_program(np.array([1.0]), np.array([[0, 0, 9.0, 0, 0]]))
        self.robot.stream_target(np.array([math.nan] * 5))
        self.pace.sleep(0.3)
        moved = float(np.max(np.abs(self.robot.arm_state.position_rad - before)))
        return self.step("bad_input_refused", not reply.ok and moved < 0.01, reason=reply.reason, moved_rad=moved)

    def _stat(self, service: str, name: str, default: float = 0.0) -> float:
        health = self.health.get(service)
        return health.stats.get(name, default) if health else default

    def report(self, rtt: dict[str, float]) -> dict[str, Any]:
        cameras = {}
        for cam in self.config.cameras:
            s = lambda k: round(self._stat("local/monitor", f"camera/{cam}/{k}", math.nan), 2)  # noqa: E731
            cameras[cam] = {
                "frames": int(s("frames")),
                "fps": s("fps"),
                "frames_skipped": int(s("frames_skipped")),
                "latency_ms": {"p50": s("latency_p50_ms"), "p99": s("latency_p99_ms")},
                "render_p50_ms": round(self._stat(f"remote/camera_{cam}", "render_p50_ms", math.nan), 2),
                "encode_p50_ms": round(self._stat(f"remote/camera_{cam}", "encode_p50_ms", math.nan), 2),
            }
        services = {
            site: sorted(n.split("/", 1)[1] for n in self.alive if n.startswith(site + "/"))
            for site in ("remote", "local")
        }
        success = all(step["ok"] for step in self.steps.values()) and all(c["frames"] > 0 for c in cameras.values())
        return {
            "success": success,
            "services": services,
            "cameras": cameras,
            "arm_state_hz": round(self._stat("local/monitor", "arm_state_hz"), 1),
            "command_rtt_ms": rtt,
            "realtime_factor": round(self._stat("remote/driver", "realtime_factor", math.nan), 4),
            "steps": self.steps,
        }

    def run(self) -> dict[str, Any]:
        if not self.wait_for_sites():
            return self.report({})
        for step in (
            self.arm_by_program,
            self.arm_by_streaming,
            self.gripper,
            self.base_square,
            self.bad_input_survives,
        ):
            self.pace.stage = step.__name__
            step()
        self.pace.stage = "command_rtt"
        rtt = self.command_rtt()
        self.pace.stage = "final_stats"
        self.pace.sleep(1.2)  # one more health period, so the stats cover the whole run
        return self.report(rtt)

    def report_so_far(self) -> dict[str, Any]:
        return self.report({})


def main(argv: list[str] | None = None) -> int:
    return run_scenario(argv, config_type=CheckConfig, scenario=Check, name="scenario_check")


if __name__ == "__main__":
    sys.exit(main())
