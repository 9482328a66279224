"""The link between the sites misbehaves: loss, a pulled cable, its return."""

from __future__ import annotations

import os
import signal
import time
from collections import Counter

import numpy as np
import pytest

from common.impairment.profile import parse_profile
from common.keys import Keys
from common.linked_sites import linked_sites as sites_linked
from common.messages import ProgramStatus, ServiceHealth
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from tests.sites import children_of


@pytest.fixture
def linked_sites():
    """remote site ← proxy ← local site, and a client on each side of the link."""
    # A slow camera: these tests are about the control path, not video over a bad link.
    with sites_linked(impairment=parse_profile("none"), remote_args=("--set", "camera_main.fps=5")) as sites:
        with (
            open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as ls,
            open_session(ZenohConfig(mode="client", connect=(sites.remote_endpoint,))) as rs,
            Node(ls, keys=Keys(), site="local", name="test_operator") as operator,
            Node(rs, keys=Keys(), site="remote", name="test_observer") as observer,
        ):
            here, there = RobotClient(operator), RobotClient(observer)
            assert wait_for(lambda: here.arm_state is not None and there.arm_state is not None, 60.0)
            time.sleep(1.0)  # the operator's heartbeats reach the robot
            yield sites.proxy, here, there, sites.remote
    assert sites.stopped_cleanly


def test_programs_over_a_lossy_link_run_exactly_once(linked_sites):
    proxy, here, there, _remote = linked_sites
    proxy.set_profile(parse_profile("loss=10%,latency=10ms"))
    ends: set[tuple[str, int]] = set()  # (id, stamp): the driver repeats an end with its stamp
    there.node.subscribe(
        there.node.keys.arm_program_status,
        ProgramStatus,
        lambda s: ends.add((s.program_id, s.stamp_ns)) if s.state == "done" else None,
    )
    start = here.arm_state.position_rad.copy()
    ids = []
    for k in range(4):
        goal = start + np.array([0.1 * (k + 1), 0.0, 0.0, 0.0, 0.0])
        pid, reply = here.run_program(np.array([0.5]), goal[None, :], timeout_s=3.0)  # video shares the lossy link
        assert reply.ok, reply.reason
        assert there.wait_program(pid, 20.0).state == "done"
        ids.append(pid)
    time.sleep(1.0)
    done = Counter(pid for pid, _ in ends)
    assert all(done[pid] == 1 for pid in ids), done
    assert proxy.stats()["to_remote"]["loss"]["events"] > 0  # the loss really happened


def test_a_short_dropout_pauses_the_program_and_it_resumes(linked_sites):
    proxy, here, there, _remote = linked_sites
    goal = there.arm_state.position_rad + np.array([0.8, 0, 0, 0, 0])
    pid, reply = here.run_program(np.array([3.0]), goal[None, :])
    assert reply.ok, reply.reason
    assert wait_for(lambda: there.arm_state.mode == "program", 2.0)
    proxy.cut(blackhole=True)
    assert wait_for(lambda: there.arm_state.mode == "paused", 1.0)
    paused_at = there.arm_state.position_rad.copy()
    time.sleep(0.5)
    assert np.max(np.abs(there.arm_state.position_rad - paused_at)) < 0.01  # held still
    proxy.restore()
    status = there.wait_program(pid, 10.0)
    assert status is not None and status.state == "done"
    assert there.wait_settled(goal, tolerance_rad=0.01, timeout_s=3.0)


def test_a_pulled_cable_makes_the_robot_hold_and_the_link_comes_back(linked_sites):
    proxy, here, there, _remote = linked_sites
    goal = there.arm_state.position_rad + np.array([0.8, 0, 0, 0, 0])
    pid, reply = here.run_program(np.array([4.0]), goal[None, :])
    assert reply.ok, reply.reason
    assert wait_for(lambda: there.arm_state.mode == "program", 2.0)
    proxy.cut(blackhole=True)  # no reset, no goodbye: traffic just stops
    cut_at = time.monotonic()
    assert wait_for(lambda: there.arm_state.mode == "paused", 1.0)  # the arm holds
    held_after_s = time.monotonic() - cut_at
    # The bound is 250 ms plus the link's latency (none here); the rest is slack for
    # a loaded 2-core CI machine. Typical: ~150-200 ms (the 200 ms heartbeat timeout, `farside bench`).
    assert held_after_s < 0.25 + 0.2, f"held {held_after_s * 1000:.0f} ms after the cut"
    status = there.wait_program(pid, 12.0)  # still silent after the 3 s grace period: aborted (slack for a loaded host)
    assert status is not None and status.state == "aborted" and "operator" in status.reason
    proxy.restore()
    restored_at = time.monotonic()
    seen = here.arm_state_count
    assert wait_for(lambda: here.arm_state_count > seen + 10, 10.0), "state did not flow again"
    reconnect_s = time.monotonic() - restored_at
    assert reconnect_s < 3.0 + 2.0  # zenoh's link lease must expire first on a blackholed link
    # Nothing queued before the cut ran late: the aborted program did not resume.
    time.sleep(0.5)
    assert there.arm_state.mode == "hold"


def test_the_local_site_flags_a_stale_stream_with_its_age(linked_sites):
    proxy, here, _there, _remote = linked_sites
    health: dict[str, float] = {}
    here.node.subscribe(f"{here.node.keys.root}/health/local/monitor", ServiceHealth, lambda m: health.update(m.stats))
    assert wait_for(lambda: health.get("camera/main/stale") == 0.0 and health.get("camera/main/frames", 0) > 0, 20.0)
    proxy.cut(blackhole=True)
    assert wait_for(lambda: health.get("camera/main/stale") == 1.0, 5.0)  # health itself is local: it still arrives
    assert health["camera/main/age_ms"] > 500.0
    proxy.restore()
    assert wait_for(lambda: health.get("camera/main/stale") == 0.0, 10.0)


def test_a_killed_remote_service_is_noticed_at_the_local_site_by_name(linked_sites):
    _proxy, here, _there, remote = linked_sites
    gone: list[str] = []
    here.node.watch_liveliness(here.node.keys.alive_pattern("remote"), lambda k, up: None if up else gone.append(k))
    (base,) = [
        pid for pid in children_of(remote.pid) if b"remote_site.base" in open(f"/proc/{pid}/cmdline", "rb").read()
    ]
    os.kill(base, signal.SIGKILL)
    killed = time.monotonic()
    assert wait_for(lambda: any(k.endswith("/remote/base") for k in gone), 1.0), gone
    assert time.monotonic() - killed < 1.0
