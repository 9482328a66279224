"""The UDP impairment relay on real loopback sockets: what it was asked to do is what happened."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from common.impairment import parse_profile
from common.impairment.datagram import DatagramProxy

STAMP = struct.Struct("<Qd")  # sequence number, send time (monotonic s)


@contextmanager
def through_relay(profile: str, **kwargs) -> Iterator[tuple[DatagramProxy, socket.socket, socket.socket]]:
    """(relay, local socket, remote socket): the local one sends to the relay, which relays to the remote."""
    remote = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    remote.bind(("127.0.0.1", 0))
    local = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with (
        remote,
        local,
        DatagramProxy(
            listen=("127.0.0.1", 0), upstream=remote.getsockname(), profile=parse_profile(profile), **kwargs
        ) as relay,
    ):
        local.connect(("127.0.0.1", relay.port))
        remote.settimeout(1.0)
        local.settimeout(1.0)
        yield relay, local, remote


def send_and_collect(
    src: socket.socket, dst: socket.socket, *, count: int, size: int = 200, spacing_s: float = 0.0
) -> dict[int, float]:
    """Send ``count`` stamped datagrams; the one-way delay (ms) of each that arrived, by number
    (received as they come, so no kernel buffer overflows and loses some by accident)."""
    arrived: dict[int, float] = {}

    def receive() -> None:
        while True:
            try:
                data = dst.recv(65_535)
            except TimeoutError:
                return
            seq, sent_s = STAMP.unpack(data[: STAMP.size])
            arrived[seq] = (time.monotonic() - sent_s) * 1000.0

    receiver = threading.Thread(target=receive)
    receiver.start()
    for seq in range(count):
        src.send(STAMP.pack(seq, time.monotonic()).ljust(size, b"\0"))
        if spacing_s:
            time.sleep(spacing_s)
    receiver.join()
    return arrived


def test_loss_drops_that_share_of_datagrams_and_counts_each() -> None:
    with through_relay("loss=10%") as (relay, local, remote):
        arrived = send_and_collect(local, remote, count=2000, spacing_s=0.0002)
        loss = relay.stats()["to_remote"]["loss"]
    assert loss["transmissions"] == 2000
    assert 2000 - len(arrived) == loss["events"]  # every missing datagram was dropped on purpose, none by accident
    assert 140 <= loss["events"] <= 260  # 10 % of 2000, seeded


def test_delay_is_never_below_the_latency() -> None:
    with through_relay("latency=40ms") as (_relay, local, remote):
        arrived = send_and_collect(local, remote, count=100, spacing_s=0.002)
    assert len(arrived) == 100 and min(arrived.values()) >= 40.0 - 0.5


def test_jitter_never_reorders_datagrams() -> None:
    with through_relay("latency=20ms,jitter=15ms") as (_relay, local, remote):
        arrived = send_and_collect(local, remote, count=200, spacing_s=0.001)
    assert len(arrived) == 200 and list(arrived) == sorted(arrived)


def test_a_capped_link_drops_at_its_full_queue_instead_of_queueing_forever() -> None:
    # 1 Mbit/s with a 50 ms queue: a 1.2 MB burst cannot fit; the tail is dropped, what passes is late by <= the queue.
    with through_relay("rate=1mbit", queue_limit_ms=50.0) as (relay, local, remote):
        started = time.monotonic()
        arrived = send_and_collect(local, remote, count=1000, size=1200, spacing_s=0.0005)  # ~19 Mbit/s offered
        sending_s = time.monotonic() - started - 1.0  # less the receiver's final 1 s of silence
        stats = relay.stats()["to_remote"]
        planned_ms = relay.delay_samples_ms("to_remote", planned=True)
    relayed = stats["loss"]["transmissions"]  # what reached the relay (a starved host may lose some before it)
    assert relayed > 500 and stats["loss"]["queue_drops"] > 0.5 * relayed
    assert len(arrived) + stats["loss"]["queue_drops"] == relayed
    assert len(arrived) * 1200 <= 125_000 * (sending_s + 0.05) + 2 * 1200  # never more than the rate carries
    # What passes waits at most the queue limit plus its own serialisation (9.6 ms at 1 Mbit/s),
    # as planned; the realised delay adds this host's scheduling, which a loaded host stretches.
    assert len(planned_ms) == len(arrived) and max(planned_ms) <= 50.0 + 9.6 + 0.1


def test_replies_go_back_to_the_client_that_asked_and_a_cut_drops_everything_until_restore() -> None:
    with through_relay("none") as (relay, local, remote):
        local.send(b"ping")
        data, relay_side = remote.recvfrom(100)
        assert data == b"ping"
        remote.sendto(b"pong", relay_side)
        assert local.recv(100) == b"pong"
        relay.cut()
        local.send(b"lost")
        with pytest.raises(TimeoutError):
            remote.recv(100)
        relay.restore()
        local.send(b"again")
        assert remote.recv(100) == b"again"
        assert relay.stats()["dropped_while_cut"] == 1
