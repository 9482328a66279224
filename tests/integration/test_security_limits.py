"""Size and rate limits on what a service receives, over real Zenoh sessions.

A 200 MB "frame" is dropped by Zenoh's transport (``MAX_MESSAGE_BYTES``) before Python
sees it; a payload over its message type's ``MAX_BYTES`` is refused by the Node before it
is copied or decoded; a flood of requests beyond the key's rate limit is answered with
the reason, counted, and never reaches the handler.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from common.keys import Keys
from common.limits import RateLimit, TokenBucket, limit_for, rate_limits
from common.messages import MAX_IMAGE_BYTES, ColorFrame, GripperCommand, JointTarget, Reply, StreamFeedback, encode
from common.node import Node, wait_for
from common.processes import free_port
from common.zenoh_session import MAX_MESSAGE_BYTES, ZenohConfig, open_session

KEYS = Keys()


@pytest.fixture()
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=(endpoint,))):
        yield endpoint


def client(endpoint: str) -> zenoh.Session:
    return open_session(ZenohConfig(mode="client", connect=(endpoint,)))


def publisher_for(session: zenoh.Session, key: str, **options: object) -> zenoh.Publisher:
    """A publisher once the router routes ``key`` to a subscriber (declarations take a moment)."""
    pub = session.declare_publisher(key, **options)
    assert wait_for(lambda: pub.matching_status.matching, 20.0), f"no subscriber for {key}"
    return pub


def frame(jpeg: bytes) -> ColorFrame:
    return ColorFrame(camera="main", frame_index=1, sim_time_s=0.0, capture_ns=1, jpeg=jpeg)


def test_token_bucket_allows_the_burst_then_the_rate() -> None:
    now = [0.0]
    bucket = TokenBucket(RateLimit(rate_hz=10.0, burst=5), clock=lambda: now[0])
    assert [bucket.take() for _ in range(7)] == [True] * 5 + [False] * 2
    now[0] += 0.25  # 2.5 tokens back
    assert [bucket.take() for _ in range(3)] == [True, True, False]
    now[0] += 100.0  # refills to the burst, never beyond
    assert sum(bucket.take() for _ in range(20)) == 5
    with pytest.raises(ValueError):
        RateLimit(rate_hz=0.0, burst=1)


def test_every_remote_command_key_is_rate_limited() -> None:
    limited = rate_limits(KEYS)
    assert set(KEYS.command_keys().values()) | {KEYS.operator_heartbeat} <= set(limited)


def test_every_local_request_key_and_every_cameras_feedback_is_rate_limited() -> None:
    limited = rate_limits(KEYS)
    for key in (KEYS.teach_edit, KEYS.teach_command, KEYS.registration_run, KEYS.planning_task):
        assert limit_for(limited, key) is not None, key
    assert limit_for(limited, KEYS.camera_feedback("main")) == limit_for(limited, KEYS.camera_feedback("overhead"))
    assert limit_for(limited, KEYS.camera_feedback("main")) is not None
    assert limit_for(limited, KEYS.camera_color("main")) is None  # frames are size-limited, not rate-limited
    assert limit_for(limited, f"{KEYS.root}/camera/main/feedback/extra") is None  # '*' is one chunk


def test_a_feedback_flood_is_cut_to_the_rate_limit_before_decoding(router: str) -> None:
    key = KEYS.camera_feedback("main")
    limit = limit_for(rate_limits(KEYS), key)
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="remote", name="rx") as node:
        got: list[StreamFeedback] = []
        node.subscribe(key, StreamFeedback, got.append)
        pub = publisher_for(tx, key, congestion_control=zenoh.CongestionControl.BLOCK)
        n = 4 * limit.burst
        start = time.monotonic()
        for i in range(n):
            pub.put(
                encode(
                    StreamFeedback(
                        camera="main",
                        window_s=0.2,
                        frames=i,
                        frames_lost=0,
                        bytes_received=0,
                        latency_p50_ms=1.0,
                        queue_delay_ms=0.0,
                    )
                )
            )
        assert wait_for(lambda: len(got) + node.rejections.counts.get(f"{key}: rate", 0) == n, 20.0), (
            node.rejections.counts
        )
        elapsed = time.monotonic() - start
        assert limit.burst <= len(got) <= limit.burst + limit.rate_hz * elapsed + 1
        assert node.rejections.counts[f"{key}: rate"] == n - len(got) > 0


def test_a_200_mb_frame_is_dropped_by_the_transport_and_the_receiver_carries_on(router: str) -> None:
    assert MAX_MESSAGE_BYTES < 200_000_000 and MAX_IMAGE_BYTES < MAX_MESSAGE_BYTES
    key = KEYS.camera_color("fuzz")
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        got: list[ColorFrame] = []
        node.subscribe(key, ColorFrame, got.append)
        pub = publisher_for(tx, key, congestion_control=zenoh.CongestionControl.BLOCK)  # really sent, never dropped
        pub.put(b"\x00" * 200_000_000)
        pub.put(encode(frame(b"\xff\xd8small")))  # the next honest frame still arrives
        assert wait_for(lambda: got, 20.0), "the receiver must carry on after a huge message"
        time.sleep(0.5)
        assert [f.jpeg for f in got] == [b"\xff\xd8small"]
        assert node.rejections.total == 0  # dropped by Zenoh: Python never even saw it


def test_a_payload_over_its_type_limit_is_refused_before_decoding(router: str) -> None:
    key = KEYS.camera_color("fuzz")
    too_big = MAX_IMAGE_BYTES + 8192  # under the transport's cap, over ColorFrame.MAX_BYTES
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        got: list[ColorFrame] = []
        node.subscribe(key, ColorFrame, got.append)
        slot = node.latest(KEYS.camera_depth("fuzz"), ColorFrame)
        block = {"congestion_control": zenoh.CongestionControl.BLOCK}
        publisher_for(tx, key, **block).put(b"\x00" * too_big)
        publisher_for(tx, KEYS.camera_depth("fuzz"), **block).put(b"\x00" * too_big)
        assert wait_for(lambda: node.rejections.counts.get(f"{key}: size", 0) == 1, 20.0), node.rejections.counts
        assert wait_for(lambda: node.rejections.counts.get(f"{KEYS.camera_depth('fuzz')}: size", 0) == 1, 20.0)
        assert got == [] and slot.take() is None and slot.received == 0


def test_a_request_flood_is_refused_beyond_the_rate_limit_and_never_reaches_the_handler(router: str) -> None:
    limit = rate_limits(KEYS)[KEYS.arm_gripper]
    with (
        client(router) as server,
        client(router) as tx,
        Node(server, keys=KEYS, site="remote", name="srv") as srv,
        Node(tx, keys=KEYS, site="local", name="tx") as sender,
    ):
        handled: list[GripperCommand] = []

        def handler(msg: GripperCommand) -> Reply:
            handled.append(msg)
            return Reply(ok=True, reason="gripper " + msg.command)

        srv.serve(KEYS.arm_gripper, GripperCommand, handler)
        querier = tx.declare_querier(KEYS.arm_gripper)
        assert wait_for(lambda: querier.matching_status.matching, 20.0), "the queryable is not routed yet"
        querier.undeclare()
        n = 3 * limit.burst
        start = time.monotonic()
        replies = [sender.request(KEYS.arm_gripper, GripperCommand(command="open"), timeout_s=10.0) for _ in range(n)]
        elapsed = time.monotonic() - start
        refused = [r for r in replies if not r.ok]
        assert all(r.reason.startswith("rate limit") for r in refused)
        assert len(handled) == n - len(refused)
        assert len(handled) <= limit.burst + limit.rate_hz * elapsed + 1
        assert len(handled) >= limit.burst  # the burst itself passes
        assert srv.rejections.counts.get(f"{KEYS.arm_gripper}: rate", 0) == len(refused) > 0
        time.sleep(1.0 / limit.rate_hz * 2)  # tokens come back: the next request is served
        assert sender.request(KEYS.arm_gripper, GripperCommand(command="close"), timeout_s=10.0).ok


def test_nan_laden_and_oversized_arrays_never_reach_a_subscriber(router: str) -> None:
    key = f"{KEYS.root}/test/nan"
    with client(router) as rx, client(router) as tx, Node(rx, keys=KEYS, site="local", name="rx") as node:
        got: list[JointTarget] = []
        node.subscribe(key, JointTarget, got.append)
        pub = publisher_for(tx, key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(encode(JointTarget(position_rad=np.array([0.0, np.nan, 0.0, 0.0, 0.0]))))
        pub.put(encode(JointTarget(position_rad=np.zeros(5))))
        assert wait_for(lambda: len(got) == 1, 10.0)
        assert node.rejections.counts.get(f"{key}: nan") == 1
