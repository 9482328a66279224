"""How one camera's colour and depth streams look on arrival, summarised for the camera
to fit each stream's rate to the link.

Every colour and depth sample that reaches this site is counted (bytes, arrival time,
publisher sequence number), whether or not a service later takes it. It takes the
messages from the Node's fan-out, the same decoded message the RgbdStream of this process
gets, and never decodes an image. Bytes are the image bytes (the envelope's ~100 B left
out). Each stream is measured on its own: its latency is from capture at the camera to
its arrival here, and its losses are gaps in its publisher's sequence numbers (the depth
skips frame indices on purpose when it runs slower than the colour).

Queueing shows up as latency above the least latency seen lately (the base delay of the
path plus one frame's serialisation). Using that difference, not the latency itself, keeps
the signal free of any offset between the two hosts' clocks. The window's *least* latency
is what counts (as in LEDBAT): a queue delays every frame, while a retransmitted packet or
a busy CPU delays only some. A depth frame's least latency depends on its size (its own
serialisation on a thin link: a full-resolution frame ~190 ms at 10 Mbit/s, one of 4x4
blocks ~12 ms), so each depth ``scale`` has its own least latency: a depth that steps up
in resolution is judged by whether its frames queue, not by being larger than the last.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.messages import CAMERA_STREAMS, ColorFrame, DepthFrame, StreamFeedback
from common.node import Node
from common.stats import LeastOver

WINDOW_S = 1.0
MIN_FRAMES = 4  # a window spans at least this many frames (up to MAX_WINDOW_S), so slow streams still say something
MAX_WINDOW_S = 5.0
BASE_HISTORY_S = 30.0  # the least latency over this long is the path's base delay


@dataclass(frozen=True)
class Arrival:
    at_s: float  # monotonic, here
    seq: int  # the publisher's sequence number
    latency_ms: float
    bytes: int
    size_class: int = 1  # frames of one class share a least latency (a depth frame's scale)


class _StreamArrivals:
    """One stream's recent arrivals and its least latency (see the module docstring)."""

    def __init__(self) -> None:
        self.arrivals: deque[Arrival] = deque()
        self.base: dict[int, LeastOver] = {}  # per size class, the least latency: the path's base delay

    def add(self, arrival: Arrival) -> None:
        self.arrivals.append(arrival)
        self.base.setdefault(arrival.size_class, LeastOver(BASE_HISTORY_S)).add(arrival.at_s, arrival.latency_ms)

    def forget_before(self, now_s: float) -> None:
        while self.arrivals and self.arrivals[0].at_s < now_s - MAX_WINDOW_S:
            self.arrivals.popleft()
        for base in self.base.values():
            base.forget_before(now_s - BASE_HISTORY_S)

    def queue_delay_ms(self, window: list[Arrival]) -> float:
        """The window's least latency above the least of its size class (LEDBAT's queueing)."""
        least = {size_class: base.least or 0.0 for size_class, base in self.base.items()}
        return max(0.0, min(a.latency_ms - least.get(a.size_class, a.latency_ms) for a in window))


class FeedbackMeter:
    """Counts one camera's arriving samples; :meth:`feedback` summarises a stream's last second."""

    def __init__(self, node: Node, camera: str, *, window_s: float = WINDOW_S) -> None:
        self.node, self.camera, self.window_s = node, camera, window_s
        self._lock = threading.Lock()
        self._streams = {stream: _StreamArrivals() for stream in CAMERA_STREAMS}
        keys = node.keys
        node.subscribe(keys.camera_color(camera), ColorFrame, lambda m: self._on_sample("color", m, len(m.image_bytes)))
        node.subscribe(
            keys.camera_depth(camera), DepthFrame, lambda m: self._on_sample("depth", m, len(m.data), m.scale)
        )

    def _on_sample(self, stream: str, msg: ColorFrame | DepthFrame, size: int, size_class: int = 1) -> None:
        now_ns, now_s = time.time_ns(), time.monotonic()
        with self._lock:
            arrivals = self._streams[stream]
            arrivals.add(Arrival(now_s, msg.seq, (now_ns - msg.capture_ns) / 1e6, size, size_class))
            arrivals.forget_before(now_s)

    def feedback(self, stream: str = "color") -> StreamFeedback:
        """The last window of ``stream``: frames, frames missing between them, bytes, queueing."""
        now_s = time.monotonic()
        with self._lock:
            arrivals = self._streams[stream]
            arrivals.forget_before(now_s)
            recent = [a for a in arrivals.arrivals if a.at_s >= now_s - self.window_s]
            window = recent if len(recent) >= MIN_FRAMES else list(arrivals.arrivals)[-MIN_FRAMES:]
            queue_delay_ms = arrivals.queue_delay_ms(window) if window else 0.0
        if not window:
            return StreamFeedback(
                camera=self.camera,
                stream=stream,
                window_s=MAX_WINDOW_S,
                frames=0,
                frames_lost=0,
                bytes_received=0,
                latency_p50_ms=0.0,
                queue_delay_ms=0.0,
            )
        span_s = min(MAX_WINDOW_S, max(self.window_s, now_s - window[0].at_s))
        seqs = [a.seq for a in window]
        restart = max((i for i in range(1, len(seqs)) if seqs[i] < seqs[i - 1]), default=0)
        seqs = seqs[restart:]  # a restarted camera numbers from 1 again: count losses since then
        latencies = [a.latency_ms for a in window]
        return StreamFeedback(
            camera=self.camera,
            stream=stream,
            window_s=span_s,
            frames=len(window),
            frames_lost=max(0, max(seqs) - min(seqs) + 1 - len(set(seqs))),
            bytes_received=sum(a.bytes for a in window),
            latency_p50_ms=float(np.median(latencies)),
            queue_delay_ms=queue_delay_ms,
        )
