"""Newest-only RGB-D frames of one remote camera, decoded and paired at the local site.

Colour and depth travel on separate keys; this pairs them by frame index, keeps only the
newest pair (older ones are dropped, never queued), and decodes JPEG and PNG in parallel.
Every local service that looks at images takes them from here. Arriving messages come
from the Node's fan-out (decoded once per process, shared with e.g. the monitor's
FeedbackMeter; ~15 µs for a 220 KB frame); the images in them are decoded only when
taken, so a service that takes few frames (or none, while idle) pays for no others.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from common.camera_model import PinholeIntrinsics
from common.errors import WireError
from common.image_codec import decode_color_jpeg, decode_depth_png, depth_mm_to_m
from common.messages import CameraInfo, ColorFrame, DepthFrame
from common.node import Node


@dataclass(frozen=True)
class RgbdFrame:
    camera: str
    frame_index: int
    sim_time_s: float
    capture_ns: int  # wall clock when the remote camera took the state it rendered
    decoded_ns: int  # wall clock when both images were decoded here
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = no reading
    intrinsics: PinholeIntrinsics


class RgbdStream:
    def __init__(self, node: Node, camera: str) -> None:
        keys = node.keys
        self.node, self.camera = node, camera
        self._cond = threading.Condition()
        self._color: ColorFrame | None = None  # newest messages; their images decoded only when taken
        self._depth: DepthFrame | None = None
        self.intrinsics: PinholeIntrinsics | None = None
        self.skipped = 0  # frames that arrived but were replaced by newer ones before use
        self._last_index: int | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"jpeg-{camera}")
        node.subscribe(keys.camera_color(camera), ColorFrame, self._on_color)
        node.subscribe(keys.camera_depth(camera), DepthFrame, self._on_depth)
        node.subscribe(keys.camera_info(camera), CameraInfo, self._on_info)

    def _on_info(self, msg: CameraInfo) -> None:
        self.intrinsics = PinholeIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy)

    def _on_color(self, msg: ColorFrame) -> None:
        with self._cond:
            self._color = msg
            self._cond.notify_all()

    def _on_depth(self, msg: DepthFrame) -> None:
        with self._cond:
            self._depth = msg
            self._cond.notify_all()

    def _take_pair(self, timeout_s: float) -> tuple[ColorFrame, DepthFrame] | None:
        deadline = time.monotonic() + timeout_s
        color = depth = None
        while True:
            with self._cond:
                while (self._color is None and color is None) or (self._depth is None and depth is None) or not self.intrinsics:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
                new_c, new_d, self._color, self._depth = self._color, self._depth, None, None
            color, depth = new_c or color, new_d or depth
            if color is not None and depth is not None:
                if color.frame_index == depth.frame_index:
                    return color, depth
                # Keep the newer half; wait for its partner.
                color, depth = (None, depth) if color.frame_index < depth.frame_index else (color, None)

    def next(self, timeout_s: float = 1.0) -> RgbdFrame | None:
        """The newest complete frame not yet returned, or None if none came in time."""
        pair = self._take_pair(timeout_s)
        if pair is None:
            return None
        color, depth = pair
        k = self.intrinsics
        hw = (k.height, k.width)
        try:
            rgb = self._pool.submit(decode_color_jpeg, color.jpeg, hw)
            depth_m = depth_mm_to_m(decode_depth_png(depth.png, hw))
            rgb = rgb.result()
        except WireError as exc:
            self.node.rejections.add(self.node.keys.camera_color(self.camera), exc)
            return None
        if self._last_index is not None and color.frame_index > self._last_index + 1:
            self.skipped += color.frame_index - self._last_index - 1
        self._last_index = color.frame_index
        return RgbdFrame(self.camera, color.frame_index, color.sim_time_s, color.capture_ns, time.time_ns(), rgb, depth_m, k)

    def close(self) -> None:
        self._pool.shutdown(wait=False)
