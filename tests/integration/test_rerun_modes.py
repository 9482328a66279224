"""`--rerun connect URL` and `--rerun serve`: processes stream into one recording over gRPC."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from common.node import wait_for
from common.processes import free_port
from common.rerun import RerunLog, RerunSpec
from common.rerun.launcher import RerunLauncher

LOG_FROM_A_PROCESS = textwrap.dedent("""
    import sys
    from common.rerun import RerunLog, RerunSpec
    log = RerunLog(RerunSpec("connect", sys.argv[1], sys.argv[2]), process=sys.argv[3])
    for i in range(5):
        log.scalars(sys.argv[3], {"value": float(i)}, sim_time_s=float(i))
    log.close(drain_s=60.0)
""")


def _entities(path) -> set[str]:
    from rerun.chunk import RrdReader

    return {chunk.entity_path for chunk in RrdReader(str(path)).stream()}


def _blueprints(path) -> int:
    from rerun.chunk import RrdReader

    return len(RrdReader(str(path)).blueprints())


def _recordings(path) -> list[str]:
    from rerun.chunk import RrdReader

    return [s.recording_id for s in RrdReader(str(path)).recordings()]


def _viewer(*args: str) -> subprocess.Popen:
    """The rerun CLI, headless (`python -m rerun` runs the viewer binary as its child): its own group."""
    return subprocess.Popen(
        [sys.executable, "-m", "rerun", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _stop(viewer: subprocess.Popen) -> None:
    """SIGTERM to the whole group (the wrapper and the binary), SIGKILL if it lingers."""
    try:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(15)
    except subprocess.TimeoutExpired:
        os.killpg(viewer.pid, signal.SIGKILL)
        viewer.wait()
    except ProcessLookupError:
        viewer.wait()  # it had already gone


def _log_from(processes: tuple[str, ...], url: str, recording_id: str) -> None:
    procs = [
        subprocess.Popen([sys.executable, "-c", LOG_FROM_A_PROCESS, url, recording_id, name]) for name in processes
    ]
    assert all(p.wait(240) == 0 for p in procs)


def test_connect_streams_every_process_into_the_viewer_on_another_host(tmp_path):
    # A headless viewer stand-in: the rerun CLI's gRPC server, streaming what it gets to a file.
    port, sink = free_port(), tmp_path / "viewer.rrd"
    viewer = _viewer("--port", str(port), "--save", str(sink))
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert wait_for(sink.exists, 120.0, period_s=0.1), "the viewer stand-in did not start"
        _log_from(("remote", "local"), url, "connect-id")
        assert wait_for(lambda: {"/stats/remote/value", "/stats/local/value"} <= _entities(sink), 120.0, period_s=0.5)
    finally:
        _stop(viewer)
    assert set(_recordings(sink)) == {"connect-id"}


def test_serve_hosts_the_recording_and_its_blueprint_for_viewers_that_join(tmp_path):
    with RerunLauncher(RerunSpec("serve"), cameras=("main",), name="test", web_port=free_port()) as launcher:
        assert launcher.child.mode == "connect" and launcher.child.target == launcher.url
        _log_from(("remote", "local"), launcher.url, launcher.spec.recording_id)
        pulled = tmp_path / "pulled.rrd"  # a viewer joining later: it gets what the server buffered
        viewer = _viewer("--save", str(pulled), launcher.url)
        try:
            assert wait_for(
                lambda: (
                    pulled.exists()
                    and {"/stats/remote/value", "/stats/local/value"} <= _entities(pulled)
                    and _blueprints(pulled) >= 1
                ),
                120.0,
                period_s=0.5,
            )
        finally:
            _stop(viewer)
    from rerun.chunk import RrdReader

    reader = RrdReader(str(pulled))
    assert [s.recording_id for s in reader.recordings()] == [launcher.spec.recording_id]
    assert len(reader.blueprints()) == 1


def test_a_missing_viewer_never_takes_a_service_down():
    # Nothing listens there: the SDK keeps trying in the background; logging still returns at once.
    with RerunLog(RerunSpec("connect", f"rerun+http://127.0.0.1:{free_port()}/proxy", "nobody"), process="t") as log:
        t0 = time.monotonic()
        for i in range(200):
            log.scalars("x", {"y": float(i)})
        assert time.monotonic() - t0 < 30.0  # generous: the point is that it returns at all
    assert log.submitted == 200


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
