"""Handheld IMU live mode: while the device's clutch button is held, the tool follows the
device's attitude live; letting go holds where it got to (issue 13, the AR paper's §3.3 device).

Listens:   imu/attitude (ImuAttitude) and imu/buttons (ImuButtons, the ``clutch`` button),
           from the MAVLink bridge (local_site/imu_bridge.py).
Does:      on each clutch press, for the page holding control (the console's lease and the
           robot's), maps the device's attitude into the base frame as the paper's eq. 8,
           ``q_w = Q * q_g`` (local_site/teaching/attitude.py), and holds the tool as if it
           were fixed in the hand from the press on: ``Q`` is the yaw offset that points the
           device where the tool points then (a clutch re-indexes, as a mouse lifted and set
           down), and the tool's attitude in the device is taken then, so the tool does not
           move at the press and turns as the device turns after it. Each attitude becomes
           the nearest attitude the 5-DOF arm can hold at the tool point where it stood (the
           shared IK), reached at most at the jog's joint speed, and streams as the jog's
           targets do. A stale or silent device, STOP, or control passing away ends it; the
           driver's deadman then holds where it got to.
Publishes: arm/target, through Teleop (the lease, the rate limit and the halt apply).
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

import numpy as np

from common.messages import ImuAttitude, ImuButtons
from common.node import Node
from common.robot_model import ARM_VELOCITY_LIMIT_RAD_S
from common.transforms import matrix_from_quat, quat_from_matrix
from local_site.console.jog import LOWER_RAD, UPPER_RAD
from local_site.console.teleop import Teleop
from local_site.teaching.attitude import calibrate_yaw_offset, device_to_base, tool_from_device_reading
from local_site.teaching.ik import IK_FRAME

CLUTCH = "clutch"
REJECTED = "console/imu"  # refusals counted in the console's health under this key
STALE_S = 0.5  # no attitude for this long ends following (the bridge's own stale_ms)


@dataclass
class Following:
    yaw_offset_wxyz: np.ndarray  # Q of eq. 8, taken at the press
    device_from_tool_wxyz: np.ndarray  # the tool in the hand, as it was at the press
    position_m: np.ndarray  # the tool point held while the attitude follows
    q_rad: np.ndarray  # the newest target
    at_s: float  # when it was last stepped (monotonic)


class ImuLive:
    def __init__(self, node: Node, teleop: Teleop, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.teleop, self.loop = node, teleop, loop
        self.attitude: ImuAttitude | None = None
        self._attitude_at_s = -math.inf
        self.following: Following | None = None
        self.status = "handheld device: clutch not held"
        node.subscribe(node.keys.imu_attitude, ImuAttitude, self._from_zenoh(self.on_attitude))
        node.subscribe(node.keys.imu_buttons, ImuButtons, self._from_zenoh(self.on_buttons))

    def _from_zenoh(self, handler):  # the teleop state lives on the event loop: hand the message over
        return lambda msg: self.loop.call_soon_threadsafe(handler, msg, time.monotonic())

    # --- the device (event loop) ------------------------------------------------------

    def on_buttons(self, msg: ImuButtons, now_s: float) -> None:
        held = CLUTCH in msg.held
        if held and self.following is None and CLUTCH in msg.pressed:
            self._engage(now_s)
        elif not held and self.following is not None:
            self.end("clutch released: holding")

    def on_attitude(self, msg: ImuAttitude, now_s: float) -> None:
        self.attitude, self._attitude_at_s = msg, now_s
        if self.following is not None:
            self._follow(now_s)

    def _engage(self, now_s: float) -> None:
        teleop = self.teleop
        holder = teleop.lease.current()
        device = self._fresh(now_s)
        state = teleop.robot.arm_state
        why = (
            "no page holds control: take control on the page, then press the clutch"
            if holder is None
            else teleop.claim(holder)
            or (HALTED_WHY if teleop.halted else None)
            or ("no fresh attitude from the handheld device" if device is None else None)
            or ("no arm state from the driver yet" if state is None else None)
            or (
                f"program {state.program_id} is running: press STOP before following the device"
                if state.mode in ("program", "paused")
                else None
            )
        )
        if why:
            self.node.rejections.add(REJECTED, f"clutch refused: {why}", cause="clutch")
            self.status = f"handheld device: clutch refused: {why}"
            return
        q = np.clip(state.position_rad, LOWER_RAD, UPPER_RAD)
        base_from_tool = teleop.jogger.ik.kinematics.frame_in_base(q, IK_FRAME)
        tool = base_from_tool[:3, :3]
        offset = calibrate_yaw_offset(device.quat_wxyz, quat_from_matrix(tool))
        in_hand = quat_from_matrix(matrix_from_quat(device_to_base(offset, device.quat_wxyz)).T @ tool)
        self.following = Following(offset, in_hand, base_from_tool[:3, 3].copy(), q, now_s)
        self.status = f"handheld device: the tool follows it ({holder.label} in control)"
        self.node.log.info("imu live: clutch pressed, the tool follows the device for %s", holder.label)

    def _follow(self, now_s: float) -> None:
        f, teleop = self.following, self.teleop
        holder = teleop.lease.current()
        if teleop.halted:
            self.end("STOP pressed: the arm holds", send=False)
            return
        if holder is None or teleop.claim(holder):
            self.end("control passed or lapsed: the arm holds", send=False)
            return
        wanted = tool_from_device_reading(
            f.yaw_offset_wxyz, self.attitude.quat_wxyz, device_from_tool_wxyz=f.device_from_tool_wxyz
        )
        result = teleop.jogger.ik.solve(f.position_m, wanted, q_seed_rad=f.q_rad, restarts=False)
        if not result.converged:
            self.status = f"handheld device: holding, the arm cannot follow: {result.reason}"
            return
        # Reached at most at the jog's joint speed (below every joint's limit): a turn of the
        # device faster than that is followed as fast as the arm may go.
        dt_s = min(now_s - f.at_s, STALE_S)
        speed = np.minimum(teleop.config.jog_joint_rad_s, ARM_VELOCITY_LIMIT_RAD_S)
        step = np.clip(result.q_rad - f.q_rad, -speed * dt_s, speed * dt_s)
        f.q_rad, f.at_s = np.clip(f.q_rad + step, LOWER_RAD, UPPER_RAD), now_s
        teleop.stream_target(f.q_rad)
        residual = math.degrees(result.attitude_residual_rad)
        self.status = (
            f"handheld device: the tool follows it ({holder.label}); nearest attitude the arm holds "
            f"{residual:.0f}° from the device's"
        )

    def tick(self, now_s: float) -> None:
        """Called a few times a second: a silent or stale device ends following."""
        if self.following is not None and self._fresh(now_s) is None:
            self.end("the handheld device went silent or stale: holding")

    def end(self, why: str, *, send: bool = True) -> None:
        """Following ends: the newest target goes out once (the driver's deadman then holds
        there), unless ``send`` is False (after a STOP nothing more may move the arm)."""
        if self.following is None:
            return
        f, self.following = self.following, None
        if send:
            self.teleop.stream_target(f.q_rad, final=True)
        self.status = f"handheld device: {why}"
        self.node.log.info("imu live: %s", why)

    def _fresh(self, now_s: float) -> ImuAttitude | None:
        a = self.attitude
        return a if a is not None and not a.stale and now_s - self._attitude_at_s <= STALE_S else None


HALTED_WHY = "STOP was pressed: release the page's keys and buttons, then press the clutch again"
