"""`farside demo --scenario pick-place` end to end over Zenoh: both sites, the overhead
camera, perception, planning, the remote base following the route, the arm picking and
placing, scored against ground truth. Kept short: the easy level, one or two bottles."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.sites import farside


@pytest.mark.parametrize("objects, seed", [(2, 2)])
def test_pick_place_easy_drives_through_the_clutter_and_fills_the_box(tmp_path, objects: int, seed: int) -> None:
    report_path = tmp_path / "pick_place.json"
    out = subprocess.run(
        farside(
            "demo",
            "--scenario",
            "pick-place",
            "--clutter",
            "easy",
            "--objects",
            str(objects),
            "--seed",
            str(seed),
            "--duration",
            "1",
            "--rerun",
            "off",
            "--report",
            str(report_path),
        ),
        capture_output=True,
        text=True,
        timeout=600,
    )
    report = json.loads(report_path.read_text())
    assert out.returncode == 0 and report["success"], (report.get("steps"), out.stderr[-3000:])
    assert report["objects_total"] == objects and report["objects_placed"] == objects
    assert report["collisions"] == 0
    assert report["min_clearance_m"] > 0.0  # the driven footprint never touched an obstacle (truth)
    assert report["path_length_m"] > 1.5  # it really drove to the far side of the clutter
    assert report["task_time_s"] > 0 and report["replans"] >= 0 and report["grasp_retries"] >= 0
    assert report["steps"]["edit_bad_refused"] is True  # a bad route edit was refused with its reason
