"""RGB-D camera service (one process per camera).

Listens:   sim/world (SimWorld, newest only): the simulator's state, mirrored into this
           process's own MjData, so rendering never slows the physics;
           camera/<cam>/feedback (StreamFeedback): how the frames arrive at the local site.
Listens:   camera/<cam>/keyframe (KeyframeRequest): an H.264 receiver joined or lost a picture,
           or (``whole_depth``) a consumer waits for a depth frame at full resolution.
Does:      at up to ``fps`` (lower while the link cannot carry it: stream_rate.py), renders
           colour and metric depth in one pass and encodes colour (``codec``: H.264 with
           libx264, low latency, a keyframe at start, every ``keyframe_interval_s`` and when
           asked, at most one per ``min_keyframe_gap_s``; or JPEG); at up to
           ``depth_fps`` of those frames also adds Kinect-like depth noise and encodes depth
           as uint16 millimetres, lossless (``depth_codec``: zstd or png). Colour and depth have their own rates: on a thin link
           the depth slows first (below ``depth_downscale_below_fps`` in 2x2, then 4x4 pixel
           blocks instead, up to ``max_depth_scale``, with whole frames when a consumer that
           needs them asks, paced to the link), then the H.264 bitrate (set live in x264, down to
           ``min_h264_bitrate_kbps``), and only then the colour's rate. Rendering and encoding run in two threads (OpenCV releases
           the GIL), newest frame only; the colour goes out before its depth is encoded.
Publishes: camera/<cam>/color (ColorFrame, priority DATA), camera/<cam>/depth (DepthFrame,
           priority DATA_LOW: queued colour overtakes it), stamped with the frame index and
           sim time of the state they show (a depth frame and its colour share the index);
           camera/<cam>/info (CameraInfo) each second.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; before mujoco loads

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.image_codec import depth_m_to_mm, downscale_depth_mm, encode_color_jpeg, encode_depth  # noqa: E402
from common.messages import (  # noqa: E402
    COLOR_CODECS,
    DEPTH_CODECS,
    CameraInfo,
    ColorFrame,
    DepthFrame,
    KeyframeRequest,
    SimWorld,
    StreamFeedback,
)
from common.node import Node  # noqa: E402
from common.service_main import run_service, start_workers  # noqa: E402
from common.stats import RateMeter, Window  # noqa: E402
from common.video_codec import H264Encoder  # noqa: E402
from remote_site.depth_sensors import SENSOR_NAMES, DepthSensor, make_depth_sensor  # noqa: E402
from remote_site.factory_calibration import factory_intrinsics  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.stream_rate import (  # noqa: E402
    BitrateConfig,
    ColorDepthRates,
    DepthScaleConfig,
    StreamRateConfig,
)
from remote_site.world import load_scene  # noqa: E402

DEPTH_SCALE_M = 0.001
# A stream that began less than this ago may have sent nothing that could have arrived yet
# (a 240 KB depth frame over a 3 Mbit/s, 300 ms link takes ~1 s): no frames in its first
# feedback is not starvation (it cut the depth to its floor at every start on a thin link).
STARTUP_S = 2.0
# A state this close to the last one rendered (every joint within 10 µrad, every body within
# 10 µm: ~0.006 px at 1 m) shows the same picture: it is not rendered again. An idle scene
# then costs the camera its encoding and depth noise, not ~14 ms of software GL per frame.
STILL_QPOS = 1e-5


@dataclass(frozen=True)
class CameraConfig:
    camera: str = "main"
    width: int = 640
    height: int = 480
    fps: float = 30.0
    codec: str = "h264"  # colour: one of common.messages.COLOR_CODECS (measured in remote_site/README.md)
    jpeg_quality: int = 85
    h264_bitrate_kbps: int = 2000  # at the top fps: each picture gets bitrate / fps bits, whatever the rate
    min_h264_bitrate_kbps: int = 300  # the link controller cuts the bitrate no lower before it cuts the colour's rate
    keyframe_interval_s: float = 2.0
    min_keyframe_gap_s: float = 0.25  # keyframe requests (many receivers, or a flood) come no closer than this
    depth_noise: bool = True  # False: the depth as rendered, whatever ``sensor`` says
    sensor: str = "simple"  # the depth sensor's model: one of remote_site.depth_sensors.SENSOR_NAMES
    factory_calibration: bool = False  # publish intrinsics off by a factory calibration's error (seeded), not the truth
    depth_codec: str = "zstd"  # one of common.messages.DEPTH_CODECS (lossless; measured in remote_site/README.md)
    world: str = ""  # a generated scenario world (remote_site.scenario_world), same in every service
    adaptive: bool = True  # fit the frame rates to the link from the local site's feedback
    min_fps: float = 1.0
    depth_fps: float = 0.0  # the depth's own top rate; 0: the colour's (``fps``)
    min_depth_fps: float = 0.5
    max_depth_scale: int = 4  # a thin link's depth in blocks of up to this many pixels a side (1: never)
    depth_downscale_below_fps: float = 5.0  # rather than cut the depth's rate below this, halve its resolution
    seed: int = 0

    def __post_init__(self) -> None:
        if self.fps <= 0 or not 1 <= self.jpeg_quality <= 100:
            raise ValueError("fps must be positive and jpeg_quality in 1..100")
        if self.codec not in COLOR_CODECS:
            raise ValueError(f"codec must be one of {COLOR_CODECS}, got {self.codec!r}")
        if self.h264_bitrate_kbps <= 0 or self.keyframe_interval_s <= 0 or self.min_keyframe_gap_s < 0:
            raise ValueError("h264_bitrate_kbps and keyframe_interval_s must be positive, min_keyframe_gap_s >= 0")
        if self.codec == "h264" and (self.width % 2 or self.height % 2):
            raise ValueError(f"H.264 needs an even image size, got {self.width}x{self.height}")
        if self.depth_codec not in DEPTH_CODECS:
            raise ValueError(f"depth_codec must be one of {DEPTH_CODECS}, got {self.depth_codec!r}")
        if self.depth_fps < 0:
            raise ValueError(f"depth_fps must be >= 0 (0: the colour's rate), got {self.depth_fps}")
        if self.sensor not in SENSOR_NAMES:
            raise ValueError(f"sensor must be one of {SENSOR_NAMES}, got {self.sensor!r}")
        if self.width % self.max_depth_scale or self.height % self.max_depth_scale:
            raise ValueError(f"max_depth_scale {self.max_depth_scale} must divide {self.width}x{self.height}")
        self.stream_rate_config()  # validates the pairs
        self.depth_rate_config()
        self.bitrate_config()
        self.depth_scale_config()

    def stream_rate_config(self) -> StreamRateConfig:
        # A camera set slower than the floor (an overhead map camera at 0.2 fps) is its own floor.
        return StreamRateConfig(max_fps=self.fps, min_fps=min(self.min_fps, self.fps))

    def depth_rate_config(self) -> StreamRateConfig:
        top = min(self.depth_fps or self.fps, self.fps)  # depth rides on colour frames: never faster than they come
        return StreamRateConfig(max_fps=top, min_fps=min(self.min_depth_fps, top))

    def depth_scale_config(self) -> DepthScaleConfig:
        return DepthScaleConfig(max_scale=self.max_depth_scale, downscale_below_fps=self.depth_downscale_below_fps)

    def bitrate_config(self) -> BitrateConfig | None:
        """The H.264 bitrate the link controller may set (None: JPEG has none)."""
        if self.codec != "h264":
            return None
        return BitrateConfig(
            max_kbps=self.h264_bitrate_kbps, min_kbps=min(self.min_h264_bitrate_kbps, self.h264_bitrate_kbps)
        )


@dataclass
class RawFrame:
    index: int
    sim_time_s: float
    capture_ns: int
    rgb: np.ndarray
    depth_m: np.ndarray


class CameraService:
    def __init__(self, node: Node, config: CameraConfig) -> None:
        self.node, self.config = node, config
        keys, cam = node.keys, config.camera
        self.world = node.latest(keys.sim_world, SimWorld)
        self.color_out = node.publisher(keys.camera_color(cam))
        self.depth_out = node.publisher(keys.camera_depth(cam))
        self.info_out = node.publisher(keys.camera_info(cam))
        self.sensor: DepthSensor | None = None  # made by the render thread, which knows the focal length
        self.model = load_scene(world=config.world)
        self.data = mujoco.MjData(self.model)
        self.info: CameraInfo | None = None
        self._handoff = threading.Condition()
        self._pending: RawFrame | None = None
        self.render_ms, self.encode_ms, self.depth_encode_ms = Window(), Window(), Window()
        self.rate, self.depth_rate = RateMeter(), RateMeter()
        self.dropped = 0  # rendered frames replaced before the encoder took them
        self.still_frames = 0  # frames of a state the last render already showed (not rendered again)
        self.rates = ColorDepthRates(
            config.stream_rate_config(),
            config.depth_rate_config(),
            config.bitrate_config(),
            config.depth_scale_config(),
        )
        self.bitrate_kbps = float(config.h264_bitrate_kbps) if config.codec == "h264" else 0.0  # what x264 was set to
        self._last_sent_s = {"color": -float("inf"), "depth": -float("inf")}
        self._first_sent_s: dict[str, float] = {}
        self._last_depth_capture_ns = -(1 << 62)
        self._last_whole_depth_ns = -(1 << 62)
        self.whole_depth_requests = 0
        self._whole_depth_asked = False
        self.keyframe_requests = 0
        self._keyframe_asked = False
        self.keyframes = 0
        self._last_keyframe_s = -float("inf")
        node.subscribe(keys.camera_keyframe(cam), KeyframeRequest, self.on_keyframe_request)
        if config.adaptive:
            node.subscribe(keys.camera_feedback(cam), StreamFeedback, self.on_feedback)

    def on_feedback(self, fb: StreamFeedback) -> None:
        if fb.camera != self.config.camera:
            self.node.rejections.add(
                self.node.keys.camera_feedback(self.config.camera), f"feedback for camera {fb.camera!r}", "camera"
            )
            return
        now_s = time.monotonic()
        rates = self.rates
        before, was_congested = (rates.color.fps, rates.depth.fps), rates.congested
        sending = (
            now_s - self._last_sent_s[fb.stream] < fb.window_s
            and now_s - self._first_sent_s.get(fb.stream, now_s) >= STARTUP_S
        )
        rates.on_feedback(fb, now_s, sending=sending)
        if rates.congested and not was_congested:
            decreases = (
                rates.color.decreases + rates.depth.decreases + (rates.bitrate.decreases if rates.bitrate else 0)
            )
            log = self.node.log.debug if decreases > 1 else self.node.log.warning  # once; then health
            log(
                "link congested at %.1f / %.1f fps colour / depth (%s: queueing %.0f ms, %d of %d frames lost, %d arrived): "
                "now %.1f / %.1f fps",
                *before,
                fb.stream,
                fb.queue_delay_ms,
                fb.frames_lost,
                fb.frames + fb.frames_lost,
                fb.frames,
                rates.color.fps,
                rates.depth.fps,
            )

    def on_keyframe_request(self, req: KeyframeRequest) -> None:
        if req.camera != self.config.camera:
            self.node.rejections.add(
                self.node.keys.camera_keyframe(self.config.camera),
                f"keyframe request for camera {req.camera!r}",
                "camera",
            )
            return
        if req.whole_depth:  # a consumer waits for a whole depth frame: the next one due is
            self.whole_depth_requests += 1
            self._whole_depth_asked = True
            return
        self.keyframe_requests += 1
        self._keyframe_asked = True  # honoured by the encoder at its next picture (min_keyframe_gap_s apart)

    # --- render thread ---------------------------------------------------------------

    def render_loop(self, stop: threading.Event) -> None:
        cfg = self.config
        with RgbdRenderer(self.model, camera_name=cfg.camera, width=cfg.width, height=cfg.height) as renderer:
            k = renderer.intrinsics
            self.sensor = make_depth_sensor(cfg.sensor if cfg.depth_noise else "ideal", focal_px=k.fx, seed=cfg.seed)
            self.info = CameraInfo(
                camera=cfg.camera,
                width=k.width,
                height=k.height,
                fx=k.fx,
                fy=k.fy,
                cx=k.cx,
                cy=k.cy,
                depth_scale_m=DEPTH_SCALE_M,
            )
            if cfg.factory_calibration:
                self.info = factory_intrinsics(self.info, seed=cfg.seed)
            index, sim_time_s = 0, None
            rendered: tuple[np.ndarray, np.ndarray] | None = None  # the last render, of self.data's state
            next_s = time.monotonic()
            while not stop.is_set():
                period_s = 1.0 / self.rates.color.fps
                world = self.world.take(timeout_s=0.0 if sim_time_s is not None else 0.5)
                if world is not None and world.qpos.shape == (self.model.nq,):
                    if rendered is None or np.max(np.abs(world.qpos - self.data.qpos)) > STILL_QPOS:
                        self.data.qpos[:] = world.qpos
                        mujoco.mj_kinematics(self.model, self.data)
                        mujoco.mj_camlight(self.model, self.data)
                        rendered = None
                    sim_time_s = world.sim_time_s
                elif world is not None:
                    self.node.rejections.add(
                        self.node.keys.sim_world, f"qpos of {world.qpos.shape}, model has {self.model.nq}", "shape"
                    )
                if sim_time_s is None:
                    continue  # no simulator yet: nothing true to show
                capture_ns = time.time_ns()
                if rendered is None:
                    t0 = time.perf_counter()
                    rendered = renderer.render(self.data)  # new arrays, never written to downstream
                    self.render_ms.add((time.perf_counter() - t0) * 1000)
                else:
                    self.still_frames += 1
                rgb, depth_m = rendered
                index += 1
                self._hand_over(RawFrame(index, sim_time_s, capture_ns, rgb, depth_m))
                next_s = max(next_s + period_s, time.monotonic() - period_s)
                stop.wait(max(0.0, next_s - time.monotonic()))
        with self._handoff:
            self._handoff.notify_all()

    def _hand_over(self, frame: RawFrame) -> None:
        with self._handoff:
            if self._pending is not None:
                self.dropped += 1
            self._pending = frame
            self._handoff.notify()

    # --- encode thread ---------------------------------------------------------------

    def encode_loop(self, stop: threading.Event) -> None:
        cam = self.config.camera
        # Depth in a second thread while this one does the colour: OpenCV releases the GIL.
        encoder = self._color_encoder()
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="depth") as depth_pool:
            while not stop.is_set():
                with self._handoff:
                    if self._pending is None:
                        self._handoff.wait(0.2)
                    frame, self._pending = self._pending, None
                if frame is None:
                    continue
                t0 = time.perf_counter()
                scale = self._depth_scale_for(frame)
                depth = None if scale is None else depth_pool.submit(self._encode_depth, frame, scale)
                header = dict(
                    camera=cam, frame_index=frame.index, sim_time_s=frame.sim_time_s, capture_ns=frame.capture_ns
                )
                color = self._encode_color(frame, encoder, header)
                self.color_out.put(color)
                self._sent("color", self.rate, t0, self.encode_ms)
                depth_mm = None
                if depth is not None:
                    depth_mm, data = depth.result()
                    self.depth_out.put(DepthFrame(codec=self.config.depth_codec, data=data, scale=scale, **header))
                    self._sent("depth", self.depth_rate, t0, self.depth_encode_ms)
                if color.codec == "h264":  # every sample: each picture may be the next one's reference
                    self.node.rerun.camera_video(
                        cam, color.data, color.keyframe, sim_time_s=frame.sim_time_s, capture_ns=frame.capture_ns
                    )
                self.node.rerun.camera_frame(
                    cam, color.jpeg or None, depth_mm, sim_time_s=frame.sim_time_s, capture_ns=frame.capture_ns
                )
        if encoder is not None:
            encoder.close()

    def _color_encoder(self) -> H264Encoder | None:
        cfg = self.config
        if cfg.codec != "h264":
            return None
        return H264Encoder(
            cfg.width,
            cfg.height,
            fps=cfg.fps,
            bitrate_kbps=cfg.h264_bitrate_kbps,
            keyframe_interval_s=cfg.keyframe_interval_s,
        )

    def _encode_color(self, frame: RawFrame, encoder: H264Encoder | None, header: dict) -> ColorFrame:
        if encoder is None:
            return ColorFrame(jpeg=encode_color_jpeg(frame.rgb, self.config.jpeg_quality), **header)
        now_s = time.monotonic()
        if self._keyframe_asked and now_s - self._last_keyframe_s >= self.config.min_keyframe_gap_s:
            self._keyframe_asked = False
            encoder.request_keyframe()
        target = self.rates.bitrate
        if target is not None and round(target.kbps) != round(self.bitrate_kbps):
            self.bitrate_kbps = float(encoder.set_bitrate_kbps(target.kbps))
        picture = encoder.encode(frame.rgb)
        if picture.keyframe:
            self.keyframes += 1
            self._last_keyframe_s = now_s
        return ColorFrame(codec="h264", data=picture.data, keyframe=picture.keyframe, **header)

    def _depth_due(self, frame: RawFrame) -> bool:
        # 0.9 of the period: a depth rate equal to the colour's takes every frame despite jitter.
        if frame.capture_ns - self._last_depth_capture_ns < 0.9e9 / self.rates.depth.fps:
            return False
        self._last_depth_capture_ns = frame.capture_ns
        return True

    def _depth_scale_for(self, frame: RawFrame) -> int | None:
        """The block size to send this frame's depth in, or None: no depth with this frame.

        The depth's rate and block size are the link controller's; but when a consumer asked
        for a whole frame (registration, clicks and maps take only whole frames) the next
        frame's depth goes whole, due or not, at most every ``DepthScale.whole_gap_s`` (0.5 s,
        longer on a link that queues them)."""
        since_whole_ns = frame.capture_ns - self._last_whole_depth_ns
        asked = self._whole_depth_asked and since_whole_ns >= self.rates.depth_scale.whole_gap_s * 1e9
        if not asked and not self._depth_due(frame):
            return None
        scale = self.rates.depth_scale.scale
        if asked or scale == 1:
            self._whole_depth_asked = False  # any whole frame answers the request
            self._last_whole_depth_ns = frame.capture_ns
            return 1
        return scale

    def _encode_depth(self, frame: RawFrame, scale: int) -> tuple[np.ndarray, bytes]:
        """The sensor's depth at full resolution (for Rerun, here), and on the wire in ``scale``-pixel blocks."""
        depth_mm = depth_m_to_mm(self.sensor.apply(frame.depth_m, frame.rgb))
        return depth_mm, encode_depth(downscale_depth_mm(depth_mm, scale), self.config.depth_codec)

    def _sent(self, stream: str, rate: RateMeter, t0: float, took_ms: Window) -> None:
        took_ms.add((time.perf_counter() - t0) * 1000)
        rate.tick()
        self._last_sent_s[stream] = time.monotonic()
        self._first_sent_s.setdefault(stream, self._last_sent_s[stream])

    # --- the service -----------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        join = start_workers(stop, self.render_loop, self.encode_loop)
        while not stop.wait(1.0):
            if self.info is not None:
                self.info_out.put(self.info)
                self.node.rerun.camera_info(self.info)  # logged once
            rates = self.rates
            self.node.stats.update({
                "fps": self.rate.rate_hz, "frames": float(self.rate.count), "dropped_before_encode": float(self.dropped),
                "still_frames": float(self.still_frames),
                "render_p50_ms": self.render_ms.percentiles(50)[0], "encode_p50_ms": self.encode_ms.percentiles(50)[0],
                "fps_target": rates.color.fps, "rate_decreases": float(rates.color.decreases + rates.depth.decreases),
                "depth_fps": self.depth_rate.rate_hz, "depth_frames": float(self.depth_rate.count),
                "depth_fps_target": rates.depth.fps, "depth_encode_p50_ms": self.depth_encode_ms.percentiles(50)[0],
                "depth_scale": float(rates.depth_scale.scale), "depth_scale_changes": float(rates.depth_scale.changes),
                "color_rate_decreases": float(rates.color.decreases), "depth_rate_decreases": float(rates.depth.decreases),
                "keyframes": float(self.keyframes), "keyframe_requests": float(self.keyframe_requests),
                "whole_depth_requests": float(self.whole_depth_requests),
                "h264_bitrate_kbps": self.bitrate_kbps,
                "bitrate_decreases": float(rates.bitrate.decreases if rates.bitrate else 0),
            })  # fmt: skip
        join()


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, CameraService, config_type=CameraConfig, default_name="camera_main", default_site="remote")


if __name__ == "__main__":
    sys.exit(main())
