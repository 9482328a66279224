"""The local site's handle on the remote robot: every command goes out as a Zenoh message.

Scripts, the scenario operators and the console use this one class, so there is exactly
one way to drive the arm and the base from the local site. Every motion command goes out
under ``control.holder``: the robot's control lease this client holds (control_client.py),
or "" (obeyed only while nobody holds control).
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable

import numpy as np

from common.messages import (
    ArmState,
    GripperCommand,
    JointTarget,
    JointTrajectory,
    Odometry,
    ProgramStatus,
    Reply,
    StopRequest,
    Twist,
)
from common.node import NO_ANSWER, Node, Outlet, new_request_id, wait_for
from local_site.control_client import RemoteControl


# Times to live: a streaming command must outlive the longest link's one-way delay (a
# satellite's 300 ms, jitter and queues: at 200/250 ms every cmd_vel and arm target arrived
# expired and the robot could not be driven over it); what happens to a late one is the
# robot's own watch: its deadman and stale timeouts run from arrival, and a backlog drained
# after a dead link arrives while the operator heartbeat says the operator is gone.
# A request is worth acting on for a little longer than one retry takes.
TARGET_TTL_MS = 1000.0
CMD_VEL_TTL_MS = 1000.0
REQUEST_TTL_MS = 2000.0


class RobotClient:
    def __init__(self, node: Node, *, stop: threading.Event | None = None) -> None:
        """``stop``: the caller's stop event; it ends every wait early (the caller sees why)."""
        self.node = node
        self._stop = stop or threading.Event()
        keys = node.keys
        self._lock = threading.Lock()
        self.arm_state: ArmState | None = None
        self.odom: Odometry | None = None
        self.program_status: dict[str, ProgramStatus] = {}
        self.arm_state_count = 0
        node.subscribe(keys.arm_state, ArmState, self._on_arm_state)
        node.subscribe(keys.base_odom, Odometry, self._on_odom)
        node.subscribe(keys.arm_program_status, ProgramStatus, self._on_status)
        self.control = RemoteControl(node)

    # Declared on first use: a service that never streams targets or cmd_vel declares no
    # publisher for them (what common/wiring.py says it does, and `farside graph` shows).
    @functools.cached_property
    def _target_out(self) -> Outlet:
        return self.node.publisher(self.node.keys.arm_target)

    @functools.cached_property
    def _cmd_vel_out(self) -> Outlet:
        return self.node.publisher(self.node.keys.base_cmd_vel)

    def close(self) -> None:
        """Release control if this client holds it (before the node closes)."""
        self.control.close()

    def _on_arm_state(self, msg: ArmState) -> None:
        with self._lock:
            self.arm_state, self.arm_state_count = msg, self.arm_state_count + 1

    def _on_odom(self, msg: Odometry) -> None:
        self.odom = msg

    def _on_status(self, msg: ProgramStatus) -> None:
        with self._lock:
            known = self.program_status.get(msg.program_id)
            if known is not None and known.state in ("done", "aborted"):
                return  # an end is final: a progress report sent just before it changes nothing
            self.program_status[msg.program_id] = msg

    # --- arm -------------------------------------------------------------------------

    def run_program(
        self,
        times_s: np.ndarray,
        positions_rad: np.ndarray,
        *,
        program_id: str | None = None,
        timeout_s: float = 2.0,
        attempts: int = 4,
    ) -> tuple[str, Reply]:
        """Submit a joint trajectory; returns its id and the driver's accept/reject reply.

        Unanswered requests are sent again (with backoff) under the same program id: the
        driver runs a program id at most once, so a retry over a lossy link is safe.
        """
        pid = program_id or new_request_id()
        times, positions = np.asarray(times_s, float), np.asarray(positions_rad, float)

        def send() -> Reply:
            msg = JointTrajectory(
                program_id=pid,
                time_from_start_s=times,
                position_rad=positions,
                ttl_ms=REQUEST_TTL_MS,
                holder=self.control.holder,
            )  # a fresh stamp each time
            sent_ns = time.time_ns()
            reply = self.node.request(self.node.keys.arm_program, msg, timeout_s=timeout_s)
            self.node.rerun.scalars("command", {"program_rtt_ms": (time.time_ns() - sent_ns) / 1e6}, stamp_ns=sent_ns)
            return reply

        return pid, _until_answered(send, attempts, self._stop)

    def wait_program(self, program_id: str, timeout_s: float) -> ProgramStatus | None:
        """The program's final status (done or aborted), or None on timeout."""

        def ended() -> bool:
            status = self.program_status.get(program_id)
            return status is not None and status.state in ("done", "aborted")

        self._wait(ended, timeout_s)
        return self.program_status.get(program_id)

    def stream_target(self, position_rad: np.ndarray) -> None:
        self._target_out.put(
            JointTarget(position_rad=np.asarray(position_rad, float), ttl_ms=TARGET_TTL_MS, holder=self.control.holder)
        )

    def gripper(self, command: str, timeout_s: float = 2.0, attempts: int = 3) -> Reply:
        """Open or close the gripper. Unanswered requests are sent again: open and close are
        idempotent, so a retry over a lossy link (or a busy host) is safe."""
        return _until_answered(
            lambda: self.node.request(
                self.node.keys.arm_gripper,
                GripperCommand(command=command, ttl_ms=REQUEST_TTL_MS, holder=self.control.holder),
                timeout_s=timeout_s,
            ),
            attempts,
            self._stop,
        )

    # --- base ------------------------------------------------------------------------

    def cmd_vel(self, vx_m_s: float, vy_m_s: float, wz_rad_s: float) -> None:
        self._cmd_vel_out.put(
            Twist(vx_m_s=vx_m_s, vy_m_s=vy_m_s, wz_rad_s=wz_rad_s, ttl_ms=CMD_VEL_TTL_MS, holder=self.control.holder)
        )

    # --- both ------------------------------------------------------------------------

    def stop(self, reason: str = "operator stop", timeout_s: float = 1.0) -> list[Reply]:
        """Stop the arm and the base: every service serving the stop key answers."""
        return self.node.request_all(self.node.keys.stop, StopRequest(reason=reason), timeout_s=timeout_s)

    def wait_arm_state(self, timeout_s: float) -> ArmState | None:
        self._wait(lambda: self.arm_state is not None, timeout_s)
        return self.arm_state

    def wait_settled(self, position_rad: np.ndarray, *, tolerance_rad: float, timeout_s: float) -> bool:
        """Wait until the arm is at ``position_rad`` and still."""

        def settled() -> bool:
            s = self.arm_state
            return s is not None and bool(
                np.max(np.abs(s.position_rad - position_rad)) < tolerance_rad
                and np.max(np.abs(s.velocity_rad_s)) < 0.01
            )

        return self._wait(settled, timeout_s)

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        return wait_for(lambda: self._stop.is_set() or predicate(), timeout_s) and predicate()


def _until_answered(send: Callable[[], Reply], attempts: int, stop: threading.Event) -> Reply:
    """``send()`` until a service answers (a refusal is final; silence is retried, with
    backoff), at most ``attempts`` times or until ``stop``; only for requests that are safe to repeat."""
    reply = Reply(ok=False, reason="not sent")
    for attempt in range(attempts):
        reply = send()
        if reply.ok or not reply.reason.startswith(NO_ANSWER):
            return reply
        if stop.wait(min(0.1 * 2**attempt, 1.0)):
            break
    return reply
