"""Local monitor service: proves the streams arrive, and says how well.

Listens:   camera/<cam>/{color,depth,info} (newest only), arm/state, base/odom,
           the liveliness tokens of both sites.
Does:      decodes every colour and depth frame it takes, measures frame rate, frames
           lost and capture-to-decoded latency; notes services arriving and leaving.
Publishes: its measurements in its health stats (``camera/<cam>/fps`` and so on), and a
           status line in the log every ``report_period_s``.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass

from common.camera_model import PinholeIntrinsics
from common.errors import WireError
from common.image_codec import decode_color_jpeg, decode_depth_png
from common.keys import parse_alive_key
from common.messages import ArmState, CameraInfo, ColorFrame, DepthFrame, Odometry
from common.node import Node
from common.service_main import run_service, start_workers
from common.stats import RateMeter, Window


@dataclass(frozen=True)
class MonitorConfig:
    cameras: tuple[str, ...] = ("main",)
    report_period_s: float = 5.0


class CameraStream:
    """Takes the newest colour and depth of one camera and decodes them."""

    def __init__(self, node: Node, camera: str) -> None:
        keys = node.keys
        self.node, self.camera = node, camera
        self.color = node.latest(keys.camera_color(camera), ColorFrame)
        self.depth = node.latest(keys.camera_depth(camera), DepthFrame)
        self.intrinsics: PinholeIntrinsics | None = None
        node.subscribe(keys.camera_info(camera), CameraInfo, self.on_info)
        self.rate = RateMeter()
        self.latency_ms = Window()
        self.lost = 0
        self._last_index: int | None = None

    def on_info(self, msg: CameraInfo) -> None:
        self.intrinsics = PinholeIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy)

    def poll(self) -> None:
        color = self.color.take(timeout_s=0.05)
        if color is None:
            return
        depth = self.depth.take(timeout_s=0.05)
        try:
            shape = (self.intrinsics.height, self.intrinsics.width) if self.intrinsics else None
            decode_color_jpeg(color.jpeg, expected_hw=shape)
            if depth is not None:
                decode_depth_png(depth.png, expected_hw=shape)
        except WireError as exc:
            self.node.rejections.add(self.node.keys.camera_color(self.camera), exc)
            return
        now_ns = time.time_ns()
        self.rate.tick()
        self.latency_ms.add((now_ns - color.capture_ns) / 1e6)
        if self._last_index is not None and color.frame_index > self._last_index + 1:
            self.lost += color.frame_index - self._last_index - 1
        self._last_index = color.frame_index

    def pump(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.poll()

    def stats(self) -> dict[str, float]:
        p50, p99 = self.latency_ms.percentiles(50, 99)
        prefix = f"camera/{self.camera}"
        return {f"{prefix}/frames": float(self.rate.count), f"{prefix}/fps": self.rate.rate_hz,
                f"{prefix}/latency_p50_ms": p50, f"{prefix}/latency_p99_ms": p99,
                f"{prefix}/frames_skipped": float(self.lost)}


class Monitor:
    def __init__(self, node: Node, config: MonitorConfig) -> None:
        self.node, self.config = node, config
        self.streams = [CameraStream(node, cam) for cam in config.cameras]
        self.arm_rate, self.odom_rate = RateMeter(), RateMeter()
        self.alive: set[str] = set()
        node.subscribe(node.keys.arm_state, ArmState, lambda _m: self.arm_rate.tick())
        node.subscribe(node.keys.base_odom, Odometry, lambda _m: self.odom_rate.tick())
        node.watch_liveliness(node.keys.alive_pattern("*"), self.on_alive)

    def on_alive(self, key: str, alive: bool) -> None:
        site, service = parse_alive_key(key)
        name = f"{site}/{service}"
        if alive:
            self.alive.add(name)
            self.node.log.info("service up: %s", name)
        else:
            self.alive.discard(name)
            self.node.log.warning("service gone: %s", name)

    def run(self, stop: threading.Event) -> None:
        join = start_workers(stop, *[s.pump for s in self.streams])
        next_report = time.monotonic() + self.config.report_period_s
        while not stop.wait(0.2):
            stats = {"arm_state_hz": self.arm_rate.rate_hz, "odom_hz": self.odom_rate.rate_hz}
            for s in self.streams:
                stats.update(s.stats())
            self.node.stats.update(stats)
            if time.monotonic() >= next_report:
                next_report += self.config.report_period_s
                cams = ", ".join(
                    f"{s.camera} {s.rate.rate_hz:.1f} fps p50 {s.latency_ms.percentiles(50)[0]:.1f} ms" for s in self.streams
                )
                self.node.log.info("%s | arm state %.0f Hz | alive: %s", cams, self.arm_rate.rate_hz, " ".join(sorted(self.alive)))
        join()


def body(node: Node, config: MonitorConfig, stop: threading.Event) -> None:
    Monitor(node, config).run(stop)


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, config_type=MonitorConfig, body=body, default_name="monitor", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
