"""IMU bridge: a simulated MAVLink device (its own process) -> the bridge -> real Zenoh sessions.

A Zenoh router and two clients live in this process (the bridge's, the test's); the bridge
runs in a thread, so its rejection counts and stats can be read directly.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from common.errors import WireError
from common.keys import Keys
from common.messages import ImuAttitude, ImuButtons
from common.node import Node
from common.transforms import matrix_from_quat, rotation_angle_rad
from common.zenoh_session import ZenohConfig, open_session
from local_site.devices.sim_imu import Timeline, buttons_mask, parse_script, quat_from_rpy_deg
from local_site.imu_bridge import ImuBridge, ImuBridgeConfig, held_from_mask, quat_from_device, quat_from_rpy_rad
from tests.paths import REPO_ROOT

REPO = REPO_ROOT
POSE_A, POSE_B = [20.0, -10.0, 30.0], [-15.0, 25.0, -60.0]


def angle_deg(q_wxyz: np.ndarray, rpy_deg: list[float]) -> float:
    return float(np.degrees(rotation_angle_rad(matrix_from_quat(q_wxyz), matrix_from_quat(quat_from_rpy_deg(rpy_deg)))))


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- pure parts -------------------------------------------------------------------------


def test_device_values_are_checked() -> None:
    assert np.allclose(quat_from_device([-1.0, 0, 0, 0]), [1, 0, 0, 0])  # same rotation, w >= 0
    for bad, cause in (([float("nan"), 0, 0, 0], "nan"), ([2.0, 0, 0, 0], "not_unit"), ([0, 0, 0, 0], "not_unit")):
        with pytest.raises(WireError) as err:
            quat_from_device(bad)
        assert err.value.cause == cause
    half = np.radians(10.0)  # roll 20 deg alone is a rotation about x
    assert np.allclose(quat_from_rpy_rad(np.radians(20.0), 0.0, 0.0), [np.cos(half), np.sin(half), 0, 0])
    assert angle_deg(quat_from_rpy_rad(*np.radians(POSE_A)), POSE_A) < 1e-6
    assert held_from_mask(0b1011, ("start", "stop", "", "slower")) == ("start", "stop", "slower")
    assert buttons_mask(("start", "slower")) == 0b1001
    with pytest.raises(ValueError):
        ImuBridgeConfig(device="COM3")
    with pytest.raises(ValueError):
        ImuBridgeConfig(button_map=("start", "start"))


def test_script_timeline() -> None:
    frames = parse_script(json.dumps([
        {"t": 0.0, "rpy_deg": [0, 0, 0], "buttons": []},
        {"t": 2.0, "rpy_deg": [40, 0, 0]},
        {"t": 3.0, "buttons": ["start"]},
        {"t": 4.0, "silent_s": 1.0},
    ]))  # fmt: skip
    timeline = Timeline(frames)
    assert angle_deg(timeline.attitude_wxyz(1.0), [20, 0, 0]) < 1e-6  # slerp halfway
    assert angle_deg(timeline.attitude_wxyz(9.0), [40, 0, 0]) < 1e-6
    assert timeline.buttons(2.9) == () and timeline.buttons(3.5) == ("start",) and timeline.buttons(9.0) == ("start",)
    assert not timeline.silent(3.9) and timeline.silent(4.5) and not timeline.silent(5.0)
    looped = Timeline(frames, loop=True)
    assert looped.duration_s == 5.0 and looped.buttons(5.5) == ()
    for bad in ('[{"t": 1, "rpy_deg": [0, 0]}]', '[{"t": 1, "buttons": ["jump"]}]', '[{"t": 2}, {"t": 1}]', "[]"):
        with pytest.raises(ValueError):
            parse_script(bad)


# --- harness ----------------------------------------------------------------------------


@dataclass
class Bridge:
    node: Node  # the bridge's own node: rejections, stats
    config: ImuBridgeConfig
    attitudes: list[ImuAttitude] = field(default_factory=list)
    buttons: list[ImuButtons] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def wait(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout_s)

    def latest(self) -> ImuAttitude | None:
        with self.cond:
            return self.attitudes[-1] if self.attitudes else None

    def wait_attitude(self, predicate: Callable[[ImuAttitude], bool], timeout_s: float = 5.0) -> ImuAttitude:
        start = len(self.attitudes)
        found: list[ImuAttitude] = []

        def seen() -> bool:
            found[:] = [a for a in self.attitudes[start:] if predicate(a)][:1]
            return bool(found)

        assert self.wait(seen, timeout_s), f"no matching attitude within {timeout_s} s; latest {self.latest()}"
        return found[0]

    def causes(self) -> dict[str, int]:
        return {tag.rsplit(": ", 1)[1]: n for tag, n in self.node.rejections.counts.items()}


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=(endpoint,))):
        yield endpoint


@contextmanager
def running_bridge(router: str, config: ImuBridgeConfig) -> Iterator[Bridge]:
    client = ZenohConfig(mode="client", connect=(router,))
    stop = threading.Event()
    with (
        open_session(client) as test_session,
        open_session(client) as bridge_session,
        Node(test_session, keys=Keys(), site="local", name="imu_test") as test_node,
        Node(bridge_session, keys=Keys(), site="local", name="imu_bridge") as bridge_node,
    ):
        bridge = Bridge(bridge_node, config)

        def keep(items: list) -> Callable[[object], None]:
            def add(msg: object) -> None:
                with bridge.cond:
                    items.append(msg)
                    bridge.cond.notify_all()

            return add

        test_node.subscribe(test_node.keys.imu_attitude, ImuAttitude, keep(bridge.attitudes))
        test_node.subscribe(test_node.keys.imu_buttons, ImuButtons, keep(bridge.buttons))
        thread = threading.Thread(target=ImuBridge(bridge_node, config).run, args=(stop,), name="bridge", daemon=True)
        thread.start()
        try:
            yield bridge
        finally:
            stop.set()
            thread.join(5.0)
    assert not thread.is_alive(), "the bridge did not stop"


@contextmanager
def sim_device(target: str, script: list[dict], *flags: str) -> Iterator[subprocess.Popen]:
    cmd = [
        sys.executable,
        "-m",
        "local_site.devices.sim_imu",
        "--target",
        target,
        "--script",
        json.dumps(script),
        "--rate-hz",
        "100",
        "--log-level",
        "warning",
        *flags,
    ]
    proc = subprocess.Popen(cmd, cwd=REPO)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def udp_config(**kw: object) -> tuple[str, ImuBridgeConfig]:
    port = free_port(socket.SOCK_DGRAM)
    return f"udpout:127.0.0.1:{port}", ImuBridgeConfig(device=f"udpin:127.0.0.1:{port}", **kw)


def fresh_near(rpy_deg: list[float]) -> Callable[[ImuAttitude], bool]:
    return lambda a: not a.stale and angle_deg(a.quat_wxyz, rpy_deg) < 1.0


# --- the bridge with a device process --------------------------------------------------


def test_attitude_and_button_edges(router: str) -> None:
    target, config = udp_config()
    script = [
        {"t": 0.0, "rpy_deg": POSE_A, "buttons": []},
        {"t": 0.4, "buttons": ["start"]},
        {"t": 0.7, "buttons": ["start", "faster"]},
        {"t": 1.0, "rpy_deg": POSE_A, "buttons": []},
        {"t": 1.4, "rpy_deg": POSE_B},
    ]
    with running_bridge(router, config) as bridge, sim_device(target, script):
        first = bridge.wait_attitude(lambda a: True)
        assert not first.stale and first.source == config.device and first.age_ms < 100
        assert angle_deg(first.quat_wxyz, POSE_A) < 1.0
        assert bridge.wait(lambda: len(bridge.buttons) >= 3)
        edges = [(b.held, b.pressed) for b in bridge.buttons[:3]]
        assert edges == [(["start"], ["start"]), (["start", "faster"], ["faster"]), ([], [])]
        bridge.wait_attitude(fresh_near(POSE_B))  # the motion came through to its end pose
        n0, t0 = len(bridge.attitudes), time.monotonic()
        time.sleep(0.5)
        rate_hz = (len(bridge.attitudes) - n0) / (time.monotonic() - t0)
        assert 35 < rate_hz < 65, f"published at {rate_hz:.0f} Hz, configured 50"
        assert bridge.node.stats["messages_total"] > 100 and bridge.node.stats["bad_messages"] == 0
        assert bridge.node.rejections.total == 0


def test_attitude_fallback_without_quaternion(router: str) -> None:
    target, config = udp_config()
    with running_bridge(router, config) as bridge, sim_device(target, [{"t": 0, "rpy_deg": POSE_B}], "--no-quaternion"):
        bridge.wait_attitude(fresh_near(POSE_B))


def test_garbage_is_counted_and_the_stream_goes_on(router: str) -> None:
    target, config = udp_config()
    script = [{"t": 0, "rpy_deg": POSE_A}]
    with running_bridge(router, config) as bridge, sim_device(target, script, "--garbage-every", "3"):
        bridge.wait_attitude(fresh_near(POSE_A))
        # Full rate despite the junk (the device sends 100 Hz; the first window includes start-up).
        assert bridge.wait(lambda: bridge.node.stats.get("attitude_hz", 0) > 80, 3.0), bridge.node.stats
        causes = bridge.causes()
        assert causes.get("bad_prefix", 0) > 10 and causes.get("bad_crc", 0) > 10, causes
        assert bridge.node.stats["bad_messages"] > 20
        assert not any(a.stale for a in bridge.attitudes)


def test_bad_quaternions_are_rejected(router: str) -> None:
    port = free_port(socket.SOCK_DGRAM)
    config = ImuBridgeConfig(device=f"udpin:127.0.0.1:{port}")
    with running_bridge(router, config) as bridge:
        device = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1)
        good = quat_from_rpy_deg(POSE_A)
        heartbeat = (mavutil.mavlink.MAV_TYPE_GENERIC, mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0)

        def all_seen() -> bool:
            causes = bridge.causes()
            return bool(bridge.attitudes) and causes.get("nan", 0) >= 1 and causes.get("not_unit", 0) >= 1

        def send_round() -> bool:  # the bridge's socket may not be bound yet at the first rounds
            device.mav.heartbeat_send(*heartbeat)  # the bridge follows only a device it heard
            for q in ([float("nan"), 0, 0, 0], [2.0, 0, 0, 0], good):
                device.mav.attitude_quaternion_send(0, *map(float, q), 0, 0, 0)
            return bridge.wait(all_seen, 0.2)

        assert any(send_round() for _ in range(25)), (bridge.causes(), bridge.latest())
        assert all(angle_deg(a.quat_wxyz, POSE_A) < 1e-3 for a in bridge.attitudes)  # only the good one
        device.close()


def test_silent_or_killed_device_goes_stale_then_fresh(router: str) -> None:
    target, config = udp_config()
    script = [{"t": 0.0, "rpy_deg": POSE_A, "buttons": ["slower"]}, {"t": 0.8, "silent_s": 1.2}]
    with running_bridge(router, config) as bridge:
        with sim_device(target, script) as proc:
            bridge.wait_attitude(fresh_near(POSE_A))
            stale = bridge.wait_attitude(lambda a: a.stale, 3.0)
            assert config.stale_ms < stale.age_ms < config.stale_ms + 100  # flagged within ~2 ticks
            assert bridge.wait(lambda: [b.held for b in bridge.buttons] == [["slower"], []])  # released, not stuck
            bridge.wait_attitude(fresh_near(POSE_A), 3.0)  # silence over
            assert bridge.wait(lambda: bridge.buttons[-1].pressed == ["slower"])
            proc.kill()
            proc.wait()
            bridge.wait_attitude(lambda a: a.stale, 2.0)
        with sim_device(target, [{"t": 0, "rpy_deg": POSE_B}]):
            bridge.wait_attitude(fresh_near(POSE_B))


def serial_link(tmp_path: Path) -> Path:
    """Where a simulated serial device's pty will be linked; skips where there are no ptys."""
    try:
        for fd in os.openpty():
            os.close(fd)
    except OSError as exc:
        pytest.skip(f"no pseudo-terminals on this machine: {exc}")
    return tmp_path / "imu0"


def test_serial_device_through_a_pty_and_its_return(router: str, tmp_path: Path) -> None:
    link = serial_link(tmp_path)
    config = ImuBridgeConfig(device=str(link), baud=115200)
    with running_bridge(router, config) as bridge:  # started first: the port is missing at first
        with sim_device(f"pty:{link}", [{"t": 0, "rpy_deg": POSE_A, "buttons": ["stop"]}]) as proc:
            bridge.wait_attitude(fresh_near(POSE_A), 8.0)
            assert bridge.wait(lambda: any(b.pressed == ["stop"] for b in bridge.buttons))
            proc.kill()  # the serial device vanishes
            proc.wait()
            bridge.wait_attitude(lambda a: a.stale, 2.0)
            assert bridge.wait(lambda: bridge.node.stats.get("device_open") == 0.0, 2.0)  # it noticed
        with sim_device(f"pty:{link}", [{"t": 0, "rpy_deg": POSE_B}]):
            bridge.wait_attitude(fresh_near(POSE_B), 8.0)
            assert bridge.node.stats["reopens"] >= 1
        assert bridge.node.rejections.total == 0, bridge.node.rejections.counts


# --- one device followed; others refused -------------------------------------------------


def test_a_second_device_is_refused_until_the_first_is_gone(router: str) -> None:
    """Two devices on one port (the orphaned simulator of issue 18): the bridge follows the
    first, refuses, counts and names the second; the attitude and the buttons are the
    first's alone. The second is followed only after the first has been silent."""
    target, config = udp_config(relock_after_ms=1000.0)
    first = [{"t": 0.0, "rpy_deg": POSE_A, "buttons": []}]
    second = [
        {"t": 0.0, "rpy_deg": POSE_B, "buttons": ["start", "faster"]},
        {"t": 0.5, "buttons": ["slower"]},
        {"t": 1.0, "buttons": ["start", "faster"]},
    ]
    comp = mavutil.mavlink.MAV_COMP_ID_IMU
    with running_bridge(router, config) as bridge, sim_device(target, first) as device_a:
        bridge.wait_attitude(fresh_near(POSE_A))
        with sim_device(target, second, "--system-id", "2", "--loop"):
            assert bridge.wait(lambda: bridge.causes().get(f"sender_2_{comp}", 0) > 100, 5.0), bridge.causes()
            assert all(angle_deg(a.quat_wxyz, POSE_A) < 1.0 for a in bridge.attitudes), "the second device moved it"
            assert bridge.buttons == [], [b.pressed for b in bridge.buttons]
            # The stats are set beside the counts, a moment later: wait for them rather than race.
            assert bridge.wait(lambda: bridge.node.stats.get("other_sender_messages", 0) > 100, 2.0), bridge.node.stats
            assert bridge.node.stats["device_system_id"] == 1
            assert set(bridge.causes()) == {f"sender_2_{comp}"}, bridge.causes()
            device_a.send_signal(signal.SIGTERM)  # the first device goes away; after 1 s of silence...
            device_a.wait(5.0)
            taken = bridge.wait_attitude(fresh_near(POSE_B), 4.0)  # ...the second is followed
            assert bridge.node.stats.get("device_system_id") == 2 or bridge.wait(
                lambda: bridge.node.stats.get("device_system_id") == 2, 1.0
            )
            assert bridge.wait(lambda: any(b.pressed for b in bridge.buttons), 3.0)
    assert taken is not None


def test_nothing_counts_before_a_heartbeat(router: str) -> None:
    """Attitudes from a sender never heard announcing itself are ignored (counted, not an
    error); a ground station's heartbeat (autopilot INVALID) does not make it a device."""
    port = free_port(socket.SOCK_DGRAM)
    config = ImuBridgeConfig(device=f"udpin:127.0.0.1:{port}")
    m = mavutil.mavlink
    with running_bridge(router, config) as bridge:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

        def refused() -> bool:
            gcs.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            gcs.mav.attitude_quaternion_send(0, *map(float, quat_from_rpy_deg(POSE_B)), 0, 0, 0)
            return bridge.wait(lambda: bridge.node.stats.get("unannounced_messages", 0) >= 4, 0.2)

        assert any(refused() for _ in range(25)), bridge.node.stats
        assert bridge.attitudes == [] and bridge.node.stats["device_system_id"] == -1
        assert bridge.node.rejections.total == 0  # not an error: nothing to follow yet
        gcs.close()


def test_a_swapped_serial_device_is_followed_at_once(router: str, tmp_path: Path) -> None:
    """A device unplugged and another (a different system id) plugged into the same serial
    port: the port was lost and reopened, so the new device is followed without waiting."""
    link = serial_link(tmp_path)
    config = ImuBridgeConfig(device=str(link), baud=115200, relock_after_ms=60_000.0)
    with running_bridge(router, config) as bridge:
        with sim_device(f"pty:{link}", [{"t": 0, "rpy_deg": POSE_A}]) as proc:
            bridge.wait_attitude(fresh_near(POSE_A), 8.0)
            proc.kill()
            proc.wait()
            assert bridge.wait(lambda: bridge.node.stats.get("device_open") == 0.0, 2.0)
        with sim_device(f"pty:{link}", [{"t": 0, "rpy_deg": POSE_B}], "--system-id", "9"):
            bridge.wait_attitude(fresh_near(POSE_B), 8.0)  # well before relock_after_ms
            assert bridge.wait(lambda: bridge.node.stats.get("device_system_id") == 9, 2.0)
        assert bridge.node.rejections.total == 0, bridge.node.rejections.counts
