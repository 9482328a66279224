"""Teaching with the handheld device, for the teaching service: its buttons (speed, pause,
and stop, which stops a program of ours running on the arm), its calibration (the yaw
offset Q of the AR paper's eq. 8), and attitude teaching: the virtual robot runs along the
taught path at the buttons' speed and each point takes the device's attitude, projected
onto what the 5-DOF arm can reach there.

A part of ``TeachingService`` kept in a file of its own: it works on the service's path,
lock, journal and preview, which the service sets up.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from common.messages import ImuAttitude, ImuButtons, Reply, TeachCommand
from common.node import wait_for
from local_site.teaching import durable
from local_site.teaching.attitude import calibrate_yaw_offset, tool_from_device_reading
from local_site.teaching.ik import project_attitude
from local_site.teaching.reach import nearest_reachable
from local_site.teaching.taught_path import PathEditError
from local_site.teaching.tool import WELD_REFERENCE_WXYZ, ee_pose_for_tip


class HandheldTeaching:
    """The device's inputs and attitude teaching (mixed into TeachingService)."""

    # --- the device's inputs ---------------------------------------------------------------

    def on_imu(self, msg: ImuAttitude) -> None:
        self.imu = msg

    def on_buttons(self, msg: ImuButtons) -> None:
        for button in msg.pressed:
            with self._lock:
                if button == "faster":
                    self.speed_scale = min(self.speed_scale * self.config.speed_step, 4.0)
                elif button == "slower":
                    self.speed_scale = max(self.speed_scale / self.config.speed_step, 0.25)
                elif button == "stop":
                    self._paused.set()
                    if self.executing:  # a program of ours is running on the real arm: stop it too
                        threading.Thread(target=self._stop_robot, name="device-stop", daemon=True).start()
                elif button == "start":
                    self._paused.clear()
                if button in ("faster", "slower"):
                    self._keep_path()  # the speed is part of the path as saved
            self.node.log.info(
                "button %s: speed x%.2f%s", button, self.speed_scale, " (paused)" if self._paused.is_set() else ""
            )
        self.publish_path()

    def _stop_robot(self) -> None:
        """The device's stop button during execution: the robot's own STOP (highest priority),
        on a thread of its own, never behind a plan or Zenoh's receive thread."""
        replies = self.robot.stop(reason="stop button on the handheld device")
        self.node.log.info("device stop: %s", "; ".join(r.reason for r in replies) or "no service answered")

    # --- calibration and attitude teaching --------------------------------------------

    def cmd_calibrate_imu(self, _msg: TeachCommand) -> Reply:
        # A device that was just switched on may need a moment: wait briefly for it.
        wait_for(lambda: self.imu is not None and not self.imu.stale, 2.0)
        imu = self.imu
        if imu is None or imu.stale:
            return Reply(ok=False, reason="no fresh attitude from the handheld device")
        offset = calibrate_yaw_offset(imu.quat_wxyz, WELD_REFERENCE_WXYZ)
        with self._lock:
            self.yaw_offset = offset
            kept = self.journal.write(durable.IMU_RECORD, durable.imu_record(offset), version=durable.IMU_VERSION)
        unkept = (
            ""
            if kept or not self.journal.enabled
            else f"; NOT kept on disk, a restart would lose it: {self.journal.fault(durable.IMU_RECORD)}"
        )
        return Reply(ok=True, reason=f"device calibrated: yaw offset {self._yaw_deg():.1f} deg{unkept}")

    def _yaw_deg(self) -> float:
        return float(np.degrees(2 * np.arctan2(self.yaw_offset[3], self.yaw_offset[0])))

    def cmd_teach_attitude(self, _msg: TeachCommand) -> Reply:
        with self._lock:
            if len(self.path) < 2:
                raise PathEditError("teach at least two points before teaching attitudes")
            if self.yaw_offset is None:
                raise PathEditError("calibrate the handheld device first (calibrate_imu)")
            if self._teaching.is_set():
                raise PathEditError("attitude teaching is already running")
            self._teaching.set()
            self._paused.clear()
        threading.Thread(target=self._run_attitude_teaching, name="attitude-teaching", daemon=True).start()
        return Reply(ok=True, reason="attitude teaching started: the virtual robot follows the path")

    def _run_attitude_teaching(self) -> None:
        """The virtual tip moves along the taught polyline; each point takes the device's
        attitude (mapped, then projected to what the arm reaches) as the tip passes it."""
        try:
            positions = self.path.positions_m
            quats, residuals = [], []
            q_seed = self._current_q()
            s_m, next_point = 0.0, 0
            lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
            last = time.monotonic()
            while next_point < len(positions):
                time.sleep(1 / 30)
                now, dt = time.monotonic(), time.monotonic() - last
                last = now
                imu = self.imu
                if imu is None or imu.stale:
                    self.status = "attitude teaching waiting: the handheld device is silent"
                    continue
                wanted = tool_from_device_reading(self.yaw_offset, imu.quat_wxyz)
                if not self._paused.is_set():
                    s_m = min(s_m + self.config.teach_speed_m_s * self.speed_scale * dt, lengths[-1])
                tip = np.array([np.interp(s_m, lengths, positions[:, k]) for k in range(3)])
                reachable, _ = project_attitude(tip, wanted)
                result = self.ik.solve(*ee_pose_for_tip(tip, reachable), q_seed_rad=q_seed, restarts=False)
                q_seed = result.q_rad
                self._virtual_q = result.q_rad
                while next_point < len(positions) and s_m >= lengths[next_point] - 1e-9:
                    # At a taught point: the nearest attitude the arm can really hold there.
                    found = nearest_reachable(self.ik, positions[next_point], wanted, q_seed_rad=q_seed)
                    if found is None:
                        raise PathEditError(f"no reachable attitude at point {next_point}")
                    quats.append(found.quat_wxyz)
                    residuals.append(found.residual_deg)
                    next_point += 1
                self.status = f"attitude teaching: {next_point}/{len(positions)} points, speed x{self.speed_scale:.2f}"
            with self._lock:
                self.path, self.planned = self.path.with_attitudes(np.array(quats), np.array(residuals)), None
                self._keep_path()  # a fault is in the health; no one waits on a reply here
            self.status = f"attitude taught for {len(quats)} points; max residual {max(residuals):.1f} deg"
        except Exception:  # the thread must end cleanly, and say why
            self.node.log.exception("attitude teaching failed")
            self.status = "attitude teaching failed; see the teaching service log"
        finally:
            self._virtual_q = None
            self._teaching.clear()
            self.publish_path()
