"""Pick and place on the arm: the pick FSM (pick_fsm.py) driven through the real robot.

Each FSM command becomes: the gripper request (if any), waited on until the fingers stop;
then the motion, planned by the teaching workflow's ``TrajectoryPlanner`` (IK per sample,
timing within the joint limits, coal collision checks against the floor, the box walls and
the other objects) and run as a driver program: joint-space motions onto each target's IK
solution, descents and ascents included. The FSM then sees the driver's gripper width,
so a grasp is confirmed by what the fingers did, and a failed one is retried (at the
object's newly perceived position) or reported, never skipped.

Every target is a pose of the ``ee`` frame in the base frame, tool straight down, or leaned
outwards up to 30 degrees in the arm's plane where straight down is out of reach.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from common.node import wait_for
from common.robot_model import ARM_MOUNT_IN_BASE_M, ArmKinematics
from common.transforms import matrix_from_quat, quat_from_matrix
from local_site.planning.pick_fsm import Gripper, PickAction, PickConfig, PickObservation, PickPlaceFsm, PickState
from local_site.robot_client import RobotClient
from local_site.teaching.collision import CollisionChecker, Obstacle, workcell_obstacles
from local_site.teaching.ik import ArmIk
from local_site.teaching.trajectory import PlannerConfig, TrajectoryPlanner

log = logging.getLogger("farside.local.planning.arm")
TOP_DOWN_WXYZ = np.array([0.0, 0.0, 1.0, 0.0])  # pi about y: the tool axis points at the floor


@dataclass(frozen=True)
class ArmTaskConfig:
    grasp_below_top_m: float = 0.025  # ee this far under the object's top face
    approach_height_m: float = 0.07
    place_height_m: float = 0.06  # ee above the floor when releasing into the box (fingertips above its rim)
    max_grasp_retries: int = 2
    box_half_m: float = 0.06  # what the operator knows of the box and the objects
    box_wall_height_m: float = 0.035
    box_wall_m: float = 0.008
    object_radius_m: float = 0.015
    object_height_m: float = 0.06
    cartesian_speed_m_s: float = 0.08
    lead_in_speed_m_s: float = 0.25
    settle_timeout_s: float = 6.0
    hold_first_s: float = 0.3
    request_timeout_s: float = 3.0
    clear_view_side_m: float = 0.24  # where the tool waits while the camera checks the box: beside the base
    clear_view_height_m: float = 0.15

    def __post_init__(self) -> None:
        if min(self.approach_height_m, self.place_height_m, self.cartesian_speed_m_s, self.lead_in_speed_m_s) <= 0:
            raise ValueError("heights and speeds must be positive")


def grasp_point(top_in_base: np.ndarray, config: ArmTaskConfig) -> np.ndarray:
    return np.asarray(top_in_base, float) - np.array([0.0, 0.0, config.grasp_below_top_m])


# Where successive objects go in the box, (along, across) the arm's radial direction through
# the box centre: a 2 x 2 grid 5 cm apart, far row first. Neighbours are 2 cm apart at the
# edges, so a bottle grasped up to ~1 cm off its perceived centre still lands beside the
# others, not on them (a 3.4 cm row along the radial left 4 mm). The released fingers (3.25 cm
# from the tool axis, fully open) clear a neighbour across the radial (3.5 cm to its edge).
# Each slot is 3.54 cm from the centre, so at any box yaw a bottle stays inside the walls
# (its centre may be 3.7 cm off). Every slot used must be within reach (the planner checks it).
PLACE_SLOTS_M = ((0.025, -0.025), (0.025, 0.025), (-0.025, -0.025), (-0.025, 0.025))


def place_point(box_in_base: np.ndarray, index: int, config: ArmTaskConfig) -> np.ndarray:
    """Where the ee releases object ``index``."""
    radial = np.asarray(box_in_base, float)[:2] - ARM_MOUNT_IN_BASE_M[:2]
    radial /= max(float(np.linalg.norm(radial)), 1e-9)
    across = np.array([-radial[1], radial[0]])
    along_m, across_m = PLACE_SLOTS_M[min(index, len(PLACE_SLOTS_M) - 1)]
    xy = np.asarray(box_in_base, float)[:2] + along_m * radial + across_m * across
    return np.array([xy[0], xy[1], config.place_height_m])


def task_targets(
    tops_in_base: Sequence[np.ndarray], box_in_base: np.ndarray, config: ArmTaskConfig
) -> list[np.ndarray]:
    """Every ee position the task will ask for (for reachability checks before driving)."""
    up = np.array([0.0, 0.0, config.approach_height_m])
    out = []
    for i, top in enumerate(tops_in_base):
        g, p = grasp_point(top, config), place_point(box_in_base, i, config)
        out += [g, g + up, p, p + up]
    return out


TILTS_DEG = (0.0, 10.0, 20.0, 30.0)  # the tool leans outwards (in the arm's plane) when straight down is out of reach


def tilted_down(position_m: np.ndarray, tilt_deg: float) -> np.ndarray:
    """The top-down attitude leaned ``tilt_deg`` outwards, away from the arm, in its plane
    (a bottle's axis stays across the fingers, so the grasp is the same)."""
    radial = np.append(np.asarray(position_m, float)[:2] - ARM_MOUNT_IN_BASE_M[:2], 0.0)
    radial /= max(float(np.linalg.norm(radial)), 1e-9)
    tangential = np.cross([0.0, 0.0, 1.0], radial)
    lean = pin.AngleAxis(-np.radians(tilt_deg), tangential).matrix()  # tool axis from -z towards +radial
    return quat_from_matrix(lean @ matrix_from_quat(TOP_DOWN_WXYZ))


def reachable_attitude(ik: ArmIk, position_m: np.ndarray) -> np.ndarray | None:
    """The least tilted attitude with an IK solution at ``position_m``, or None."""
    for tilt in TILTS_DEG:
        quat = tilted_down(position_m, tilt)
        if ik.solve(np.asarray(position_m, float), quat).converged:
            return quat
    return None


def unreachable(ik: ArmIk, targets: Sequence[np.ndarray], *, slack_m: float = 0.0) -> str | None:
    """Why one of the targets (or the same moved ``slack_m`` further from the arm) has no IK
    solution at any of the allowed tilts, or None."""
    for t in targets:
        t = np.asarray(t, float)
        radial = t[:2] - ARM_MOUNT_IN_BASE_M[:2]
        t = t + np.append(slack_m * radial / max(float(np.linalg.norm(radial)), 1e-9), 0.0)
        if reachable_attitude(ik, t) is None:
            result = ik.solve(t, tilted_down(t, TILTS_DEG[-1]))
            return f"({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) in the base frame: {result.reason}"
    return None


def task_obstacles(
    box_in_base: np.ndarray, others_in_base: Sequence[np.ndarray], config: ArmTaskConfig
) -> list[Obstacle]:
    """The floor, the box's walls and the objects not being picked, in the base frame."""
    h, t, wh = config.box_half_m, config.box_wall_m / 2, config.box_wall_height_m / 2
    bx, by = float(box_in_base[0]), float(box_in_base[1])
    walls = [
        (f"box_wall_{k}", (bx + px, by + py, wh), (sx, sy, wh))
        for k, (px, py, sx, sy) in enumerate(((h - t, 0, t, h), (-h + t, 0, t, h), (0, h - t, h, t), (0, -h + t, h, t)))
    ]
    obstacles = workcell_obstacles(walls)
    for k, top in enumerate(others_in_base):
        placement = np.eye(4)
        placement[:3, 3] = [top[0], top[1], config.object_height_m / 2]
        obstacles.append(
            Obstacle(f"object_{k}", coal.Cylinder(config.object_radius_m, config.object_height_m), placement)
        )
    return obstacles


@dataclass(frozen=True)
class PickOutcome:
    ok: bool
    reason: str
    grasp_retries: int
    history: list[tuple[str, str, str]]


class ArmTask:
    """Runs one pick-and-place at a time on the real arm (blocking; call from a worker)."""

    def __init__(self, robot: RobotClient, *, kinematics: ArmKinematics, ik: ArmIk, config: ArmTaskConfig) -> None:
        self.robot, self.kinematics, self.ik, self.config = robot, kinematics, ik, config
        self._planner_config = PlannerConfig(
            cartesian_speed_m_s=config.cartesian_speed_m_s, lead_in_speed_m_s=config.lead_in_speed_m_s
        )

    def pick_and_place(
        self,
        top_in_base: np.ndarray,
        box_in_base: np.ndarray,
        index: int,
        others_in_base: Sequence[np.ndarray],
        *,
        seen_top_in_base: Callable[[], np.ndarray | None],
        lifted: Callable[[], bool | None] = lambda: None,
        stop: threading.Event,
    ) -> PickOutcome:
        """``lifted`` says, after the ascent, whether perception saw the object rise with the
        gripper (True), still standing where it was (False), or cannot tell (None)."""
        cfg = self.config
        planner = TrajectoryPlanner(
            kinematics=self.kinematics,
            ik=self.ik,
            config=self._planner_config,
            collisions=CollisionChecker(self.kinematics, task_obstacles(box_in_base, others_in_base, cfg)),
        )
        fsm = PickPlaceFsm(
            grasp_point(top_in_base, cfg),
            place_point(box_in_base, index, cfg),
            PickConfig(approach_height_m=cfg.approach_height_m, max_grasp_retries=cfg.max_grasp_retries),
        )
        action = fsm.action()
        while not fsm.finished:
            if stop.is_set():
                action = fsm.abort("cancelled")
                break
            error = self._execute(action, planner)
            state = self.robot.arm_state
            log.info(
                "%s -> %s: gripper %.1f mm, ee %s",
                action.state.value,
                error or "done",
                1000 * (state.gripper_width_m if state else 0.0),
                None if state is None else np.round(state.ee_position_in_base_m, 3).tolist(),
            )
            seen = seen_top_in_base()
            rose = lifted() if action.state is PickState.ASCEND and not error else None
            if action.state is PickState.ASCEND and not error:
                log.info("lifted (perception): %s", {True: "yes", False: "no", None: "cannot tell"}[rose])
            action = fsm.step(
                PickObservation(
                    done_command_id=None if error else action.command_id,
                    gripper_width_m=state.gripper_width_m if state else 0.0,
                    error=error,
                    object_lifted=rose,
                    object_xyz_m=None if seen is None else grasp_point(seen, cfg),
                )
            )
        history = [(a.value, b.value, why) for a, b, why in fsm.history]
        return PickOutcome(fsm.state is PickState.DONE, fsm.reason or "placed", fsm.grasp_retries, history)

    def clear_view(self, box_in_base: np.ndarray, others_in_base: Sequence[np.ndarray]) -> str | None:
        """Move the tool beside the base, off the overhead camera's line to the box (it holds
        above the box after a release, hiding what is in it); the reason if it could not."""
        cfg = self.config
        planner = TrajectoryPlanner(
            kinematics=self.kinematics,
            ik=self.ik,
            config=self._planner_config,
            collisions=CollisionChecker(self.kinematics, task_obstacles(box_in_base, others_in_base, cfg)),
        )
        why = None
        for side in (1.0, -1.0):
            target = np.array([ARM_MOUNT_IN_BASE_M[0], side * cfg.clear_view_side_m, cfg.clear_view_height_m])
            if reachable_attitude(self.ik, target) is None:
                why = f"({target[0]:.2f}, {target[1]:.2f}, {target[2]:.2f}) has no IK solution"
                continue
            why = self._move(PickState.ASCEND_PLACE, target, planner)
            if why is None:
                return None
        return why

    # --- one FSM command ---------------------------------------------------------------

    def _execute(self, action: PickAction, planner: TrajectoryPlanner) -> str | None:
        """Carry out one command; the reason if it could not be."""
        if action.gripper is not None:
            reply = self.robot.gripper(
                "open" if action.gripper is Gripper.OPEN else "close", timeout_s=self.config.request_timeout_s
            )
            if not reply.ok:
                return f"gripper {action.gripper.value} refused: {reply.reason}"
            if not self._gripper_settled():  # the FSM judges by the width it sees; say so once
                log.warning("gripper still moving after %.0f s; judging by its width now", self.config.settle_timeout_s)
        if action.target_xyz_m is None:
            return None
        return self._move(action.state, action.target_xyz_m, planner)

    def _gripper_settled(self) -> bool:
        time.sleep(0.15)  # the request has been answered; give the fingers a moment to start
        last: list[float] = []

        def still() -> bool:
            s = self.robot.arm_state
            if s is None:
                return False
            last.append(s.gripper_width_m)
            del last[:-15]
            return len(last) == 15 and max(last) - min(last) < 5e-4

        return wait_for(still, self.config.settle_timeout_s, period_s=0.02)

    def _move(self, state: PickState, target: np.ndarray, planner: TrajectoryPlanner) -> str | None:
        why = self._move_once(target, planner)
        # Planned from a state older than the driver's, or held by the driver while this site
        # was silent (it is back, or we would not be here): once more, from a fresh state.
        if why and ("segment 0 needs" in why or "operator gone" in why):
            log.warning("%s: %s; planning again from a fresh arm state", state.value, why)
            time.sleep(0.3)
            why = self._move_once(target, planner)
        return why

    def _move_once(self, target: np.ndarray, planner: TrajectoryPlanner) -> str | None:
        # The state that counts is one sent after the last program ended (the arm holding its
        # reference): an older one, still queued when "done" arrived, would start the next
        # program from the wrong angles and the driver would refuse its first segment.
        asked_ns = time.time_ns()

        def fresh_hold() -> bool:  # published after this moment: on a loaded host the newest at hand may be older
            s = self.robot.arm_state
            return s is not None and s.stamp_ns > asked_ns and s.mode == "hold"

        if not wait_for(fresh_hold, 5.0):
            return "no fresh arm state with the arm holding"
        arm = self.robot.arm_state
        here = np.asarray(arm.ee_position_in_base_m, float)
        if float(np.linalg.norm(here - target)) < 0.002:
            return None
        # A joint-space motion from the measured angles onto the target's IK solution, sampled
        # finely, timed and collision-checked by the planner: between two top-down poses a few
        # centimetres apart it stays within millimetres of the straight line.
        # From the reference the driver holds, not the measured angles: under load (a bottle in
        # the fingers) they differ, and the driver times the first segment from its reference.
        quat = reachable_attitude(self.ik, target)
        if quat is None:
            return (
                f"({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}) is out of the arm's reach at every allowed tilt"
            )
        program = planner.plan(target[None], quat[None], start_q_rad=arm.target_rad)
        if not program.ok:
            return "; ".join(program.problems)
        if len(program.times_s) < 2:
            return None  # already there
        trajectory = program.to_joint_trajectory("pending")
        # Begin with the start angles, due after ``hold_first_s``: the driver times its first
        # segment from its own reference, which may differ a little from the state seen here.
        times = np.concatenate(([self.config.hold_first_s], trajectory.time_from_start_s + self.config.hold_first_s))
        positions = np.vstack((program.q_rad[0], trajectory.position_rad))
        pid, reply = self.robot.run_program(times, positions)
        if not reply.ok:
            return f"program refused: {reply.reason}"
        status = self.robot.wait_program(pid, program.duration_s + 15.0)
        if status is None or status.state != "done":
            return f"program {pid} ended as {status.state if status else 'nothing'}: {status.reason if status else 'timeout'}"
        return None
