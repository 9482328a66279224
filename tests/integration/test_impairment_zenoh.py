"""Two real Zenoh routers with the impairment proxy on the link between them.

The remote router listens; the local router connects to it through the proxy; a client on
each side talks only to its own router, as farside services do.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common.impairment import ImpairmentProxy, parse_profile
from common.zenoh_session import PRIORITY_LINKS, ZenohConfig, open_session
from tests.sites import free_port


STAMP = struct.Struct("<qQ")  # wall-clock send time (ns), sequence number


@dataclass
class Link:
    proxy: ImpairmentProxy
    local: zenoh.Session  # a client of the local site's router
    remote: zenoh.Session  # a client of the remote site's router


@contextmanager
def two_sites(profile: str) -> Iterator[Link]:
    remote_ep = f"tcp/127.0.0.1:{free_port()}"
    local_ep = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        stack.enter_context(open_session(ZenohConfig(mode="router", listen=(remote_ep,))))
        proxy = stack.enter_context(
            ImpairmentProxy(
                listen=("127.0.0.1", 0),
                upstream=("127.0.0.1", int(remote_ep.rsplit(":", 1)[1])),
                profile=parse_profile(profile),
            )
        )
        stack.enter_context(open_session(ZenohConfig(mode="router", listen=(local_ep,), connect=(proxy.endpoint,))))
        remote = stack.enter_context(open_session(ZenohConfig(mode="client", connect=(remote_ep,))))
        local = stack.enter_context(open_session(ZenohConfig(mode="client", connect=(local_ep,))))
        assert proxy.wait_connections(len(PRIORITY_LINKS), timeout_s=5), (
            "the local router did not connect through the proxy"
        )
        yield Link(proxy, local, remote)


@dataclass
class Received:
    delays_ms: list[float] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    event: threading.Event = field(default_factory=threading.Event)

    def __call__(self, sample: zenoh.Sample) -> None:
        sent_ns, _seq = STAMP.unpack(sample.payload.to_bytes())
        self.delays_ms.append((time.time_ns() - sent_ns) / 1e6)
        self.times_s.append(time.monotonic())
        self.event.set()


def wait_until_routed(publisher: zenoh.Session, key: str, received: Received, timeout_s: float = 5.0) -> None:
    """Put until the first sample crosses (subscriptions propagate across the link first)."""
    deadline = time.monotonic() + timeout_s
    while not received.event.wait(0.05):
        assert time.monotonic() < deadline, f"no sample on {key} crossed the link in {timeout_s} s"
        publisher.put(key, STAMP.pack(time.time_ns(), 0))
    time.sleep(0.2)  # let stragglers of the warm-up arrive
    received.delays_ms.clear()


def one_way(
    publisher: zenoh.Session, subscriber: zenoh.Session, key: str, *, count: int, spacing_s: float
) -> np.ndarray:
    received = Received()
    with subscriber.declare_subscriber(key, received):
        wait_until_routed(publisher, key, received)
        for seq in range(1, count + 1):
            publisher.put(key, STAMP.pack(time.time_ns(), seq))
            time.sleep(spacing_s)
        deadline = time.monotonic() + 3
        while len(received.delays_ms) < count and time.monotonic() < deadline:
            time.sleep(0.01)
    assert len(received.delays_ms) == count, f"{len(received.delays_ms)} of {count} samples crossed"
    return np.array(received.delays_ms)


def test_puts_cross_with_the_added_latency_each_way():
    with two_sites("to_remote:latency=40ms;to_local:latency=15ms,jitter=2ms") as link:
        to_remote = one_way(link.local, link.remote, "farside/test/cmd", count=30, spacing_s=0.02)
        to_local = one_way(link.remote, link.local, "farside/test/state", count=30, spacing_s=0.02)
        stats = link.proxy.stats()
    # Zenoh itself adds well under 1 ms on loopback (LIBRARY-FACTS): the rest is the proxy.
    # Never less than asked; the upper slack is for a loaded 2-core CI machine's scheduling.
    assert 40 - 0.5 <= to_remote.min() and np.median(to_remote) <= 40 + 10, to_remote
    assert 15 - 2 <= np.median(to_local) <= 15 + 10, to_local
    assert np.median(to_remote) - np.median(to_local) >= 15, (to_remote, to_local)  # each way its own
    assert stats["to_remote"]["chunks"] > 0 and stats["to_local"]["chunks"] > 0


def test_samples_flow_again_within_3_s_after_cut_and_restore():
    key = "farside/test/stream"
    with two_sites("latency=5ms") as link:
        received = Received()
        with link.remote.declare_subscriber(key, received):
            wait_until_routed(link.local, key, received)
            stop = threading.Event()

            def publish() -> None:
                seq = 0
                while not stop.wait(0.01):
                    seq += 1
                    link.local.put(key, STAMP.pack(time.time_ns(), seq))

            publisher = threading.Thread(target=publish)
            publisher.start()
            try:
                time.sleep(0.3)
                assert len(received.delays_ms) > 10
                link.proxy.cut()
                cut_s = time.monotonic()
                time.sleep(0.6)
                during_cut = [t for t in received.times_s if t > cut_s + 0.1]
                assert not during_cut, f"{len(during_cut)} samples crossed a cut link"
                restore_s = time.monotonic()
                link.proxy.restore()
                deadline = restore_s + 3.0
                while not any(t > restore_s for t in received.times_s) and time.monotonic() < deadline:
                    time.sleep(0.01)
                resumed = [t for t in received.times_s if t > restore_s]
                assert resumed, "no sample crossed within 3 s of restore"
                assert resumed[0] - restore_s <= 3.0
            finally:
                stop.set()
                publisher.join()
        assert link.proxy.stats()["connections"]["accepted"] >= 2  # the local router reconnected
