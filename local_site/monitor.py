"""Local monitor service: proves the streams arrive, and says how well.

Listens:   camera/<cam>/{color,depth,info} (newest only), arm/state, base/odom,
           the liveliness tokens of both sites.
Does:      decodes every colour and depth frame it takes (each once; an H.264 picture is
           decoded, not turned into RGB, which no one here looks at), measures per
           stream the frame rate, frames lost and capture-to-decoded latency; notes
           services arriving and leaving.
Publishes: camera/<cam>/feedback (StreamFeedback, 5 Hz per stream, colour and depth): how
           each stream arrives, so the camera fits each rate to the link (also for the
           ``feedback_cameras``, measured but not decoded); its measurements
           in its health stats, and a status line in the log every ``report_period_s``:
           ``camera/<cam>/{fps,latency_p50_ms,...}`` for RGB-D frames (colour and depth
           decoded, at the depth's rate), ``camera/<cam>/color/{fps,latency_p50_ms,...}``
           for the colour alone, ``camera/<cam>/<stream>/{arrived_fps,mbit_s,queue_delay_ms}``
           for what arrives of each stream.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass


from common.keys import parse_alive_key
from common.messages import CAMERA_STREAMS, ArmState, Odometry, StreamFeedback
from common.node import Node
from common.service_main import run_service, start_workers
from common.stats import RateMeter, Window
from local_site.rgbd_stream import RgbdStream
from local_site.stream_feedback import FeedbackMeter


@dataclass(frozen=True)
class MonitorConfig:
    cameras: tuple[str, ...] = ("main",)
    # Cameras whose arrivals are only measured and fed back, never decoded here: without
    # feedback a camera keeps its configured rates whatever the link (the overhead's 2 fps of
    # ~1 MB depth in pick and place flooded LTE and took the main colour down to ~4 fps).
    feedback_cameras: tuple[str, ...] = ()
    report_period_s: float = 5.0
    stale_ms: float = 500.0  # a stream with no frame for this long is flagged stale


class CameraStream:
    """Measures one camera's stream as the local site receives it."""

    def __init__(self, node: Node, camera: str, stale_ms: float) -> None:
        self.node, self.camera, self.stale_ms = node, camera, stale_ms
        self.stream = RgbdStream(node, camera)
        self.arrivals = FeedbackMeter(node, camera)
        # The camera's rate control acts on this: it rides the control link, not behind the video it steers.
        self.feedback_out = node.publisher(node.keys.camera_feedback(camera))
        self.feedback: dict[str, StreamFeedback] = {}
        self.rate, self.color_rate = RateMeter(), RateMeter()
        self.latency_ms, self.color_latency_ms = Window(), Window()
        self.last_frame_s: float | None = None
        self.stale = False

    def pump_color(self, stop: threading.Event) -> None:
        while not stop.is_set():
            frame = self.stream.next_color(timeout_s=0.2, rgb=False)  # it measures; nobody looks at the pixels
            if frame is not None:
                self.color_rate.tick()
                latency_ms = (frame.decoded_ns - frame.capture_ns) / 1e6
                self.color_latency_ms.add(latency_ms)
                self.node.rerun.scalars(
                    f"camera/{self.camera}/color",
                    {"latency_ms": latency_ms},
                    sim_time_s=frame.sim_time_s,
                    stamp_ns=frame.capture_ns,
                )
                self.last_frame_s = time.monotonic()

    def pump(self, stop: threading.Event) -> None:
        while not stop.is_set():
            frame = self.stream.next(timeout_s=0.2, rgb=False, coarse=True)  # every depth frame, blocks too
            if frame is not None:
                self.rate.tick()
                latency_ms = (frame.decoded_ns - frame.capture_ns) / 1e6
                self.latency_ms.add(latency_ms)
                self.node.rerun.scalars(
                    f"camera/{self.camera}",
                    {"latency_ms": latency_ms},
                    sim_time_s=frame.sim_time_s,
                    stamp_ns=frame.capture_ns,
                )
                self.last_frame_s = time.monotonic()
            self.check_stale()
        self.stream.close()

    def publish_feedback(self) -> None:
        for stream in CAMERA_STREAMS:
            self.feedback[stream] = self.arrivals.feedback(stream)
            self.feedback_out.put(self.feedback[stream])

    def age_ms(self) -> float:
        return float("nan") if self.last_frame_s is None else 1000.0 * (time.monotonic() - self.last_frame_s)

    def check_stale(self) -> None:
        """Flag the stream stale, with its age, once no frame came for ``stale_ms``."""
        stale = self.last_frame_s is not None and self.age_ms() > self.stale_ms
        if stale != self.stale:
            self.stale = stale
            if stale:
                self.node.log.warning("camera %s stale: last frame %.0f ms ago", self.camera, self.age_ms())
            else:
                self.node.log.info("camera %s fresh again", self.camera)

    def stats(self) -> dict[str, float]:
        p50, p95, p99 = self.latency_ms.percentiles(50, 95, 99)
        c50, c95, c99 = self.color_latency_ms.percentiles(50, 95, 99)
        prefix = f"camera/{self.camera}"
        return {
            f"{prefix}/frames": float(self.rate.count),
            f"{prefix}/fps": self.rate.rate_hz,
            f"{prefix}/latency_p50_ms": p50,
            f"{prefix}/latency_p95_ms": p95,
            f"{prefix}/latency_p99_ms": p99,
            f"{prefix}/frames_skipped": float(self.stream.skipped),
            f"{prefix}/unpaired": float(self.stream.unpaired),
            f"{prefix}/color/frames": float(self.color_rate.count),
            f"{prefix}/color/fps": self.color_rate.rate_hz,
            f"{prefix}/color/latency_p50_ms": c50,
            f"{prefix}/color/latency_p95_ms": c95,
            f"{prefix}/color/latency_p99_ms": c99,
            f"{prefix}/age_ms": self.age_ms(),
            f"{prefix}/stale": float(self.stale),
            **self._arrival_stats(prefix),
        }

    def _arrival_stats(self, prefix: str) -> dict[str, float]:
        out: dict[str, float] = {}
        for stream, fb in self.feedback.items():
            out.update(
                {
                    f"{prefix}/{stream}/arrived_fps": fb.frames / fb.window_s,
                    f"{prefix}/{stream}/queue_delay_ms": fb.queue_delay_ms,
                    f"{prefix}/{stream}/mbit_s": fb.bytes_received * 8 / 1e6 / fb.window_s,
                }
            )
        if self.feedback:  # the camera's whole stream, as before the split
            out[f"{prefix}/mbit_s"] = sum(out[f"{prefix}/{s}/mbit_s"] for s in self.feedback)
        return out


class FeedbackOnly:
    """A camera's arrivals measured and fed back (so it fits its rates to the link), no decode."""

    def __init__(self, node: Node, camera: str) -> None:
        self.arrivals = FeedbackMeter(node, camera)
        self.feedback_out = node.publisher(node.keys.camera_feedback(camera))

    def publish_feedback(self) -> None:
        for stream in CAMERA_STREAMS:
            self.feedback_out.put(self.arrivals.feedback(stream))


class Monitor:
    def __init__(self, node: Node, config: MonitorConfig) -> None:
        self.node, self.config = node, config
        self.streams = [CameraStream(node, cam, config.stale_ms) for cam in config.cameras]
        self.fed_back = [FeedbackOnly(node, cam) for cam in config.feedback_cameras if cam not in config.cameras]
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
        join = start_workers(stop, *[p for s in self.streams for p in (s.pump, s.pump_color)])
        next_report = time.monotonic() + self.config.report_period_s
        while not stop.wait(0.2):
            stats = {"arm_state_hz": self.arm_rate.rate_hz, "odom_hz": self.odom_rate.rate_hz}
            for s in self.streams:
                s.publish_feedback()
                stats.update(s.stats())
            for f in self.fed_back:
                f.publish_feedback()
            self.node.stats.update(stats)
            self.node.rerun.scalars("", {k: v for k, v in stats.items() if k.startswith("camera/")})
            self.node.rerun.scalars(
                "link",
                {
                    "alive_services": float(len(self.alive)),
                    "arm_state_hz": stats["arm_state_hz"],
                    "stale_streams": float(sum(s.stale for s in self.streams)),
                    "odom_hz": stats["odom_hz"],
                },
            )
            if time.monotonic() >= next_report:
                next_report += self.config.report_period_s
                cams = ", ".join(
                    f"{s.camera} colour {s.color_rate.rate_hz:.1f} fps p50 {s.color_latency_ms.percentiles(50)[0]:.1f} ms, "
                    f"RGB-D {s.rate.rate_hz:.1f} fps p50 {s.latency_ms.percentiles(50)[0]:.1f} ms"
                    + (f" STALE {s.age_ms():.0f} ms" if s.stale else "")
                    for s in self.streams
                )
                self.node.log.info(
                    "%s | arm state %.0f Hz | alive: %s", cams, self.arm_rate.rate_hz, " ".join(sorted(self.alive))
                )
        join()


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, Monitor, config_type=MonitorConfig, default_name="monitor", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
