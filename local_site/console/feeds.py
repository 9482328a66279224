"""Newest-only JPEG feeds for the page: a camera's colour image or its AR preview.

A feed subscribes to its Zenoh key only while at least one page watches it, so a console
nobody looks at costs the site nothing. Samples arrive on Zenoh's thread through the
Node's fan-out (the envelope decoded once, ~15 µs; a malformed one counted and dropped)
and the newest is kept; the asyncio side is woken and takes only what it sends. A JPEG
travels to the page as it came from the camera: never decoded or re-encoded here. H.264 colour is decoded as it arrives, every picture in order (an ``H264Receiver``, which
refuses a picture it cannot decode whole and asks the camera for a keyframe), and only the
picture a page takes is made into a JPEG (at the page's rate: its acks pace ``take``), once
however many pages watch it. The page keeps drawing JPEG.
"""

from __future__ import annotations

import asyncio
import dataclasses
import threading
import time

import av

from common.image_codec import encode_color_jpeg
from common.messages import ColorFrame
from common.node import Node, Subscription
from common.stats import Window
from common.video_codec import to_rgb
from local_site.h264_receiver import H264Receiver

TRANSCODE_JPEG_QUALITY = 85  # the camera's own JPEG default


class JpegFeed:
    def __init__(self, node: Node, key: str, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.key, self._loop = node, key, loop
        self._lock = threading.Lock()
        # The newest frame and when it arrived here: a JPEG ColorFrame, or an H.264 one with its picture.
        self._newest: tuple[ColorFrame, av.VideoFrame | None, int] | None = None
        self._h264: H264Receiver | None = None
        self._transcoded: tuple[av.VideoFrame, ColorFrame] | None = None  # the picture last made a JPEG, and that
        self._subscriber: Subscription | None = None
        self._viewers = 0
        self.version = 0  # bumped on the loop for each arrival
        self._event = asyncio.Event()
        self.arrival_latency_ms = Window(1000)  # capture → arrival here: the raw stream, for comparison

    # --- watching ------------------------------------------------------------------------

    def acquire(self) -> None:
        self._viewers += 1
        if self._subscriber is None:
            self._subscriber = self.node.subscribe(self.key, ColorFrame, self._on_frame)

    def release(self) -> None:
        self._viewers = max(0, self._viewers - 1)
        if self._viewers == 0 and self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
            with self._lock:
                self._newest, self._transcoded = None, None
                h264, self._h264 = self._h264, None
            if h264 is not None:
                h264.close()  # a new viewer starts a new decoder, from the keyframe it asks for

    def close(self) -> None:
        self._viewers = 1
        self.release()

    # --- frames --------------------------------------------------------------------------

    def _on_frame(self, frame: ColorFrame) -> None:  # Zenoh's thread, through the Node's fan-out
        if frame.codec == "h264":
            self._to_decoder(frame)  # every picture, in order, at once: the next ones refer to it
        else:
            self._keep(frame, None, time.time_ns())

    def _to_decoder(self, frame: ColorFrame) -> None:
        try:
            ours = self.key == self.node.keys.camera_color(frame.camera)
        except ValueError:  # a camera name no key can hold
            ours = False
        if not ours:  # e.g. H.264 on an AR preview key
            self.node.rejections.add(self.key, f"H.264 frame of camera {frame.camera!r} on {self.key}", "codec")
            return
        with self._lock:
            if self._h264 is None:
                self._h264 = H264Receiver(self.node, frame.camera, self._keep)
            h264 = self._h264
        h264.put(frame)

    def _keep(self, frame: ColorFrame, picture: av.VideoFrame | None, arrival_ns: int) -> None:
        with self._lock:
            self._newest = (frame, picture, arrival_ns)
        try:
            self._loop.call_soon_threadsafe(self._bump)
        except RuntimeError:
            pass  # the loop has closed: the console is shutting down

    def _bump(self) -> None:
        self.version += 1
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def newer_than(self, version: int, timeout_s: float) -> int:
        """Wait until a frame newer than ``version`` arrived (or the timeout); the current version."""
        if self.version == version:
            try:
                await asyncio.wait_for(self._event.wait(), timeout_s)
            except TimeoutError:
                pass
        return self.version

    def take(self) -> tuple[ColorFrame, int] | None:
        """The newest frame as a JPEG ColorFrame, with when it arrived here (wall clock, ns);
        None if there is none yet."""
        with self._lock:
            newest = self._newest
        if newest is None:
            return None
        frame, picture, arrival_ns = newest
        if picture is not None:
            frame = self._as_jpeg(frame, picture)
        self.arrival_latency_ms.add((arrival_ns - frame.capture_ns) / 1e6)
        return frame, arrival_ns

    def _as_jpeg(self, frame: ColorFrame, picture: av.VideoFrame) -> ColorFrame:
        """An H.264 picture as the JPEG frame the page draws, made once per picture."""
        done = self._transcoded
        if done is None or done[0] is not picture:
            jpeg = encode_color_jpeg(to_rgb(picture), TRANSCODE_JPEG_QUALITY)
            done = (picture, dataclasses.replace(frame, codec="jpeg", jpeg=jpeg, data=b""))
            self._transcoded = done
        return done[1]
