"""Small measurement helpers: latency windows and rates, for reports and health."""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np


class Window:
    """The last ``size`` samples of a quantity, with percentiles."""

    def __init__(self, size: int = 5000) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()
        self.count = 0

    def add(self, value: float) -> None:
        with self._lock:
            self._values.append(value)
            self.count += 1

    def percentiles(self, *qs: float) -> list[float]:
        with self._lock:
            values = np.fromiter(self._values, float)
        if values.size == 0:
            return [float("nan")] * len(qs)
        return [float(v) for v in np.percentile(values, qs)]

    def summary(self) -> dict[str, float]:
        p50, p99 = self.percentiles(50, 99)
        return {"p50": round(p50, 3), "p99": round(p99, 3), "n": self.count}


class RateMeter:
    """Events per second over the time since the first event."""

    def __init__(self) -> None:
        self.count = 0
        self._first_s: float | None = None
        self._last_s: float | None = None

    def tick(self, now_s: float | None = None) -> None:
        now_s = time.monotonic() if now_s is None else now_s
        if self._first_s is None:
            self._first_s = now_s
        self._last_s = now_s
        self.count += 1

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self._last_s == self._first_s:
            return 0.0
        return (self.count - 1) / (self._last_s - self._first_s)


class LeastOver:
    """The least value seen within the last ``history_s`` seconds (a monotonic deque: O(1)
    amortised per sample). The least one-way delay of a path is its base delay, and a
    sample's delay above it is time it spent queued, whatever the offset between the two
    hosts' clocks: the stream feedback and the operator heartbeat both measure it so."""

    def __init__(self, history_s: float) -> None:
        self.history_s = history_s
        self._samples: deque[tuple[float, float]] = deque()  # (at_s, value), values increasing

    def add(self, at_s: float, value: float) -> float:
        """Note ``value`` seen at ``at_s``; returns the least within the history."""
        while self._samples and self._samples[-1][1] >= value:
            self._samples.pop()
        self._samples.append((at_s, value))
        self.forget_before(at_s - self.history_s)
        return self._samples[0][1]

    def forget_before(self, at_s: float) -> None:
        while len(self._samples) > 1 and self._samples[0][0] < at_s:
            self._samples.popleft()

    @property
    def least(self) -> float | None:
        return self._samples[0][1] if self._samples else None
