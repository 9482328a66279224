"""The Node's one-subscription-per-key fan-out, over real Zenoh sessions.

Two handlers of one key in one process share one Zenoh subscriber: a sample is decoded
once per message type, a bad one counted once, a flood limited once; removing handlers
removes the subscriber with the last one. Health carries the process's CPU %.
"""

from __future__ import annotations

import time

import pytest
import zenoh

import common.node as node_module
from common.keys import Keys
from common.limits import rate_limits
from common.messages import ColorFrame, ServiceHealth, StreamFeedback, decode, encode
from common.node import Node, wait_for
from tests.integration.test_security_limits import client, publisher_for, router  # noqa: F401 (router: a fixture)

KEYS = Keys()


def matched(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return publisher_for(session, key, congestion_control=zenoh.CongestionControl.BLOCK)


def frame(index: int) -> ColorFrame:
    return ColorFrame(camera="main", frame_index=index, sim_time_s=0.0, capture_ns=1, jpeg=b"\xff\xd8x\xff\xd9")


def test_handlers_of_one_key_share_one_subscription_and_one_decode(
    router: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    decodes: list[type] = []
    real_decode = node_module.decode
    monkeypatch.setattr(node_module, "decode", lambda data, cls: decodes.append(cls) or real_decode(data, cls))
    key = KEYS.camera_color("main")
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        first: list[ColorFrame] = []
        second: list[ColorFrame] = []
        raw: list[bytes] = []
        node.subscribe(key, ColorFrame, first.append)
        node.subscribe(key, ColorFrame, second.append)
        node.subscribe_raw(key, raw.append, max_bytes=ColorFrame.MAX_BYTES)
        slot = node.latest(key, ColorFrame)
        assert list(node._fanouts) == [key]  # one Zenoh subscriber for four handlers
        pub = matched(tx, key)
        for i in range(1, 6):
            pub.put(encode(frame(i)))
        assert wait_for(lambda: len(first) == 5 and len(second) == 5 and len(raw) == 5, 20.0)
        assert all(a is b for a, b in zip(first, second))  # the same decoded message
        assert [m.frame_index for m in first] == [1, 2, 3, 4, 5]
        assert decodes == [ColorFrame] * 5  # once per sample, not once per handler
        assert decode(raw[-1], ColorFrame).frame_index == 5
        assert slot.take().frame_index == 5 and slot.received == 5


def test_a_bad_sample_is_counted_once_however_many_handlers(router: str) -> None:
    key = KEYS.camera_color("main")
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        got: list[ColorFrame] = []
        node.subscribe(key, ColorFrame, got.append)
        node.subscribe(key, ColorFrame, got.append)
        pub = matched(tx, key)
        pub.put(b"\xc1 not msgpack")
        pub.put(encode(frame(1)))
        assert wait_for(lambda: len(got) == 2, 20.0)
        assert node.rejections.counts == {f"{key}: msgpack": 1}


def test_a_flood_takes_one_token_per_sample_for_all_handlers(router: str) -> None:
    key = KEYS.camera_feedback("main")
    burst = rate_limits(KEYS)[KEYS.camera_feedback_pattern].burst
    fb = StreamFeedback(
        camera="main", window_s=1.0, frames=1, frames_lost=0, bytes_received=0, latency_p50_ms=1.0, queue_delay_ms=0.0
    )
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="remote", name="rx") as node:
        a: list[StreamFeedback] = []
        b: list[StreamFeedback] = []
        node.subscribe(key, StreamFeedback, a.append)
        node.subscribe(key, StreamFeedback, b.append)
        pub = matched(tx, key)
        sent = 3 * burst
        for _ in range(sent):
            pub.put(encode(fb))
        assert wait_for(lambda: len(a) + node.rejections.counts.get(f"{key}: rate", 0) == sent, 20.0)
        assert len(a) == len(b) and burst <= len(a) < sent  # the same samples passed for both


def test_the_last_handler_gone_removes_the_subscription(router: str) -> None:
    key = KEYS.camera_color("main")
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        kept: list[ColorFrame] = []
        dropped: list[ColorFrame] = []
        keep = node.subscribe(key, ColorFrame, kept.append)
        node.subscribe(key, ColorFrame, dropped.append).undeclare()
        pub = matched(tx, key)
        pub.put(encode(frame(1)))
        assert wait_for(lambda: kept, 20.0) and dropped == []
        keep.undeclare()
        assert node._fanouts == {}
        assert wait_for(lambda: not pub.matching_status.matching, 20.0)  # the Zenoh subscriber is gone
        again: list[ColorFrame] = []
        node.subscribe(key, ColorFrame, again.append)
        pub = matched(tx, key)
        pub.put(encode(frame(2)))
        assert wait_for(lambda: again, 20.0) and len(kept) == 1


def test_health_carries_the_process_cpu_percent(router: str) -> None:
    with (
        client(router) as rx,
        client(router) as tx,
        Node(tx, keys=KEYS, site="local", name="busy"),
        Node(rx, keys=KEYS, site="local", name="watcher") as watcher,
    ):
        seen: list[ServiceHealth] = []
        watcher.subscribe(KEYS.health("local", "busy"), ServiceHealth, seen.append)
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:  # spin: this process uses about a core meanwhile
            pass
        assert wait_for(lambda: len(seen) >= 2, 10.0)
        # Present and positive; how much the spin gets depends on the machine's load (not asserted).
        assert 0.0 < seen[-1].stats["cpu_percent"] <= 250.0  # both sessions' threads count too
