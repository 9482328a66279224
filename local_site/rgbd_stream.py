"""Newest-only frames of one remote camera, decoded (and paired) at the local site.

Colour and depth travel on separate keys at their own rates (the depth may come at a
fraction of the colour's rate, and later, being larger). ``next`` pairs the newest depth
frame with the colour frame of the same index (both were rendered together) and decodes
both (JPEG or H.264 colour; zstd or PNG depth, a thin link's coarser depth brought back to
the camera's grid, for the consumers that ask: ``coarse=True``); ``next_color`` gives the newest colour alone (what an operator watches). Older
frames are dropped, never queued. Every local service that looks at images takes them
from here. Arriving messages come from the Node's fan-out (decoded once per process,
shared with e.g. the monitor's FeedbackMeter; ~15 µs for a 220 KB frame). JPEG and depth
images are decoded only when taken; H.264 pictures are decoded as they arrive, in order,
by this stream's one ``H264Receiver`` (a picture it refuses is never shown, and the camera
is asked for a keyframe), and turned into RGB only when taken. A colour image decoded for
``next_color`` is reused by ``next`` rather than decoded twice. Make one RgbdStream per
camera per process: each is a decoder.

A stream nobody takes from costs nothing: once ``idle_after_s`` pass without a ``next``
or ``next_color``, it stops listening to the colour and depth keys (the router then
forwards none of their bytes to this process) and forgets its frames; the next take
listens again and gets frames from the next H.264 keyframe on (the receiver asks for one).
Services that look at images only now and then (registration runs, teaching clicks) pay
for the stream only while they look; a stats-only consumer (``stream_feedback``) never
decodes at all.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import av
import numpy as np

from common.camera_model import PinholeIntrinsics
from common.errors import WireError
from common.image_codec import decode_color_jpeg, decode_depth, depth_mm_to_m, upscale_depth_mm
from common.messages import CameraInfo, ColorFrame, DepthFrame, KeyframeRequest
from common.node import Node, Subscription
from common.video_codec import to_rgb
from local_site.h264_receiver import H264Receiver

IDLE_AFTER_S = 5.0  # no take for this long: stop listening until the next one
RECENT_COLOR_FRAMES = (
    32  # colour messages (with their H.264 pictures: ~0.46 MB each at 640x480) kept for a later depth (~1 s at 30 fps)
)
DECODED_COLOR_FRAMES = 4  # decoded colour images kept for reuse
WHOLE_DEPTH_REQUEST_PERIOD_S = 0.5  # a take waiting for a whole depth frame asks the camera at most this often


@dataclass(frozen=True)
class RgbdFrame:
    camera: str
    frame_index: int
    sim_time_s: float
    capture_ns: int  # wall clock when the remote camera took the state it rendered
    decoded_ns: int  # wall clock when both images were decoded here
    rgb: np.ndarray | None  # (H, W, 3) uint8; None only when taken with rgb=False (an H.264 picture left as decoded)
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = no reading
    intrinsics: PinholeIntrinsics


@dataclass(frozen=True)
class _Color:
    msg: ColorFrame
    picture: av.VideoFrame | None  # H.264: the decoded picture (YUV); JPEG: None, decoded when taken


@dataclass(frozen=True)
class ColorImage:
    camera: str
    frame_index: int
    sim_time_s: float
    capture_ns: int
    decoded_ns: int
    rgb: np.ndarray | None  # (H, W, 3) uint8; None only when taken with rgb=False (an H.264 picture left as decoded)


class RgbdStream:
    def __init__(self, node: Node, camera: str, *, idle_after_s: float | None = IDLE_AFTER_S) -> None:
        """``idle_after_s``: stop listening after this long without a take (None: never)."""
        keys = node.keys
        self.node, self.camera, self.idle_after_s = node, camera, idle_after_s
        self._cond = threading.Condition()
        # Recent colour by frame index: the message and, for H.264, its decoded picture.
        self._colors: OrderedDict[int, _Color] = OrderedDict()
        self._newest_color: _Color | None = None  # not yet taken by next_color
        # Newest depth not yet taken by next: [False] at full resolution, [True] at any (coarse=True).
        self._depth: dict[bool, DepthFrame | None] = {False: None, True: None}
        self._rgb: OrderedDict[int, np.ndarray] = OrderedDict()  # decoded colour, by frame index
        self.intrinsics: PinholeIntrinsics | None = None
        self.skipped = 0  # depth frames (so RGB-D frames) that arrived but were replaced by newer ones before use
        self.unpaired = 0  # depth frames whose colour never came (or came too long before)
        self._newest_depth_scale = 1  # the last depth frame's block size: > 1, the link is thin
        self._whole_out = None  # camera/<cam>/keyframe, made at the first wait for a whole depth frame
        self._last_whole_request_s = -float("inf")
        self.whole_depth_requests = 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"jpeg-{camera}")
        self.h264: H264Receiver | None = None  # made at the first H.264 frame
        self.pauses = 0  # times it stopped listening for want of takes
        self._listen_lock = threading.Lock()
        self._listening: list[Subscription] = []
        self._last_take_s = time.monotonic()
        self._takers = 0  # in next / next_color now: a long wait is not idleness
        node.subscribe(keys.camera_info(camera), CameraInfo, self._on_info)
        with self._taking():
            pass

    @contextmanager
    def _taking(self) -> Iterator[None]:
        """Around every take: listen (again, after a pause) and count as not idle meanwhile."""
        with self._listen_lock:
            self._takers += 1
            if not self._listening:
                if self.h264 is not None:
                    self.h264.rejoin()
                keys = self.node.keys
                self._listening = [
                    self.node.subscribe(keys.camera_color(self.camera), ColorFrame, self._on_color),
                    self.node.subscribe(keys.camera_depth(self.camera), DepthFrame, self._on_depth),
                ]
        try:
            yield
        finally:
            with self._listen_lock:
                self._takers -= 1
                self._last_take_s = time.monotonic()

    def _pause_if_idle(self) -> None:
        """On the worker thread (undeclaring from Zenoh's own callback could wait on itself)."""
        with self._listen_lock:
            if not self._listening or self._takers or time.monotonic() - self._last_take_s < self.idle_after_s:
                return
            listening, self._listening = self._listening, []
            self.pauses += 1
        for sub in listening:
            sub.undeclare()
        with self._cond:  # nothing old is handed out when someone takes again
            self._colors.clear()
            self._rgb.clear()
            self._newest_color, self._depth = None, {False: None, True: None}

    def _check_idle(self) -> None:
        if self.idle_after_s is not None and time.monotonic() - self._last_take_s >= self.idle_after_s:
            try:
                self._pool.submit(self._pause_if_idle)
            except RuntimeError:
                pass  # closed: the stream is going away anyway

    def _on_info(self, msg: CameraInfo) -> None:
        self.intrinsics = PinholeIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy)

    def _on_color(self, msg: ColorFrame) -> None:
        self._check_idle()
        if msg.codec != "h264":
            self._keep_color(_Color(msg, None))
            return
        if self.h264 is None:
            self.h264 = H264Receiver(
                self.node, self.camera, lambda m, picture, _arrival_ns: self._keep_color(_Color(m, picture))
            )
        self.h264.put(msg)

    def _keep_color(self, color: _Color) -> None:
        index = color.msg.frame_index
        with self._cond:
            if self._colors and index < next(reversed(self._colors)):
                self._colors.clear()  # the camera restarted: its indices begin again
                self._rgb.clear()
            self._colors[index] = color
            while len(self._colors) > RECENT_COLOR_FRAMES:
                self._colors.popitem(last=False)
            self._newest_color = color
            self._cond.notify_all()

    def _on_depth(self, msg: DepthFrame) -> None:
        with self._cond:
            if self._depth[True] is not None:
                self.skipped += 1
            self._depth[True] = msg
            self._newest_depth_scale = msg.scale
            if msg.scale == 1:
                self._depth[False] = msg
            self._cond.notify_all()

    def _wait(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not (ready() and self.intrinsics):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._cond.wait(remaining)
        return True

    def _rgb_of(self, color: _Color, want_rgb: bool = True) -> np.ndarray | None:
        """The decoded colour image of ``color`` (reused if decoded before); WireError if bad.
        ``want_rgb=False``: an H.264 picture (decoded already, in order) is only checked, not
        turned into RGB (None)."""
        index = color.msg.frame_index
        with self._cond:
            rgb = self._rgb.get(index)
        if rgb is None:
            k = self.intrinsics
            if color.picture is None:
                rgb = decode_color_jpeg(color.msg.jpeg, (k.height, k.width))
            elif (color.picture.height, color.picture.width) != (k.height, k.width):
                raise WireError(
                    f"H.264 picture is {color.picture.width}x{color.picture.height}, the camera's {k.width}x{k.height}",
                    cause="shape",
                )
            elif not want_rgb:
                return None
            else:
                rgb = to_rgb(color.picture)
            with self._cond:
                self._rgb[index] = rgb
                while len(self._rgb) > DECODED_COLOR_FRAMES:
                    self._rgb.popitem(last=False)
        return rgb

    def next_color(self, timeout_s: float = 1.0, *, rgb: bool = True) -> ColorImage | None:
        """The newest colour frame not yet returned here, decoded; None if none came in time.
        ``rgb=False`` (a consumer that only measures, as the monitor): an H.264 picture is not
        turned into RGB (~1 ms a picture), its ``rgb`` is None."""
        with self._taking():
            return self._next_color(timeout_s, rgb)

    def _next_color(self, timeout_s: float, want_rgb: bool = True) -> ColorImage | None:
        with self._cond:
            if not self._wait(lambda: self._newest_color is not None, timeout_s):
                return None
            color, self._newest_color = self._newest_color, None
        try:
            rgb = self._rgb_of(color, want_rgb)
        except WireError as exc:
            self.node.rejections.add(self.node.keys.camera_color(self.camera), exc)
            return None
        msg = color.msg
        return ColorImage(self.camera, msg.frame_index, msg.sim_time_s, msg.capture_ns, time.time_ns(), rgb)

    def _ask_whole_depth(self) -> None:
        """The depth comes in blocks and a take waits for a whole frame: ask the camera for one
        (it sends the next frame due whole), at most every ``WHOLE_DEPTH_REQUEST_PERIOD_S``."""
        now_s = time.monotonic()
        if now_s - self._last_whole_request_s < WHOLE_DEPTH_REQUEST_PERIOD_S:
            return
        self._last_whole_request_s = now_s
        if self._whole_out is None:
            self._whole_out = self.node.publisher(self.node.keys.camera_keyframe(self.camera))
        self.whole_depth_requests += 1
        self._whole_out.put(
            KeyframeRequest(camera=self.camera, reason="waiting for a whole depth frame", whole_depth=True)
        )

    def _take_pair(self, timeout_s: float, coarse: bool) -> tuple[_Color, DepthFrame] | None:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                while True:  # a whole frame may be asked for again while waiting (the request may be lost)
                    if not coarse and self._depth[False] is None and self._newest_depth_scale > 1:
                        self._ask_whole_depth()
                    left_s = deadline - time.monotonic()
                    if self._wait(lambda: self._depth[coarse] is not None, min(left_s, WHOLE_DEPTH_REQUEST_PERIOD_S)):
                        break
                    if left_s <= WHOLE_DEPTH_REQUEST_PERIOD_S:
                        return None
                depth = self._depth[coarse]
                color = self._colors.get(depth.frame_index)
                if color is not None or (self._colors and next(reversed(self._colors)) > depth.frame_index + 2):
                    self._depth[coarse] = None  # paired, or its colour is not coming: the next depth then
                if color is not None:
                    return color, depth
                if self._depth[coarse] is None:
                    self.unpaired += 1
                    continue
                # Its colour may still be on its way (the two keys are not ordered): wait a little.
                self._cond.wait(min(0.05, max(0.0, deadline - time.monotonic())))
                if time.monotonic() >= deadline:
                    return None

    def next(self, timeout_s: float = 1.0, *, rgb: bool = True, coarse: bool = False) -> RgbdFrame | None:
        """The newest complete (colour + depth) frame not yet returned, or None if none came in
        time. ``rgb=False``: as for ``next_color``, the depth decoded all the same.

        Only full-resolution depth unless ``coarse``: on a thin link the camera sends its depth
        in pixel blocks, and a whole frame whenever a take here waits for one (asked for on
        ``camera/<cam>/keyframe``, at most twice a second; the camera paces them to the link),
        which is what registration, clicks and maps get (their accuracy is the full frame's). A
        consumer that shows or measures the stream (the monitor) takes every frame, blocks
        brought back to the camera's grid."""
        with self._taking():
            return self._next(timeout_s, rgb, coarse)

    def _next(self, timeout_s: float, want_rgb: bool = True, coarse: bool = False) -> RgbdFrame | None:
        pair = self._take_pair(timeout_s, coarse)
        if pair is None:
            return None
        color, depth = pair
        k = self.intrinsics
        keys = self.node.keys
        rgb = self._pool.submit(self._rgb_of, color, want_rgb)
        try:
            depth_m = depth_mm_to_m(self._depth_mm(depth, k))
        except WireError as exc:
            self.node.rejections.add(keys.camera_depth(self.camera), exc)
            return None
        try:
            rgb = rgb.result()
        except WireError as exc:
            self.node.rejections.add(keys.camera_color(self.camera), exc)
            return None
        msg = color.msg
        return RgbdFrame(self.camera, msg.frame_index, msg.sim_time_s, msg.capture_ns, time.time_ns(), rgb, depth_m, k)

    @staticmethod
    def _depth_mm(depth: DepthFrame, k: PinholeIntrinsics) -> np.ndarray:
        """The depth on the camera's grid: a thin link's frame of ``scale``-pixel blocks back
        at full size (``upscale_depth_mm``), so every consumer sees colour and depth aligned."""
        s = depth.scale
        if k.height % s or k.width % s:
            raise WireError(f"a depth of {s}x{s} blocks does not tile the camera's {k.width}x{k.height}", cause="shape")
        return upscale_depth_mm(decode_depth(depth.data, depth.codec, (k.height // s, k.width // s)), s)

    def close(self) -> None:
        self._pool.shutdown(wait=False)
        if self.h264 is not None:
            self.h264.close()
