"""Fuzzing the local site's request handlers with well-typed, hostile values.

The decoders refuse what is malformed (``test_fuzz_decoders``); this goes past them, as
``test_fuzz_handlers`` does for the remote site. The real teaching, planning and
registration services are built in-process on a Zenoh peer session (no robot answers),
given what they need to reach their deep code (a registered camera with depth frames of a
table, an arm state, a perceived pick-and-place world), and each message hypothesis makes
goes through the real encode/decode, then straight to the real handler: no handler raises,
every request gets a Reply with a reason, and a refused request changes nothing (the taught
path, the plan, the registration run). The long run drives the same properties harder:

    python -m tests.integration.test_fuzz_local_handlers --per-handler 10000 [--seed N]

runs until each handler has answered ``--per-handler`` messages (past the decoder) and
prints per handler how many messages were sent, refused by the decoder, accepted and
refused by the handler (and the most common reasons); any failure fails the run.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.camera_model import intrinsics_from_fovy
from common.keys import Keys
from common.messages import (
    PATH_EDITS,
    ROUTE_EDIT_OPS,
    TASK_OPS,
    TEACH_COMMANDS,
    ArmState,
    ImuAttitude,
    Message,
    ObjectList,
    PathEdit,
    RegistrationRequest,
    Reply,
    TaskRequest,
    TeachCommand,
)
from common.node import Node
from common.robot_model import ARM_LIMITS_RAD
from common.zenoh_session import ZenohConfig, open_session
from local_site.planning.service import PlanningConfig, PlanningService
from local_site.registration.service import RegistrationConfig, RegistrationService
from local_site.rgbd_stream import RgbdFrame
from local_site.teaching import program_io
from local_site.teaching.service import TeachingConfig, TeachingService
from local_site.teaching.taught_path import TaughtPath, TaughtPoint
from tests.fuzzing import floats, over_the_wire, typed

SETTINGS = dict(
    deadline=None,
    database=None,
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ],
)
# key -> outcome -> count: "sent", "decoder" (refused before the handler), "accepted", "refused"
COUNTS: defaultdict[str, Counter[str]] = defaultdict(Counter)
REASONS: defaultdict[str, Counter[str]] = defaultdict(Counter)


def _counted(key: str, reply: Reply | None) -> None:
    COUNTS[key]["sent"] += 1
    if reply is None:
        COUNTS[key]["decoder"] += 1
        return
    COUNTS[key]["accepted" if reply.ok else "refused"] += 1
    gist = re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "#", reply.reason)[:60]  # the reason without its numbers
    REASONS[key][("ok: " if reply.ok else "refused: ") + gist] += 1


def _answered(reply: object) -> Reply:
    assert isinstance(reply, Reply), f"a handler answered {reply!r}"
    assert reply.reason.strip(), f"a reply without a reason: {reply}"
    return reply


# --- the services, in-process ------------------------------------------------------------

INTR = intrinsics_from_fovy(640, 480, 58.0)
Q0 = np.array([0.0, -0.5, 1.0, 0.8, 0.0])


def camera_above_table() -> np.ndarray:
    """base_from_camera: 0.7 m above the base frame's origin plane, 0.45 m ahead, looking down."""
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # OpenCV x, y, z in base
    pose[:3, 3] = [0.45, 0.0, 0.7]
    return pose


def table_frames(n: int) -> list[RgbdFrame]:
    """The table top (z = 0.11 m) 0.59 m below the camera, a 4 cm block on it, a strip with no
    depth readings on the left, and a little depth noise."""
    depth = np.full((INTR.height, INTR.width), 0.59)
    depth[200:280, 300:400] = 0.55
    depth[:, :40] = 0.0
    frames = []
    for i in range(n):
        noisy = np.where(depth > 0, depth + np.random.default_rng(i).normal(0.0, 0.0005, depth.shape), 0.0)
        frames.append(
            RgbdFrame(
                "main",
                i,
                0.1 * i,
                i,
                i,
                np.zeros((INTR.height, INTR.width, 3), np.uint8),
                noisy.astype(np.float32),
                INTR,
            )
        )
    return frames


def arm_state(q: np.ndarray, mode: str = "hold") -> ArmState:
    q = np.asarray(q, float)
    return ArmState(
        sim_time_s=0.0,
        position_rad=q,
        velocity_rad_s=np.zeros(5),
        target_rad=q,
        gripper_width_m=0.0,
        gripper_target_m=0.0,
        ee_position_in_base_m=np.zeros(3),
        ee_quat_in_base_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        mode=mode,
        program_id="p" if mode == "program" else "",
    )


@dataclass
class Teaching:
    svc: TeachingService
    files_dir: Path
    seeds: list[TaughtPoint]

    def reset(self, points: int) -> None:
        """A fresh path of the first ``points`` seed points (the path grows no further than the example)."""
        with self.svc._lock:
            self.svc.path = TaughtPath(tuple(self.seeds[:points]), self.svc.path.revision + 1)
            self.svc.planned, self.svc.speed_scale = None, 1.0


@dataclass
class Planning:
    svc: PlanningService
    ids: list[int]
    box_id: int


@dataclass
class Registration:
    svc: RegistrationService


@dataclass
class Local:
    teaching: Teaching
    planning: Planning
    registration: Registration


@contextmanager
def local_services(root: Path) -> Iterator[Local]:
    """The three services on one peer session (a robot name of their own), ready to fuzz."""
    from remote_site import scenario_world as sw
    from tests.unit.local_site.planning.test_planning_service import seen

    with ExitStack() as stack:
        session = stack.enter_context(open_session(ZenohConfig(mode="peer")))
        keys = Keys(f"fuzzlocal{int(time.time() * 1000) % 10**8}")
        nodes = {
            name: stack.enter_context(Node(session, keys=keys, site="local", name=name))
            for name in ("teaching", "planning", "registration")
        }
        files = root / "files"
        (files / "dir").mkdir(parents=True)
        teach = TeachingService(nodes["teaching"], TeachingConfig(files_dir=str(files)))
        view = teach.views["main"]
        view.base_from_camera = camera_above_table()
        view.recent.extend(table_frames(3))
        teach.robot._on_arm_state(arm_state(Q0))
        # a fresh attitude: calibrate_imu answers at once (without one it waits 2 s for the device)
        teach.on_imu(ImuAttitude(quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), stale=False, age_ms=5.0))
        pixels = ((350, 240), (200, 240), (320, 150), (450, 300), (250, 330))
        seeds = [teach.point_at_click("main", u, v) for u, v in pixels]
        saved = program_io.SavedPath(
            np.array([p.position_m for p in seeds]), np.array([p.quat_wxyz for p in seeds]), 1.0
        )
        program_io.save_json(files / "good.json", saved)
        program_io.export_xml(files / "good.xml", saved)
        (files / "bad.json").write_text('{"schema": "farside.taught_path", "points": [NaN]}')
        (files / "bad.xml").write_text('<!DOCTYPE x [<!ENTITY a "b">]><trajectory>&a;</trajectory>')

        plan = PlanningService(nodes["planning"], PlanningConfig())
        scene = seen(sw.WorldSpec("easy", 3, 2))
        positions = np.vstack([scene["tops"], scene["box"][None]])
        ids = [3, 5, 8][: len(scene["tops"])] + [11]
        plan.grid = scene["grid"]
        labels = ["red", "yellow", "green"][: len(ids) - 1] + ["box"]
        plan.objects = ObjectList(
            camera="overhead",
            ids=ids,
            labels=labels,
            positions_in_world_m=positions,
            positions_in_base_m=positions,
            hits=[30] * len(ids),
            yaws_rad=np.array([0.0] * (len(ids) - 1) + [scene["box_yaw"]]),
        )

        reg = RegistrationService(nodes["registration"], RegistrationConfig())
        yield Local(Teaching(teach, files, seeds), Planning(plan, ids[:-1], ids[-1]), Registration(reg))
        plan._task_stop.set()


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Local]:
    with local_services(tmp_path_factory.mktemp("fuzz_local")) as services:
        yield services


# --- teaching ------------------------------------------------------------------------------

FILE_PATHS = [
    "good.json",
    "good.xml",
    "bad.json",
    "bad.xml",
    "new.json",
    "new.xml",
    "dir/new.json",
    "../x",
    "../../x.json",
    "/etc/passwd",
    "/tmp/x.json",
    "a" * 1000,
    "a" * 255 + ".json",
    "",
    "dir/",
    "dir",
    ".",
    "..",
    "a/../../b",
    "good.json/..",
    "nul\x00.json",
    "~/x",
    "files/../../x.json",
    "\\..\\x",
    "é☃.json",
]
_pixel = st.one_of(
    st.floats(-50.0, 700.0),
    st.sampled_from([-0.5, -0.51, 0.0, 239.5, 319.5, 479.49, 479.5, 639.49, 639.5, 5e-324, 1e300, -1e300]),
    floats,
)
_index = st.one_of(st.integers(-3, 10), st.sampled_from([-(2**63) + 1, 2**63 - 1, 200, 201]))


@st.composite
def _orders(draw: st.DrawFn) -> list[int]:
    if draw(st.booleans()):
        return draw(st.permutations(list(range(draw(st.integers(0, 8))))))
    return draw(st.lists(_index, max_size=10))


path_edits = st.builds(
    PathEdit,
    op=st.sampled_from(PATH_EDITS),
    camera=st.sampled_from(["main", "main", "main", "side", "", "x" * 64]),
    u=_pixel,
    v=_pixel,
    index=_index,
    order=_orders(),
)
teach_commands = st.builds(
    TeachCommand,
    command=st.sampled_from(TEACH_COMMANDS),
    path=st.one_of(st.sampled_from(FILE_PATHS), st.text(max_size=1024)),
)
teaching_messages = st.one_of(typed(PathEdit), typed(TeachCommand), *[path_edits, teach_commands] * 3)


def check_teaching(t: Teaching, msg: Message) -> None:
    svc = t.svc
    wire = over_the_wire(msg)
    key = "teaching.on_edit" if isinstance(msg, PathEdit) else "teaching.on_command"
    if wire is None:
        _counted(key, None)
        return
    before, speed = svc.path, svc.speed_scale
    started = time.monotonic()
    reply = _answered(svc.on_edit(wire) if isinstance(wire, PathEdit) else svc.on_command(wire))
    _counted(key, reply)
    assert time.monotonic() - started < 60.0, f"{wire} took {time.monotonic() - started:.1f} s"  # no hang (a loaded CI)
    svc.yaw_offset = None  # never calibrated for long: attitude teaching (its own thread, for ever) is always refused
    assert not svc._teaching.is_set()
    if not reply.ok:
        assert svc.path is before and svc.path.revision == before.revision and svc.speed_scale == speed, reply.reason
        return
    if isinstance(wire, PathEdit) or wire.command in ("load", "import_xml"):
        assert svc.path.revision == before.revision + 1, reply.reason
    else:
        assert svc.path is before, reply.reason
    if isinstance(wire, TeachCommand) and wire.command in ("save", "export_xml", "load", "import_xml"):
        assert (t.files_dir / wire.path).resolve().is_relative_to(t.files_dir.resolve()), wire.path
    assert len(svc.path) <= 200


def teaching_property(t: Teaching, points: int, messages: list[Message]) -> None:
    t.reset(points)
    for msg in messages:
        check_teaching(t, msg)
    assert {p.name for p in t.files_dir.parent.iterdir()} == {"files"}, "a file was written outside files_dir"


@settings(max_examples=200, **SETTINGS)
@given(points=st.integers(0, 5), messages=st.lists(teaching_messages, min_size=1, max_size=6))
def test_teaching_handlers_never_break_and_refusals_change_nothing(
    local: Local, points: int, messages: list[Message]
) -> None:
    teaching_property(local.teaching, points, messages)


def test_hostile_file_paths_are_refused_with_a_reason(local: Local) -> None:
    t = local.teaching
    t.reset(3)
    for path in ("../x", "/etc/passwd", "../../x.json", "a/../../b", "", "a" * 1000):
        for command in ("save", "export_xml", "load", "import_xml"):
            before = t.svc.path
            reply = _answered(t.svc.on_command(TeachCommand(command=command, path=path)))
            assert not reply.ok and t.svc.path is before, (command, path, reply.reason)
    assert {p.name for p in t.files_dir.parent.iterdir()} == {"files"}


# --- planning ------------------------------------------------------------------------------

CURRENT = "<the current plan>"  # replaced by the service's plan id when sent


@st.composite
def task_requests(draw: st.DrawFn, ids: list[int], box_id: int) -> TaskRequest:
    known = st.sampled_from([*ids, box_id])
    some_id = st.one_of(known, known, st.sampled_from([-1, 0, 99, 2**63 - 1, -(2**63) + 1]))
    in_map = hnp.arrays(np.float64, 2, elements=st.floats(-0.8, 3.5))
    far = hnp.arrays(np.float64, 2, elements=st.sampled_from([-1e300, 1e300, -50.0, 50.0, 1e9, 0.0]))
    odd = hnp.arrays(np.float64, st.sampled_from([0, 1, 3]), elements=floats)
    selection = st.one_of(
        st.lists(st.sampled_from(ids), min_size=1, max_size=len(ids), unique=True),  # often feasible
        st.lists(some_id, max_size=5, unique=draw(st.booleans())),
    )
    return TaskRequest(
        op=draw(st.sampled_from((*TASK_OPS, "plan", "edit"))),
        object_ids=draw(selection),
        box_id=draw(st.one_of(st.just(box_id), st.just(box_id), some_id)),
        algorithm=draw(st.sampled_from(["astar", "dijkstra"])),
        plan_id=draw(st.one_of(st.just(CURRENT), st.just(CURRENT), st.sampled_from(["", "nope", "x" * 64]))),
        edit_op=draw(st.sampled_from((*ROUTE_EDIT_OPS * 3, "", "teleport"))),
        index=draw(st.one_of(st.integers(0, 2), _index)),
        xy_m=draw(st.one_of(in_map, in_map, in_map, far, odd)),
    )


def check_planning(p: Planning, msg: TaskRequest, cancel_early: bool = False) -> None:
    svc = p.svc
    if msg.plan_id == CURRENT:
        msg.plan_id = svc.plan.plan_id if svc.plan is not None else ""
    wire = over_the_wire(msg)
    if wire is None:
        _counted("planning.on_task", None)
        return
    plan, task = svc.plan, svc._task
    revision = plan.revision if plan is not None else None
    reply = _answered(svc.on_task(wire))
    _counted("planning.on_task", reply)
    if svc._task is not task:  # a confirmed task: it asks the absent base to drive, and must end with why
        assert reply.ok and wire.op == "confirm", reply
        if cancel_early:
            _answered(svc.on_task(TaskRequest(op="cancel")))
        svc._task.join(15.0)
        assert not svc._task.is_alive(), "the task hangs without a base"
        assert svc.status.state in ("failed", "cancelled") and svc.status.reason, svc.status
    if not reply.ok:
        assert svc.plan is plan and svc._task is task, reply.reason
        assert (plan.revision if plan is not None else None) == revision
    elif wire.op in ("plan", "edit"):
        assert svc.plan is not None and reply.request_id == svc.plan.plan_id
        assert svc.plan is not plan if wire.op == "plan" else svc.plan.revision == revision + 1


def planning_property(p: Planning, messages: list[tuple[TaskRequest, bool]]) -> None:
    for msg, cancel_early in messages:
        check_planning(p, msg, cancel_early)


def planning_messages(p: Planning) -> st.SearchStrategy[list[tuple[TaskRequest, bool]]]:
    targeted = task_requests(p.ids, p.box_id)
    return st.lists(st.tuples(st.one_of(typed(TaskRequest), targeted, targeted), st.booleans()), min_size=1, max_size=4)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_planning_handler_never_breaks_and_refusals_change_nothing(local: Local, data: st.DataObject) -> None:
    planning_property(local.planning, data.draw(planning_messages(local.planning)))


def test_a_confirmed_task_without_a_base_fails_with_the_reason(local: Local) -> None:
    p = local.planning
    check_planning(p, TaskRequest(op="plan", object_ids=p.ids[:1], box_id=p.box_id))
    assert p.svc.plan is not None and p.svc.plan.object_ids == p.ids[:1]
    check_planning(p, TaskRequest(op="confirm", plan_id=p.svc.plan.plan_id))
    assert p.svc.status.state == "failed" and "base" in p.svc.status.reason


# --- registration --------------------------------------------------------------------------

_limits = st.tuples(*(st.floats(lo - 0.02, hi + 0.02) for lo, hi in ARM_LIMITS_RAD))
arm_states = st.one_of(
    st.none(),
    typed(ArmState),
    st.builds(arm_state, st.builds(np.array, _limits), st.sampled_from(["hold", "hold", "streaming", "program", ""])),
    st.builds(
        arm_state, hnp.arrays(np.float64, 5, elements=st.one_of(floats, st.sampled_from([1e3, 1e6, -1e6, 1e300])))
    ),
)
_cameras = st.lists(st.sampled_from(["main", "main", "side", "", "main "]), max_size=4)
registration_requests = st.one_of(typed(RegistrationRequest), st.builds(RegistrationRequest, cameras=_cameras))


def check_registration(r: Registration, state: ArmState | None, msg: RegistrationRequest, busy: bool) -> None:
    svc = r.svc
    svc.robot.arm_state = None if state is None else over_the_wire(state)  # what the robot would have sent
    svc._pending = ("an earlier run", ["main"]) if busy else None
    pending = svc._pending
    wire = over_the_wire(msg)
    if wire is None:
        _counted("registration.on_request", None)
        return
    started = time.monotonic()
    reply = _answered(svc.on_request(wire))
    _counted("registration.on_request", reply)
    assert time.monotonic() - started < 60.0, f"{state} took {time.monotonic() - started:.1f} s"
    assert svc._running is None and svc.runs == 0
    if reply.ok:
        run_id, cameras = svc._pending
        assert not busy and reply.request_id == run_id and set(cameras) <= set(svc.config.cameras) and cameras
        assert svc.robot.arm_state.mode != "program" and svc._wake.is_set()
    else:
        assert svc._pending is pending, reply.reason
    svc._pending = None  # no run loop here: the next request finds the service idle
    svc._wake.clear()


@settings(max_examples=200, **SETTINGS)
@given(state=arm_states, msg=registration_requests, busy=st.booleans())
def test_registration_handler_never_breaks_and_refusals_start_nothing(
    local: Local, state: ArmState | None, msg: RegistrationRequest, busy: bool
) -> None:
    check_registration(local.registration, state, msg, busy)


def test_an_arm_state_far_outside_the_joint_limits_is_refused_at_once(local: Local) -> None:
    """Found by the fuzzing: the clearance check walked 0.02 rad steps from such a pose
    (4 s from 1000 rad, hours from 1e6, a MemoryError from 1e300) on the Zenoh thread."""
    for q in ([0.0, 0.0, 0.0, 0.0, 1e6], [0.0, 0.0, 0.0, 0.0, 1e300], [1e3, 0.0, 0.0, 0.0, 0.0]):
        started = time.monotonic()
        check_registration(
            local.registration, arm_state(np.array(q)), RegistrationRequest(cameras=["main"]), busy=False
        )
        assert time.monotonic() - started < 1.0
    svc = local.registration.svc
    svc.robot.arm_state = arm_state(np.array([0.0, 0.0, 0.0, 0.0, 1e6]))
    reply = svc.on_request(RegistrationRequest(cameras=["main"]))
    assert not reply.ok and "outside their limits" in reply.reason and svc._pending is None
    svc.robot.arm_state = arm_state(Q0)
    reply = svc.on_request(RegistrationRequest(cameras=["main"]))
    assert reply.ok, reply.reason  # a pose inside the limits still registers
    svc._pending = None
    svc._wake.clear()


# --- the long run --------------------------------------------------------------------------


def long_run(per_handler: int, seed: int, only: tuple[str, ...] = ()) -> dict[str, Any]:
    """Drive every property until each handler key has met ``per_handler`` messages
    (``only``: the services to fuzz, default all; Ctrl-C ends the run with what it has)."""
    from tests.unit.local_site.console.test_console_inbound import check_parse, console_requests

    report: dict[str, Any] = {"per_handler": per_handler, "seed": seed, "failures": []}
    start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, local_services(Path(tmp)) as services:

        def run(keys: tuple[str, ...], examples_per_round: int, prop: Any, **strategies: st.SearchStrategy) -> None:
            if only and keys[0].split(".")[0] not in only:
                return
            rounds, began = 0, time.monotonic()
            while min(COUNTS[k]["accepted"] + COUNTS[k]["refused"] for k in keys) < per_handler:  # past the decoder
                rounds += 1
                test = settings(max_examples=examples_per_round, phases=[Phase.generate, Phase.shrink], **SETTINGS)(
                    given(**strategies)(prop)
                )
                try:
                    hypothesis_seed(seed + rounds)(test)()
                except Exception as exc:  # a failure of a property: reported, and the run fails
                    report["failures"].append(f"{keys}: {type(exc).__name__}: {exc}"[:2000])
                    break
                except KeyboardInterrupt:
                    report["interrupted"] = list(keys)
                    break
            for k in keys:
                COUNTS[k]["duration_s"] = round(time.monotonic() - began)

        run(
            ("teaching.on_edit", "teaching.on_command"),
            1000,
            lambda points, messages: teaching_property(services.teaching, points, messages),
            points=st.integers(0, 5),
            messages=st.lists(teaching_messages, min_size=1, max_size=6),
        )
        run(
            ("registration.on_request",),
            2000,
            lambda state, msg, busy: check_registration(services.registration, state, msg, busy),
            state=arm_states,
            msg=registration_requests,
            busy=st.booleans(),
        )
        run(("console.parse",), 5000, lambda text: _counted("console.parse", check_parse(text)), text=console_requests)
        run(
            ("planning.on_task",),
            500,
            lambda messages: planning_property(services.planning, messages),
            messages=planning_messages(services.planning),
        )
    report["handlers"] = {
        k: {**dict(v), "handled": v["accepted"] + v["refused"], "top_reasons": dict(REASONS[k].most_common(12))}
        for k, v in sorted(COUNTS.items())
    }
    report["duration_s"] = round(time.monotonic() - start, 1)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="long fuzz run of the local site's request handlers")
    parser.add_argument("--per-handler", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", default=[], choices=["teaching", "planning", "registration", "console"])
    args = parser.parse_args(argv)
    report = long_run(args.per_handler, args.seed, tuple(args.only))
    print(json.dumps(report, indent=2))
    return 0 if not report["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
