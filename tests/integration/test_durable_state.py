"""Nothing an operator did is lost (issue 17): the teaching service journals every
acknowledged edit and the IMU calibration, restores them at start, and says so when the
disk refuses; a real teaching process killed with SIGKILL under the supervisor comes back
with every edit it acknowledged."""

from __future__ import annotations

import errno
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from common import journal
from common.keys import Keys
from common.messages import ImuAttitude, PathEdit, Reply, ServiceHealth, TaughtPath, TeachCommand
from common.node import Node, wait_for
from common.processes import free_port
from common.supervisor import ServiceSpec, SiteSpec, Supervisor
from common.zenoh_session import ZenohConfig, open_session
from local_site.teaching import program_io
from local_site.teaching.durable import PATH_RECORD, path_record
from local_site.teaching.service import TeachingService
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ, TaughtPoint
from local_site.teaching.taught_path import TaughtPath as PathValue
from tests.integration.test_imu_bridge import POSE_A, sim_device, udp_config
from tests.integration.test_teaching_jobs import ready_teaching, zigzag

CLICKS = [(240.0, 200.0), (320.0, 240.0), (400.0, 280.0), (300.0, 300.0), (360.0, 180.0)]
DEVICE_WXYZ = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # the device yawed 34 degrees


@pytest.fixture
def node() -> Iterator[Node]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(f"durable{time.time_ns() % 10**9}"), site="local", name="teaching") as n,
    ):
        yield n


def _teaching(node: Node, state: Path, files: Path) -> TeachingService:
    return ready_teaching(node, state_dir=str(state), files_dir=str(files))


def test_every_acknowledged_click_edit_and_the_calibration_come_back(node: Node, tmp_path: Path) -> None:
    svc = _teaching(node, tmp_path / "state", tmp_path / "files")
    acked = [r for r in (svc.on_edit(PathEdit(op="add", camera="main", u=u, v=v)) for u, v in CLICKS) if r.ok]
    assert len(acked) >= 3, [r.reason for r in acked]
    assert svc.on_edit(PathEdit(op="reorder", order=list(range(len(svc.path)))[::-1])).ok
    assert svc.on_edit(PathEdit(op="delete", index=0)).ok
    svc.imu = ImuAttitude(quat_wxyz=DEVICE_WXYZ, stale=False, age_ms=5.0)
    assert svc.cmd_calibrate_imu(TeachCommand(command="calibrate_imu")).ok
    before, offset = svc.path, svc.yaw_offset.copy()
    svc.close(wait=True)

    again = TeachingService(node, svc.config)  # the restarted service: same state directory
    assert again.path.revision == before.revision and len(again.path) == len(before) == len(acked) - 1
    assert np.allclose(again.path.positions_m, before.positions_m)
    assert np.allclose(again.path.quats_wxyz, before.quats_wxyz)
    assert [p.camera for p in again.path.points] == [p.camera for p in before.points]
    assert [p.pixel for p in again.path.points] == [p.pixel for p in before.points]
    assert np.allclose(again.yaw_offset, offset)
    again.close(wait=True)


def test_a_full_disk_is_said_in_the_reply_and_the_health_and_editing_goes_on(
    node: Node, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = _teaching(node, tmp_path / "state", tmp_path / "files")
    first = svc.on_edit(PathEdit(op="add", camera="main", u=320.0, v=240.0))
    assert first.ok and "NOT kept" not in first.reason

    def full(fd: int, data: bytes) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(journal, "write_all", full)
    second = svc.on_edit(PathEdit(op="add", camera="main", u=360.0, v=260.0))
    assert second.ok and "NOT kept on disk" in second.reason and "ENOSPC" in second.reason, second.reason
    assert len(svc.path) == 2  # from memory
    svc.journal.report(node.stats, node.notes)
    assert "No space left on device" in node.notes["journal"] and node.stats["journal/ok"] == 0.0
    svc.close(wait=True)
    # What was on disk before the disk filled is what a restart finds.
    again = TeachingService(node, svc.config)
    assert len(again.path) == 1 and np.allclose(again.path.positions_m, svc.path.positions_m[:1])
    again.close(wait=True)


def test_a_corrupt_journal_is_kept_aside_reported_and_the_service_starts_empty(node: Node, tmp_path: Path) -> None:
    state = tmp_path / "state" / node.name
    state.mkdir(parents=True)
    (state / f"{PATH_RECORD}.journal").write_bytes(b"\x93half a record")
    svc = _teaching(node, tmp_path / "state", tmp_path / "files")
    assert len(svc.path) == 0
    aside = [p.name for p in state.iterdir() if ".corrupt-" in p.name]
    assert len(aside) == 1
    svc.journal.report(node.stats, node.notes)
    assert aside[0] in node.notes["journal"] and node.stats["journal/restore_faults"] == 1.0
    assert svc.on_edit(PathEdit(op="add", camera="main", u=320.0, v=240.0)).ok  # and it works
    assert (state / aside[0]).read_bytes() == b"\x93half a record"
    svc.close(wait=True)


def test_a_journaled_path_that_is_out_of_reach_now_is_kept_aside_not_loaded(node: Node, tmp_path: Path) -> None:
    state = tmp_path / "state"
    far = PathValue((point_at([3.0, 0.0, 0.2]),), revision=4)
    journal.service_journal(str(state), node.name).write(PATH_RECORD, path_record(far, 1.0), version=1)
    svc = _teaching(node, state, tmp_path / "files")
    assert len(svc.path) == 0 and "out of reach" in svc.journal.status()
    svc.close(wait=True)


def point_at(position_m: list[float] | np.ndarray) -> TaughtPoint:
    return TaughtPoint(position_m=np.asarray(position_m, float))


# --- a real process, killed under the supervisor -----------------------------------------


def _teaching_pid(supervisor: Supervisor) -> int | None:
    child = supervisor.children[0]
    return child.process.pid if child.process is not None and child.process.poll() is None else None


def test_sigkill_after_a_burst_of_edits_loses_no_acknowledged_edit(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"durable{os.getpid()}")
    files = tmp_path / "files"
    files.mkdir()
    positions = zigzag(30)
    program_io.save_json(files / "start.json", program_io.SavedPath(positions, np.tile(TOOL_DOWN_WXYZ, (30, 1))))
    site = SiteSpec(
        site="local",
        robot=keys.robot,
        services=(
            ServiceSpec(name="teaching", module="local_site.teaching.service", settings={"files_dir": str(files)}),
        ),
    )
    supervisor = Supervisor(
        site, router_endpoint=ep, log_level="warning", extra_args=("--state-dir", str(tmp_path / "state"))
    )
    stop = threading.Event()
    with (
        open_session(ZenohConfig(mode="router", listen=(ep,))) as session,
        Node(session, keys=keys, site="local", name="operator") as client,
    ):
        paths: list[TaughtPath] = []
        health: list[ServiceHealth] = []
        client.subscribe(keys.teach_path, TaughtPath, paths.append)
        client.subscribe(keys.health("local", "teaching"), ServiceHealth, health.append)
        device = client.publisher(keys.imu_attitude)
        running = threading.Thread(target=supervisor.run, args=(stop,), daemon=True)
        running.start()
        try:

            def edit(**kw: object) -> Reply:
                return client.request(keys.teach_edit, PathEdit(**kw), timeout_s=5.0)

            def command(name: str, **kw: object) -> Reply:
                return client.request(keys.teach_command, TeachCommand(command=name, **kw), timeout_s=10.0)

            assert wait_for(lambda: paths, 60.0), "the teaching service never published its path"
            assert command("load", path="start.json").ok
            assert wait_for(lambda: len(paths[-1].positions_m) == len(positions), 10.0)
            for _ in range(20):
                device.put(ImuAttitude(quat_wxyz=DEVICE_WXYZ, stale=False, age_ms=5.0))
            calibrated = command("calibrate_imu")
            assert calibrated.ok, calibrated.reason
            expected = PathValue(tuple(point_at(p) for p in positions), revision=paths[-1].revision)
            # The burst: as fast as the service answers; the model applies only what it acknowledged.
            acknowledged = 0
            for i in range(24):
                if i % 3 == 2:
                    msg = dict(op="reorder", order=list(range(len(expected)))[::-1])
                else:
                    msg = dict(op="delete", index=i % len(expected))
                reply = edit(**msg)
                if reply.ok:
                    acknowledged += 1
                    expected = (
                        expected.reorder(msg["order"]) if msg["op"] == "reorder" else expected.delete(msg["index"])
                    )
            victim = _teaching_pid(supervisor)
            os.kill(victim, signal.SIGKILL)  # right after the last acknowledgement
            assert acknowledged >= 20
            killed_at = len(paths)
            assert wait_for(lambda: (_teaching_pid(supervisor) or victim) != victim, 20.0), "not restarted"
            assert wait_for(lambda: len(paths) > killed_at and paths[-1].revision == expected.revision, 60.0), (
                f"after the restart: {[p.revision for p in paths[killed_at:]][-3:]}, expected {expected.revision}"
            )
            back = paths[-1]
            assert np.allclose(back.positions_m, expected.positions_m), "a restored point differs"
            assert wait_for(
                lambda: (
                    health and health[-1].stats.get("imu_calibrated") == 1.0 and health[-1].notes.get("journal") == "ok"
                ),
                20.0,
            ), health[-1:]
            assert calibrated.reason.endswith(f"{health[-1].stats['imu_yaw_offset_deg']:.1f} deg")  # the same offset
        finally:
            stop.set()
            running.join(timeout=20.0)


# --- the IMU bridge: the device it follows survives its SIGKILL ----------------------------


def test_a_killed_imu_bridge_follows_the_same_device_after_its_restart(tmp_path: Path) -> None:
    """The bridge's acknowledged state is the device it locked onto (its health says which).
    Killed, it comes back following that device: a second one sending heartbeats twenty times
    as often right after the kill (which a bridge starting empty would lock onto first) is
    refused and counted."""
    ep, keys = f"tcp/127.0.0.1:{free_port()}", Keys(f"durimu{os.getpid()}")
    target, config = udp_config()
    site = SiteSpec(
        site="local",
        robot=keys.robot,
        services=(ServiceSpec(name="imu_bridge", module="local_site.imu_bridge", settings={"device": config.device}),),
    )
    supervisor = Supervisor(
        site, router_endpoint=ep, log_level="warning", extra_args=("--state-dir", str(tmp_path / "state"))
    )
    stop, loud = threading.Event(), threading.Event()
    with (
        open_session(ZenohConfig(mode="router", listen=(ep,))) as session,
        Node(session, keys=keys, site="local", name="operator") as client,
        sim_device(target, [{"t": 0, "rpy_deg": POSE_A}], "--system-id", "1", "--loop"),
    ):
        health: list[ServiceHealth] = []
        client.subscribe(keys.health("local", "imu_bridge"), ServiceHealth, health.append)
        running = threading.Thread(target=supervisor.run, args=(stop,), daemon=True)
        running.start()
        second = mavutil.mavlink_connection(target, source_system=2)

        def other_device() -> None:  # heartbeats at 20 Hz (the followed one sends them at 1 Hz)
            while not stop.wait(0.05):
                if loud.is_set():
                    second.mav.heartbeat_send(
                        mavutil.mavlink.MAV_TYPE_GENERIC, mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0
                    )
                    second.mav.attitude_quaternion_send(0, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)

        sender = threading.Thread(target=other_device, daemon=True)
        sender.start()
        try:
            assert wait_for(
                lambda: (
                    health
                    and health[-1].stats.get("device_system_id") == 1.0
                    and health[-1].notes.get("journal") == "ok"
                ),
                60.0,
            ), health[-1:]
            victim = _teaching_pid(supervisor)
            os.kill(victim, signal.SIGKILL)
            loud.set()
            assert wait_for(lambda: (_teaching_pid(supervisor) or victim) != victim, 20.0), "not restarted"
            restarted_at = len(health)
            assert wait_for(
                lambda: len(health) > restarted_at and health[-1].stats.get("other_sender_messages", 0) > 20, 60.0
            ), health[-1:]
            after = health[restarted_at:]
            assert all(h.stats.get("device_system_id") in (1.0, None) for h in after), [
                h.stats.get("device_system_id") for h in after
            ]
            assert any(k.endswith("sender_2_1") or "sender_2_" in k for k in health[-1].rejected), health[-1].rejected
        finally:
            stop.set()
            running.join(timeout=20.0)
            second.close()
