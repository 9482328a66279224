"""The registration service's durable state, unit by unit (issue 17): an ok result is
journaled and comes back unused and marked with its age; the re-check at the arm's pose
trusts it when the marker is where it says, refuses it when the camera has moved, and does
not look while the arm moves. The marker measurement is scripted here (the real one is in
test_registration_durable, over both sites)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.keys import Keys
from common.messages import RegistrationResult
from common.node import Node
from common.zenoh_session import ZenohConfig, open_session
from local_site.registration import service as registration
from local_site.registration.capture import StopCapture
from local_site.registration.service import RegistrationConfig, RegistrationService
from tests.integration.test_fuzz_local_handlers import Q0, arm_state, camera_above_table

MARKER_IN_CAMERA_M = np.array([0.02, -0.01, 0.5])


@pytest.fixture
def node() -> Iterator[Node]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(f"regjournal{time.time_ns() % 10**9}"), site="local", name="registration") as n,
    ):
        yield n


def _ok_result(pose: np.ndarray) -> RegistrationResult:
    return RegistrationResult(
        camera="main",
        ok=True,
        reason="run r1: marker seen at 8 of 8 stops, rms 0.80 mm",
        base_from_camera=pose,
        marker_in_base_m=np.zeros((8, 3)),
        marker_in_camera_m=np.zeros((8, 3)),
        residuals_mm=np.full(8, 0.8),
        inliers=np.ones(8, bool),
        rms_mm=0.8,
        sim_time_s=3.0,
    )


def _service(node: Node, state: Path) -> RegistrationService:
    svc = RegistrationService(node, RegistrationConfig(state_dir=str(state)))
    svc.arm_history.append(arm_state(Q0))
    return svc


def _seen_at(monkeypatch: pytest.MonkeyPatch, marker_in_base_m: np.ndarray) -> None:
    def capture(index, q_rad, **_kw) -> StopCapture:
        return StopCapture(index, q_rad, in_base_m={"main": marker_in_base_m}, in_camera_m={"main": MARKER_IN_CAMERA_M})

    monkeypatch.setattr(registration, "capture_stop", capture)


def _where(pose: np.ndarray) -> np.ndarray:
    return pose[:3, :3] @ MARKER_IN_CAMERA_M + pose[:3, 3]


def test_an_ok_result_comes_back_unused_marked_then_trusted_after_its_recheck(
    node: Node, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pose = camera_above_table()
    first = _service(node, tmp_path)
    first._publish("main", _ok_result(pose), keep=True)
    assert first.journal.status() == "ok" and first.last_results["main"].ok

    again = _service(node, tmp_path)  # the restart
    shown = again.last_results["main"]
    assert not shown.ok and "not yet re-checked" in shown.reason and "journaled" in shown.reason
    assert np.array_equal(shown.base_from_camera, np.eye(4))  # nothing to use yet
    _seen_at(monkeypatch, _where(pose) + np.array([0.002, 0.0, 0.0]))  # 2 mm off: within the inlier threshold
    again.recheck(threading.Event())
    trusted = again.last_results["main"]
    assert trusted.ok and "re-checked against the arm" in trusted.reason and "2.0 mm" in trusted.reason
    assert trusted.reason.startswith("restored run r1:") and "journaled" in trusted.reason
    assert np.allclose(trusted.base_from_camera, pose) and not again.unchecked


def test_a_camera_that_moved_fails_its_recheck(node: Node, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pose = camera_above_table()
    _service(node, tmp_path)._publish("main", _ok_result(pose), keep=True)
    again = _service(node, tmp_path)
    _seen_at(monkeypatch, _where(pose) + np.array([0.0, 0.03, 0.0]))  # 30 mm: the camera was knocked
    again.recheck(threading.Event())
    result = again.last_results["main"]
    assert not result.ok and "failed its re-check" in result.reason and "30.0 mm" in result.reason


def test_no_recheck_while_the_arm_moves_or_the_marker_is_out_of_view(
    node: Node, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pose = camera_above_table()
    _service(node, tmp_path)._publish("main", _ok_result(pose), keep=True)
    again = _service(node, tmp_path)
    looked: list[int] = []
    monkeypatch.setattr(
        registration,
        "capture_stop",
        lambda index, q_rad, **_kw: looked.append(index) or StopCapture(index, q_rad, failures={"main": "not seen"}),
    )
    moving = arm_state(Q0)
    moving.velocity_rad_s = np.full(5, 0.1)
    again.arm_history.append(moving)
    again.recheck(threading.Event())
    assert not looked  # moving: not even a look
    again.arm_history.append(arm_state(Q0))
    again.recheck(threading.Event())
    assert looked and "main" in again.unchecked and not again.last_results["main"].ok


def test_a_damaged_registration_record_is_kept_aside(node: Node, tmp_path: Path) -> None:
    folder = tmp_path / node.name
    folder.mkdir()
    (folder / "camera_main.journal").write_bytes(b"\x00" * 40)
    svc = _service(node, tmp_path)
    assert "main" not in svc.last_results and any(".corrupt-" in p.name for p in folder.iterdir())
    assert node.notes["journal"].count("unreadable") == 1
