"""One open page: its websocket, the feed it watches, and how its frames fare.

Video is newest-only with one frame in flight: the next frame goes out when the page has
drawn the last one (or after ``frame_ack_timeout_s``), so a slow page or link sees fresh
frames at a lower rate instead of an ever older queue.
"""

from __future__ import annotations

import asyncio
import collections
import json
import time

from aiohttp import web

from common.limits import TokenBucket
from common.stats import Window
from local_site.console.access import Operator
from local_site.console.feeds import JpegFeed
from local_site.console.inbound import FrameAck
from local_site.console.lease import Holder

FPS_WINDOW = 60  # frames over which the shown rate is taken


class PageSession:
    def __init__(
        self,
        ws: web.WebSocketResponse,
        *,
        ack_timeout_s: float,
        budget: TokenBucket,
        teleop_budget: TokenBucket,
        operator: Operator,
        page_id: int,
    ) -> None:
        self.ws, self.ack_timeout_s = ws, ack_timeout_s
        self.operator = operator  # the logged-in session this page belongs to
        self.holder = Holder(operator.operator_id, page_id)  # what the control lease binds to
        self.budget = budget  # this page's own rate limit: one page cannot spend another's
        self.teleop_budget = teleop_budget  # its streamed drive/jog/control messages, apart from requests
        self.teleop_said: tuple[str, bool, str] | None = None  # the last teleop answer shown (said once, not at 20 Hz)
        self.in_flight = 0  # requests sent on and not yet answered
        self.feed: JpegFeed | None = None
        self.view: tuple[str, str] | None = None
        self._view_changed = asyncio.Event()
        self._acked = asyncio.Event()
        self._in_flight: dict[int, tuple[int, int]] = {}  # frame_index -> (capture_ns, arrival at the console ns)
        self._shown_s: collections.deque[float] = collections.deque(maxlen=FPS_WINDOW)
        self.latency_ms = Window(1000)  # capture → drawn in the page
        self.behind_raw_ms = Window(1000)  # arrival at the console → drawn in the page
        self.frames_shown = 0

    async def send_json(self, data: dict) -> None:
        if not self.ws.closed:
            try:
                await self.ws.send_str(json.dumps(data))
            except ConnectionError:
                pass  # the page went away; its handler ends the session

    def watch(self, view: tuple[str, str], feed: JpegFeed) -> None:
        if self.feed is not None:
            self.feed.release()
        self.view, self.feed = view, feed
        feed.acquire()
        self._shown_s.clear()
        self._view_changed.set()

    def close(self) -> None:
        if self.feed is not None:
            self.feed.release()
            self.feed = None

    def on_ack(self, ack: FrameAck) -> None:
        sent = self._in_flight.pop(ack.frame_index, None)
        if sent is not None:
            capture_ns, arrival_ns = sent
            self.latency_ms.add(ack.shown_ms - capture_ns / 1e6)
            self.behind_raw_ms.add(ack.shown_ms - arrival_ns / 1e6)
            self._shown_s.append(time.monotonic())
            self.frames_shown += 1
        self._acked.set()

    @property
    def fps(self) -> float:
        shown = list(self._shown_s)
        if len(shown) < 2 or shown[-1] <= shown[0] or time.monotonic() - shown[-1] > 2.0:
            return 0.0
        return (len(shown) - 1) / (shown[-1] - shown[0])

    async def send_frames(self) -> None:
        """Send the watched feed's newest frames until the page closes."""
        version = -1
        while not self.ws.closed:
            feed, view = self.feed, self.view
            if feed is None or view is None:
                self._view_changed.clear()
                await self._view_changed.wait()
                continue
            self._view_changed.clear()
            version = await feed.newer_than(version, 1.0)
            if self._view_changed.is_set() or feed is not self.feed:
                version = -1
                continue
            taken = feed.take()
            if taken is None:
                continue
            frame, arrival_ns = taken
            header = json.dumps(
                {
                    "camera": view[0],
                    "layer": view[1],
                    "frame_index": frame.frame_index,
                    "capture_ns": frame.capture_ns,
                    "sim_time_s": frame.sim_time_s,
                }
            ).encode()
            self._in_flight = {frame.frame_index: (frame.capture_ns, arrival_ns)}
            self._acked.clear()
            try:
                await self.ws.send_bytes(len(header).to_bytes(4, "big") + header + frame.jpeg)
            except ConnectionError:
                return
            try:
                await asyncio.wait_for(self._acked.wait(), self.ack_timeout_s)
            except TimeoutError:
                pass  # an ack lost or a page in the background: send the next one anyway
