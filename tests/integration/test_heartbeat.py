"""The robot's watch on its operator: present on a long link, gone soon after a cut, a backlog ignored."""

from __future__ import annotations

import time

import pytest

from common.heartbeat import HEARTBEAT_TIMEOUT_MS, OperatorWatch
from common.keys import Keys
from common.messages import OperatorHeartbeat
from common.node import Node, wait_for
from common.stats import LeastOver
from common.zenoh_session import ZenohConfig, open_session


def test_least_over_keeps_the_least_within_its_history() -> None:
    least = LeastOver(history_s=10.0)
    assert least.least is None
    assert least.add(0.0, 5.0) == 5.0 and least.add(1.0, 7.0) == 5.0 and least.add(2.0, 3.0) == 3.0
    assert least.add(11.0, 9.0) == 3.0  # 3.0 was seen at 2 s: still within 10 s
    assert least.add(12.5, 8.0) == 8.0  # now it is older than the history; 9.0 went with it (8 < 9)
    least.forget_before(100.0)
    assert least.least == 8.0  # the newest stays: a silence is not a zero delay


@pytest.fixture
def watched():
    with open_session(ZenohConfig(mode="peer")) as session:
        keys = Keys(f"hb{time.time_ns() % 10**9}")
        with (
            Node(session, keys=keys, site="remote", name="driver") as robot,
            Node(session, keys=keys, site="local", name="operator") as operator,
        ):
            watch = OperatorWatch(robot)
            out = operator.publisher(keys.operator_heartbeat)

            def beat(age_ms: float) -> None:  # a heartbeat that took age_ms to arrive (or a clock offset)
                out.put(OperatorHeartbeat(period_ms=50.0, stamp_ns=time.time_ns() - int(age_ms * 1e6)))

            yield watch, beat


def test_an_operator_behind_a_long_link_is_present_and_gone_soon_after_the_cut(watched) -> None:
    watch, beat = watched
    for _ in range(10):  # 300 ms one way, as on satellite: older than the timeout, every one
        beat(300.0)
        time.sleep(0.05)
    assert watch.update() is True and watch.late == 0
    cut = time.monotonic()
    assert wait_for(lambda: watch.update() is False, 2.0, period_s=0.005)
    assert time.monotonic() - cut < 2 * HEARTBEAT_TIMEOUT_MS / 1000  # the timeout, with slack for a busy host


def test_a_heartbeat_from_a_draining_backlog_does_not_count(watched) -> None:
    watch, beat = watched
    for _ in range(5):
        beat(20.0)
        time.sleep(0.05)
    assert wait_for(lambda: watch.update() is False, 2.0, period_s=0.005)  # the operator went silent
    beat(20.0 + HEARTBEAT_TIMEOUT_MS + 300.0)  # queued for half a second behind a dead link
    time.sleep(0.2)
    assert watch.update() is False and watch.late == 1
    beat(20.0)  # a fresh one: back
    assert wait_for(lambda: watch.update() is True, 2.0)
