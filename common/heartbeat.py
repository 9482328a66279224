"""Operator presence: the local site's heartbeat, and how the remote site watches it.

Zenoh liveliness sees a killed process at once but a cut link only after the lease
(about a second here), so the robot side watches an application heartbeat instead: the
local site's supervisor publishes one every ``period_ms``; when no *fresh* one has arrived
for ``timeout_ms``, the operator is gone and the robot holds. Fresh: its age on arrival is
at most ``timeout_ms`` above the least age seen over the last ``BASE_HISTORY_S`` (the
link's own one-way delay, plus any offset between the two hosts' clocks). So a heartbeat
from a backlog draining after the link died does not count, while on a long link
(satellite: 300 ms one way) every heartbeat is not "late" by its age alone, as it was
when the age was compared with the timeout itself: then the robot never saw its operator
and did not hold on a cut until the liveliness lease ran out. Before the first heartbeat the
robot obeys whoever commands it (tests, scripts on the robot's host). With ``watch_site``
the watch also follows the local site's liveliness tokens, to say by name which of the
operator's services left or came back (a killed site is seen at once, a cut link after
the lease).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from common import wiring
from common.keys import Keys, parse_alive_key
from common.messages import OperatorHeartbeat, encode
from common.node import Node
from common.stats import LeastOver

HEARTBEAT_PERIOD_MS = 50.0
HEARTBEAT_TIMEOUT_MS = 200.0
BASE_HISTORY_S = 30.0  # the least heartbeat age over this long is the link's base delay


def publish_heartbeats(
    session: zenoh.Session, keys: Keys, stop: threading.Event, period_ms: float = HEARTBEAT_PERIOD_MS
) -> None:
    """Send heartbeats until ``stop`` (run it in a thread of the local site's supervisor)."""
    qos = wiring.key_entry("operator/heartbeat").qos  # the supervisor is no Node: its QoS from the same table
    publisher = session.declare_publisher(
        keys.operator_heartbeat,
        priority=qos.zenoh_priority,
        express=qos.express,
        congestion_control=zenoh.CongestionControl.DROP if qos.drop else zenoh.CongestionControl.BLOCK,
    )
    seq = 0
    try:
        while not stop.wait(period_ms / 1000.0):
            seq += 1
            publisher.put(encode(OperatorHeartbeat(period_ms=period_ms, seq=seq)))
    finally:
        publisher.undeclare()


class OperatorWatch:
    """Tells a robot-side service whether its operator is present; logs each change once."""

    def __init__(
        self,
        node: Node,
        *,
        timeout_ms: float = HEARTBEAT_TIMEOUT_MS,
        on_change: Callable[[bool], None] | None = None,
        watch_site: bool = False,
    ) -> None:
        self.node, self.timeout_s, self.on_change = node, timeout_ms / 1000.0, on_change
        self._last_s: float | None = None
        self._present = False
        self.late = 0  # heartbeats that arrived too old to count
        self._base_age = LeastOver(BASE_HISTORY_S)  # the least age on arrival: the link's delay
        self.site_services: set[str] = set()  # the operator's services alive now (with watch_site)
        self._lock = threading.Lock()
        node.subscribe(node.keys.operator_heartbeat, OperatorHeartbeat, self._on_heartbeat)
        if watch_site:
            node.watch_liveliness(node.keys.alive_pattern("local"), self._on_site_service)

    def _on_site_service(self, key: str, alive: bool) -> None:
        _site, service = parse_alive_key(key)
        with self._lock:
            known = service in self.site_services
            (self.site_services.add if alive else self.site_services.discard)(service)
            left = not self.site_services
        if alive and not known:
            self.node.log.info("operator site: %s is up", service)
        elif not alive and known:
            self.node.log.warning("operator site: %s left%s", service, " (no operator service is left)" if left else "")

    def _on_heartbeat(self, msg: OperatorHeartbeat) -> None:
        # A heartbeat that spent longer than the timeout in queues (a backlog draining after
        # the link died) says nothing about the operator now: it does not count.
        now_s, age_s = time.monotonic(), (time.time_ns() - msg.stamp_ns) / 1e9
        with self._lock:
            base_s = self._base_age.add(now_s, age_s)
            if age_s - base_s > self.timeout_s:
                self.late += 1
                return
            self._last_s = now_s
        self.update()

    def update(self, now_s: float | None = None) -> bool | None:
        """True if present, False if gone, None if no operator was ever seen."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            if self._last_s is None:
                return None
            present = now_s - self._last_s <= self.timeout_s
            changed, self._present = present != self._present, present
        if changed:
            if present:
                self.node.log.info("operator present (heartbeat)")
            else:
                self.node.log.warning("operator gone: no heartbeat for %.0f ms", 1000 * (now_s - self._last_s))
            if self.on_change is not None:
                self.on_change(present)
        return present
