"""What one camera's stream looks like on arrival, summarised for the camera to fit the link.

Every colour and depth sample that reaches this site is counted (bytes, arrival time,
frame index), whether or not a service later takes it. It takes the messages from the
Node's fan-out, the same decoded message the RgbdStream of this process gets, and never
decodes an image. Bytes are the image bytes (the envelope's ~100 B left out).

A frame is complete when both halves arrived; its latency is from capture at the camera
to its later half here.

Queueing shows up as latency above the least latency seen lately (the base delay of the
path plus one frame's serialisation). Using that difference, not the latency itself, keeps
the signal free of any offset between the two hosts' clocks. The window's *least* latency
is what counts (as in LEDBAT): a queue delays every frame, while a retransmitted packet or
a busy CPU delays only some.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.messages import ColorFrame, DepthFrame, StreamFeedback
from common.node import Node

WINDOW_S = 1.0
MIN_FRAMES = 4  # a window spans at least this many frames (up to MAX_WINDOW_S), so slow streams still say something
MAX_WINDOW_S = 5.0
BASE_HISTORY_S = 30.0  # the least latency over this long is the path's base delay
_PENDING_LIMIT = 64  # half-frames waiting for their partner; older ones are lost


@dataclass(frozen=True)
class Arrival:
    at_s: float  # monotonic, here
    frame_index: int
    latency_ms: float
    bytes: int


class FeedbackMeter:
    """Counts one camera's arriving samples; :meth:`feedback` summarises the last second."""

    def __init__(self, node: Node, camera: str, *, window_s: float = WINDOW_S) -> None:
        self.node, self.camera, self.window_s = node, camera, window_s
        self._lock = threading.Lock()
        self._halves: dict[int, tuple[int, int]] = {}  # frame index -> (bytes, capture_ns) of the first half
        self._complete: deque[Arrival] = deque()
        self._base: deque[tuple[float, float]] = deque()  # (at_s, latency_ms), increasing latency
        keys = node.keys
        node.subscribe(keys.camera_color(camera), ColorFrame, lambda m: self._on_sample(m, len(m.jpeg)))
        node.subscribe(keys.camera_depth(camera), DepthFrame, lambda m: self._on_sample(m, len(m.png)))

    def _on_sample(self, msg: ColorFrame | DepthFrame, size: int) -> None:
        now_ns, now_s = time.time_ns(), time.monotonic()
        with self._lock:
            first = self._halves.pop(msg.frame_index, None)
            if first is None:
                self._halves[msg.frame_index] = (size, msg.capture_ns)
                while len(self._halves) > _PENDING_LIMIT:
                    self._halves.pop(min(self._halves))
                return
            arrival = Arrival(now_s, msg.frame_index, (now_ns - msg.capture_ns) / 1e6, first[0] + size)
            self._complete.append(arrival)
            self._note_base(arrival)
            self._forget_before(now_s)

    def _note_base(self, arrival: Arrival) -> None:
        # A monotonic deque: the front is the least latency within BASE_HISTORY_S.
        while self._base and self._base[-1][1] >= arrival.latency_ms:
            self._base.pop()
        self._base.append((arrival.at_s, arrival.latency_ms))

    def _forget_before(self, now_s: float) -> None:
        while self._complete and self._complete[0].at_s < now_s - MAX_WINDOW_S:
            self._complete.popleft()
        while self._base and self._base[0][0] < now_s - BASE_HISTORY_S:
            self._base.popleft()

    def feedback(self) -> StreamFeedback:
        """The last window: complete frames, indices missing between them, bytes, queueing."""
        now_s = time.monotonic()
        with self._lock:
            self._forget_before(now_s)
            recent = [a for a in self._complete if a.at_s >= now_s - self.window_s]
            window = recent if len(recent) >= MIN_FRAMES else list(self._complete)[-MIN_FRAMES:]
            base_ms = self._base[0][1] if self._base else 0.0
        if not window:
            return StreamFeedback(camera=self.camera, window_s=MAX_WINDOW_S, frames=0, frames_lost=0,
                                  bytes_received=0, latency_p50_ms=0.0, queue_delay_ms=0.0)
        span_s = min(MAX_WINDOW_S, max(self.window_s, now_s - window[0].at_s))
        indices = [a.frame_index for a in window]
        latencies = [a.latency_ms for a in window]
        return StreamFeedback(
            camera=self.camera, window_s=span_s, frames=len(window),
            frames_lost=max(0, max(indices) - min(indices) + 1 - len(set(indices))),
            bytes_received=sum(a.bytes for a in window), latency_p50_ms=float(np.median(latencies)),
            queue_delay_ms=max(0.0, min(latencies) - base_ms),
        )
