"""Newest-only JPEG feeds for the page: a camera's colour image or its AR preview.

A feed subscribes to its Zenoh key only while at least one page watches it, so a console
nobody looks at costs the site nothing. Samples arrive on Zenoh's thread and are kept as
bytes (the newest only); the asyncio side is woken and decodes only what it sends.
The JPEG travels to the page as it came from the camera: never decoded or re-encoded here.
"""

from __future__ import annotations

import asyncio
import threading
import time

from common.errors import WireError
from common.messages import ColorFrame, decode
from common.node import Node, Subscription
from common.stats import Window


class JpegFeed:
    def __init__(self, node: Node, key: str, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.key, self._loop = node, key, loop
        self._lock = threading.Lock()
        self._payload: bytes | None = None
        self._arrival_ns = 0
        self._subscriber: Subscription | None = None
        self._viewers = 0
        self.version = 0  # bumped on the loop for each arrival
        self._event = asyncio.Event()
        self.arrival_latency_ms = Window(1000)  # capture → arrival here: the raw stream, for comparison

    # --- watching ------------------------------------------------------------------------

    def acquire(self) -> None:
        self._viewers += 1
        if self._subscriber is None:
            self._subscriber = self.node.subscribe_raw(self.key, self._on_sample, max_bytes=ColorFrame.MAX_BYTES)

    def release(self) -> None:
        self._viewers = max(0, self._viewers - 1)
        if self._viewers == 0 and self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
            with self._lock:
                self._payload = None

    def close(self) -> None:
        self._viewers = 1
        self.release()

    # --- frames --------------------------------------------------------------------------

    def _on_sample(self, payload: bytes) -> None:  # Zenoh's thread, through the Node's fan-out
        with self._lock:
            self._payload, self._arrival_ns = payload, time.time_ns()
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
        """The newest frame, decoded and checked, with when it arrived here (wall clock, ns);
        None if there is none or it is malformed."""
        with self._lock:
            payload, arrival_ns = self._payload, self._arrival_ns
        if payload is None:
            return None
        try:
            frame = decode(payload, ColorFrame)
        except WireError as exc:
            self.node.rejections.add(self.key, exc)
            with self._lock:
                if self._payload is payload:
                    self._payload = None
            return None
        self.arrival_latency_ms.add((arrival_ns - frame.capture_ns) / 1e6)
        return frame, arrival_ns
