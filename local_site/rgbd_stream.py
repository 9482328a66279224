"""Newest-only RGB-D frames of one remote camera, decoded and paired at the local site.

Colour and depth travel on separate keys; this pairs them by frame index, keeps only the
newest pair (older ones are dropped, never queued), and decodes JPEG and PNG in parallel.
Every local service that looks at images takes them from here. Arriving samples are only
kept as bytes: a service that takes few frames (or none, while idle) pays for no others.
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
from common.messages import CameraInfo, ColorFrame, DepthFrame, decode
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
        self._color: bytes | None = None  # newest payloads, decoded only when taken
        self._depth: bytes | None = None
        self.intrinsics: PinholeIntrinsics | None = None
        self.skipped = 0  # frames that arrived but were replaced by newer ones before use
        self._last_index: int | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"jpeg-{camera}")
        node.subscribe_raw(keys.camera_color(camera), self._on_color)
        node.subscribe_raw(keys.camera_depth(camera), self._on_depth)
        node.subscribe(keys.camera_info(camera), CameraInfo, self._on_info)

    def _on_info(self, msg: CameraInfo) -> None:
        self.intrinsics = PinholeIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy)

    def _on_color(self, payload: bytes) -> None:
        with self._cond:
            self._color = payload
            self._cond.notify_all()

    def _on_depth(self, payload: bytes) -> None:
        with self._cond:
            self._depth = payload
            self._cond.notify_all()

    def _decoded(self, payload: bytes, msg_type: type, key: str) -> ColorFrame | DepthFrame | None:
        try:
            return decode(payload, msg_type)
        except WireError as exc:
            self.node.rejections.add(key, exc)
            return None

    def _take_pair(self, timeout_s: float) -> tuple[ColorFrame, DepthFrame] | None:
        deadline = time.monotonic() + timeout_s
        keys = self.node.keys
        color = depth = None
        while True:
            with self._cond:
                while (self._color is None and color is None) or (self._depth is None and depth is None) or not self.intrinsics:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
                raw_c, raw_d, self._color, self._depth = self._color, self._depth, None, None
            color = self._decoded(raw_c, ColorFrame, keys.camera_color(self.camera)) if raw_c else color
            depth = self._decoded(raw_d, DepthFrame, keys.camera_depth(self.camera)) if raw_d else depth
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
