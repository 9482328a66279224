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
