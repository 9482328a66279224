"""A registration move waits out a program the driver paused (the operator's heartbeat
lapsed on a loaded host or a link's hiccup) and goes on when it resumes; one the driver
aborts after its grace fails the run with the driver's reason."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from common.keys import Keys
from common.messages import ProgramStatus, Reply
from common.node import Node
from common.zenoh_session import ZenohConfig, open_session
from local_site.registration.service import RegistrationConfig, RegistrationService, RunFailed
from tests.integration.test_fuzz_local_handlers import Q0, arm_state


@dataclass
class ScriptedDriver:
    """A program's statuses over time, as the driver would report them."""

    script: list[tuple[float, str, str]]  # (seconds after the request, state, reason)
    arm_state: object = field(default_factory=lambda: arm_state(Q0))
    started_s: float = 0.0

    def run_program(self, _t: np.ndarray, _q: np.ndarray) -> tuple[str, Reply]:
        self.started_s = time.monotonic()
        return "p1", Reply(ok=True, reason="accepted")

    def wait_program(self, program_id: str, timeout_s: float) -> ProgramStatus | None:
        time.sleep(timeout_s)
        age = time.monotonic() - self.started_s
        now = [(state, reason) for at, state, reason in self.script if at <= age]
        return ProgramStatus(program_id=program_id, state=now[-1][0], progress=0.5, reason=now[-1][1]) if now else None


@pytest.fixture
def service() -> Iterator[RegistrationService]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(f"regmoves{time.time_ns() % 10**9}"), site="local", name="registration") as node,
    ):
        yield RegistrationService(node, RegistrationConfig(min_move_s=0.2, move_timeout_s=0.5))


def test_a_paused_move_is_waited_out_and_goes_on_when_it_resumes(service: RegistrationService) -> None:
    # 0.2 s move + 0.5 s timeout: a 1.5 s pause outlasts the deadline unless the pause moves it.
    service.robot = ScriptedDriver(
        [(0.0, "running", ""), (0.1, "paused", "operator silent: holding"), (1.6, "running", ""), (1.8, "done", "")]
    )
    service._move(Q0, threading.Event())  # no RunFailed


def test_a_move_the_driver_aborts_after_its_grace_fails_with_the_reason(service: RegistrationService) -> None:
    service.robot = ScriptedDriver(
        [(0.0, "running", ""), (0.1, "paused", "operator silent: holding"), (0.8, "aborted", "operator gone > 3000 ms")]
    )
    with pytest.raises(RunFailed, match="aborted: operator gone"):
        service._move(Q0, threading.Event())
