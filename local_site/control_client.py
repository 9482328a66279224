"""The local side of the robot's control lease: claim it, keep it, release it.

The driver holds the lease (remote_site/driver.py); while a client holds it the robot obeys
motion commands only from that client. ``RobotClient`` sends every command under
``RemoteControl.holder`` ("" = no claim: obeyed only while nobody holds control), so a
script, the CLI or the console (on behalf of the page that drives) holds control the same
way: ``want(name)`` claims and then renews from a thread of its own, several times per
lease timeout, until ``drop()`` releases it. Nothing here blocks the caller except
``claim()``, which waits for the driver's answer.

Renewals go out on a fixed period and never wait for the previous answer: over a satellite
(300 ms each way, up to a second more in the modem's queue) an answer takes longer than a
renewal period, and renewals that each waited for theirs went out less often than the
driver's lease needs, so it lapsed between them. Control counts as granted for one lease
after the newest granting answer *arrived*, however late: the robot is the authority (it
checks the holder of every command), and a command of ours that reaches it travels behind
the renewals sent before it on the same ordered link, so it finds the lease renewed. Timing
the grant from the claim's send time instead refused the operator's keys whenever the
answers lagged more than a lease behind on a congested downlink (satellite hard: answers
2.5 s late while the renewals reached the robot in 0.3 s).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from common.messages import ControlRequest, ControlState, Reply
from common.node import NO_ANSWER, Node

REQUEST_TTL_MS = 2000.0
RENEWALS_PER_TIMEOUT = 4  # the lease survives three lost renewals
IN_FLIGHT_MAX = 4  # requests waiting for their answers at once: a dead link does not pile up threads


class RemoteControl:
    def __init__(self, node: Node, *, timeout_s: float = 2.0) -> None:  # above a satellite round trip and its queue
        self.node, self.timeout_s = node, timeout_s
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.holder = ""  # the name commands are sent under ("" = none)
        self._granted = False  # the driver's newest answer for ``holder`` was yes
        self.reason = ""  # that answer's reason
        self.state: ControlState | None = None  # the driver's newest control/state
        self._release: str = ""  # a holder to release at the next turn of the thread
        self._granted_until_s = -float("inf")  # the newest granting answer's arrival + the lease
        self._answered_s = -float("inf")  # send time of the newest answer taken (older ones arriving late are not)
        self._in_flight = 0
        self._pool = ThreadPoolExecutor(max_workers=IN_FLIGHT_MAX, thread_name_prefix=f"{node.name}-control")
        node.subscribe(node.keys.control_state, ControlState, self._on_state)
        self._thread = threading.Thread(target=self._keep, name=f"{node.name}-control", daemon=True)
        self._thread.start()

    def _on_state(self, msg: ControlState) -> None:
        self.state = msg
        if msg.holder != self.holder and self._granted:
            self._granted = False  # lapsed or taken over: the next renewal says why

    @property
    def granted(self) -> bool:
        """The robot obeys ``holder`` now: it granted its claim, and that lease cannot have lapsed yet."""
        return self._granted and time.monotonic() < self._granted_until_s

    def why_not(self) -> str:
        """Why ``granted`` is False (the robot's answer, or a grant too old to count)."""
        if self._granted and time.monotonic() >= self._granted_until_s:
            return (
                f"no fresh answer from the robot: its last grant could have lapsed ({self._lease_s():g} s lease); "
                "waiting for its answer"
            )
        return self.reason

    @property
    def robot_holder(self) -> str:
        """Who the robot says holds control ("" = free or not heard from)."""
        return self.state.holder if self.state is not None else ""

    def claim(self, holder: str) -> Reply:
        """Claim control as ``holder`` now, waiting for the answer; renewed until ``drop()``."""
        with self._lock:
            if self.holder and self.holder != holder:
                self._release = self.holder
            self.holder = holder
        reply = self._request("claim", holder)
        self._wake.set()
        return reply

    def want(self, holder: str) -> None:
        """Claim control as ``holder`` from the thread (returns at once; see ``granted``)."""
        with self._lock:
            if holder == self.holder:
                return
            if self.holder:
                self._release = self.holder
            self.holder, self._granted, self.reason = holder, False, "claiming control"
        self._wake.set()

    def drop(self) -> None:
        """Release control (from the thread; returns at once)."""
        with self._lock:
            if not self.holder:
                return
            self._release, self.holder, self._granted = self.holder, "", False
        self._wake.set()

    def close(self) -> None:
        self.drop()
        self._closed.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _request(self, op: str, holder: str) -> Reply:
        sent_s = time.monotonic()
        reply = self.node.request(
            self.node.keys.control_lease,
            ControlRequest(op=op, holder=holder, ttl_ms=REQUEST_TTL_MS),
            timeout_s=self.timeout_s,
        )
        now = time.monotonic()
        with self._lock:
            if holder == self.holder and op != "release" and sent_s >= self._answered_s:
                if reply.ok or not reply.reason.startswith(NO_ANSWER):
                    self._answered_s = sent_s
                    self._granted, self.reason = reply.ok, reply.reason
                    if reply.ok:
                        self._granted_until_s = now + self._lease_s()
                else:  # a lost renewal: still held until the driver's lease could have lapsed
                    self._granted = self._granted and now < self._granted_until_s
                    self.reason = reply.reason
        return reply

    def _send(self, *requests: tuple[str, str]) -> None:
        """``(op, holder)`` requests, in order, on the pool: the thread goes on renewing while
        their answers travel (a release then a claim stay in that order)."""
        with self._lock:
            if self._in_flight >= IN_FLIGHT_MAX:
                return  # every worker waits on a dead link: a renewal more would only queue
            self._in_flight += 1
        self._pool.submit(self._requests, requests)

    def _requests(self, requests: tuple[tuple[str, str], ...]) -> None:
        try:
            for op, holder in requests:
                self._request(op, holder)
        except Exception as exc:  # the session closing under us: the lease lapses by itself
            self.node.log.debug("control request failed: %s", exc)
        finally:
            with self._lock:
                self._in_flight -= 1

    def _keep(self) -> None:
        """Release what was dropped, claim or renew what is wanted; a claim doubles as the renewal."""
        while not self._closed.is_set():
            with self._lock:
                release, self._release, holder = self._release, "", self.holder
            requests = ((("release", release),) if release else ()) + ((("claim", holder),) if holder else ())
            if requests:
                self._send(*requests)
            self._wake.wait(self._period_s() if holder else None)
            self._wake.clear()
        with self._lock:
            release, self._release = self._release, ""
        if release:
            try:
                self._request("release", release)
            except Exception as exc:
                self.node.log.debug("control release failed: %s", exc)

    def _lease_s(self) -> float:
        state = self.state
        return state.timeout_ms / 1000.0 if state is not None and state.timeout_ms > 0 else 2.0

    def _period_s(self) -> float:
        return self._lease_s() / RENEWALS_PER_TIMEOUT
