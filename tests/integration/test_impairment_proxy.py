"""The impairment proxy on real loopback TCP: what it was asked to do is what happened."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from common.impairment import ImpairmentProxy, LinkImpairment, LinkModel, parse_hostport, parse_profile
from common.impairment.proxy import MSS_BYTES

FRAME = struct.Struct("<Qd48x")  # sequence number, send time (monotonic s); 64 bytes


@contextmanager
def through_proxy(profile: str, **kwargs) -> Iterator[tuple[ImpairmentProxy, socket.socket, socket.socket]]:
    """(proxy, local end, remote end) of one TCP connection through a proxy."""
    with (
        socket.create_server(("127.0.0.1", 0)) as server,
        ImpairmentProxy(
            listen=("127.0.0.1", 0), upstream=server.getsockname(), profile=parse_profile(profile), **kwargs
        ) as proxy,
    ):
        server.settimeout(5)
        local = socket.create_connection(("127.0.0.1", proxy.port), timeout=5)
        remote, _ = server.accept()
        for s in (local, remote):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.settimeout(10)
        with local, remote:
            yield proxy, local, remote


def recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def one_way_ms(src: socket.socket, dst: socket.socket, *, count: int, spacing_s: float) -> tuple[list[int], np.ndarray]:
    """Send ``count`` stamped frames ``spacing_s`` apart; the receive order and one-way delays."""
    seqs, delays = [], []

    def receive() -> None:
        for _ in range(count):
            seq, sent_s = FRAME.unpack(recv_exactly(dst, FRAME.size))
            delays.append((time.monotonic() - sent_s) * 1000.0)
            seqs.append(seq)

    receiver = threading.Thread(target=receive)
    receiver.start()
    start_s = time.monotonic()
    for i in range(count):
        pause_s = start_s + i * spacing_s - time.monotonic()
        if pause_s > 0:
            time.sleep(pause_s)
        src.sendall(FRAME.pack(i, time.monotonic()))
    receiver.join(30)
    assert not receiver.is_alive(), "frames did not all arrive"
    return seqs, np.array(delays)


def test_latency_and_normal_jitter_are_realised():
    with through_proxy("to_remote:latency=40ms,jitter=5ms;to_local:latency=15ms") as (proxy, local, remote):
        seqs, delays = one_way_ms(local, remote, count=100, spacing_s=0.02)
        _, back = one_way_ms(remote, local, count=50, spacing_s=0.005)
        assert proxy.wait_idle()
        stats = proxy.stats()
    assert seqs == list(range(100))
    assert abs(np.median(delays) - 40) <= 3, np.median(delays)
    assert 3.5 <= np.std(delays) <= 6.5, np.std(delays)  # asked 5 ms
    assert abs(np.median(back) - 15) <= 3 and np.percentile(back, 99) <= 15 + 5, back
    # One chunk per frame, unless a starved CPU let two frames queue up before a read.
    assert 95 <= stats["to_remote"]["chunks"] <= 100 and 45 <= stats["to_local"]["chunks"] <= 50
    assert abs(stats["to_remote"]["delay_ms"]["p50"] - 40) <= 3
    assert stats["to_local"]["late_ms"]["p50"] <= 1.0  # the proxy's own timing error


def test_uniform_jitter_stays_in_its_band():
    with through_proxy("latency=30ms,jitter=10ms,jitter_dist=uniform") as (_proxy, local, remote):
        _, delays = one_way_ms(local, remote, count=80, spacing_s=0.025)
    assert delays.min() >= 20 - 0.5 and delays.max() <= 40 + 3, (delays.min(), delays.max())
    assert abs(np.median(delays) - 30) <= 3
    assert 4.0 <= np.std(delays) <= 7.5  # uniform on +-10 ms: std 5.8 ms


def test_order_and_bytes_are_preserved_under_jitter_and_loss():
    payload = os.urandom(3_000_000)
    with through_proxy("latency=5ms,jitter=20ms,loss=2%") as (proxy, local, remote):
        seqs, _ = one_way_ms(local, remote, count=300, spacing_s=0.0005)  # far denser than the jitter
        sender = threading.Thread(target=local.sendall, args=(payload,))
        sender.start()
        got = recv_exactly(remote, len(payload))
        sender.join()
        assert proxy.stats()["to_remote"]["loss"]["events"] > 0
    assert seqs == list(range(300))
    assert hashlib.sha256(got).digest() == hashlib.sha256(payload).digest()


def test_rate_cap_is_realised_and_the_queue_is_bounded():
    rate_mbit, total = 8.0, 2_000_000  # 1 MB/s: 2 s
    with through_proxy(f"to_remote:rate={rate_mbit:g}mbit", queue_limit_ms=100) as (proxy, local, remote):
        sender = threading.Thread(target=local.sendall, args=(b"x" * total,))
        sender.start()
        first = recv_exactly(remote, 1)
        first_s = time.monotonic()
        recv_exactly(remote, total - 1)
        elapsed_s = time.monotonic() - first_s
        sender.join()
        assert proxy.wait_idle()
        stats = proxy.stats()["to_remote"]
    realised_mbit = (total - len(first)) * 8 / elapsed_s / 1e6
    assert abs(realised_mbit - rate_mbit) <= 0.1 * rate_mbit, realised_mbit
    assert abs(stats["throughput_mbit"] - rate_mbit) <= 0.1 * rate_mbit, stats
    limit = rate_mbit * 1e6 / 8 * 0.1
    assert 0.5 * limit <= stats["max_queue_bytes"] <= limit + 2 * 2000, stats  # limit plus one read slice
    assert stats["delay_ms"]["p99"] <= 100 + 20  # queueing delay bounded by the queue limit


def test_loss_rate_and_retransmission_delay():
    latency_ms, rto_ms = 20.0, 200.0
    with through_proxy("to_remote:latency=20ms,loss=10%;to_local:latency=20ms") as (proxy, local, remote):
        seqs, delays = one_way_ms(local, remote, count=200, spacing_s=0.008)
        assert proxy.wait_idle()
        stats = proxy.stats()
    loss = stats["to_remote"]["loss"]
    assert loss["retransmit_timeout_ms"] == rto_ms
    assert 0.05 <= loss["rate"] <= 0.16, loss  # asked 10 % of ~200 transmissions
    assert loss["events"] >= loss["delayed_chunks"] > 0
    assert seqs == list(range(200))  # a loss delays, never reorders or drops
    # A lost frame arrives one RTO (or a backoff multiple) late, and blocks the frames behind it.
    assert delays.max() >= latency_ms + rto_ms - 3, delays.max()
    assert (delays > latency_ms + 50).sum() >= loss["delayed_chunks"]
    assert delays.min() >= latency_ms - 0.5
    assert stats["to_local"]["loss"]["events"] == 0


def test_cut_drops_the_connection_and_refuses_new_ones_until_restore():
    with through_proxy("latency=1ms") as (proxy, local, remote):
        local.sendall(b"ping")
        assert recv_exactly(remote, 4) == b"ping"
        port = proxy.port
        proxy.cut()
        assert proxy.state == "cut"
        local.settimeout(2)
        try:
            assert local.recv(10) == b""
        except ConnectionResetError:
            pass  # a reset is as good as an orderly close here
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
        assert proxy.wait_connections(0, timeout_s=2)
        proxy.restore()
        assert proxy.port == port and proxy.state == "up"
        with socket.create_connection(("127.0.0.1", port), timeout=2) as again:
            again.sendall(b"back")
            assert proxy.wait_connections(1, timeout_s=2)
        assert proxy.stats()["connections"]["accepted"] == 2


def test_blackhole_holds_bytes_until_restore():
    with through_proxy("latency=1ms") as (proxy, local, remote):
        proxy.cut(blackhole=True)
        local.sendall(b"held")
        remote.settimeout(0.3)
        with pytest.raises(TimeoutError):
            remote.recv(4)
        assert proxy.active_connections == 1
        proxy.restore()
        remote.settimeout(2)
        assert recv_exactly(remote, 4) == b"held"


def test_seeded_runs_repeat_the_same_delays():
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        # One planned delay per chunk read: if a starved CPU let two frames arrive as one chunk,
        # the samples shift; that run says nothing about seeding, so it is repeated (at most twice).
        for _attempt in range(3):
            with through_proxy(f"latency=20ms,jitter=8ms,seed={seed}") as (proxy, local, remote):
                _, delays = one_way_ms(local, remote, count=20, spacing_s=0.04)
                planned = np.array(proxy.delay_samples_ms("to_remote", planned=True))
            if len(planned) == 20:
                return planned, delays
        pytest.fail("frames kept coalescing into fewer chunks than sent")

    (a, a_seen), (b, b_seen), (c, _) = run(3), run(3), run(4)
    assert len(a) == len(b) == 20
    # Same draws (frames 40 ms apart never queue). The jitter is a smooth process of time from
    # the first chunk on (proxy.JITTER_SLEW), so a chunk read 1 ms later in one run sees it up to
    # 0.5 ms further on: the same process, up to the readers' scheduling.
    assert np.median(np.abs(a - b)) <= 0.5 and np.abs(a - b).max() <= 2.0, np.abs(a - b)
    assert np.median(np.abs(a_seen - b_seen)) <= 1.0  # as seen by the receiver, up to scheduling noise
    assert np.abs(a - c).max() > 3.0  # another seed, other draws


def test_set_profile_applies_to_new_chunks():
    with through_proxy("latency=5ms") as (proxy, local, remote):
        _, before = one_way_ms(local, remote, count=10, spacing_s=0.01)
        proxy.set_profile(parse_profile("latency=35ms"))
        _, after = one_way_ms(local, remote, count=10, spacing_s=0.01)
    assert abs(np.median(before) - 5) <= 3 and abs(np.median(after) - 35) <= 3


def test_unimpaired_throughput_is_not_the_bottleneck():
    total = 400 * 1024 * 1024
    with through_proxy("none") as (proxy, local, remote):
        block = b"\0" * (1 << 20)

        def send() -> None:
            for _ in range(total // len(block)):
                local.sendall(block)

        sender = threading.Thread(target=send)
        start_s = time.monotonic()
        sender.start()
        buf, got = bytearray(1 << 20), 0
        while got < total:
            got += remote.recv_into(buf)
        elapsed_s = time.monotonic() - start_s
        sender.join()
    assert total / elapsed_s >= 100e6, f"{total / elapsed_s / 1e6:.0f} MB/s"


def test_link_model_loss_draws_match_the_rate_and_the_backoff():
    model = LinkModel("to_remote", LinkImpairment(latency_ms=150, loss_pct=30), seed=1, queue_limit_ms=100)
    delays = [model.schedule(MSS_BYTES, read_s=0.0, after_s=0.0) * 1000 - 150 for _ in range(20_000)]
    rate = model.loss_events / model.transmissions
    assert abs(rate - 0.30) <= 0.01, rate
    rto = 300.0  # max(200 ms, 2 x 150 ms)
    assert set(np.round(delays, 6)) <= {rto * (2**k - 1) for k in range(7)}
    assert abs(np.mean(np.array(delays) > 0) - 0.30) <= 0.015  # one segment per chunk


def test_link_model_is_deterministic_per_seed_and_caps_the_rate():
    def plan(seed: int) -> list[float]:
        m = LinkModel("to_local", LinkImpairment(latency_ms=10, jitter_ms=3, loss_pct=5), seed=seed, queue_limit_ms=100)
        return [m.schedule(500, read_s=i * 0.01, after_s=0.0) for i in range(200)]

    assert plan(5) == plan(5) and plan(5) != plan(6)
    capped = LinkModel("to_local", LinkImpairment(rate_mbit=8), seed=0, queue_limit_ms=100)
    releases = [capped.schedule(1000, read_s=0.0, after_s=0.0) for _ in range(1000)]  # 1 MB at once
    assert math.isclose(releases[-1], 1.0, abs_tol=0.002)  # 1 MB at 1 MB/s, less one burst
    assert capped.backpressure_s(0.0) > 0  # the reader must wait: the queue is over its limit


def test_parse_hostport():
    assert parse_hostport("127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert parse_hostport("tcp/10.77.0.1:7447") == ("10.77.0.1", 7447)
    assert parse_hostport("[::1]:80") == ("::1", 80)
    for bad in ("7447", "host:", "host:99999", ":80"):
        with pytest.raises(ValueError, match="expected HOST:PORT"):
            parse_hostport(bad)


def test_command_line_proxy_forwards_reports_and_stops():
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(10)
        upstream = "%s:%d" % server.getsockname()
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "common.impairment.proxy",
                "--listen",
                "127.0.0.1:0",
                "--upstream",
                upstream,
                "--impair",
                "latency=5ms",
                "--seed",
                "9",
                "--stats-every",
                "0.2",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            hello = json.loads(proc.stdout.readline())
            port = int(hello["listening"].rsplit(":", 1)[1])
            with socket.create_connection(("127.0.0.1", port), timeout=5) as local:
                remote, _ = server.accept()
                with remote:
                    local.sendall(b"hello")
                    assert recv_exactly(remote, 5) == b"hello"
            periodic = json.loads(proc.stdout.readline())
            assert periodic["profile"]["seed"] == 9 and "to_local" in periodic
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0
    final = json.loads(out.strip().splitlines()[-1])
    assert final["to_remote"]["bytes"] == 5 and final["to_remote"]["delay_ms"]["p50"] >= 5


def test_command_line_rejects_a_bad_profile():
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "common.impairment.proxy",
            "--listen",
            "127.0.0.1:0",
            "--upstream",
            "127.0.0.1:1",
            "--impair",
            "latency=5",
        ],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert done.returncode == 2 and "latency='5' needs a unit" in done.stderr
