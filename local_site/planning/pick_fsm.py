"""The pick-and-place state machine (seed 004 III-D) as pure logic: no clocks, no I/O.

Move -> Descend -> Grasp -> Ascend -> Move -> Descend -> Release -> Ascend, then DONE. The
caller ticks ``step(observation)`` (at 20 Hz in the service) and sends the returned action;
each new command carries a fresh ``command_id`` and the FSM only moves on when the executor
reports that very id done, so a stale "motion finished" can never skip a state.

Grasp confirmation uses only the driver's gripper state: after closing, fingers that stopped
short of fully closed hold something; after the ascent they must still be apart (and, when
perception can tell, the object must have risen). A failed grasp re-opens, goes back above
the object (at its updated position if one is observed) and descends again, up to
``max_grasp_retries`` times; then FAILED with the reason. Nothing is skipped silently.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class PickState(Enum):
    MOVE_ABOVE_PICK = "move_above_pick"
    DESCEND = "descend"
    GRASP = "grasp"
    ASCEND = "ascend"
    MOVE_ABOVE_PLACE = "move_above_place"
    DESCEND_PLACE = "descend_place"
    RELEASE = "release"
    ASCEND_PLACE = "ascend_place"
    DONE = "done"
    FAILED = "failed"


class Gripper(Enum):
    OPEN = "open"
    CLOSE = "close"


@dataclass(frozen=True)
class PickConfig:
    approach_height_m: float = 0.10  # above the pick / place point for the move and ascent
    closed_width_m: float = 0.004  # finger gap at or below this = fully closed = nothing held
    open_width_m: float = 0.030  # finger gap at or above this = open enough to grasp
    max_grasp_retries: int = 2

    def __post_init__(self) -> None:
        if self.approach_height_m <= 0 or not 0 <= self.closed_width_m < self.open_width_m:
            raise ValueError("need approach_height_m > 0 and 0 <= closed_width_m < open_width_m")
        if self.max_grasp_retries < 0:
            raise ValueError("max_grasp_retries must be >= 0")


@dataclass(frozen=True)
class PickObservation:
    done_command_id: int | None  # the latest command the executor fully carried out
    gripper_width_m: float  # current gap between the fingers
    error: str | None = None  # the executor refused or failed the current command (IK, collision)
    object_lifted: bool | None = None  # perception: the object rose with the gripper; None = unknown
    object_xyz_m: np.ndarray | None = None  # perception: the object's current position, if seen


@dataclass(frozen=True, eq=False)
class PickAction:
    state: PickState
    command_id: int
    target_xyz_m: np.ndarray | None  # tool point target (frame of pick/place); None when finished
    gripper: Gripper | None  # None: leave the gripper as it is
    new: bool  # this step entered the state: send the command (re-sending is harmless)
    reason: str = ""  # why FAILED, or what the last transition was


@dataclass
class PickPlaceFsm:
    pick_xyz_m: np.ndarray
    place_xyz_m: np.ndarray
    config: PickConfig = field(default_factory=PickConfig)
    state: PickState = field(init=False, default=PickState.MOVE_ABOVE_PICK)
    grasp_retries: int = field(init=False, default=0)
    reason: str = field(init=False, default="")
    history: list[tuple[PickState, PickState, str]] = field(init=False, default_factory=list)
    _command_id: int = field(init=False, default=1)
    _new: bool = field(init=False, default=True)

    def __post_init__(self) -> None:
        for name in ("pick_xyz_m", "place_xyz_m"):
            value = np.asarray(getattr(self, name), float).reshape(-1)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be three finite numbers")
            setattr(self, name, value)

    @property
    def finished(self) -> bool:
        return self.state in (PickState.DONE, PickState.FAILED)

    def action(self) -> PickAction:
        """The command for the current state (call it once before the first observation);
        ``new`` is True only the first time a command is handed out."""
        up = np.array([0.0, 0.0, self.config.approach_height_m])
        targets = {
            PickState.MOVE_ABOVE_PICK: (self.pick_xyz_m + up, Gripper.OPEN),
            PickState.DESCEND: (self.pick_xyz_m, None),
            PickState.GRASP: (self.pick_xyz_m, Gripper.CLOSE),
            PickState.ASCEND: (self.pick_xyz_m + up, None),
            PickState.MOVE_ABOVE_PLACE: (self.place_xyz_m + up, None),
            PickState.DESCEND_PLACE: (self.place_xyz_m, None),
            PickState.RELEASE: (self.place_xyz_m, Gripper.OPEN),
            PickState.ASCEND_PLACE: (self.place_xyz_m + up, None),
        }
        target, gripper = targets.get(self.state, (None, None))
        reason = self.history[-1][2] if self.history else "start"
        new, self._new = self._new, False
        return PickAction(self.state, self._command_id, None if target is None else target.copy(), gripper, new, reason)

    def abort(self, reason: str) -> PickAction:
        """Stop now (route cancelled, commands stale, timeout seen by the caller)."""
        if not self.finished:
            self._go(PickState.FAILED, reason)
        return self.action()

    def step(self, obs: PickObservation) -> PickAction:
        if self.finished:
            return self.action()
        if obs.error:
            return self.abort(f"{self.state.value}: {obs.error}")
        if obs.done_command_id != self._command_id:
            return self.action()  # still executing the current command
        width, cfg, s = obs.gripper_width_m, self.config, self.state
        if s is PickState.MOVE_ABOVE_PICK:
            if width < cfg.open_width_m:
                return self.abort(
                    f"gripper did not open: {width * 1000:.1f} mm gap, need {cfg.open_width_m * 1000:.1f}"
                )
            self._go(PickState.DESCEND, "above the object, gripper open")
        elif s is PickState.DESCEND:
            self._go(PickState.GRASP, "at the object")
        elif s is PickState.GRASP:
            if width <= cfg.closed_width_m:
                self._retry(obs, f"fingers closed fully ({width * 1000:.1f} mm): nothing between them")
            else:
                self._go(PickState.ASCEND, f"fingers stopped at {width * 1000:.1f} mm: holding")
        elif s is PickState.ASCEND:
            if width <= cfg.closed_width_m:
                self._retry(obs, f"object slipped during the ascent: fingers at {width * 1000:.1f} mm")
            elif obs.object_lifted is False:
                self._retry(obs, "object did not rise with the gripper")
            else:
                self._go(PickState.MOVE_ABOVE_PLACE, "object lifted")
        elif s is PickState.MOVE_ABOVE_PLACE:
            if width <= cfg.closed_width_m:
                return self.abort("object dropped on the way to the place point")
            self._go(PickState.DESCEND_PLACE, "above the place point")
        elif s is PickState.DESCEND_PLACE:
            self._go(PickState.RELEASE, "at the place point")
        elif s is PickState.RELEASE:
            if width < cfg.open_width_m:
                return self.abort(f"gripper did not open to release: {width * 1000:.1f} mm gap")
            self._go(PickState.ASCEND_PLACE, "released")
        elif s is PickState.ASCEND_PLACE:
            self._go(PickState.DONE, "placed")
        return self.action()

    def _retry(self, obs: PickObservation, why: str) -> None:
        if self.grasp_retries >= self.config.max_grasp_retries:
            self._go(PickState.FAILED, f"grasp failed after {self.grasp_retries} retries: {why}")
            return
        self.grasp_retries += 1
        if obs.object_xyz_m is not None:  # the object may have been nudged: aim at where it is now
            seen = np.asarray(obs.object_xyz_m, float).reshape(-1)
            if seen.shape == (3,) and np.all(np.isfinite(seen)):
                self.pick_xyz_m = seen
        self._go(PickState.MOVE_ABOVE_PICK, f"retry {self.grasp_retries}/{self.config.max_grasp_retries}: {why}")

    def _go(self, to: PickState, why: str) -> None:
        self.history.append((self.state, to, why))
        self.state = to
        if to is PickState.FAILED:
            self.reason = why
        self._command_id += 1
        self._new = True
