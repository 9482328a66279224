"""`farside demo --rerun save`: every service of both sites in one saved recording."""

from __future__ import annotations

import json
import subprocess


from tests.sites import farside


# What each site must have logged (entity path -> a component it carries).
REMOTE = {
    "/world/camera/main/color": "VideoStream:sample",  # camera: the H.264 samples as sent (main is h264)
    "/world/camera/main/depth": "DepthImage:buffer",
    "/stats/arm/position_rad": "Scalars:scalars",  # driver: arm state
    "/world/base/robot/arm/capsule": "Capsules3D:translations",  # driver: the links posed from the joints
    "/world/base": "Transform3D:translation",  # base: odometry
}
LOCAL = {
    "/stats/camera/main/latency_ms": "Scalars:scalars",  # monitor: per frame
    "/stats/camera/main/fps": "Scalars:scalars",
    "/stats/camera/main/frames_skipped": "Scalars:scalars",
    "/stats/link/alive_services": "Scalars:scalars",
}


def test_demo_saves_one_recording_with_both_sites_data_and_the_blueprint(tmp_path):
    from rerun.chunk import RrdReader

    recording, report_path = tmp_path / "demo.rrd", tmp_path / "report.json"
    out = subprocess.run(
        farside("demo", "--duration", "20", "--rerun", "save", str(recording), "--report", str(report_path)),
        capture_output=True,
        text=True,
        timeout=600,
    )
    report = json.loads(report_path.read_text())
    # The check itself may miss a tracking bound on a loaded machine (test_demo judges it); here: the recording.
    assert out.returncode in (0, 1) and "rerun" in report, out.stderr[-3000:]
    assert report["rerun"]["mode"] == "save" and report["rerun"]["target"] == str(recording)
    assert recording.exists() and not (tmp_path / "demo.rrd.parts").exists()  # parts merged, then removed

    reader = RrdReader(str(recording))
    [store] = reader.recordings()  # one recording, on the id the demo handed out
    assert store.recording_id == report["rerun"]["recording_id"]
    assert len(reader.blueprints()) == 1  # sent once, by the demo
    rows: dict[str, int] = {}
    columns: dict[str, set[str]] = {}
    timelines: dict[str, set[str]] = {}
    for chunk in reader.store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    for site, expected in (("remote", REMOTE), ("local", LOCAL)):
        for path, component in expected.items():
            assert rows.get(path, 0) > 1, f"{site}: nothing logged on {path}"
            assert any(component in c for c in columns[path]), f"{site}: {path} has no {component}: {columns[path]}"
    for path in ("/world/camera/main/color", "/stats/arm/position_rad", "/stats/camera/main/latency_ms"):
        assert "sim_time" in timelines[path] and "log_time" not in timelines[path]  # stamped by the data's own time
