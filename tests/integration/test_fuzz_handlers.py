"""Fuzzing the remote site's request and command handlers with well-typed, hostile values.

The decoders refuse what is malformed (``test_fuzz_decoders``); what they let through is
well-typed but may still be hostile: huge or negative times, targets far outside the
joint limits, absurd speeds, unknown commands, empty ids. Each message hypothesis makes
goes through the real encode/decode, then straight to the real handler of a real driver
(MuJoCo physics) and base service, with the physics stepped in between: no handler
raises, every request gets a Reply (a refusal with its reason), and the arm's reference
never leaves the joint position and velocity limits, nor the base its speed limits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.keys import Keys
from common.messages import BaseRoute, GripperCommand, JointTarget, JointTrajectory, Message, Reply, StopRequest, Twist
from common.node import Node
from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S
from common.zenoh_session import ZenohConfig, open_session
from remote_site.base import BaseConfig, BaseService
from remote_site.driver import Driver, DriverConfig
from tests.fuzzing import floats, over_the_wire, typed


class Robot:
    def __init__(self, node: Node) -> None:
        self.driver = Driver(node, DriverConfig())
        self.base = BaseService(node, BaseConfig())
        self.references: list[np.ndarray] = []
        self.now_s = time.monotonic()
        set_reference = self.driver.sim.arm_reference

        def spy(q_rad: np.ndarray) -> None:  # records what the joints are told to follow
            self.references.append(np.array(q_rad, dtype=float))
            set_reference(q_rad)

        self.driver.sim.arm_reference = spy  # type: ignore[method-assign]

    def run(self, steps: int) -> None:
        """Physics time runs ahead of the wall clock here (steps take microseconds)."""
        dt = self.driver.sim.model.opt.timestep
        for i in range(steps):
            self.now_s = max(self.now_s + dt, time.monotonic())  # never backwards
            self.driver.step(self.now_s, dt)
            if i % 5 == 0:
                self.base.tick(5 * dt)


@pytest.fixture(scope="module")
def robot() -> Iterator[Robot]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys("fuzzbot"), site="remote", name="fuzz") as node,
    ):
        yield Robot(node)


@st.composite
def programs(draw: st.DrawFn) -> JointTrajectory:
    """Programs the decoder accepts (times increase, one row per time) with hostile values."""
    n = draw(st.integers(1, 12))
    steps = draw(hnp.arrays(np.float64, n, elements=st.floats(1e-6, 1e6)))
    positions = draw(hnp.arrays(np.float64, (n, 5), elements=floats))
    return JointTrajectory(
        program_id=draw(st.text(min_size=1, max_size=128)),
        time_from_start_s=np.cumsum(steps),
        position_rad=positions,
        ttl_ms=draw(st.floats(0.0, 60_000.0)),
    )


@st.composite
def routes(draw: st.DrawFn) -> BaseRoute:
    n = draw(st.integers(2, 10))
    return BaseRoute(
        route_id=draw(st.text(min_size=1, max_size=64)),
        op=draw(st.sampled_from(["follow", "cancel"])),
        waypoints_xy_m=draw(hnp.arrays(np.float64, (n, 2), elements=floats)),
        headings_rad=draw(hnp.arrays(np.float64, n - 1, elements=floats)),
        has_goal_yaw=draw(st.booleans()),
        goal_yaw_rad=draw(floats),
        ttl_ms=draw(st.floats(0.0, 60_000.0)),
    )


HANDLED = (JointTarget, JointTrajectory, GripperCommand, StopRequest, Twist, BaseRoute)
_action = st.one_of(
    *(typed(cls) for cls in HANDLED),
    programs(),
    routes(),
    st.builds(GripperCommand, command=st.sampled_from(["open", "close"]), ttl_ms=st.floats(0.0, 60_000.0)),
)


def dispatch(robot: Robot, msg: Message) -> Reply | None:
    d, b = robot.driver, robot.base
    handler = {
        JointTarget: d.on_target,
        JointTrajectory: d.on_program,
        GripperCommand: d.on_gripper,
        Twist: b.on_cmd_vel,
        BaseRoute: b.on_route,
    }.get(type(msg))
    if isinstance(msg, StopRequest):
        replies = [d.on_stop(msg), b.on_stop(msg)]
        assert all(isinstance(r, Reply) and r.ok for r in replies)
        return replies[0]
    return handler(msg)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(actions=st.lists(_action, min_size=1, max_size=6))
def test_hostile_but_well_typed_commands_never_break_a_handler_or_a_limit(robot: Robot, actions: list[Message]) -> None:
    robot.references.clear()
    for action in actions:
        msg = over_the_wire(action)
        if msg is None:
            continue  # the decoder's job, fuzzed elsewhere
        reply = dispatch(robot, msg)
        if isinstance(msg, (JointTrajectory, GripperCommand, BaseRoute)):
            assert isinstance(reply, Reply) and len(reply.reason) > 0
        robot.run(50)
    dt = robot.driver.sim.model.opt.timestep
    for q in robot.references:
        assert np.all(q >= ARM_LIMITS_RAD[:, 0] - 1e-9) and np.all(q <= ARM_LIMITS_RAD[:, 1] + 1e-9), q
    for a, b in zip(robot.references, robot.references[1:]):
        assert np.all(np.abs(b - a) <= ARM_VELOCITY_LIMIT_RAD_S * dt * 1.01 + 1e-9), (a, b)
    applied = robot.base._applied
    limits = robot.base.config.limits
    assert math.hypot(applied[0], applied[1]) <= limits.max_linear_m_s + 1e-9
    assert abs(applied[2]) <= limits.max_angular_rad_s + 1e-9
