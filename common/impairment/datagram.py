"""The impairment proxy for a UDP link (Zenoh's reliable UDP, ``udp/...?rel=1``: QUIC).

    local router ──UDP──▶ DatagramProxy ──UDP──▶ remote router

The TCP proxy (``proxy.py``) can only delay a stream's bytes; over UDP the network's own
behaviour is expressible, and this relay applies it per datagram with the same
:class:`LinkModel` and profiles: a datagram is lost with ``loss_pct``, dropped when the
bottleneck queue holds more than ``queue_limit_ms`` (drop-tail), serialised at
``rate_mbit`` and delayed by ``latency_ms`` plus jitter, never reordered. Recovery is then
the transport's job (QUIC retransmits; best-effort samples stay lost), as on a real path.

Each client address (the local router's socket) gets an upstream socket of its own, as a
NAT would; flows idle for ``FLOW_IDLE_S`` are forgotten. ``cut()`` drops every datagram
both ways until ``restore()`` (a pulled cable: UDP has no connection to refuse).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import selectors
import socket
import threading
import time
from typing import Any

from common.impairment.profile import ImpairmentProfile
from common.impairment.proxy import ImpairedLink

log = logging.getLogger("farside.impairment")

MAX_DATAGRAM_BYTES = 65_535
FLOW_IDLE_S = 60.0
# Room for a burst while the relay's thread is busy: datagrams the kernel drops here would be
# losses nobody asked for (a 4 MB burst of video at ~30 Mbit/s is ~1 s).
SOCKET_BUFFER_BYTES = 4 * 1024 * 1024


def _datagram_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
    return sock


class DatagramProxy(ImpairedLink):
    """Relay UDP from ``listen`` to ``upstream``, impairing each direction per ``profile``."""

    def __init__(
        self,
        *,
        listen: tuple[str, int],
        upstream: tuple[str, int],
        profile: ImpairmentProfile,
        queue_limit_ms: float = 100.0,
    ) -> None:
        super().__init__(profile, queue_limit_ms)
        self.listen, self.upstream = listen, upstream
        self._socket: socket.socket | None = None
        self._flows: dict[tuple[str, int], tuple[socket.socket, float]] = {}  # client -> (upstream socket, last seen)
        self._selector = selectors.DefaultSelector()
        self._due: list[tuple[float, int, socket.socket, tuple[str, int] | None, bytes, str, float]] = []
        self._order = itertools.count()
        self._wake = threading.Condition()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._state = "stopped"  # stopped | up | cut
        self.dropped_while_cut = 0

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> DatagramProxy:
        if self._state != "stopped":
            raise RuntimeError("the datagram proxy is already started")
        self._socket = _datagram_socket()
        self._socket.bind(self.listen)
        self._socket.setblocking(False)
        self._selector.register(self._socket, selectors.EVENT_READ, None)
        self._stopping.clear()
        self._state = "up"
        self._threads = [
            threading.Thread(target=self._read_loop, name="udp-proxy-read", daemon=True),
            threading.Thread(target=self._release_loop, name="udp-proxy-release", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        log.info(
            "datagram proxy udp %s:%d -> %s:%d (%s)", self.listen[0], self.port, *self.upstream, self._profile.name
        )
        return self

    def stop(self) -> None:
        if self._state == "stopped":
            return
        self._state = "stopped"
        self._stopping.set()
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for sock, _ in self._flows.values():
            sock.close()
        self._flows.clear()
        if self._socket is not None:
            self._socket.close()
        self._selector.close()
        self._selector = selectors.DefaultSelector()

    def __enter__(self) -> DatagramProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- link faults and profile -------------------------------------------------------

    def cut(self, *, blackhole: bool = True) -> None:
        """Drop every datagram both ways (those already in flight too) until ``restore``.
        Always a blackhole, as a pulled cable (``blackhole`` matches the TCP proxy's ``cut``):
        UDP has no connection to refuse."""
        self._state = "cut"
        with self._wake:
            self._due.clear()
        log.info("datagram proxy: link cut")

    def restore(self) -> None:
        if self._state == "cut":
            for direction in self._directions.values():
                direction.set_link(direction.link)  # an empty bottleneck after the outage
            self._state = "up"
            log.info("datagram proxy: link restored")

    @property
    def port(self) -> int:
        return self._socket.getsockname()[1] if self._socket is not None else self.listen[1]

    def endpoint(self, options: str = "") -> str:
        """The Zenoh endpoint of this proxy, e.g. ``udp/127.0.0.1:PORT?rel=1``."""
        return f"udp/{self.listen[0]}:{self.port}" + (f"?{options}" if options else "")

    @property
    def state(self) -> str:
        return self._state

    def stats(self) -> dict[str, Any]:
        now = time.monotonic()
        return {
            "profile": self._profile.name,
            "state": self._state,
            "flows": len(self._flows),
            "dropped_while_cut": self.dropped_while_cut,
            **{name: d.stats(now) for name, d in self._directions.items()},
        }

    def reset_stats(self) -> None:
        for direction in self._directions.values():
            direction.reset_stats()
        self.dropped_while_cut = 0

    def delay_samples_ms(self, direction: str, *, planned: bool = False) -> list[float]:
        """Each relayed datagram's delay: as realised, or as the model planned it."""
        model = self._directions[direction]
        with model.lock:
            return list(model.planned_ms if planned else model.delays_ms)

    # --- relaying ----------------------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._stopping.is_set():
            for key, _ in self._selector.select(timeout=0.1):
                client = key.data  # None: the listening socket; else the client this flow serves
                try:
                    data, sender = key.fileobj.recvfrom(MAX_DATAGRAM_BYTES)
                except (BlockingIOError, ConnectionRefusedError):
                    continue  # an ICMP "port unreachable" from a router not up yet
                except OSError:
                    if self._stopping.is_set():
                        return
                    continue
                now = time.monotonic()
                if client is None:
                    self._forward(self._flow(sender, now), None, data, "to_remote", now)
                else:
                    self._forward(self._socket, client, data, "to_local", now)
            self._forget_idle_flows(time.monotonic())

    def _flow(self, client: tuple[str, int], now: float) -> socket.socket:
        """The upstream socket of ``client``'s flow (made on its first datagram)."""
        known = self._flows.get(client)
        if known is None:
            sock = _datagram_socket()
            sock.connect(self.upstream)
            sock.setblocking(False)
            self._selector.register(sock, selectors.EVENT_READ, client)
            known = (sock, now)
        self._flows[client] = (known[0], now)
        return known[0]

    def _forget_idle_flows(self, now: float) -> None:
        for client, (sock, seen) in list(self._flows.items()):
            if now - seen > FLOW_IDLE_S:
                self._selector.unregister(sock)
                sock.close()
                del self._flows[client]

    def _forward(self, out: socket.socket, to: tuple[str, int] | None, data: bytes, direction: str, now: float) -> None:
        if self._state != "up":
            self.dropped_while_cut += 1
            return
        release = self._directions[direction].schedule_datagram(len(data), now)
        if release is None:
            return  # lost or dropped at the bottleneck: counted by the model
        with self._wake:
            heapq.heappush(self._due, (release, next(self._order), out, to, data, direction, now))
            self._wake.notify()

    def _release_loop(self) -> None:
        while not self._stopping.is_set():
            with self._wake:
                while not self._due and not self._stopping.is_set():
                    self._wake.wait(0.1)
                if self._stopping.is_set():
                    return
                release, _, out, to, data, direction, read_s = self._due[0]
                wait_s = release - time.monotonic()
                if wait_s > 0:
                    self._wake.wait(min(wait_s, 0.1))
                    continue
                heapq.heappop(self._due)
            try:
                out.send(data) if to is None else out.sendto(data, to)
            except OSError:
                pass  # the far router is not up (yet): the datagram is lost, as on a real path
            done = time.monotonic()
            model = self._directions[direction]
            model.record(len(data), read_s, release, done)
