"""Registration end to end: both sites and the registration service as real processes.

The test (and only the test) reads sim/truth to score the registered camera pose:
base_from_camera_true = inverse(world_from_base) @ world_from_camera.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time

import numpy as np

from common.messages import RegistrationRequest, RegistrationResult, SimTruth
from common.node import wait_for
from common.transforms import invert, planar_pose, rotation_angle_rad
from local_site.robot_client import RobotClient
from tests.sites import running_sites, stop_process

log = logging.getLogger(__name__)

TRANSLATION_TOLERANCE_MM = 2.0
ROTATION_TOLERANCE_DEG = 0.2
SITE_SERVICE_WAIT_S = 10.0  # the site starts its services together; ours imports Pinocchio


def _true_base_from_camera(truth: SimTruth, camera: str) -> np.ndarray:
    world_from_camera = truth.world_from_cameras[truth.camera_names.index(camera)]
    return invert(planar_pose(*truth.base_pose)) @ world_from_camera


def test_registration_recovers_the_camera_pose_and_returns_the_arm() -> None:
    t_start = time.monotonic()
    with running_sites(test_name="registration_test") as sites:
        service = None
        # deploy/local_site.toml may already run the service; never run two (both would drive the arm).
        if not sites.wait_alive({"local/registration"}, timeout_s=SITE_SERVICE_WAIT_S):
            service = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "local_site.registration.service",
                    "--connect",
                    sites.local_endpoint,
                    "--site",
                    "local",
                    "--name",
                    "registration",
                    "--log-level",
                    "warning",
                ]
            )
        try:
            node, keys = sites.node, sites.node.keys
            robot = RobotClient(node)
            results: list[RegistrationResult] = []
            truths: list[SimTruth] = []
            lock = threading.Lock()

            def on_result(msg: RegistrationResult) -> None:
                with lock:
                    results.append(msg)

            node.subscribe(keys.registration("main"), RegistrationResult, on_result)
            node.subscribe(keys.sim_truth, SimTruth, truths.append)
            assert sites.wait_alive({"local/registration"}, timeout_s=30.0), "registration service did not start"
            start = robot.wait_arm_state(10.0)
            assert start is not None
            # Just after start-up the queryable (declared after the liveliness token) or the
            # service's first arm state may still be missing: ask until it takes the request.
            deadline = time.monotonic() + 20.0
            while True:
                sent_ns = time.time_ns()
                reply = node.request(keys.registration_run, RegistrationRequest(cameras=["main"]), timeout_s=5.0)
                transient = reply.reason.startswith(("no answer", "no arm state"))
                if not transient or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert reply.ok, reply.reason
            busy = node.request(keys.registration_run, RegistrationRequest(), timeout_s=5.0)
            assert not busy.ok and "busy" in busy.reason

            def ours() -> list[RegistrationResult]:
                with lock:
                    return [r for r in results if r.stamp_ns > sent_ns]

            assert wait_for(lambda: bool(ours()), timeout_s=50.0), "no registration result"
            result = ours()[0]
            assert result.reason.startswith(f"run {reply.request_id}:"), result.reason
            assert result.ok, result.reason
            truth = truths[-1]
            true_pose = _true_base_from_camera(truth, "main")
            translation_mm = 1000 * float(np.linalg.norm(result.base_from_camera[:3, 3] - true_pose[:3, 3]))
            rotation_deg = math.degrees(rotation_angle_rad(result.base_from_camera, true_pose))
            print(
                f"\nregistration: translation error {translation_mm:.2f} mm, rotation error {rotation_deg:.3f} deg, "
                f"rms {result.rms_mm:.2f} mm, {int(result.inliers.sum())}/{len(result.inliers)} inliers, "
                f"{time.monotonic() - t_start:.1f} s since start"
            )
            assert len(result.marker_in_base_m) >= 8 and result.inliers.sum() >= 8
            assert translation_mm < TRANSLATION_TOLERANCE_MM
            assert rotation_deg < ROTATION_TOLERANCE_DEG

            # The arm is back where it started, and the last result is republished.
            end = robot.arm_state
            assert np.max(np.abs(end.position_rad - start.position_rad)) < 0.01
            n = len(results)
            assert wait_for(lambda: len(results) > n, timeout_s=3.0), "last result not republished"
            assert results[-1].stamp_ns == result.stamp_ns
        finally:
            if service is not None:
                stop_process(service)
