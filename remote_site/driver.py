"""Robot driver service: owns the MuJoCo physics, the arm, the gripper and the wheels.

Listens:   arm/target (JointTarget, streaming, newest wins), base/wheel/cmd (WheelCommand),
           arm/program (JointTrajectory, query), arm/gripper (GripperCommand, query),
           stop (StopRequest, query), control/lease (ControlRequest, query).
Does:      holds the robot's control lease (common/control_lease.py): while a client holds
           it, arm targets, programs and gripper requests from anyone else are refused with
           who holds it (STOP never is); silent for ``control_timeout_ms`` it lapses.
           Steps the physics in real time at ``physics_rate_hz``; the arm follows a
           reference kept inside joint position and velocity limits (remote_site.arm_control);
           stale streaming targets make the arm hold; a silent base service stops the wheels.
Publishes: arm/state at ``state_rate_hz``, arm/program/status, base/wheel/state,
           control/state (on each change and at ``control_state_hz``; the base obeys it too),
           sim/world (for the simulated cameras), sim/truth (for scoring only).
"""

from __future__ import annotations

import collections
import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.messages import (
    ArmState,
    ControlRequest,
    ControlState,
    GripperCommand,
    JointTarget,
    JointTrajectory,
    ProgramStatus,
    Reply,
    SimTruth,
    SimWorld,
    StopRequest,
    WheelCommand,
    WheelState,
)
from common.control_lease import ControlLease, Named, command_refusal
from common.heartbeat import OperatorWatch
from common.node import Node
from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S, GRIPPER_OPEN_M
from common.service_main import run_service
from remote_site.arm_control import PROGRAM, STREAMING, ArmController, ArmLimits
from remote_site.base_limits import BaseLimits, step_towards
from remote_site.mecanum import MecanumGeometry
from remote_site.sim import YoubotSim
from remote_site.disturbances import Disturbances
from remote_site.scenario_world import layout, parse_world
from remote_site.world import load_scene

GRIPPER_WIDTH_M = {"open": 2 * GRIPPER_OPEN_M, "close": 0.0}


@dataclass(frozen=True)
class DriverConfig:
    physics_rate_hz: float = 500.0
    state_rate_hz: float = 100.0
    world_rate_hz: float = 100.0
    truth_rate_hz: float = 10.0
    deadman_ms: float = 200.0
    wheel_timeout_ms: float = 200.0
    operator_timeout_ms: float = 200.0  # no operator heartbeat for this long → hold (a program pauses)
    operator_grace_ms: float = 3000.0  # a paused program resumes if the operator is back within this, else aborts
    max_catchup_steps: int = 25  # beyond this we are too slow: drop time rather than sprint
    world: str = ""  # a generated scenario world (remote_site.scenario_world), same in every service
    control_timeout_ms: float = 2000.0  # the control lease lapses after this long without a claim or renew
    control_state_hz: float = 5.0
    disturb: tuple[str, ...] = ()  # pick-place worlds: "nudge", "obstacle" (remote_site/disturbances.py)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.disturb and not self.world:
            raise ValueError("disturb needs a generated world (world = pick-place:...)")
        for name in ("state_rate_hz", "world_rate_hz", "truth_rate_hz"):
            rate = getattr(self, name)
            if not 0 < rate <= self.physics_rate_hz:
                raise ValueError(f"{name} must be in (0, physics_rate_hz]")
        if self.deadman_ms <= 0 or self.wheel_timeout_ms <= 0 or self.control_timeout_ms <= 0:
            raise ValueError("timeouts must be positive")
        if not 0 < self.control_state_hz <= self.physics_rate_hz:
            raise ValueError("control_state_hz must be in (0, physics_rate_hz]")


class Driver:
    def __init__(self, node: Node, config: DriverConfig) -> None:
        self.node, self.config = node, config
        self.sim = YoubotSim(load_scene(world=config.world), timestep_s=1.0 / config.physics_rate_hz)
        self.disturbances = (
            Disturbances(self.sim, layout(parse_world(config.world)), config.disturb, config.seed, node.log, node.notes)
            if config.disturb
            else None
        )
        limits = ArmLimits(ARM_LIMITS_RAD[:, 0].copy(), ARM_LIMITS_RAD[:, 1].copy(), ARM_VELOCITY_LIMIT_RAD_S.copy())
        self.arm = ArmController(limits, deadman_s=config.deadman_ms / 1000.0)
        self.arm.reset(self.sim.arm_position)
        self.gripper_target_m = GRIPPER_WIDTH_M["open"]
        self.geometry, self.base_limits = MecanumGeometry(), BaseLimits()
        self._wheel_twist, self._wheel_at_s, self._base_applied = np.zeros(3), -math.inf, np.zeros(3)
        self._lock = threading.Lock()
        self._answered: collections.OrderedDict[str, Reply] = collections.OrderedDict()  # program id -> reply
        self.control: ControlLease[Named] = ControlLease(timeout_s=config.control_timeout_ms / 1000.0)
        self.control_refused = 0
        keys = node.keys
        self.operator = OperatorWatch(
            node, timeout_ms=config.operator_timeout_ms, on_change=self.on_operator, watch_site=True
        )
        node.subscribe(keys.arm_target, JointTarget, self.on_target)
        node.subscribe(keys.base_wheel_cmd, WheelCommand, self.on_wheels)
        node.serve(keys.arm_program, JointTrajectory, self.on_program)
        node.serve(keys.arm_gripper, GripperCommand, self.on_gripper)
        node.serve(keys.stop, StopRequest, self.on_stop)
        node.serve(keys.control_lease, ControlRequest, self.on_control)
        self.control_out = node.publisher(keys.control_state)
        self.state_out = node.publisher(keys.arm_state)
        # DROP, not BLOCK (its key's QoS in common/wiring.py): a dead link must never stall the physics loop (it did, for the
        # ~1 s lease, with the arm's status stuck). A lost end of program is made good by
        # repeating the last one each second; the client treats an end as final.
        self.status_out = node.publisher(keys.arm_program_status)
        self._last_end: ProgramStatus | None = None
        self.wheel_state_out = node.publisher(keys.base_wheel_state)
        self.world_out = node.publisher(keys.sim_world)
        self.truth_out = node.publisher(keys.sim_truth)

    def report_status(self, status: ProgramStatus) -> None:
        if status.state in ("done", "aborted"):
            self._last_end = status
        self.status_out.put(status)

    # --- commands (Zenoh threads) ------------------------------------------------------

    def on_control(self, msg: ControlRequest) -> Reply:
        who = Named(msg.holder)
        with self._lock:
            before = self.control.current()
            if msg.op == "release":
                ok = self.control.release(who)
                reason = f"{who} released control" if ok else f"{who!r} does not hold control"
            elif msg.op == "renew":
                ok = self.control.touch(who)
                reason = f"{who} holds control" if ok else f"{who!r} does not hold control: claim it"
            else:
                refused = self.control.claim(who)
                ok, reason = refused is None, refused or f"{who} has control"
            after = self.control.current()
            state = self._control_state()
            # Passed to another: the old holder's stream must not run on under the new one. A
            # holder's own release keeps its last target (the deadman then holds there).
            holding_arm = before is not None and after is not None and after != before and self.arm.mode == STREAMING
            if holding_arm:
                self.arm.hold(f"control passed from {before}")
        if after != before:
            self.node.log.info("control: %s", f"held by {after}" if after else f"released by {before}")
        self.control_out.put(state)  # before the reply: the base knows before the holder's first command
        return Reply(ok=ok, reason=reason, request_id=msg.holder)

    def _control_state(self) -> ControlState:
        holder = self.control.current()
        return ControlState(
            holder=holder or "",
            held_s=self.control.held_s() if holder else 0.0,
            timeout_ms=self.config.control_timeout_ms,
            refused=self.control_refused,
        )

    def _not_holder(self, key: str, holder: str) -> str | None:
        """Why a motion command from ``holder`` is refused (another holds control), counted; call under the lock."""
        reason = command_refusal(self.control.current() or "", holder)
        if reason:
            self.control_refused += 1
            self.node.rejections.add(key, reason, cause="control")
        return reason

    def _expire_control(self) -> None:
        """A holder silent on control/lease loses control. Its motion is not stopped here: a
        stream that stops makes the deadman hold, a program has the operator watch, and a
        stream still arriving (its renewals lost on a loaded link) must not be cut short."""
        with self._lock:
            lapsed = self.control.expire()
            state = self._control_state()
        if lapsed is not None:
            self.node.log.warning("control: %s silent for %.1f s: control lapsed", lapsed, self.control.timeout_s)
        self.control_out.put(state)

    def on_target(self, msg: JointTarget) -> None:
        with self._lock:
            if self._not_holder(self.node.keys.arm_target, msg.holder):
                return
            reason = self.arm.stream(msg.position_rad, time.monotonic())
        if reason:
            self.node.rejections.add(self.node.keys.arm_target, reason, cause="refused")

    def on_program(self, msg: JointTrajectory) -> Reply:
        with self._lock:
            earlier = self._answered.get(msg.program_id)
            if earlier is not None:  # a retry of a request we already answered: never run twice
                return earlier
            refused = command_refusal(self.control.current() or "", msg.holder)
            if refused:  # not remembered: the same program may run once its sender holds control
                self.control_refused += 1
                return Reply(ok=False, request_id=msg.program_id, reason=refused)
            replaced = self.arm.program
            reason = self.arm.start_program(msg.program_id, msg.time_from_start_s, msg.position_rad, time.monotonic())
            reply = Reply(
                ok=reason is None,
                request_id=msg.program_id,
                reason=reason
                or f"program {msg.program_id} accepted: {len(msg.time_from_start_s)} waypoints, "
                f"{msg.time_from_start_s[-1]:.2f} s",
            )
            self._answered[msg.program_id] = reply
            while len(self._answered) > 1000:
                self._answered.popitem(last=False)
        if reply.ok:
            if replaced is not None:  # the newest program wins, and the one it replaced ends, said so
                self.report_status(
                    ProgramStatus(
                        program_id=replaced.program_id,
                        state="aborted",
                        progress=0.0,
                        reason=f"replaced by program {msg.program_id}",
                    )
                )
            self.report_status(ProgramStatus(program_id=msg.program_id, state="running", progress=0.0))
        return reply

    def on_gripper(self, msg: GripperCommand) -> Reply:
        with self._lock:
            refused = command_refusal(self.control.current() or "", msg.holder)
            if refused:
                self.control_refused += 1
                return Reply(ok=False, reason=refused)
            self.gripper_target_m = GRIPPER_WIDTH_M[msg.command]
        return Reply(ok=True, reason=f"gripper {msg.command}")

    def on_stop(self, msg: StopRequest) -> Reply:
        with self._lock:
            aborted = self.arm.hold(f"stop requested: {msg.reason or 'no reason given'}")
        if aborted is not None:
            self.report_status(
                ProgramStatus(program_id=aborted.program_id, state="aborted", progress=0.0, reason="stopped")
            )
        return Reply(ok=True, reason="arm holding" + (f"; program {aborted.program_id} aborted" if aborted else ""))

    def on_operator(self, present: bool) -> None:
        """Operator silent: hold (a program pauses); back within the grace period: the program
        resumes; gone longer: it is aborted (in ``step``). Streaming never resumes by itself."""
        now = time.monotonic()
        with self._lock:
            changed = self.arm.resume(now) if present else self.arm.pause(now, "operator silent")
            program = self.arm.program
        if changed:
            self.report_status(
                ProgramStatus(
                    program_id=program.program_id,
                    state="running" if present else "paused",
                    progress=self.arm.progress(now),
                    reason="" if present else "operator silent: holding",
                )
            )

    def on_wheels(self, msg: WheelCommand) -> None:
        twist = self.geometry.twist(msg.wheel_rad_s)
        reason = self.base_limits.violation(twist)
        if reason:
            self.node.rejections.add(self.node.keys.base_wheel_cmd, reason, cause="limit")
            return
        with self._lock:
            self._wheel_twist, self._wheel_at_s = twist, time.monotonic()

    # --- the physics loop --------------------------------------------------------------

    def step(self, now_s: float, dt_s: float) -> None:
        operator = self.operator.update(now_s)
        grace_ms = self.config.operator_grace_ms
        with self._lock:
            paused = self.arm.paused_at_s
            gone_too_long = paused is not None and now_s - paused > grace_ms / 1000.0
            aborted = self.arm.hold(f"operator gone for {grace_ms:.0f} ms") if gone_too_long else None
            reference, finished = self.arm.update(now_s, dt_s)
            wheels_fresh = now_s - self._wheel_at_s <= self.config.wheel_timeout_ms / 1000.0
            wanted = self._wheel_twist if wheels_fresh and operator is not False else np.zeros(3)
            gripper = self.gripper_target_m
        # Normally the base service already limits; this keeps the hardware inside the
        # envelope even if it dies mid-motion (then we decelerate at the limit).
        self._base_applied = step_towards(self._base_applied, wanted, dt_s, self.base_limits)
        self.sim.arm_reference(reference)
        self.sim.gripper_reference(gripper)
        self.sim.base_velocity(self._base_applied)
        self.sim.step()
        if self.disturbances is not None:
            self.disturbances.update()
        if aborted is not None:
            self.report_status(
                ProgramStatus(
                    program_id=aborted.program_id,
                    state="aborted",
                    progress=0.0,
                    reason=f"operator gone for more than {grace_ms:.0f} ms",
                )
            )
        if finished is not None:
            self.report_status(ProgramStatus(program_id=finished.program_id, state="done", progress=1.0))

    def publish_state(self, now_s: float) -> None:
        sim = self.sim
        with self._lock:
            mode, target = self.arm.mode, self.arm.goal_rad.copy()
            program = self.arm.program
            gripper_target = self.gripper_target_m
            if program is not None and mode == PROGRAM:  # under the lock: never after its end
                self.report_status(
                    ProgramStatus(program_id=program.program_id, state="running", progress=self.arm.progress(now_s))
                )
        ee_pos, ee_quat = sim.ee_in_base()
        state = ArmState(
            sim_time_s=sim.time_s, position_rad=sim.arm_position, velocity_rad_s=sim.arm_velocity, target_rad=target,
            gripper_width_m=sim.gripper_width_m, gripper_target_m=gripper_target,
            ee_position_in_base_m=ee_pos, ee_quat_in_base_wxyz=ee_quat, mode=mode,
            program_id=program.program_id if program else "",
        )  # fmt: skip
        self.state_out.put(state)
        self.node.rerun.arm_state(state)  # thinned and logged off this thread
        self.wheel_state_out.put(
            WheelState(sim_time_s=sim.time_s, wheel_rad_s=self.geometry.wheel_speeds(*sim.base_twist))
        )

    def publish_truth(self) -> None:
        positions, quats = self.sim.free_body_poses()
        box_poses, box_sizes = self.sim.static_boxes()
        self.truth_out.put(SimTruth(
            sim_time_s=self.sim.time_s, base_pose=self.sim.base_pose, body_names=list(self.sim.free_bodies),
            body_positions_m=positions, body_quats_wxyz=quats, camera_names=list(self.sim.camera_names),
            world_from_cameras=self.sim.world_from_cameras(), camera_fovy_deg=self.sim.model.cam_fovy.astype(float),
            box_names=list(self.sim.static_box_names),
            world_from_boxes=box_poses, box_half_sizes_m=box_sizes, robot_obstacle_contacts=self.sim.robot_obstacle_contacts(),
        ))  # fmt: skip

    def run(self, stop: threading.Event) -> None:
        cfg = self.config
        dt_s = 1.0 / cfg.physics_rate_hz
        every = {
            name: max(1, round(cfg.physics_rate_hz / rate))
            for name, rate in (
                ("state", cfg.state_rate_hz),
                ("world", cfg.world_rate_hz),
                ("truth", cfg.truth_rate_hz),
                ("control", cfg.control_state_hz),
            )
        }
        start_s = time.monotonic()
        steps = dropped = 0
        window = (start_s, self.sim.time_s)
        while not stop.is_set():
            now_s = time.monotonic()
            due = int((now_s - start_s) / dt_s) - steps - dropped
            if due > cfg.max_catchup_steps:
                dropped += due - cfg.max_catchup_steps
                due = cfg.max_catchup_steps
            for _ in range(due):
                self.step(now_s, dt_s)
                steps += 1
                if steps % every["state"] == 0:
                    self.publish_state(now_s)
                if steps % every["world"] == 0:
                    self.world_out.put(
                        SimWorld(
                            sim_time_s=self.sim.time_s,
                            qpos=self.sim.data.qpos.copy(),
                            realtime_factor=self.node.stats.get("realtime_factor", 1.0),
                        )
                    )
                if steps % every["truth"] == 0:
                    self.publish_truth()
                if steps % every["control"] == 0:
                    self._expire_control()
            if now_s - window[0] >= 1.0:
                if self._last_end is not None:
                    self.status_out.put(self._last_end)
                rtf = (self.sim.time_s - window[1]) / (now_s - window[0])
                total = self.sim.time_s / max(now_s - start_s, 1e-9)
                self.node.stats.update(
                    {
                        "realtime_factor": total,
                        "realtime_factor_1s": rtf,
                        "sim_time_s": self.sim.time_s,
                        "operator_services": float(len(self.operator.site_services)),
                        "control_refused": float(self.control_refused),
                        "control_held": float(self.control.current() is not None),
                    }
                )
                window = (now_s, self.sim.time_s)
            stop.wait(max(0.0, start_s + (steps + dropped + 1) * dt_s - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, Driver, config_type=DriverConfig, default_name="driver", default_site="remote")


if __name__ == "__main__":
    sys.exit(main())
