"""The Rerun helper: modes, the bounded non-blocking buffer, own timestamps, merged parts."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common.messages import ServiceHealth
from common.node import Node, wait_for
from common.rerun import RerunLog, RerunSpec, parse_rerun
from common.rerun.spec import merge_parts
from common.keys import Keys
from common.zenoh_session import ZenohConfig, open_session


def _entities(path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).store().stream():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def test_off_mode_starts_nothing_imports_nothing_and_queues_nothing():
    code = textwrap.dedent("""
        import sys, threading, numpy as np
        from common.rerun import RerunLog
        from common.messages import Odometry
        log = RerunLog.off()
        before = threading.active_count()
        for i in range(1000):
            log.scalars("x", {"y": float(i)})
            log.camera_frame("main", b"jpeg", np.zeros((4, 4), np.uint16), sim_time_s=0.0, capture_ns=1)
            log.odometry(Odometry(sim_time_s=0.0, x_m=0, y_m=0, yaw_rad=0, vx_m_s=0, vy_m_s=0, wz_rad_s=0, commanded=np.zeros(3)))
        log.close()
        assert threading.active_count() == before, "a thread was started"
        assert "rerun" not in sys.modules, "rerun was imported"
        assert log.submitted == 0 and log.stats() == {}
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_buffer_is_bounded_drops_the_oldest_and_counts_them(tmp_path):
    # No worker: nothing drains, as when the sink is slower than the service. Calls still return.
    log = RerunLog(RerunSpec("save", str(tmp_path / "x.rrd"), "rid"), queue_size=8, start=False)
    for i in range(100):
        log.scalars("test", {"i": float(i)})
    assert len(log._queue) == 8
    assert log.dropped == 92 and log.stats()["rerun_dropped"] == 92
    assert [item.args[1]["i"] for item in log._queue] == [float(i) for i in range(92, 100)]  # the newest kept


def test_fast_streams_are_thinned_to_their_rate_before_queueing(tmp_path):
    log = RerunLog(RerunSpec("save", str(tmp_path / "x.rrd"), "rid"), start=False)
    t0 = time.monotonic()
    for _ in range(50):
        log.camera_frame("main", b"jpeg", np.zeros((4, 4), np.uint16), sim_time_s=0.0, capture_ns=1)
    elapsed_s = time.monotonic() - t0
    assert 1 <= len(log._queue) <= 2 + 5 * elapsed_s  # images at 5 Hz at most, however fast they come


def test_saved_items_carry_their_own_time_not_the_time_of_logging(tmp_path):
    path = tmp_path / "own_time.rrd"
    stamp_ns = 1_700_000_000_123_456_789
    log = RerunLog(RerunSpec("save", str(path), "rid-own-time"), strict=True)
    log.scalars("camera/main", {"latency_ms": 12.5}, sim_time_s=42.25, stamp_ns=stamp_ns)
    log.close(drain_s=60.0)  # a loaded machine: all of it, however long it takes
    assert log.errors == 0 and log.logged == 1
    [chunk] = _entities(path)["/stats/camera/main/latency_ms"]
    assert set(chunk.timeline_names) == {"sim_time", "stamp"}  # Rerun's own log_time/log_tick are off
    batch = chunk.to_record_batch()
    assert batch.column("sim_time")[0].as_py().total_seconds() == pytest.approx(42.25)
    assert batch.column("stamp")[0].value == stamp_ns


def test_every_kind_of_item_logs_in_strict_mode(tmp_path):
    from common.camera_model import PinholeIntrinsics
    from common.image_codec import encode_color_jpeg
    from common.messages import ArmState, CameraInfo, Odometry, RegistrationResult

    path = tmp_path / "all.rrd"
    jpeg = encode_color_jpeg(np.zeros((48, 64, 3), np.uint8))
    intr = PinholeIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    arm = dict(
        velocity_rad_s=np.zeros(5),
        target_rad=np.zeros(5),
        gripper_width_m=0.01,
        gripper_target_m=0.0,
        ee_quat_in_base_wxyz=np.array([1.0, 0, 0, 0]),
        mode="program",
        program_id="p1",
    )
    log = RerunLog(RerunSpec("save", str(path), "rid-all"), strict=True)
    log.blueprint(("main",))
    log.camera_info(
        CameraInfo(camera="main", width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5, depth_scale_m=0.001)
    )
    log.camera_frame("main", jpeg, np.full((48, 64), 900, np.uint16), sim_time_s=1.0, capture_ns=time.time_ns())
    for k in range(3):  # three states of one program: an executed path
        log._next_s.clear()
        log.arm_state(
            ArmState(
                sim_time_s=1.0 + k, position_rad=np.full(5, 0.1 * k), ee_position_in_base_m=np.full(3, 0.1 * k), **arm
            )
        )
    log.odometry(
        Odometry(sim_time_s=1.0, x_m=0.1, y_m=0.2, yaw_rad=0.3, vx_m_s=0, vy_m_s=0, wz_rad_s=0, commanded=np.zeros(3))
    )
    log.registration(
        RegistrationResult(
            camera="main",
            ok=True,
            reason="ok",
            base_from_camera=np.eye(4),
            marker_in_base_m=np.random.rand(8, 3),
            marker_in_camera_m=np.random.rand(8, 3),
            residuals_mm=np.random.rand(8),
            inliers=np.ones(8, bool),
            rms_mm=1.0,
            sim_time_s=1.0,
        )
    )
    log.taught_path(np.random.rand(3, 3), np.random.rand(10, 3))
    log.preview("main", jpeg, sim_time_s=1.0, capture_ns=time.time_ns())
    log.point_cloud(
        "main", np.full((48, 64), 1.0, np.float32), intr, np.eye(4), sim_time_s=1.0, capture_ns=time.time_ns()
    )
    log.occupancy_grid(np.eye(10, dtype=bool), resolution_m=0.05, origin_m=(-0.25, -0.25))
    log.stand_point(0.3, 0.1, 0.5)
    log.base_route(np.random.rand(5, 2))
    log.close(drain_s=60.0)
    assert log.errors == 0 and log.dropped == 0
    entities = _entities(path)
    for expected in (
        "/world/camera/main",
        "/world/camera/main/color",
        "/world/camera/main/depth",
        "/world/base",
        "/world/base/robot/arm/capsule",
        "/world/base/teach/executed",
        "/world/base/teach/taught",
        "/world/base/teach/planned",
        "/world/base/points/main",
        "/world/base/registration/main/from_kinematics",
        "/stats/registration/main/residual_mm",
        "/preview/main",
        "/world/map/occupancy",
        "/world/map/stand_point",
        "/world/map/route",
        "/stats/arm/position_rad",
    ):
        assert expected in entities, expected
    from rerun.chunk import RrdReader

    assert len(RrdReader(str(path)).blueprints()) == 1


def test_h264_colour_logs_as_video_stream_samples_in_strict_mode(tmp_path):
    """Every access unit goes to Rerun as sent (no re-encode, not thinned); the depth of the
    same frames still goes as images."""
    from common.video_codec import H264Encoder

    path = tmp_path / "video.rrd"
    encoder = H264Encoder(64, 48, fps=30, bitrate_kbps=300)
    log = RerunLog(RerunSpec("save", str(path), "rid-video"), strict=True)
    for i in range(5):
        p = encoder.encode(np.full((48, 64, 3), 40 * i, np.uint8))
        log.camera_video("main", p.data, p.keyframe, sim_time_s=i / 30, capture_ns=time.time_ns())
        log.camera_frame("main", None, np.full((48, 64), 900, np.uint16), sim_time_s=i / 30, capture_ns=time.time_ns())
    log.close(drain_s=60.0)
    assert log.errors == 0 and log.dropped == 0
    assert log.logged == 5 + 1  # five samples; the depth thinned to one at 5 Hz
    assert {"/world/camera/main/color", "/world/camera/main/depth"} <= set(_entities(path))


def test_flags_parse_into_specs_and_bad_ones_are_refused_with_why():
    assert parse_rerun(None) == RerunSpec()
    assert parse_rerun(["save", "x.rrd"], "id1").args() == ["--rerun", "save", "x.rrd", "--rerun-id", "id1"]
    assert parse_rerun(["connect"]).target.startswith("rerun+http://")
    for bad, why in (
        (["save"], "needs a PATH"),
        (["spawn", "x"], "only save PATH"),
        (["bogus"], "mode must be"),
        (["connect", "http://x"], "needs a URL"),
    ):
        with pytest.raises(ValueError, match=why):
            parse_rerun(bad)
    assert RerunSpec("save", "x.rrd").with_id().recording_id  # the launcher hands out an id


def test_parts_saved_by_separate_processes_merge_into_one_recording(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    code = textwrap.dedent("""
        import sys
        from common.rerun import RerunLog, RerunSpec
        log = RerunLog(RerunSpec("save", sys.argv[1], "shared-id"), process=sys.argv[2])
        log.scalars(sys.argv[2], {"value": 1.0}, sim_time_s=1.0)
        log.close(drain_s=60.0)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(parts), name]) for name in ("remote", "local")]
    assert all(p.wait(240) == 0 for p in procs)
    assert sorted(p.name for p in parts.glob("*.rrd")) == ["local.rrd", "remote.rrd"]  # one file per process
    merged = merge_parts(tmp_path / "merged.rrd", sorted(parts.glob("*.rrd")))
    from rerun.chunk import RrdReader

    [recording] = RrdReader(str(merged)).recordings()
    assert recording.recording_id == "shared-id"
    assert {"/stats/remote/value", "/stats/local/value"} <= set(_entities(merged))


def test_dropped_items_show_in_the_services_health(tmp_path):
    log = RerunLog(RerunSpec("save", str(tmp_path / "x.rrd"), "rid"), queue_size=2, start=False)
    for i in range(10):
        log.scalars("test", {"i": float(i)})
    seen: list[ServiceHealth] = []
    conf = ZenohConfig(mode="peer")
    with open_session(conf) as session, Node(session, keys=Keys(), site="local", name="rerun_test", rerun=log) as node:
        node.subscribe(node.keys.health("local", "rerun_test"), ServiceHealth, seen.append)
        assert wait_for(lambda: bool(seen), 15.0)
    assert seen[-1].stats["rerun_dropped"] == 8.0


def test_a_process_that_logs_and_stops_at_once_still_saves_what_it_logged(tmp_path):
    path = tmp_path / "short.rrd"
    log = RerunLog(RerunSpec("save", str(path), "rid-short"))
    for i in range(5):
        log.scalars("short", {"i": float(i)}, sim_time_s=float(i))
    log.close()  # the recording was opened up front: nothing waits on the import
    assert log.logged == 5 and log.dropped == 0
    assert sum(c.num_rows for c in _entities(path)["/stats/short/i"]) == 5


def test_stopping_is_bounded_what_is_left_is_dropped_and_counted(tmp_path):
    log = RerunLog(RerunSpec("save", str(tmp_path / "x.rrd"), "rid-stop"), queue_size=1000)
    for i in range(1000):
        log.scalars("stop", {"i": float(i)})
    log.close(drain_s=0.0)
    assert not log._worker.is_alive()
    assert log.logged + log.dropped == 1000 and log.dropped > 0


@pytest.mark.parametrize(
    "flags, why",
    [
        (["remote", "--listen", "tcp/127.0.0.1:7999", "--rerun", "bogus"], "mode must be one of"),
        (["demo", "--rerun", "save"], "needs a PATH"),
        (["bench", "--rerun", "connect", "http://x"], "needs a URL"),
        (["teach", "show", "--rerun", "save"], "needs a PATH"),
    ],
)
def test_bad_rerun_flags_are_refused_with_why_before_anything_starts(flags, why):
    from tests.sites import farside

    out = subprocess.run(farside(*flags), capture_output=True, text=True, timeout=240)
    assert out.returncode != 0 and why in out.stderr, out.stderr[-2000:]
    assert "Traceback" not in out.stderr, out.stderr[-2000:]  # a clear error, not a crash
