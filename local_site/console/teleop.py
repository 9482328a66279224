"""Direct teleoperation from the console: the held drive keys and jog buttons of the page
that holds control become cmd_vel and streamed arm targets (RobotClient, the one way to
move the robot).

Runs on the console's event loop, inline: cmd_vel and arm/target are non-blocking puts,
so a stream needs no worker thread. Newest wins: puts go out at most ``teleop_max_hz``;
a drive input arriving sooner waits in one slot for the next slot time, a newer one
replaces it. A release (all zero) goes out at once. The remote side stays the last line:
the base stops a cmd_vel older than 250 ms, the driver holds when targets stop for 200 ms.

Who may move: the control lease (lease.py), and the robot's own: the console claims the
robot's lease on behalf of the page holding its own (``Holder.robot_holder``, renewed by
RobotClient.control until the page releases, closes or goes silent), and sends nothing
until the robot granted it; the robot refuses anyone else's motion. STOP, from any page,
halts the stream until the holder releases its keys (a held key must not drive again right
behind a STOP).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from common.messages import ArmState, Odometry
from common.node import Node
from common.stats import Window
from local_site.console.config import ConsoleConfig
from local_site.console.inbound import Control, Drive, Jog, TeleopInput
from local_site.console.jog import LOWER_RAD, UPPER_RAD, ArmJog
from local_site.console.lease import ControlLease, Holder
from local_site.console.predict import BasePredictor
from local_site.robot_client import RobotClient

HALTED = "STOP was pressed: release the keys and buttons, then press again to move"


@dataclass(frozen=True)
class Outcome:
    ok: bool
    reason: str = ""
    cause: str = ""  # counted under console/ws when not ok
    extra: dict = field(default_factory=dict)


class Teleop:
    def __init__(self, node: Node, robot: RobotClient, config: ConsoleConfig, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.robot, self.config, self.loop = node, robot, config, loop
        self.lease = ControlLease(timeout_s=config.control_timeout_s)
        self.jogger = ArmJog()
        self._min_interval_s = 1.0 / config.teleop_max_hz
        self._drive_sent_s = self._target_sent_s = -math.inf
        self._moving = False  # the last cmd_vel sent was not zero
        self._pending: Drive | None = None  # newest drive input waiting for its slot
        self._flush: asyncio.TimerHandle | None = None
        self._jog_ref: np.ndarray | None = None  # the jog's joint target, integrated from the held buttons
        self._jog_frame, self._jog_at_s = "", -math.inf
        self._target: tuple[np.ndarray, float] | None = None  # the newest arm target sent, when
        self.halted = False
        self.base_predictor = BasePredictor()  # the cmd_vels sent and the odometry back: the predictive display
        # Command round trip: a start from rest sent here until the remote reports it applied
        # (odometry's commanded twist, or the arm state's mode), measured on this clock.
        self.command_rtt_ms = Window(200)
        self._rtt_lock = threading.Lock()
        self._base_start_s: float | None = None
        self._arm_start_s: float | None = None
        self._base_applied = False
        self._arm_streaming = False
        node.subscribe(node.keys.base_odom, Odometry, self._on_odom)
        node.subscribe(node.keys.arm_state, ArmState, self._on_arm_state)

    # --- the page's input ----------------------------------------------------------------

    def handle(self, who: Holder, request: TeleopInput) -> Outcome:
        if isinstance(request, Control):
            return self._control(who, request)
        if not request.moving:  # a release: the holder's clears a STOP's halt; another page's moves nothing
            if self.lease.holder == who:
                self.lease.touch(who)
                self.halted = False
                if isinstance(request, Drive):
                    self._send_drive(0.0, 0.0, 0.0)
                else:
                    self._end_jog()
            return Outcome(True, "released")
        reason = self.claim(who)
        if reason:
            return Outcome(False, reason, "control")
        if self.halted:
            return Outcome(False, HALTED, "halted")
        return self._drive(request) if isinstance(request, Drive) else self._jog(request)

    def claim(self, who: Holder) -> str | None:
        """The page ``who`` takes or keeps control, here and at the robot; why it may not move yet, or None."""
        reason = self.lease.claim(who)
        if reason:
            return reason
        control = self.robot.control
        control.want(who.robot_holder)  # at once: nothing is sent until the thread's claim is answered
        if not control.granted:
            holder = control.robot_holder
            return (
                f"the robot has not granted control yet: {control.why_not()}"
                if not holder or holder == who.robot_holder
                else f"the robot is controlled by {holder!r}: {control.why_not()}"
            )
        return None

    def _control(self, who: Holder, request: Control) -> Outcome:
        if request.op == "heartbeat":
            return Outcome(True, extra={"held": self.lease.touch(who), "sent_ms": request.sent_ms})
        if request.op == "release":
            if not self.lease.release(who):
                return Outcome(False, "this page does not hold control", "control")
            self.let_go(f"{who.label} released control")
            return Outcome(True, "control released")
        reason = self.lease.claim(who)
        if reason:
            return Outcome(False, reason, "control")
        self.robot.control.want(who.robot_holder)
        return Outcome(True, f"{who.label} has control")

    def let_go(self, why: str) -> None:
        """No page holds control any more: the motion stops, then the robot's lease is released."""
        self.stop_motion(why)
        self.robot.control.drop()

    def _drive(self, d: Drive) -> Outcome:
        c = self.config
        linear = math.hypot(d.vx_m_s, d.vy_m_s)
        if linear > c.drive_max_linear_m_s * 1.001 or abs(d.wz_rad_s) > c.drive_max_angular_rad_s * 1.001:
            return Outcome(
                False,
                f"drive ({linear:.3f} m/s, {abs(d.wz_rad_s):.3f} rad/s) exceeds the limits "
                f"({c.drive_max_linear_m_s} m/s, {c.drive_max_angular_rad_s} rad/s)",
                "range",
            )
        wait_s = self._drive_sent_s + self._min_interval_s - time.monotonic()
        if wait_s <= 0:
            self._send_drive(d.vx_m_s, d.vy_m_s, d.wz_rad_s)
        else:
            self._pending = d
            if self._flush is None:
                self._flush = self.loop.call_later(wait_s, self._send_pending)
        return Outcome(True, "driving")

    def _send_pending(self) -> None:
        self._flush, pending, self._pending = None, self._pending, None
        if pending is not None:
            self._send_drive(pending.vx_m_s, pending.vy_m_s, pending.wz_rad_s)

    def _send_drive(self, vx_m_s: float, vy_m_s: float, wz_rad_s: float) -> None:
        moving = bool(vx_m_s or vy_m_s or wz_rad_s)
        if not moving:  # a stop overtakes whatever waits
            self._pending = None
            if self._flush is not None:
                self._flush.cancel()
                self._flush = None
        now = time.monotonic()
        with self._rtt_lock:
            if moving and not self._base_applied and self._base_start_s is None:
                self._base_start_s = now
            elif not moving:
                self._base_start_s = None  # stopped before the base applied it: no round trip to measure
        self.base_predictor.sent(time.time(), (vx_m_s, vy_m_s, wz_rad_s))  # before its stamp: in force once applied
        self.robot.cmd_vel(vx_m_s, vy_m_s, wz_rad_s)
        self._drive_sent_s, self._moving = now, moving

    def _jog(self, j: Jog) -> Outcome:
        c, state = self.config, self.robot.arm_state
        if state is None:
            return Outcome(False, "no arm state from the driver yet: cannot jog", "arm")
        if state.mode in ("program", "paused"):
            return Outcome(False, f"program {state.program_id} is running: press STOP before jogging", "arm")
        now = time.monotonic()
        if self._jog_ref is None or j.frame != self._jog_frame or now - self._jog_at_s > c.jog_restart_s:
            self._jog_ref, dt_s = np.clip(state.position_rad, LOWER_RAD, UPPER_RAD), 0.0  # from where the arm is
        else:
            dt_s = min(now - self._jog_at_s, c.jog_restart_s)  # real time, not message count, sets the distance
        self._jog_frame, self._jog_at_s = j.frame, now
        velocity = np.asarray(j.velocity, float)
        if j.frame == "joint":
            step = self.jogger.joint(self._jog_ref, velocity * c.jog_joint_rad_s, dt_s)
        else:
            turn = velocity[3:5] * c.jog_tool_rad_s if len(velocity) == 5 else (0.0, 0.0)
            step = self.jogger.tool(
                self._jog_ref, velocity[:3] * c.jog_tool_m_s, dt_s, frame=j.frame, angular_rad_s=tuple(turn)
            )
        self._jog_ref = step.q_rad
        if now - self._target_sent_s >= self._min_interval_s:  # the next message carries the newer target
            self._send_target(self._jog_ref, now)
        return Outcome(not step.reason, step.reason or "jogging", "limit" if step.reason else "")

    def _send_target(self, q_rad: np.ndarray, now: float) -> None:
        with self._rtt_lock:
            if not self._arm_streaming and self._arm_start_s is None:
                self._arm_start_s = now
        self.robot.stream_target(q_rad)
        self._target_sent_s, self._target = now, (np.array(q_rad, float), now)

    def stream_target(self, q_rad: np.ndarray, *, final: bool = False) -> None:
        """A target from the page in control's other input (the handheld device, imu_live.py),
        on the jog's stream: at most ``teleop_max_hz``, newest wins; ``final`` goes out at once."""
        now = time.monotonic()
        self._jog_ref = None  # a jog held meanwhile starts again from the measured joints
        if final or now - self._target_sent_s >= self._min_interval_s:
            self._send_target(np.asarray(q_rad, float), now)

    def arm_target(self, within_s: float = 1.0) -> np.ndarray | None:
        """The joints the arm is heading for: the newest target streamed within ``within_s``
        (the driver reaches it within its speed limits), else None (it stays where it is)."""
        sent = self._target
        return None if sent is None or time.monotonic() - sent[1] > within_s else sent[0].copy()

    def _end_jog(self) -> None:
        """The arm stops where the jog got to (then the driver's deadman holds it there)."""
        if self._jog_ref is not None:
            self._send_target(self._jog_ref, time.monotonic())
        self._jog_ref = None

    # --- events --------------------------------------------------------------------------

    def stop_motion(self, why: str) -> None:
        """Zero cmd_vel at once, and the jog ended, whoever was moving."""
        if self._moving or self._pending is not None:
            self.node.log.info("teleop: %s: base stopped", why)
        self._send_drive(0.0, 0.0, 0.0)
        self._end_jog()

    def on_stop(self) -> None:
        """A STOP from any page: the stream is halted until the holder releases its keys."""
        self.halted = self.lease.holder is not None
        self.stop_motion("STOP pressed")
        self._jog_ref = self._target = None  # the arm holds where it is

    def page_closed(self, who: Holder) -> None:
        if self.lease.release(who):
            self.let_go(f"the page of {who.label} closed")

    def tick(self) -> None:
        """Called a few times a second: a silent holder loses control and its motion stops."""
        lapsed = self.lease.expire()
        if lapsed is not None:
            self.node.log.warning("teleop: %s silent for %.1f s: control lapsed", lapsed.label, self.lease.timeout_s)
            self.let_go(f"control of {lapsed.label} lapsed")

    def status(self, who: Holder) -> dict[str, object]:
        rtt50, rtt99 = self.command_rtt_ms.percentiles(50, 99)
        control = self.robot.control
        return {
            **self.lease.status(who),
            "halted": self.halted,
            "robot_holder": control.robot_holder or None,
            "robot_granted": control.granted and self.lease.holder == who,
            "command_rtt_p50_ms": _rounded(rtt50),
            "command_rtt_p99_ms": _rounded(rtt99),
            "command_rtt_n": self.command_rtt_ms.count,
        }

    # --- the remote's answers (Zenoh threads) ----------------------------------------------

    def _on_odom(self, msg: Odometry) -> None:
        self.base_predictor.on_odom(msg)
        applied = bool(np.any(np.abs(msg.commanded) > 1e-9))
        with self._rtt_lock:
            if applied and self._base_start_s is not None:
                self.command_rtt_ms.add(1000 * (time.monotonic() - self._base_start_s))
                self._base_start_s = None
            self._base_applied = applied

    def _on_arm_state(self, msg: ArmState) -> None:
        streaming = msg.mode == "streaming"
        with self._rtt_lock:
            if streaming and self._arm_start_s is not None:
                self.command_rtt_ms.add(1000 * (time.monotonic() - self._arm_start_s))
                self._arm_start_s = None
            self._arm_streaming = streaming


def _rounded(x: float) -> float | None:
    return round(x, 1) if math.isfinite(x) else None
