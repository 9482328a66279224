"""Per-key rate limits on the inputs a flood could use to starve a control loop or a service.

Sizes are limited per message type (``Message.MAX_BYTES`` in ``common.messages``) and
checked by ``common.node`` before a payload is even copied out of Zenoh; rates are limited
here, per key, with a token bucket each receiver applies before decoding, so a flood
costs one comparison per message. The limits sit well above what the local site sends
(targets and cmd_vel stream at <= 100 Hz, heartbeats at 20 Hz, stream feedback at 5 Hz
per camera; keyframe requests <= 2 Hz per receiving process and camera; requests are rare).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common.keys import Keys


@dataclass(frozen=True)
class RateLimit:
    """At most ``rate_hz`` messages per second on average, ``burst`` at once."""

    rate_hz: float
    burst: int

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.burst < 1:
            raise ValueError("a rate limit needs rate_hz > 0 and burst >= 1")


def rate_limits(keys: Keys) -> dict[str, RateLimit]:
    """The rate limit of each input key a flood could use (Zenoh key expressions: a ``*``
    stands for one chunk, such as a camera's name)."""
    return {
        keys.arm_target: RateLimit(rate_hz=500.0, burst=250),
        keys.base_cmd_vel: RateLimit(rate_hz=200.0, burst=100),
        keys.operator_heartbeat: RateLimit(rate_hz=200.0, burst=100),
        keys.arm_program: RateLimit(rate_hz=20.0, burst=40),
        keys.arm_gripper: RateLimit(rate_hz=20.0, burst=40),
        keys.stop: RateLimit(rate_hz=50.0, burst=100),
        keys.base_route: RateLimit(rate_hz=20.0, burst=40),
        keys.control_lease: RateLimit(rate_hz=20.0, burst=40),  # renewed a few times a second
        keys.camera_feedback_pattern: RateLimit(rate_hz=50.0, burst=50),  # sent at 5 Hz per camera
        # each receiving process asks at most twice a second per camera; the camera honours a few a second
        keys.camera_keyframe_pattern: RateLimit(rate_hz=20.0, burst=20),
        # The local site's requests come from a person or a scripted operator: a few a second.
        keys.teach_edit: RateLimit(rate_hz=50.0, burst=200),
        keys.teach_command: RateLimit(rate_hz=50.0, burst=200),
        keys.registration_run: RateLimit(rate_hz=20.0, burst=40),
        keys.planning_task: RateLimit(rate_hz=20.0, burst=40),
    }


def limit_for(limits: dict[str, RateLimit], key: str) -> RateLimit | None:
    """The limit on ``key``: its own, or that of the first key expression it matches."""
    if key in limits:
        return limits[key]
    for pattern, limit in limits.items():
        if "*" in pattern and zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)):
            return limit
    return None


class TokenBucket:
    """Thread-safe token bucket; ``take()`` is True if the message may pass."""

    def __init__(self, limit: RateLimit, clock: Callable[[], float] = time.monotonic) -> None:
        self.limit, self._clock = limit, clock
        self._tokens = float(limit.burst)
        self._at = clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = self._clock()
            self._tokens = min(float(self.limit.burst), self._tokens + (now - self._at) * self.limit.rate_hz)
            self._at = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            return False

    def reason(self, key: str) -> str:
        return f"rate limit: more than {self.limit.rate_hz:g} messages/s (burst {self.limit.burst}) on {key}"
