"""A user-space impairment proxy on the TCP link between the two sites' routers.

    local router ──TCP──▶ ImpairmentProxy ──TCP──▶ remote router
                 to_remote ─────────────▶
                 ◀───────────── to_local

Every chunk read from one socket is written to the other at a planned release time. Each
direction has its own :class:`LinkImpairment`, seeded RNG and bottleneck, shared by all
connections (Zenoh may open more than one); order is kept per connection and direction.

The model of one direction, applied to a chunk of n bytes read at time t:

1. Bottleneck (``rate_mbit``): a token bucket on a virtual clock. The link is busy until
   ``free_s``; the chunk is serialised from ``max(t - burst/rate, free_s)`` for n/rate
   seconds (burst = one read slice, at most 2 ms of traffic). The bytes ahead of the chunk
   are the bottleneck queue; when it holds more than ``queue_limit_ms`` of traffic the
   proxy stops reading, so TCP flow control pushes back on the sender (a router buffer that
   pushes back instead of dropping, since bytes cannot be dropped from a TCP stream).
2. Propagation: ``latency_ms`` plus the jitter at the chunk's departure, the total clipped
   at 0. The jitter is a smooth process of time: a new target every 6 x ``jitter_ms``
   (normal with std dev ``jitter_ms``, or uniform in ±``jitter_ms``), approached at half a
   millisecond per millisecond, so the delays have the profile's median and spread and a
   later chunk never overtakes an earlier one (see JITTER_STEP_SIGMAS).
3. Loss: TCP delivers every byte, so loss shows as delay. The chunk is cut into virtual
   segments of MSS_BYTES; each transmission is lost with probability ``loss_pct``. A lost
   segment is retransmitted after RTO = max(200 ms, 2 × latency) (Linux's minimum RTO, and
   one round trip on a symmetric link), doubling on each further loss of the same segment
   (RFC 6298 backoff). The chunk waits for its slowest segment. This is the conservative
   case: with enough data in flight, fast retransmit recovers in about one round trip.
4. Order: a TCP stream cannot reorder, so a chunk is never released before the previous
   chunk of its connection and direction (head-of-line blocking behind a loss).

Known limit: the proxy acknowledges bytes at once (it is the sender's TCP peer), so under a
rate cap the sender's own kernel send buffer fills with unsent bytes: on loopback at
4 Mbit/s that was ~2.8 MB (~5.7 s) by default and ~0.2 MB with the sender's SO_SNDBUF at
64 KiB (Zenoh: ``transport/link/tcp/so_sndbuf``). The proxy's queue stays at its limit.

Run by hand:  python -m common.impairment.proxy --listen 127.0.0.1:7450 --upstream 127.0.0.1:7447 --impair lte
(SIGUSR1 cuts the link, SIGUSR2 restores it, SIGINT/SIGTERM stop and print the final stats.)
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import random
import signal
import socket
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from common.impairment.profile import (
    DEFAULT_PROFILES_FILE,
    DIRECTIONS,
    ImpairmentProfile,
    LinkImpairment,
    parse_profile,
)

log = logging.getLogger("farside.impairment")

MSS_BYTES = 1448  # TCP payload of a 1500-byte Ethernet frame
MIN_RTO_MS = 200.0  # Linux TCP_RTO_MIN
MAX_BACKOFFS = 6  # a segment lost this many times in a row is delivered after the last backoff
READ_BYTES = 256 * 1024  # read size on an uncapped link
SLICE_S = 0.002  # a capped link reads at most this much traffic at a time, so bytes flow smoothly
WINDOW_BYTES = 4 * 1024 * 1024  # per connection and direction, like a TCP window: beyond it the proxy stops reading
SAMPLES = 100_000  # delay samples kept per direction
# Jitter is a smooth process of time, not an independent draw per chunk: a new target every
# JITTER_STEP_SIGMAS x jitter (at least JITTER_MIN_STEP_S), approached at JITTER_SLEW ms of
# delay per ms, so a later chunk or datagram never overtakes an earlier one and keeping the
# order never pushes a delay up. Independent draws kept in order (the model before) made each
# datagram wait for the largest draw ahead of it: with video's ~1000 datagrams/s the one-way
# median became latency + 2.3 x jitter (lte +9 ms, satellite +29 ms, 150 ms/40 ms +68 ms), so
# every round trip through the proxy was longer than its profile's.
JITTER_STEP_SIGMAS = 6.0
JITTER_MIN_STEP_S = 0.01
JITTER_SLEW = 0.5
# The slewed process spends part of each step between two targets (a variance below the
# targets'): normal targets are drawn this much wider, so the delay's std dev is ``jitter_ms``.
JITTER_NORMAL_SCALE = 1.17


def retransmit_timeout_ms(link: LinkImpairment) -> float:
    return max(MIN_RTO_MS, 2.0 * link.latency_ms)


def parse_hostport(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or a Zenoh-style ``tcp/HOST:PORT``."""
    body = text.removeprefix("tcp/")
    host, sep, port = body.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 127.0.0.1:7447), not {text!r}")
    return host, int(port)


class LinkModel:
    """One direction of the link: its impairment, RNG, bottleneck and measurements.

    Pure timing model (no sockets): ``schedule`` plans a chunk's release time from its read
    time, ``record`` notes when it was actually written. Thread-safe.
    """

    def __init__(self, name: str, link: LinkImpairment, seed: int, queue_limit_ms: float) -> None:
        self.name = name
        self.queue_limit_ms = queue_limit_ms
        self.lock = threading.Lock()
        self.set_link(link, seed)
        self.reset_stats()

    def set_link(self, link: LinkImpairment, seed: int | None = None) -> None:
        with self.lock:
            self.link = link
            self.free_s = 0.0
            if seed is not None:
                self.rng = random.Random(f"farside-impairment/{seed}/{self.name}")
            self._jitter: tuple[float, float, float, float] | None = (
                None  # (time s, value ms, target ms, next target s)
            )

    def reset_stats(self) -> None:
        with self.lock:
            self.chunks = self.bytes = 0
            self.delays_ms: deque[float] = deque(maxlen=SAMPLES)
            self.planned_ms: deque[float] = deque(maxlen=SAMPLES)
            self.late_ms: deque[float] = deque(maxlen=SAMPLES)
            self.loss_events = self.transmissions = self.delayed_chunks = 0
            self.first_read_s: float | None = None
            self.last_done_s: float | None = None
            self.max_queue_bytes = 0.0
            self.held_bytes = self.max_held_bytes = 0
            self.queue_drops = 0  # datagrams dropped at a full bottleneck queue
            self.last_release_s = 0.0

    def read_size(self) -> int:
        rate = self.link.rate_bytes_per_s
        return READ_BYTES if rate is None else int(min(READ_BYTES, max(MSS_BYTES, rate * SLICE_S)))

    def queue_bytes(self, now_s: float) -> float:
        rate = self.link.rate_bytes_per_s
        return 0.0 if rate is None else max(0.0, self.free_s - now_s) * rate

    def backpressure_s(self, now_s: float) -> float:
        """How long the reader must wait before the bottleneck queue has room again."""
        rate = self.link.rate_bytes_per_s
        if rate is None:
            return 0.0
        return (self.free_s - now_s) - self.queue_limit_ms / 1000.0

    def schedule(self, n_bytes: int, read_s: float, after_s: float) -> float:
        """The release time of a chunk read at ``read_s``; never before ``after_s``."""
        with self.lock:
            link = self.link
            if self.first_read_s is None:
                self.first_read_s = read_s
            sent_s = read_s
            rate = link.rate_bytes_per_s
            if rate is not None:
                burst_s = self.read_size() / rate
                self.free_s = max(read_s - burst_s, self.free_s) + n_bytes / rate
                sent_s = max(read_s, self.free_s)
                self.max_queue_bytes = max(self.max_queue_bytes, (self.free_s - read_s) * rate)
            delay_ms = max(0.0, link.latency_ms + self._jitter_ms(link, sent_s)) + self._loss_delay_ms(link, n_bytes)
            self.held_bytes += n_bytes
            self.max_held_bytes = max(self.max_held_bytes, self.held_bytes)
            release_s = max(sent_s + delay_ms / 1000.0, after_s)
            self.planned_ms.append((release_s - read_s) * 1000.0)
            return release_s

    def schedule_datagram(self, n_bytes: int, read_s: float) -> float | None:
        """The release time of a datagram read at ``read_s``, or None if the link drops it:
        lost (``loss_pct`` per datagram), or its bottleneck queue already holds more than
        ``queue_limit_ms`` (a router's drop-tail buffer: datagrams, unlike a TCP stream's
        bytes, can be dropped). Datagrams are not reordered: never before the previous one."""
        with self.lock:
            link = self.link
            if self.first_read_s is None:
                self.first_read_s = read_s
            self.transmissions += 1
            if link.loss_pct and self.rng.random() < link.loss_pct / 100.0:
                self.loss_events += 1
                return None
            sent_s = read_s
            rate = link.rate_bytes_per_s
            if rate is not None:
                if (self.free_s - read_s) * 1000.0 > self.queue_limit_ms:
                    self.queue_drops += 1
                    return None
                self.free_s = max(read_s, self.free_s) + n_bytes / rate
                sent_s = self.free_s
                self.max_queue_bytes = max(self.max_queue_bytes, (self.free_s - read_s) * rate)
            release_s = max(
                sent_s + max(0.0, link.latency_ms + self._jitter_ms(link, sent_s)) / 1000.0, self.last_release_s
            )
            self.last_release_s = release_s
            self.held_bytes += n_bytes
            self.max_held_bytes = max(self.max_held_bytes, self.held_bytes)
            self.planned_ms.append((release_s - read_s) * 1000.0)
            return release_s

    def _jitter_ms(self, link: LinkImpairment, t_s: float) -> float:
        """The jitter at time ``t_s``: the smooth process of JITTER_STEP_SIGMAS (its slope is
        at least -JITTER_SLEW, so what departs later arrives later)."""
        if link.jitter_ms == 0:
            return 0.0
        step_s = max(JITTER_MIN_STEP_S, JITTER_STEP_SIGMAS * link.jitter_ms / 1000.0)
        if self._jitter is None or t_s - self._jitter[0] > 4 * step_s:  # the start, or after a silence
            value = self._jitter_target(link)
            self._jitter = (t_s, value, self._jitter_target(link), t_s + step_s)
            return value
        at_s, value, target, next_s = self._jitter
        while next_s <= t_s:
            value = _slew(value, target, next_s - at_s)
            at_s, target, next_s = max(at_s, next_s), self._jitter_target(link), next_s + step_s
        value = _slew(value, target, t_s - at_s)
        self._jitter = (max(at_s, t_s), value, target, next_s)
        return value

    def _jitter_target(self, link: LinkImpairment) -> float:
        if link.jitter_dist == "uniform":
            return self.rng.uniform(-link.jitter_ms, link.jitter_ms)
        return self.rng.gauss(0.0, link.jitter_ms * JITTER_NORMAL_SCALE)

    def _loss_delay_ms(self, link: LinkImpairment, n_bytes: int) -> float:
        segments = math.ceil(n_bytes / MSS_BYTES)
        self.transmissions += segments
        if link.loss_pct == 0:
            return 0.0
        p = link.loss_pct / 100.0
        worst = 0
        for _ in range(segments):
            losses = 0
            while losses < MAX_BACKOFFS and self.rng.random() < p:
                losses += 1
            worst = max(worst, losses)
            self.loss_events += losses
            self.transmissions += losses
        if worst == 0:
            return 0.0
        self.delayed_chunks += 1
        return retransmit_timeout_ms(link) * (2**worst - 1)  # RTO, then 2 RTO, 4 RTO, ...

    def record(self, n_bytes: int, read_s: float, release_s: float, done_s: float) -> None:
        with self.lock:
            self.chunks += 1
            self.bytes += n_bytes
            self.held_bytes -= n_bytes
            self.delays_ms.append((done_s - read_s) * 1000.0)
            self.late_ms.append((done_s - release_s) * 1000.0)
            self.last_done_s = done_s

    def forget(self, n_bytes: int) -> None:
        """Bytes that were held when their connection closed."""
        with self.lock:
            self.held_bytes -= n_bytes

    def stats(self, now_s: float) -> dict[str, Any]:
        with self.lock:
            delays = np.fromiter(self.delays_ms, float)
            late = np.fromiter(self.late_ms, float)
            span_s = (self.last_done_s - self.first_read_s) if self.chunks and self.last_done_s else 0.0
            throughput = self.bytes / span_s if span_s > 0 else 0.0
            rate = self.link.rate_bytes_per_s
            return {
                "link": self.link.describe(),
                "chunks": self.chunks,
                "bytes": self.bytes,
                "delay_ms": _summary(delays),
                "late_ms": _summary(late),  # realised minus planned: the proxy's own timing error
                "loss": {
                    "events": self.loss_events,
                    "transmissions": self.transmissions,
                    "rate": self.loss_events / self.transmissions if self.transmissions else 0.0,
                    "delayed_chunks": self.delayed_chunks,
                    "queue_drops": self.queue_drops,
                    "retransmit_timeout_ms": retransmit_timeout_ms(self.link),
                },
                "throughput_bytes_per_s": round(throughput, 1),
                "throughput_mbit": round(throughput * 8 / 1e6, 3),
                "queue_bytes": round(self.queue_bytes(now_s)),
                "max_queue_bytes": round(self.max_queue_bytes),
                "queue_limit_bytes": None if rate is None else round(rate * self.queue_limit_ms / 1000.0),
                "held_bytes": self.held_bytes,
                "max_held_bytes": self.max_held_bytes,
            }


def _slew(value: float, target: float, dt_s: float) -> float:
    """``value`` moved towards ``target`` for ``dt_s`` at JITTER_SLEW (ms per ms)."""
    room = JITTER_SLEW * max(0.0, dt_s) * 1000.0
    return value + max(-room, min(room, target - value))


def _summary(values: np.ndarray) -> dict[str, float | int]:
    if values.size == 0:
        return {"n": 0}
    p50, p95, p99 = np.percentile(values, (50, 95, 99))
    return {
        "n": int(values.size),
        "p50": round(float(p50), 3),
        "p95": round(float(p95), 3),
        "p99": round(float(p99), 3),
        "mean": round(float(values.mean()), 3),
        "min": round(float(values.min()), 3),
        "max": round(float(values.max()), 3),
    }


class _Pipe:
    """One direction of one connection: a reader thread plans, a writer thread releases."""

    def __init__(self, conn: _Connection, src: socket.socket, dst: socket.socket, direction: LinkModel) -> None:
        self.conn, self.src, self.dst, self.direction = conn, src, dst, direction
        self.items: deque[tuple[float, float, bytes | None]] = deque()  # (release_s, read_s, data); None = EOF
        self.cond = threading.Condition()
        self.held_bytes = 0
        self.last_release_s = 0.0

    def read_loop(self) -> None:
        try:
            while self._wait_for_room():
                data = self.src.recv(self.direction.read_size())
                if not self.conn.proxy.wait_link_up(self.conn.closed):
                    return
                read_s = time.monotonic()
                release_s = read_s if not data else self.direction.schedule(len(data), read_s, self.last_release_s)
                self.last_release_s = max(release_s, self.last_release_s)
                with self.cond:
                    self.items.append((self.last_release_s, read_s, data or None))
                    self.held_bytes += len(data)
                    self.cond.notify_all()
                if not data:
                    return
        except OSError as exc:
            self.conn.close(f"{self.direction.name} read: {exc}")
        finally:
            self.conn.thread_done()

    def _wait_for_room(self) -> bool:
        closed = self.conn.closed
        while not closed.is_set():
            with self.cond:
                if self.held_bytes >= self.conn.proxy.window_bytes:
                    self.cond.wait(0.05)
                    continue
            wait_s = self.direction.backpressure_s(time.monotonic())
            if wait_s <= 0:
                return True
            closed.wait(min(wait_s, 0.05))
        return False

    def write_loop(self) -> None:
        closed = self.conn.closed
        data: bytes | None = None
        try:
            while True:
                with self.cond:
                    while not self.items and not closed.is_set():
                        self.cond.wait()
                    if closed.is_set():
                        return
                    release_s, read_s, data = self.items.popleft()
                wait_s = release_s - time.monotonic()
                if wait_s > 0 and closed.wait(wait_s):
                    return
                if not self.conn.proxy.wait_link_up(closed):
                    return
                if data is None:
                    self.dst.shutdown(socket.SHUT_WR)
                    self.conn.half_closed()
                    return
                self.dst.sendall(data)
                self.direction.record(len(data), read_s, release_s, time.monotonic())
                with self.cond:
                    self.held_bytes -= len(data)
                    self.cond.notify_all()
                data = None
        except OSError as exc:
            self.conn.close(f"{self.direction.name} write: {exc}")
        finally:
            if data:  # taken from the queue but never delivered
                self.direction.forget(len(data))
            self.conn.thread_done()

    def drop_held(self) -> None:
        with self.cond:
            self.direction.forget(sum(len(d) for _, _, d in self.items if d))
            self.items.clear()
            self.held_bytes = 0
            self.cond.notify_all()


class _Connection:
    """A client connection and its upstream connection, forwarded both ways."""

    def __init__(self, proxy: ImpairmentProxy, client: socket.socket, upstream: socket.socket) -> None:
        self.proxy = proxy
        self.sockets = (client, upstream)
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self._threads_left = 4
        self._half_closed = 0
        self.pipes = (
            _Pipe(self, client, upstream, proxy._directions["to_remote"]),
            _Pipe(self, upstream, client, proxy._directions["to_local"]),
        )

    def start(self) -> None:
        for pipe in self.pipes:
            for loop in (pipe.read_loop, pipe.write_loop):
                threading.Thread(target=loop, name=f"impair-{pipe.direction.name}", daemon=True).start()

    def half_closed(self) -> None:
        with self._lock:
            self._half_closed += 1
            both = self._half_closed == 2
        if both:
            self.close("closed by both ends")

    def close(self, why: str) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        log.debug("connection closed: %s", why)
        for s in self.sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)  # wakes the threads blocked in recv/send
            except OSError:
                pass  # already disconnected: nothing left to wake
        for pipe in self.pipes:
            with pipe.cond:
                pipe.cond.notify_all()

    def thread_done(self) -> None:
        with self._lock:
            self._threads_left -= 1
            last = self._threads_left == 0
        if last:  # only now is no thread using the sockets: closing cannot hit a reused fd
            self.close("threads done")
            for pipe in self.pipes:
                pipe.drop_held()
            for s in self.sockets:
                s.close()
            self.proxy._forget(self)


class ImpairedLink:
    """The two directions of an impaired link and the profile they follow: what the TCP
    proxy and the UDP relay (``datagram.py``) share."""

    def __init__(self, profile: ImpairmentProfile, queue_limit_ms: float) -> None:
        if queue_limit_ms <= 0:
            raise ValueError(f"queue_limit_ms must be positive, not {queue_limit_ms!r}")
        self._profile = profile
        self._directions = {d: LinkModel(d, profile.direction(d), profile.seed, queue_limit_ms) for d in DIRECTIONS}

    @property
    def profile(self) -> ImpairmentProfile:
        return self._profile

    def set_profile(self, profile: ImpairmentProfile) -> None:
        """Impair from now on per ``profile``; what is already planned keeps its release time."""
        reseed = profile.seed != self._profile.seed
        self._profile = profile
        for name, direction in self._directions.items():
            direction.set_link(profile.direction(name), profile.seed if reseed else None)


class ImpairmentProxy(ImpairedLink):
    """Forward TCP from ``listen`` to ``upstream``, impairing each direction per ``profile``."""

    def __init__(
        self,
        *,
        listen: tuple[str, int],
        upstream: tuple[str, int],
        profile: ImpairmentProfile,
        queue_limit_ms: float = 100.0,
        window_bytes: int = WINDOW_BYTES,
        connect_timeout_s: float = 3.0,
    ) -> None:
        super().__init__(profile, queue_limit_ms)
        if window_bytes < READ_BYTES:
            raise ValueError(f"window_bytes must be at least {READ_BYTES}, not {window_bytes!r}")
        self.window_bytes = window_bytes
        self.listen = listen
        self.upstream = upstream
        self.connect_timeout_s = connect_timeout_s
        self._lock = threading.Lock()
        self._connections: set[_Connection] = set()
        self._listener: socket.socket | None = None
        self._port = listen[1]
        self._state = "stopped"  # stopped | up | cut | blackholed
        self._link_up = threading.Event()
        self._stopping = threading.Event()
        self._started_s = time.monotonic()
        self.accepted = self.upstream_failures = 0

    # lifecycle
    def start(self) -> ImpairmentProxy:
        with self._lock:
            if self._state != "stopped":
                raise RuntimeError("the impairment proxy is already started")
            self._stopping.clear()
            self._open_listener()
            self._state = "up"
            self._link_up.set()
        log.info("impairment proxy %s:%d -> %s:%d (%s)", self.listen[0], self._port, *self.upstream, self._profile.name)
        return self

    def stop(self) -> None:
        with self._lock:
            self._state = "stopped"
            self._stopping.set()
            self._close_listener()
            connections = list(self._connections)
        self._link_up.set()  # release anything waiting on a blackholed link, so it sees the stop
        for conn in connections:
            conn.close("proxy stopped")

    def __enter__(self) -> ImpairmentProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # link faults
    def cut(self, *, blackhole: bool = False) -> None:
        """Take the link down until :meth:`restore`.

        Default: drop every connection and refuse new ones (the listening socket is closed,
        connects get ECONNREFUSED), as when a router or host goes away. ``blackhole=True``:
        keep connections but move no bytes either way, and hold new connections unconnected,
        as when a cable is pulled; TCP and Zenoh's lease decide what happens then.
        """
        with self._lock:
            if self._state == "stopped":
                raise RuntimeError("cut() on a stopped impairment proxy")
            self._link_up.clear()
            if blackhole:
                self._state = "blackholed"
                log.info("impairment proxy: link blackholed")
                return
            self._state = "cut"
            self._close_listener()
            connections = list(self._connections)
        for conn in connections:
            conn.close("link cut")
        log.info("impairment proxy: link cut, %d connection(s) dropped", len(connections))

    def restore(self) -> None:
        with self._lock:
            if self._state == "cut":
                self._open_listener()
            if self._state in ("cut", "blackholed"):
                self._state = "up"
                for direction in self._directions.values():
                    direction.set_link(direction.link)  # an empty bottleneck after the outage
                self._link_up.set()
                log.info("impairment proxy: link restored")

    def wait_link_up(self, closed: threading.Event) -> bool:
        """Wait while the link is blackholed; False if ``closed`` is set first."""
        while not self._link_up.wait(0.05):
            if closed.is_set():
                return False
        return not closed.is_set()

    # measurements
    @property
    def port(self) -> int:
        return self._port

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint a router connects to in order to go through this proxy."""
        host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(self.listen[0], self.listen[0])
        return f"tcp/[{host}]:{self._port}" if ":" in host else f"tcp/{host}:{self._port}"

    @property
    def state(self) -> str:
        return self._state

    @property
    def active_connections(self) -> int:
        with self._lock:
            return len(self._connections)

    def wait_connections(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Wait until exactly ``count`` connections are open (closing ones take a moment to go)."""
        deadline = time.monotonic() + timeout_s
        while self.active_connections != count:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Wait until no bytes are held in either direction (everything read was written)."""
        deadline = time.monotonic() + timeout_s
        while any(d.held_bytes for d in self._directions.values()):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def reset_stats(self) -> None:
        for direction in self._directions.values():
            direction.reset_stats()
        self._started_s = time.monotonic()

    def delay_samples_ms(self, direction: str, *, planned: bool = False) -> list[float]:
        """Per chunk, in order: realised (or planned) release-minus-read delay of ``direction``."""
        d = self._directions[direction]
        with d.lock:
            return list(d.planned_ms if planned else d.delays_ms)

    def stats(self) -> dict[str, Any]:
        now_s = time.monotonic()
        return {
            "profile": self._profile.to_dict(),
            "state": self._state,
            "elapsed_s": round(now_s - self._started_s, 3),
            "connections": {
                "active": self.active_connections,
                "accepted": self.accepted,
                "upstream_failures": self.upstream_failures,
            },
            **{name: d.stats(now_s) for name, d in self._directions.items()},
        }

    # sockets
    def _open_listener(self) -> None:
        family, kind, proto, _, address = socket.getaddrinfo(
            self.listen[0] or None, self._port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        listener = socket.socket(family, kind, proto)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(address)
        listener.listen(64)
        listener.settimeout(0.25)  # the accept loop notices a cut or stop at least this often
        self._port = listener.getsockname()[1]
        self._listener = listener
        threading.Thread(target=self._accept_loop, args=(listener,), name="impair-accept", daemon=True).start()

    def _close_listener(self) -> None:
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # never connected: nothing to shut down
            self._listener.close()
            self._listener = None

    def _accept_loop(self, listener: socket.socket) -> None:
        while self._listener is listener:
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed by cut() or stop()
            self.accepted += 1
            threading.Thread(target=self._connect_upstream, args=(client,), name="impair-connect", daemon=True).start()

    def _connect_upstream(self, client: socket.socket) -> None:
        client.setblocking(True)
        if self._state == "cut" or not self.wait_link_up(self._stopping) or self._state != "up":
            client.close()  # a blackholed link holds the connection until restore; a cut one drops it
            return
        try:
            upstream = socket.create_connection(self.upstream, timeout=self.connect_timeout_s)
        except OSError as exc:
            with self._lock:
                self.upstream_failures += 1
            log.warning("impairment proxy: cannot reach upstream %s:%d: %s", *self.upstream, exc)
            client.close()
            return
        upstream.settimeout(None)
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = _Connection(self, client, upstream)
        with self._lock:
            if self._state not in ("up", "blackholed"):
                client.close()
                upstream.close()
                return
            self._connections.add(conn)
        conn.start()

    def _forget(self, conn: _Connection) -> None:
        with self._lock:
            self._connections.discard(conn)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.impairment.proxy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--listen", required=True, help="HOST:PORT the local router connects to")
    parser.add_argument("--upstream", required=True, help="HOST:PORT of the remote router")
    parser.add_argument("--impair", required=True, help="profile name or inline spec (see profile.py)")
    parser.add_argument("--profiles", default=str(DEFAULT_PROFILES_FILE), help="named profiles file")
    parser.add_argument("--seed", type=int, help="override the profile's seed")
    parser.add_argument("--queue-limit-ms", type=float, default=100.0, help="bottleneck queue of a capped link")
    parser.add_argument("--stats-every", type=float, default=0.0, metavar="S", help="print stats JSON every S seconds")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.INFO),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        profile = parse_profile(args.impair, args.profiles)
        if args.seed is not None:
            profile = ImpairmentProfile(profile.name, profile.to_remote, profile.to_local, seed=args.seed)
        listen, upstream = parse_hostport(args.listen), parse_hostport(args.upstream)
    except ValueError as exc:
        print(f"impairment proxy: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    proxy = ImpairmentProxy(listen=listen, upstream=upstream, profile=profile, queue_limit_ms=args.queue_limit_ms)
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: proxy.cut())
    signal.signal(signal.SIGUSR2, lambda *_: proxy.restore())
    with proxy:
        print(
            json.dumps(
                {"listening": f"{listen[0]}:{proxy.port}", "upstream": args.upstream, "profile": profile.describe()}
            ),
            flush=True,
        )
        while not stop.wait(args.stats_every or 3600):
            if args.stats_every:
                print(json.dumps(proxy.stats()), flush=True)
        print(json.dumps(proxy.stats()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
