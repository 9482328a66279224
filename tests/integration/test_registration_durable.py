"""A registration survives its service's SIGKILL (issue 17): the restarted service restores
the journaled result, marks it with its age and does not let it be used until it has
re-checked it against the arm (the marker where the restored pose and forward kinematics
both put it, the arm not moved by the service)."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np

from common.messages import RegistrationRequest, RegistrationResult
from common.node import wait_for
from local_site.registration.service import RegistrationConfig
from local_site.registration.stops import plan_stops, square_corners
from common.robot_model import ArmKinematics
from local_site.robot_client import RobotClient
from tests.sites import running_sites
from tests.integration.test_supervisor import _service_pid


def _first_stop() -> np.ndarray:
    cfg = RegistrationConfig()
    targets = square_corners(centre_xy_m=cfg.square_centre_m, side_m=cfg.square_side_m, heights_m=cfg.heights_m)
    return plan_stops(ArmKinematics(), targets, wrist_pitch_rad=cfg.wrist_pitch_rad, clearance=cfg.clearance)[0]


def _register(node, since) -> RegistrationResult:
    deadline = time.monotonic() + 20.0
    while True:  # the queryable or the first arm state may lag the liveliness token
        sent_ns = time.time_ns()
        reply = node.request(node.keys.registration_run, RegistrationRequest(cameras=["main"]), timeout_s=5.0)
        if (
            reply.ok
            or not reply.reason.startswith(("no answer", "no arm state", "busy"))
            or time.monotonic() > deadline
        ):
            break
        time.sleep(0.5)
    assert reply.ok, reply.reason
    assert wait_for(lambda: since(sent_ns), 90.0), "no registration result"
    return since(sent_ns)[0]


def test_a_killed_registration_comes_back_marked_and_is_trusted_only_after_its_recheck() -> None:
    with running_sites(test_name="registration_durable") as sites:
        node, keys = sites.node, sites.node.keys
        robot = RobotClient(node)
        results: list[RegistrationResult] = []
        lock = threading.Lock()

        def on_result(msg: RegistrationResult) -> None:
            with lock:
                results.append(msg)

        def since(t_ns: int) -> list[RegistrationResult]:
            with lock:
                return [r for r in results if r.stamp_ns > t_ns]

        node.subscribe(keys.registration("main"), RegistrationResult, on_result)
        assert sites.wait_alive({"local/registration"}, timeout_s=60.0)
        assert robot.wait_arm_state(20.0) is not None
        for _ in range(3):  # on a loaded host a run may be paused (operator heartbeat late) or starved: again
            registered = _register(node, since)
            if registered.ok or not any(w in registered.reason for w in ("paused", "no frame after the arm settled")):
                break
        assert registered.ok, registered.reason

        # Killed at once after its result was published: the result was journaled before it.
        victim = _service_pid(sites.processes["local"].pid, "local_site.registration.service")
        os.kill(victim, signal.SIGKILL)
        killed_ns = time.time_ns()
        assert wait_for(lambda: any(r.reason.startswith("restored") for r in since(killed_ns)), 60.0), (
            "the restarted service did not restore the registration"
        )
        restored = next(r for r in since(killed_ns) if r.reason.startswith("restored"))
        assert not restored.ok and "not yet re-checked" in restored.reason and "journaled" in restored.reason
        assert f"restored {registered.reason}" in restored.reason
        assert _service_pid(sites.processes["local"].pid, "local_site.registration.service") != victim

        # The service never moves the arm to check; the operator (here the test) puts the
        # marker in view, and the still arm is enough.
        pid, moved = robot.run_program(np.array([3.0]), _first_stop()[None, :])
        assert moved.ok, moved.reason
        status = robot.wait_program(pid, 20.0)
        assert status is not None and status.state == "done", status
        assert wait_for(lambda: any(r.ok for r in since(killed_ns)), 30.0), [r.reason for r in since(killed_ns)][-2:]
        trusted = next(r for r in since(killed_ns) if r.ok)
        print(f"\nrestored: {restored.reason}\ntrusted: {trusted.reason}")
        assert "re-checked against the arm" in trusted.reason and "journaled" in trusted.reason
        assert np.allclose(trusted.base_from_camera, registered.base_from_camera)
        assert trusted.rms_mm == registered.rms_mm
        health = sites.health.get("local/registration")
        assert health is not None and health.notes.get("journal") == "ok", health
