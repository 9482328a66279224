"""The teaching service over Zenoh with real sites: clicks, edits, bad input, programs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.camera_model import PinholeIntrinsics, project
from common.messages import CameraInfo, PathEdit, RegistrationResult, TaughtPath, TeachCommand
from common.node import wait_for
from common.transforms import invert, transform_points
from local_site.robot_client import RobotClient
from local_site.scenarios.scoring import box_top_corners
from local_site.scenarios.truth import TruthView
from tests.sites import running_sites


class Teacher:
    def __init__(self, sites) -> None:
        self.node, keys = sites.node, sites.node.keys
        self.local_endpoint = sites.local_endpoint
        self.truth = TruthView(self.node)
        self.robot = RobotClient(self.node)
        self.path: TaughtPath | None = None
        self.info: CameraInfo | None = None
        self.node.subscribe(keys.teach_path, TaughtPath, lambda m: setattr(self, "path", m))
        self.node.subscribe(keys.camera_info("main"), CameraInfo, lambda m: setattr(self, "info", m))
        assert sites.wait_alive({"local/teaching"})
        assert wait_for(lambda: self.path is not None and self.info is not None and self.robot.arm_state, 20.0)

    def edit(self, **kw):
        return self.node.request(self.node.keys.teach_edit, PathEdit(**kw), timeout_s=5.0)

    def command(self, command: str, path: str = ""):
        return self.node.request(self.node.keys.teach_command, TeachCommand(command=command, path=path), timeout_s=30.0)

    def register_with_truth(self) -> None:
        """Stand-in for a registration run (tested on its own): the true camera pose."""
        pub = self.node.publisher(self.node.keys.registration("main"), drop=False)
        pose = self.truth.base_from_camera("main")
        pub.put(
            RegistrationResult(
                camera="main",
                ok=True,
                base_from_camera=pose,
                marker_in_base_m=np.zeros((0, 3)),
                marker_in_camera_m=np.zeros((0, 3)),
                residuals_mm=np.zeros(0),
                inliers=np.zeros(0, bool),
                rms_mm=0.0,
                sim_time_s=0.0,
            )
        )

    def workpiece_pixels(self) -> np.ndarray:
        """The workpiece's top corners in the image, moved 4 px towards the face centre."""
        i = self.info
        intr = PinholeIntrinsics(i.width, i.height, i.fx, i.fy, i.cx, i.cy)
        box, half = self.truth.box_in_base("workpiece")
        px = project(intr, transform_points(invert(self.truth.base_from_camera("main")), box_top_corners(box, half)))
        centre = px.mean(axis=0)
        return px + 4.0 * (centre - px) / np.linalg.norm(centre - px, axis=1, keepdims=True)

    def revision(self) -> int:
        return self.path.revision


@pytest.fixture(scope="module")
def files_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("teaching_files")


@pytest.fixture(scope="module")
def teacher(files_dir):
    with running_sites(local_args=("--set", f"teaching.files_dir={files_dir}")) as sites:
        yield Teacher(sites)


def _unchanged_after(teacher: Teacher, reply, why: str) -> None:
    before = teacher.revision()
    assert not reply.ok and why in reply.reason, reply.reason
    assert not wait_for(lambda: teacher.revision() != before, 0.5)


def test_a_click_before_registration_is_refused(teacher):
    _unchanged_after(teacher, teacher.edit(op="add", camera="main", u=320.0, v=240.0), "not registered")


def test_clicks_become_points_and_edits_apply(teacher):
    teacher.register_with_truth()
    px = teacher.workpiece_pixels()
    assert wait_for(lambda: teacher.edit(op="add", camera="main", u=px[0, 0], v=px[0, 1]).ok, 5.0)
    for u, v in px[1:3]:
        reply = teacher.edit(op="add", camera="main", u=float(u), v=float(v))
        assert reply.ok, reply.reason
    assert wait_for(lambda: len(teacher.path.positions_m) == 3, 3.0)
    top_z = teacher.truth.box_in_base("workpiece")[0][2, 3] + teacher.truth.box_in_base("workpiece")[1][2]
    assert np.all(np.abs(teacher.path.positions_m[:, 2] - top_z) < 0.005)
    first = teacher.path.positions_m[0].copy()
    assert teacher.edit(op="reorder", order=[2, 1, 0]).ok
    assert wait_for(lambda: np.allclose(teacher.path.positions_m[2], first), 3.0)
    assert teacher.edit(op="delete", index=1).ok
    assert wait_for(lambda: len(teacher.path.positions_m) == 2, 3.0)
    reply = teacher.edit(op="insert", index=1, camera="main", u=float(px[1, 0]), v=float(px[1, 1]))
    assert reply.ok, reply.reason
    assert wait_for(lambda: len(teacher.path.positions_m) == 3, 3.0)


@pytest.mark.parametrize(
    "edit, why",
    [
        (dict(op="add", camera="main", u=-5.0, v=10.0), "outside"),
        (dict(op="add", camera="main", u=320.0, v=5.0), "depth"),  # the sky: no depth reading
        (dict(op="add", camera="side", u=10.0, v=10.0), "unknown camera"),
        (dict(op="delete", index=99), "out of range"),
        (dict(op="move", index=-1, camera="main", u=1.0, v=1.0), "out of range"),
        (dict(op="reorder", order=[0, 0, 1]), "permutation"),
    ],
)
def test_bad_edits_are_refused_and_change_nothing(teacher, edit, why):
    teacher.register_with_truth()
    _unchanged_after(teacher, teacher.edit(**edit), why)


def test_a_point_out_of_reach_is_refused(teacher):
    teacher.register_with_truth()
    info = teacher.info
    # The floor far behind the table, low in the image... search a pixel with a far floor point.
    reply = teacher.edit(op="add", camera="main", u=30.0, v=info.height - 30.0)
    _unchanged_after(teacher, reply, "reach")


def test_simulate_then_execute_runs_the_program(teacher):
    if len(teacher.path.positions_m) < 2:
        pytest.skip("needs the points of test_clicks_become_points_and_edits_apply")
    reply = teacher.command("simulate")
    assert reply.ok, reply.reason
    reply = teacher.command("execute")
    assert reply.ok, reply.reason
    status = teacher.robot.wait_program(reply.request_id, 120.0)
    assert status is not None and status.state == "done"
    # A retry of that request (same program id) is answered again but never run twice.
    held = teacher.robot.arm_state.position_rad.copy()
    _, again = teacher.robot.run_program(np.array([1.0]), np.zeros((1, 5)), program_id=reply.request_id)
    assert again.ok and again.request_id == reply.request_id
    assert not wait_for(lambda: np.max(np.abs(teacher.robot.arm_state.position_rad - held)) > 0.01, 1.5)


def test_save_load_and_bad_files(teacher, files_dir):
    if len(teacher.path.positions_m) == 0:
        pytest.skip("needs taught points")
    saved = teacher.path.positions_m.copy()
    assert teacher.command("save", "path.json").ok
    assert json.loads((files_dir / "path.json").read_text())
    (files_dir / "bad.json").write_text('{"points": [[NaN, 0, 0]]}')
    _unchanged_after(teacher, teacher.command("load", "bad.json"), "")
    assert teacher.command("export_xml", str(files_dir / "path.xml")).ok  # absolute, but inside: fine
    assert teacher.command("import_xml", "path.xml").ok
    assert wait_for(lambda: np.allclose(teacher.path.positions_m, saved, atol=1e-6), 3.0)


@pytest.mark.parametrize("path", ["../escaped.json", "/tmp/farside_escaped.json", "sub/../../escaped.json"])
def test_files_outside_the_teaching_directory_are_refused(teacher, files_dir, path):
    reply = teacher.command("save", path)
    assert not reply.ok and "outside the teaching files directory" in reply.reason, reply.reason
    assert not (files_dir.parent / "escaped.json").exists() and not Path("/tmp/farside_escaped.json").exists()


def test_the_teach_cli_shows_the_path_and_reports_refusals(teacher, tmp_path):
    import subprocess

    from rerun.chunk import RrdReader

    from common.rerun.entities import TAUGHT
    from tests.sites import farside

    connect, recording = teacher.local_endpoint, tmp_path / "cli.rrd"
    shown = subprocess.run(
        farside("teach", "show", "--connect", connect, "--rerun", "save", str(recording)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert shown.returncode == 0 and "revision" in shown.stdout, shown.stderr
    logged = {chunk.entity_path for chunk in RrdReader(str(recording)).store().stream()}
    assert "/" + TAUGHT.lstrip("/") in logged, logged  # what it showed is in the recording too
    refused = subprocess.run(
        farside("teach", "delete", "--index", "999", "--connect", connect), capture_output=True, text=True, timeout=60
    )
    assert refused.returncode == 1 and "refused" in refused.stdout


def test_a_path_file_through_the_table_is_refused_at_load_and_nothing_moves(teacher, files_dir):
    """A file gets the checks a click gets: the point under the table top is named, the path stays."""
    file = files_dir / "through_table.json"
    file.write_text(
        json.dumps(
            {
                "schema": "farside.taught_path",
                "version": 1,
                "speed_scale": 1.0,
                "metadata": {},
                "points": [
                    {"position_m": [0.45, -0.05, 0.15], "quat_wxyz": [0.0, 0.70710678, 0.70710678, 0.0]},
                    {"position_m": [0.45, 0.05, 0.05], "quat_wxyz": [0.0, 0.70710678, 0.70710678, 0.0]},
                ],
            }
        )
    )
    held = teacher.robot.arm_state.position_rad.copy()
    _unchanged_after(teacher, teacher.command("load", str(file)), "point 1 at (450, 50, 50) mm is out of reach")
    assert not wait_for(lambda: np.max(np.abs(teacher.robot.arm_state.position_rad - held)) > 0.01, 1.0)
