"""Every service's health as one watcher sees it: the CPU each service used over a run,
and the camera streams' figures as the local monitor measured them.

For reports (the demo, the bench): it listens on ``health/**`` and keeps, per
"site/service", the ``cpu_percent`` samples each Node publishes once a second. The first
``skip_s`` seconds of each service are left out (imports and start-up are not its steady
cost).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import zenoh

from common.errors import WireError
from common.keys import Keys
from common.messages import ServiceHealth, decode


class HealthWatch:
    def __init__(self, session: zenoh.Session, keys: Keys, *, skip_s: float = 3.0) -> None:
        self.skip_s = skip_s
        self._lock = threading.Lock()
        self._first_s: dict[str, float] = {}
        self._cpu: dict[str, list[float]] = defaultdict(list)
        self.latest: dict[str, ServiceHealth] = {}
        self.malformed = 0  # health messages that did not decode (reported, not logged per message)
        self._subscriber = session.declare_subscriber(f"{keys.root}/health/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), ServiceHealth)
        except WireError:
            self.malformed += 1
            return
        name, now_s = f"{msg.site}/{msg.service}", time.monotonic()
        with self._lock:
            self.latest[name] = msg
            first = self._first_s.setdefault(name, now_s)
            if "cpu_percent" in msg.stats and now_s - first >= self.skip_s:
                self._cpu[name].append(msg.stats["cpu_percent"])

    def cpu_percent(self) -> dict[str, float]:
        """Mean CPU % of one core per service over the run (after its first ``skip_s``), and
        ``total``: their sum (out of 100 × the cores)."""
        with self._lock:
            per = {name: round(sum(v) / len(v), 1) for name, v in sorted(self._cpu.items()) if v}
        return {**per, "total": round(sum(per.values()), 1)} if per else {}

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass  # the session is already closed


def stream_figures(stats: dict[str, float], camera: str) -> dict[str, dict[str, float]]:
    """Per stream of ``camera`` (colour; RGB-D, i.e. depth with its colour), from the local
    monitor's health stats: decoded fps and capture → decoded latency, and what arrives
    (fps, Mbit/s, queueing)."""

    def get(name: str) -> float:
        return round(stats.get(f"camera/{camera}/{name}", float("nan")), 2)

    return {
        "color": {
            "fps": get("color/fps"),
            "latency_p50_ms": get("color/latency_p50_ms"),
            "latency_p99_ms": get("color/latency_p99_ms"),
            "arrived_fps": get("color/arrived_fps"),
            "mbit_s": get("color/mbit_s"),
            "queue_delay_ms": get("color/queue_delay_ms"),
        },
        "depth": {
            "fps": get("fps"),
            "latency_p50_ms": get("latency_p50_ms"),
            "latency_p99_ms": get("latency_p99_ms"),
            "arrived_fps": get("depth/arrived_fps"),
            "mbit_s": get("depth/mbit_s"),
            "queue_delay_ms": get("depth/queue_delay_ms"),
        },
    }
