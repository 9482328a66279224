"""The pick-and-place FSM against a scripted executor: the happy path, a failed grasp that
is retried, repeated failures that end in FAILED with the reason, slips and refusals."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from local_site.planning.pick_fsm import Gripper, PickAction, PickConfig, PickObservation, PickPlaceFsm, PickState

PICK = np.array([0.45, 0.05, 0.03])
PLACE = np.array([0.30, -0.30, 0.12])
OPEN_M, BOTTLE_M = 0.048, 0.022  # finger gap fully open; what a held bottle leaves
HAPPY = [
    PickState.MOVE_ABOVE_PICK,
    PickState.DESCEND,
    PickState.GRASP,
    PickState.ASCEND,
    PickState.MOVE_ABOVE_PLACE,
    PickState.DESCEND_PLACE,
    PickState.RELEASE,
    PickState.ASCEND_PLACE,
    PickState.DONE,
]


class ScriptedExecutor:
    """Carries out each new command at once; ``grasps`` says per close whether the fingers
    meet the object, ``lifts`` per ascent what happens: "ok", "slip" (it falls out, the
    fingers close) or "stuck" (the fingers keep their gap but the object stays down)."""

    def __init__(self, grasps: list[bool], lifts: list[str] | None = None, seen_xyz: np.ndarray | None = None) -> None:
        self.grasps: Iterator[bool] = iter(grasps)
        self.lifts: Iterator[str] = iter(lifts or [])
        self.seen_xyz = seen_xyz
        self.width_m = 0.0  # starts closed
        self.done_id: int | None = None
        self.lifted: bool | None = None
        self.targets: list[np.ndarray] = []

    def observe(self, action: PickAction) -> PickObservation:
        if action.new and action.target_xyz_m is not None:
            self.targets.append(action.target_xyz_m)
            if action.gripper is Gripper.OPEN:
                self.width_m = OPEN_M
            elif action.gripper is Gripper.CLOSE:
                self.width_m = BOTTLE_M if next(self.grasps) else 0.0
            if action.state is PickState.ASCEND:
                outcome = next(self.lifts, "ok")
                self.lifted = outcome == "ok"
                if outcome == "slip":
                    self.width_m = 0.0
            self.done_id = action.command_id
        return PickObservation(self.done_id, self.width_m, object_lifted=self.lifted, object_xyz_m=self.seen_xyz)


def run(fsm: PickPlaceFsm, executor: ScriptedExecutor, max_ticks: int = 100) -> list[PickState]:
    states, action = [], fsm.action()
    for _ in range(max_ticks):
        if action.new:
            states.append(action.state)
        if fsm.finished:
            return states
        action = fsm.step(executor.observe(action))
    raise AssertionError(f"not finished after {max_ticks} ticks: {fsm.state}")


def test_happy_path_runs_the_eight_phases_in_order() -> None:
    fsm = PickPlaceFsm(PICK, PLACE)
    executor = ScriptedExecutor(grasps=[True])
    assert run(fsm, executor) == HAPPY
    assert fsm.grasp_retries == 0
    up = np.array([0.0, 0.0, PickConfig().approach_height_m])
    expected = [PICK + up, PICK, PICK, PICK + up, PLACE + up, PLACE, PLACE, PLACE + up]
    np.testing.assert_allclose(np.array(executor.targets), np.array(expected))


def test_first_action_opens_the_gripper_above_the_object() -> None:
    action = PickPlaceFsm(PICK, PLACE).action()
    assert action.state is PickState.MOVE_ABOVE_PICK and action.gripper is Gripper.OPEN and action.new
    np.testing.assert_allclose(action.target_xyz_m, PICK + [0, 0, 0.10])


def test_nothing_advances_until_the_current_command_is_done() -> None:
    fsm = PickPlaceFsm(PICK, PLACE)
    first = fsm.action()
    for stale in (None, first.command_id - 1):
        again = fsm.step(PickObservation(stale, OPEN_M))
        assert again.state is PickState.MOVE_ABOVE_PICK and again.command_id == first.command_id and not again.new
    nxt = fsm.step(PickObservation(first.command_id, OPEN_M))
    assert nxt.state is PickState.DESCEND and nxt.new and nxt.command_id > first.command_id
    assert fsm.step(PickObservation(first.command_id, OPEN_M)).state is PickState.DESCEND  # the old id again


def test_failed_grasp_is_retried_at_the_object_seen_now() -> None:
    nudged = PICK + [0.02, -0.01, 0.0]
    fsm = PickPlaceFsm(PICK, PLACE)
    executor = ScriptedExecutor(grasps=[False, True], seen_xyz=nudged)
    states = run(fsm, executor)
    retry = [PickState.MOVE_ABOVE_PICK, PickState.DESCEND, PickState.GRASP]
    assert states == HAPPY[:3] + retry + HAPPY[3:]
    assert fsm.grasp_retries == 1
    assert any("nothing between them" in why for _, _, why in fsm.history)
    np.testing.assert_allclose(executor.targets[4], nudged)  # re-descends where the object is now


def test_repeated_failures_end_in_failed_with_the_reason() -> None:
    fsm = PickPlaceFsm(PICK, PLACE, PickConfig(max_grasp_retries=2))
    states = run(fsm, ScriptedExecutor(grasps=[False, False, False]))
    assert states[-1] is PickState.FAILED and states.count(PickState.GRASP) == 3
    assert fsm.grasp_retries == 2
    final = fsm.action()
    assert final.state is PickState.FAILED and final.target_xyz_m is None
    assert "grasp failed after 2 retries" in fsm.reason and "nothing between them" in fsm.reason
    assert fsm.reason == final.reason
    assert fsm.step(PickObservation(final.command_id, 0.0)).state is PickState.FAILED  # stays failed


@pytest.mark.parametrize("outcome, why", [("slip", "slipped during the ascent"), ("stuck", "did not rise")])
def test_object_not_lifted_counts_as_a_failed_grasp(outcome: str, why: str) -> None:
    once = PickPlaceFsm(PICK, PLACE, PickConfig(max_grasp_retries=2))
    states = run(once, ScriptedExecutor(grasps=[True, True], lifts=[outcome, "ok"]))
    assert states[-1] is PickState.DONE and once.grasp_retries == 1 and states.count(PickState.ASCEND) == 2
    always = PickPlaceFsm(PICK, PLACE, PickConfig(max_grasp_retries=2))
    states = run(always, ScriptedExecutor(grasps=[True] * 3, lifts=[outcome] * 3))
    assert states[-1] is PickState.FAILED and why in always.reason and always.grasp_retries == 2


def test_executor_refusal_and_abort_fail_with_the_reason() -> None:
    fsm = PickPlaceFsm(PICK, PLACE)
    action = fsm.step(PickObservation(None, 0.0, error="IK: target 0.71 m from the shoulder"))
    assert action.state is PickState.FAILED and action.new
    assert fsm.reason == "move_above_pick: IK: target 0.71 m from the shoulder"
    other = PickPlaceFsm(PICK, PLACE)
    assert other.abort("route cancelled").state is PickState.FAILED and other.reason == "route cancelled"


def test_gripper_that_does_not_open_fails_instead_of_descending() -> None:
    fsm = PickPlaceFsm(PICK, PLACE)
    action = fsm.step(PickObservation(fsm.action().command_id, 0.01))
    assert action.state is PickState.FAILED and "did not open" in action.reason


def test_invalid_targets_and_config_are_refused() -> None:
    with pytest.raises(ValueError):
        PickPlaceFsm(np.array([0.4, 0.0]), PLACE)
    with pytest.raises(ValueError):
        PickPlaceFsm(PICK, np.array([np.nan, 0.0, 0.1]))
    with pytest.raises(ValueError):
        PickConfig(closed_width_m=0.04, open_width_m=0.03)
