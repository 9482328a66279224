"""Every farside message: exact round trips, and strict validation of what arrives.

``decode`` is the gate between the network and the services, so besides round trips the
tests feed it every kind of malformation (wrong schema/version, missing fields, wrong
types, NaN, wrong shapes, oversize values, out-of-range values, random junk) and require
a ``WireError`` with the right ``cause`` each time, never any other exception.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import time
import typing
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages as m
from common.codec import pack, unpack
from common.errors import WireError

FUZZ = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

# --- one valid instance of every message ----------------------------------------------


def _reply() -> m.Reply:
    return m.Reply(ok=False, reason="joint 3 target outside its limits", request_id="req-7")


def _arm_state() -> m.ArmState:
    return m.ArmState(
        sim_time_s=12.5,
        position_rad=np.array([0.1, -0.2, 0.3, -0.4, 0.5]),
        velocity_rad_s=np.array([0.0, 0.01, -0.02, 0.03, 0.0]),
        target_rad=np.array([0.1, -0.2, 0.3, -0.4, 0.6]),
        gripper_width_m=0.021,
        gripper_target_m=0.024,
        ee_position_in_base_m=np.array([0.3, 0.01, 0.45]),
        ee_quat_in_base_wxyz=np.array([0.7071067811865476, 0.0, 0.7071067811865476, 0.0]),
        mode="program",
        program_id="pick-1",
    )


def _joint_target() -> m.JointTarget:
    return m.JointTarget(position_rad=np.array([0.0, 0.5, -0.5, 0.25, 1.0]))


def _joint_trajectory() -> m.JointTrajectory:
    return m.JointTrajectory(
        program_id="wave",
        time_from_start_s=np.array([0.5, 1.25, 3.0]),
        position_rad=np.arange(15, dtype=float).reshape(3, 5) / 10.0,
    )


def _program_status() -> m.ProgramStatus:
    return m.ProgramStatus(program_id="wave", state="running", progress=0.25, reason="")


def _gripper_command() -> m.GripperCommand:
    return m.GripperCommand(command="close")


def _stop_request() -> m.StopRequest:
    return m.StopRequest(reason="operator pressed stop")


def _twist() -> m.Twist:
    return m.Twist(vx_m_s=0.3, vy_m_s=-0.1, wz_rad_s=0.2)


def _odometry() -> m.Odometry:
    return m.Odometry(
        sim_time_s=3.0,
        x_m=1.0,
        y_m=-0.5,
        yaw_rad=0.3,
        vx_m_s=0.2,
        vy_m_s=0.0,
        wz_rad_s=-0.1,
        commanded=np.array([0.2, 0.0, -0.1]),
    )


def _wheel_command() -> m.WheelCommand:
    return m.WheelCommand(wheel_rad_s=np.array([1.0, -1.0, 2.0, -2.0]))


def _wheel_state() -> m.WheelState:
    return m.WheelState(sim_time_s=0.75, wheel_rad_s=np.array([0.5, 0.5, 0.5, 0.5]))


def _stream_feedback() -> m.StreamFeedback:
    return m.StreamFeedback(
        camera="main",
        window_s=1.0,
        frames=28,
        frames_lost=2,
        bytes_received=6_500_000,
        latency_p50_ms=31.5,
        queue_delay_ms=3.0,
    )


def _camera_info() -> m.CameraInfo:
    return m.CameraInfo(
        camera="main", width=640, height=480, fx=525.0, fy=524.5, cx=319.5, cy=239.5, depth_scale_m=0.001
    )


def _color_frame() -> m.ColorFrame:
    return m.ColorFrame(
        camera="main",
        frame_index=42,
        sim_time_s=1.4,
        capture_ns=1_700_000_000_000_000_000,
        jpeg=b"\xff\xd8\xff\xe0fakejpeg\xff\xd9",
    )


def _keyframe_request() -> m.KeyframeRequest:
    return m.KeyframeRequest(camera="main", reason="joined")


def _depth_frame() -> m.DepthFrame:
    return m.DepthFrame(
        camera="wrist", frame_index=7, sim_time_s=0.2, capture_ns=123, codec="png", data=b"\x89PNG\r\n\x1a\nfake"
    )


def _sim_world() -> m.SimWorld:
    return m.SimWorld(sim_time_s=4.0, qpos=np.linspace(-1.0, 1.0, 17), realtime_factor=0.98)


def _sim_truth() -> m.SimTruth:
    return m.SimTruth(
        sim_time_s=4.0,
        base_pose=np.array([0.5, 0.25, 1.0]),
        body_names=["base_link", "cube"],
        body_positions_m=np.array([[0.5, 0.25, 0.0], [1.0, 0.0, 0.02]]),
        body_quats_wxyz=np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]),
        camera_names=["main"],
        world_from_cameras=np.eye(4)[None, :, :].copy(),
        camera_fovy_deg=np.array([45.0]),
        box_names=["table", "workpiece"],
        world_from_boxes=np.stack([np.eye(4), np.eye(4)]),
        box_half_sizes_m=np.array([[0.4, 0.3, 0.02], [0.02, 0.02, 0.02]]),
        robot_obstacle_contacts=2,
    )


def _imu_attitude() -> m.ImuAttitude:
    c = math.cos(math.pi / 4)
    return m.ImuAttitude(quat_wxyz=np.array([c, 0.0, 0.0, c]), stale=False, age_ms=12.5, source="udpin:0.0.0.0:14550")


def _operator_heartbeat() -> m.OperatorHeartbeat:
    return m.OperatorHeartbeat(period_ms=50.0)


def _imu_buttons() -> m.ImuButtons:
    return m.ImuButtons(held=["start"], pressed=["faster", "stop"])


def _registration_request() -> m.RegistrationRequest:
    return m.RegistrationRequest(cameras=["main", "wrist"])


def _registration_result() -> m.RegistrationResult:
    base_from_camera = np.eye(4)
    base_from_camera[:3, 3] = [0.8, -0.4, 0.6]
    return m.RegistrationResult(
        camera="main",
        ok=True,
        reason="",
        base_from_camera=base_from_camera,
        marker_in_base_m=np.array([[0.3, 0.0, 0.4], [0.25, 0.1, 0.35], [0.2, -0.1, 0.5]]),
        marker_in_camera_m=np.array([[0.1, 0.0, 1.0], [0.05, 0.1, 1.1], [0.0, -0.1, 0.9]]),
        residuals_mm=np.array([1.5, 0.75, 12.0]),
        inliers=np.array([True, True, False]),
        rms_mm=1.2,
        sim_time_s=5.0,
    )


def _path_edit() -> m.PathEdit:
    return m.PathEdit(op="reorder", camera="main", u=320.5, v=200.25, index=2, order=[2, 0, 1])


def _taught_path() -> m.TaughtPath:
    return m.TaughtPath(
        revision=4,
        positions_m=np.array([[0.3, 0.0, 0.2], [0.35, 0.1, 0.25]]),
        quats_wxyz=np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
        attitude_residual_deg=np.array([0.0, 3.5]),
        speed_scale=0.5,
        status="2 points",
    )


def _teach_command() -> m.TeachCommand:
    return m.TeachCommand(command="save", path="/tmp/taught.json")


def _service_health() -> m.ServiceHealth:
    return m.ServiceHealth(
        site="remote",
        service="driver",
        rejected={"farside/youbot/arm/target: shape": 3},
        stats={"state_hz": 99.8, "lag_ms": 1.0},
    )


def _base_route() -> m.BaseRoute:
    return m.BaseRoute(
        route_id="r-1",
        waypoints_xy_m=np.array([[0.0, 0.0], [1.0, 0.5]]),
        headings_rad=np.array([0.3]),
        has_goal_yaw=True,
        goal_yaw_rad=0.1,
        ttl_ms=2000.0,
    )


def _route_status() -> m.RouteStatus:
    return m.RouteStatus(route_id="r-1", state="following", segment=0, remaining_m=1.1, reason="")


def _object_list() -> m.ObjectList:
    return m.ObjectList(
        camera="overhead",
        frame_sim_time_s=1.5,
        ids=[1, 2],
        labels=["red", "box"],
        positions_in_world_m=np.array([[2.9, 0.1, 0.06], [3.0, 0.2, 0.01]]),
        positions_in_base_m=np.array([[0.4, 0.1, 0.06], [0.4, -0.1, 0.01]]),
        hits=[3, 4],
        yaws_rad=np.array([0.0, 1.2]),
        position_std_m=np.array([0.004, 0.002]),
    )


def _base_pose() -> m.BasePose:
    return m.BasePose(
        camera="overhead",
        sim_time_s=12.5,
        ok=True,
        x_m=1.2,
        y_m=-0.3,
        yaw_rad=0.4,
        length_m=0.58,
        width_m=0.38,
        fill=0.8,
    )


def _floor_calibration() -> m.FloorCalibration:
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = [1.2, 0.0, 3.2]
    return m.FloorCalibration(
        camera="overhead",
        world_from_camera=world_from_camera,
        floor_from_image=np.eye(3),
        rms_px=0.4,
        marker_px=np.array([[10.0, 20.0], [600.0, 20.0], [600.0, 460.0], [10.0, 460.0]]),
    )


def _task_request() -> m.TaskRequest:
    return m.TaskRequest(op="edit", plan_id="p-1", edit_op="insert", index=0, xy_m=np.array([0.5, 0.5]))


def _planned_route() -> m.PlannedRoute:
    return m.PlannedRoute(
        plan_id="p-1",
        algorithm="astar",
        waypoints_xy_m=np.array([[0.0, 0.0], [2.5, 0.3]]),
        headings_rad=np.array([0.1]),
        via_xy_m=np.array([[1.0, 0.5]]),
        stand_xy_m=np.array([2.5, 0.3]),
        stand_yaw_rad=0.2,
        length_m=2.52,
        min_clearance_m=0.2,
        revision=1,
    )


def _task_status() -> m.TaskStatus:
    return m.TaskStatus(
        plan_id="p-1",
        state="picking",
        objects_total=3,
        objects_placed=1,
        grasp_retries=0,
        replans=1,
        path_length_m=2.5,
        reason="",
    )


def _control_request() -> m.ControlRequest:
    return m.ControlRequest(op="claim", holder="cli:alice", ttl_ms=2000.0)


def _control_state() -> m.ControlState:
    return m.ControlState(holder="console:operator-1:page1", held_s=3.5, timeout_ms=2000.0, refused=2)


FACTORIES: dict[type[m.Message], Callable[[], m.Message]] = {
    m.Reply: _reply,
    m.ArmState: _arm_state,
    m.JointTarget: _joint_target,
    m.JointTrajectory: _joint_trajectory,
    m.ProgramStatus: _program_status,
    m.GripperCommand: _gripper_command,
    m.StopRequest: _stop_request,
    m.Twist: _twist,
    m.Odometry: _odometry,
    m.WheelCommand: _wheel_command,
    m.WheelState: _wheel_state,
    m.CameraInfo: _camera_info,
    m.StreamFeedback: _stream_feedback,
    m.ColorFrame: _color_frame,
    m.DepthFrame: _depth_frame,
    m.KeyframeRequest: _keyframe_request,
    m.SimWorld: _sim_world,
    m.SimTruth: _sim_truth,
    m.ImuAttitude: _imu_attitude,
    m.ImuButtons: _imu_buttons,
    m.RegistrationRequest: _registration_request,
    m.RegistrationResult: _registration_result,
    m.PathEdit: _path_edit,
    m.TaughtPath: _taught_path,
    m.TeachCommand: _teach_command,
    m.ServiceHealth: _service_health,
    m.OperatorHeartbeat: _operator_heartbeat,
    m.BaseRoute: _base_route,
    m.RouteStatus: _route_status,
    m.ObjectList: _object_list,
    m.BasePose: _base_pose,
    m.FloorCalibration: _floor_calibration,
    m.TaskRequest: _task_request,
    m.PlannedRoute: _planned_route,
    m.TaskStatus: _task_status,
    m.ControlRequest: _control_request,
    m.ControlState: _control_state,
}
CLASSES = list(FACTORIES)
ids = [c.__name__ for c in CLASSES]


def _body_fields(cls: type[m.Message]) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.name not in ("stamp_ns", "seq")]


def _fields_of(hint_test: Callable[[Any, dataclasses.Field], bool]) -> list[tuple[type[m.Message], str]]:
    return [(cls, f.name) for cls in CLASSES for f, hint in _body_fields(cls) if hint_test(hint, f)]


FLOAT_FIELDS = _fields_of(lambda h, f: h is float)
INT_FIELDS = _fields_of(lambda h, f: h is int)
BOOL_FIELDS = _fields_of(lambda h, f: h is bool)
STR_FIELDS = _fields_of(lambda h, f: h is str)
BYTES_FIELDS = _fields_of(lambda h, f: h is bytes)
ARRAY_FIELDS = _fields_of(lambda h, f: h is np.ndarray)
FLOAT_ARRAY_FIELDS = _fields_of(lambda h, f: h is np.ndarray and f.metadata["dtype"].kind == "f")
BOOL_ARRAY_FIELDS = _fields_of(lambda h, f: h is np.ndarray and f.metadata["dtype"].kind == "b")
# str fields whose value check() restricts to a fixed set
ENUM_STR_FIELDS = {
    (m.GripperCommand, "command"),
    (m.PathEdit, "op"),
    (m.TeachCommand, "command"),
    (m.BaseRoute, "op"),
    (m.TaskRequest, "op"),
    (m.TaskRequest, "algorithm"),
    (m.TaskRequest, "edit_op"),
    (m.StreamFeedback, "stream"),
    (m.DepthFrame, "codec"),
    (m.ColorFrame, "codec"),
    (m.ControlRequest, "op"),
}
LIST_FIELDS = _fields_of(lambda h, f: typing.get_origin(h) is list)
DICT_FIELDS = _fields_of(lambda h, f: typing.get_origin(h) is dict)


def _pid(pair: tuple[type, str]) -> str:
    return f"{pair[0].__name__}.{pair[1]}"


def _field(cls: type[m.Message], name: str) -> dataclasses.Field:
    return next(f for f, _ in _body_fields(cls) if f.name == name)


def assert_messages_equal(a: m.Message, b: m.Message) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), f.name
            assert y.dtype == x.dtype, f.name
            np.testing.assert_array_equal(y, x, err_msg=f.name)
        else:
            assert type(y) is type(x), f.name
            assert y == x, f.name


def _envelope(msg: m.Message) -> dict[str, Any]:
    return unpack(m.encode(msg))


def _decode_body(cls: type[m.Message], **changes: Any) -> m.Message:
    """Decode a valid message of ``cls`` whose body fields were replaced by ``changes``."""
    env = _envelope(FACTORIES[cls]())
    env["b"].update(changes)
    return m.decode(pack(env), cls)


def _cause(call: Callable[[], object]) -> str:
    with pytest.raises(WireError) as info:
        call()
    assert type(info.value) is WireError
    return info.value.cause


def _body_cause(cls: type[m.Message], **changes: Any) -> str:
    return _cause(lambda: _decode_body(cls, **changes))


# --- coverage of the module -----------------------------------------------------------


def test_every_message_class_has_a_factory_and_a_unique_schema() -> None:
    defined = {c for c in vars(m).values() if inspect.isclass(c) and issubclass(c, m.Message) and c is not m.Message}
    assert defined == set(FACTORIES)
    schemas = [c.SCHEMA for c in CLASSES]
    assert len(set(schemas)) == len(schemas)
    assert all(s.startswith("farside.") for s in schemas)


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_factories_build_valid_messages(cls: type[m.Message]) -> None:
    msg = FACTORIES[cls]()
    msg.check()  # does not raise
    assert isinstance(msg, cls)


# --- round trips and header -----------------------------------------------------------


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_round_trip_is_exact(cls: type[m.Message]) -> None:
    msg = FACTORIES[cls]()
    msg.stamp_ns, msg.seq = 1_234_567_890_123, 99
    back = m.decode(m.encode(msg), cls)
    assert_messages_equal(back, msg)
    assert back.stamp_ns == 1_234_567_890_123
    assert back.seq == 99


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_encode_stamps_unstamped_messages_with_the_wall_clock(cls: type[m.Message]) -> None:
    msg = FACTORIES[cls]()
    msg.seq = 5
    assert msg.stamp_ns == 0
    before = time.time_ns()
    data = m.encode(msg)
    after = time.time_ns()
    assert before <= msg.stamp_ns <= after
    back = m.decode(data, cls)
    assert back.stamp_ns == msg.stamp_ns
    assert back.seq == 5


def test_envelope_layout() -> None:
    msg = _twist()
    msg.stamp_ns, msg.seq = 10, 3
    env = _envelope(msg)
    assert env == {
        "schema": "farside.Twist",
        "v": 3,
        "t": 10,
        "n": 3,
        "b": {"vx_m_s": 0.3, "vy_m_s": -0.1, "wz_rad_s": 0.2, "ttl_ms": 0.0, "holder": ""},
    }


def test_integer_arrays_are_accepted_as_float_arrays() -> None:
    back = _decode_body(m.JointTarget, position_rad=np.array([0, 1, 2, 3, 4], dtype="<i4"))
    assert back.position_rad.dtype == np.float64
    np.testing.assert_array_equal(back.position_rad, [0.0, 1.0, 2.0, 3.0, 4.0])


def test_integer_values_are_accepted_for_float_fields() -> None:
    back = _decode_body(m.Twist, vx_m_s=1)
    assert back.vx_m_s == 1.0
    assert type(back.vx_m_s) is float


# --- envelope -------------------------------------------------------------------------


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_decoding_as_the_wrong_class_is_a_schema_error(cls: type[m.Message]) -> None:
    data = m.encode(FACTORIES[cls]())
    for other in CLASSES:
        if other is not cls:
            assert _cause(lambda: m.decode(data, other)) == "schema", other.__name__


@pytest.mark.parametrize("version", [0, 2, 4, -1, 2**63, "3", None, [3], 3.5], ids=repr)
def test_wrong_version_is_a_version_error(version: object) -> None:
    env = _envelope(_twist())  # Twist is at version 3
    env["v"] = version
    assert _cause(lambda: m.decode(pack(env), m.Twist)) == "version"


@pytest.mark.parametrize("version", [True, 3.0], ids=repr)
def test_version_of_the_wrong_type_is_a_version_error(version: object) -> None:
    env = _envelope(_twist())
    env["v"] = version
    assert _cause(lambda: m.decode(pack(env), m.Twist)) == "version"


@pytest.mark.parametrize(
    ("key", "value"),
    [("schema", np.array([1.0, 2.0])), ("schema", np.zeros(0)), ("v", np.array([1, 1])), ("v", np.array([1]))],
    ids=["schema-2", "schema-empty", "v-2", "v-1"],
)
def test_array_in_the_envelope_is_a_wire_error(key: str, value: np.ndarray) -> None:
    env = _envelope(_twist())
    env[key] = value
    assert _cause(lambda: m.decode(pack(env), m.Twist)) in ("schema", "version", "envelope")


@pytest.mark.parametrize(
    "mutate",
    [
        lambda e: e.pop("t"),
        lambda e: e.pop("b"),
        lambda e: e.pop("schema"),
        lambda e: e.update(extra=1),
        lambda e: e.update(t=-1),
        lambda e: e.update(t=True),
        lambda e: e.update(t=1.5),
        lambda e: e.update(t="1"),
        lambda e: e.update(t=2**64 - 1),
        lambda e: e.update(n=-5),
        lambda e: e.update(n=None),
        lambda e: e.update(n=False),
        lambda e: e.update(n=[0]),
    ],
)
def test_bad_envelopes_are_envelope_errors(mutate: Callable[[dict], object]) -> None:
    env = _envelope(_twist())
    mutate(env)
    assert _cause(lambda: m.decode(pack(env), m.Twist)) == "envelope"


@pytest.mark.parametrize("payload", [[1, 2, 3], "farside.Twist", 7, None, {}, b"\x00"], ids=repr)
def test_non_map_payloads_are_envelope_errors(payload: object) -> None:
    assert _cause(lambda: m.decode(pack(payload), m.Twist)) == "envelope"


def test_garbage_bytes_are_msgpack_errors() -> None:
    assert _cause(lambda: m.decode(b"\xc1\xc1", m.Twist)) == "msgpack"
    assert _cause(lambda: m.decode(m.encode(_twist())[:-1], m.Twist)) == "msgpack"


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_payload_over_the_class_limit_is_a_size_error(cls: type[m.Message]) -> None:
    data = m.encode(FACTORIES[cls]())
    padded = data + b"\x00" * (cls.MAX_BYTES - len(data) + 1)
    assert _cause(lambda: m.decode(padded, cls)) == "size"


# --- body fields ----------------------------------------------------------------------


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_missing_or_extra_body_fields_are_field_errors(cls: type[m.Message]) -> None:
    names = [f.name for f, _ in _body_fields(cls)]
    for name in names:
        env = _envelope(FACTORIES[cls]())
        del env["b"][name]
        assert _cause(lambda: m.decode(pack(env), cls)) == "fields", name
    env = _envelope(FACTORIES[cls]())
    env["b"]["unexpected"] = 1
    assert _cause(lambda: m.decode(pack(env), cls)) == "fields"
    env = _envelope(FACTORIES[cls]())
    env["b"] = {name.encode(): v for name, v in env["b"].items()}  # bytes keys are not field names
    assert _cause(lambda: m.decode(pack(env), cls)) == "fields"
    for body in ([], "x", None, 3, [list(env["b"].values())]):
        env["b"] = body
        assert _cause(lambda: m.decode(pack(env), cls)) == "fields", repr(body)


def test_header_fields_inside_the_body_are_field_errors() -> None:
    env = _envelope(_twist())
    env["b"]["seq"] = 1
    assert _cause(lambda: m.decode(pack(env), m.Twist)) == "fields"


@pytest.mark.parametrize("target", FLOAT_FIELDS, ids=_pid)
def test_wrong_types_for_float_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in ["1.0", True, None, [1.0], b"1", {"x": 1.0}, np.array(1.0), np.array([1.0])]:
        assert _body_cause(cls, **{name: value}) == "type", repr(value)


@pytest.mark.parametrize("target", INT_FIELDS, ids=_pid)
def test_wrong_types_for_int_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in [True, False, 1.0, 1.5, "3", None, [1], 2**63, -(2**63)]:
        assert _body_cause(cls, **{name: value}) == "type", repr(value)


@pytest.mark.parametrize("target", BOOL_FIELDS, ids=_pid)
def test_wrong_types_for_bool_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in [1.0, 0.0, 1, 0, "true", None, [True]]:
        assert _body_cause(cls, **{name: value}) == "type", repr(value)


@pytest.mark.parametrize("target", STR_FIELDS, ids=_pid)
def test_wrong_types_for_str_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in [5, 1.0, True, None, b"text", ["text"], {"a": "b"}]:
        assert _body_cause(cls, **{name: value}) == "type", repr(value)


@pytest.mark.parametrize("target", BYTES_FIELDS, ids=_pid)
def test_wrong_types_for_bytes_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in ["text", 5, None, [1, 2], np.zeros(4, dtype="|u1")]:
        assert _body_cause(cls, **{name: value}) == "type", repr(value)


@pytest.mark.parametrize("target", ARRAY_FIELDS, ids=_pid)
def test_wrong_types_for_array_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    good = getattr(FACTORIES[cls](), name)
    for value in (good.tolist(), 1.0, None, "array", good.tobytes(), {"a": 1}):
        assert _body_cause(cls, **{name: value}) == "type", repr(value)[:40]


@pytest.mark.parametrize("target", FLOAT_ARRAY_FIELDS, ids=_pid)
def test_bool_arrays_for_float_array_fields_are_dtype_errors(target: tuple[type, str]) -> None:
    cls, name = target
    good = getattr(FACTORIES[cls](), name)
    assert _body_cause(cls, **{name: np.ones(good.shape, dtype=bool)}) == "dtype"


@pytest.mark.parametrize("target", BOOL_ARRAY_FIELDS, ids=_pid)
def test_number_arrays_for_bool_array_fields_are_dtype_errors(target: tuple[type, str]) -> None:
    cls, name = target
    good = getattr(FACTORIES[cls](), name)
    for dtype in ("<f8", "<i8", "|u1"):
        assert _body_cause(cls, **{name: np.ones(good.shape, dtype=dtype)}) == "dtype", dtype


@pytest.mark.parametrize("target", LIST_FIELDS, ids=_pid)
def test_wrong_types_for_list_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    (item,) = typing.get_args(typing.get_type_hints(cls)[name])
    good_item = {str: "ok", int: 1}[item]
    wrong_item = {str: 1, int: "1"}[item]
    for value in ("a,b", None, {"a": 1}, [wrong_item], [None], [b"name"], [1.5], [True], [good_item] * 4097):
        assert _body_cause(cls, **{name: value}) == "type", repr(value)[:40]


@pytest.mark.parametrize("target", DICT_FIELDS, ids=_pid)
def test_wrong_types_for_dict_fields_are_type_errors(target: tuple[type, str]) -> None:
    cls, name = target
    _, value_type = typing.get_args(typing.get_type_hints(cls)[name])
    good, wrong = ("1", 1) if value_type is str else (1, "1")
    for value in ([["a", 1]], "a", None, {"a": wrong}, {"a": None}, {b"a": good}, {f"k{i}": good for i in range(4097)}):
        assert _body_cause(cls, **{name: value}) == "type", repr(value)[:40]


def test_dict_values_are_type_checked_per_declared_type() -> None:
    assert _body_cause(m.ServiceHealth, rejected={"k": 1.5}) == "type"
    assert _body_cause(m.ServiceHealth, rejected={"k": True}) == "type"
    back = _decode_body(m.ServiceHealth, stats={"rate": 3})
    assert back.stats == {"rate": 3.0}
    assert type(back.stats["rate"]) is float
    assert _body_cause(m.ServiceHealth, stats={"rate": math.nan}) == "nan"


@pytest.mark.parametrize("target", FLOAT_FIELDS, ids=_pid)
def test_non_finite_float_fields_are_nan_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in [math.nan, math.inf, -math.inf]:
        assert _body_cause(cls, **{name: value}) == "nan", repr(value)


@pytest.mark.parametrize("target", FLOAT_ARRAY_FIELDS, ids=_pid)
def test_non_finite_array_elements_are_nan_errors(target: tuple[type, str]) -> None:
    cls, name = target
    for value in (math.nan, math.inf, -math.inf):
        for index in (0, -1):
            bad = getattr(FACTORIES[cls](), name).copy()
            bad.flat[index] = value
            assert _body_cause(cls, **{name: bad}) == "nan", (value, index)


@pytest.mark.parametrize("target", ARRAY_FIELDS, ids=_pid)
def test_wrong_array_shapes_are_shape_errors(target: tuple[type, str]) -> None:
    cls, name = target
    declared = _field(cls, name).metadata["shape"]
    good = getattr(FACTORIES[cls](), name)
    wrong = [
        good[..., None],
        good.reshape(-1) if good.ndim > 1 else good.reshape(1, -1),
        np.zeros((1, 1, 1, 1), good.dtype),
    ]
    for axis, size in enumerate(declared):
        if size is not None:  # one element too many / too few along a fixed axis
            for n in (size - 1, size + 1):
                shape = list(good.shape)
                shape[axis] = n
                wrong.append(np.zeros(shape, good.dtype))
    for bad in wrong:
        assert bad.ndim != len(declared) or any(s is not None and s != n for s, n in zip(declared, bad.shape)), (
            bad.shape
        )  # the cases really are wrong
        assert _body_cause(cls, **{name: bad}) == "shape", bad.shape


@pytest.mark.parametrize("target", STR_FIELDS, ids=_pid)
def test_oversized_strings_are_size_errors(target: tuple[type, str]) -> None:
    cls, name = target
    max_len = _field(cls, name).metadata["max_len"]
    ok = "x" * max_len
    if (cls, name) in ENUM_STR_FIELDS:
        assert _body_cause(cls, **{name: ok}) == "range"
    else:
        assert getattr(_decode_body(cls, **{name: ok}), name) == ok
    assert _body_cause(cls, **{name: "x" * (max_len + 1)}) == "size"


@pytest.mark.parametrize("target", BYTES_FIELDS, ids=_pid)
def test_oversized_bytes_are_size_errors(target: tuple[type, str]) -> None:
    cls, name = target
    max_len = _field(cls, name).metadata["max_len"]
    assert max_len < cls.MAX_BYTES  # so the field check, not the payload limit, is what trips
    assert getattr(_decode_body(cls, **{name: b"\x01" * max_len}), name) == b"\x01" * max_len
    assert _body_cause(cls, **{name: b"\x01" * (max_len + 1)}) == "size"


def test_oversized_list_items_and_dict_keys_are_size_errors() -> None:
    assert _body_cause(m.SimTruth, body_names=["x" * 257, "cube"]) == "size"
    assert _body_cause(m.ServiceHealth, rejected={"k" * 257: 1}) == "size"


@pytest.mark.parametrize(
    ("cls", "name", "shape"),
    [(m.JointTrajectory, "time_from_start_s", (10_001,)), (m.SimWorld, "qpos", (10_001,))],
)
def test_arrays_over_their_element_limit_are_size_errors(
    cls: type[m.Message], name: str, shape: tuple[int, ...]
) -> None:
    assert _body_cause(cls, **{name: np.zeros(shape)}) == "size"


# --- range checks ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes",
    [
        {"time_from_start_s": np.zeros(0), "position_rad": np.zeros((0, 5))},
        {"time_from_start_s": np.array([1.0, 1.0, 2.0])},
        {"time_from_start_s": np.array([1.0, 3.0, 2.0])},
        {"time_from_start_s": np.array([3.0, 2.0, 1.0])},
        {"time_from_start_s": np.array([-0.5, 1.0, 2.0])},
        {"position_rad": np.zeros((2, 5))},
        {"position_rad": np.zeros((4, 5))},
        {"program_id": ""},
    ],
    ids=["empty", "repeated-time", "decreasing-time", "reversed", "negative-start", "fewer-rows", "more-rows", "no-id"],
)
def test_joint_trajectory_ranges(changes: dict[str, Any]) -> None:
    assert _body_cause(m.JointTrajectory, **changes) == "range"


def test_joint_trajectory_edge_cases_that_are_valid() -> None:
    one = _decode_body(m.JointTrajectory, time_from_start_s=np.array([0.0]), position_rad=np.zeros((1, 5)))
    assert one.time_from_start_s.shape == (1,)
    tiny = _decode_body(m.JointTrajectory, time_from_start_s=np.array([0.0, 1e-9, 2e-9]))
    assert tiny.position_rad.shape == (3, 5)


@pytest.mark.parametrize("command", ["", "Open", "OPEN", "half", "open ", "stop"])
def test_gripper_command_must_be_open_or_close(command: str) -> None:
    assert _body_cause(m.GripperCommand, command=command) == "range"


@pytest.mark.parametrize("command", ["open", "close"])
def test_gripper_commands_that_are_valid(command: str) -> None:
    assert _decode_body(m.GripperCommand, command=command).command == command


@pytest.mark.parametrize(
    "changes",
    [
        {"fx": 0.0},
        {"fx": -525.0},
        {"fy": 0.0},
        {"fy": -1e-9},
        {"width": 0},
        {"height": -480},
        {"width": 8193},
        {"height": 10_000},
        {"depth_scale_m": 0.0},
        {"depth_scale_m": -0.001},
    ],
    ids=repr,
)
def test_camera_info_ranges(changes: dict[str, Any]) -> None:
    assert _body_cause(m.CameraInfo, **changes) == "range"


@pytest.mark.parametrize(
    "changes",
    [
        {"window_s": 0.0},
        {"window_s": 61.0},
        {"frames": -1},
        {"frames_lost": -3},
        {"bytes_received": -1},
        {"queue_delay_ms": -0.5},
    ],
    ids=repr,
)
def test_stream_feedback_ranges(changes: dict[str, Any]) -> None:
    assert _body_cause(m.StreamFeedback, **changes) == "range"


@pytest.mark.parametrize(
    "quat", [[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.1], [0.5, 0.5, 0.5, 0.4]], ids=repr
)
def test_imu_attitude_must_be_a_unit_quaternion(quat: list[float]) -> None:
    assert _body_cause(m.ImuAttitude, quat_wxyz=np.array(quat)) == "range"


def test_imu_attitude_accepts_nearly_unit_quaternions() -> None:
    back = _decode_body(m.ImuAttitude, quat_wxyz=np.array([1.0 + 5e-4, 0.0, 0.0, 0.0]))
    assert back.quat_wxyz[0] == 1.0 + 5e-4


@pytest.mark.parametrize(
    "changes",
    [{"held": ["jump"]}, {"pressed": ["Start"]}, {"held": ["start", ""]}, {"pressed": ["stop", "faster", "x"]}],
    ids=repr,
)
def test_imu_buttons_must_be_known(changes: dict[str, Any]) -> None:
    assert _body_cause(m.ImuButtons, **changes) == "range"


def test_imu_buttons_may_be_empty() -> None:
    back = _decode_body(m.ImuButtons, held=[], pressed=[])
    assert back.held == [] and back.pressed == []


@pytest.mark.parametrize("op", ["", "Add", "remove", "add "])
def test_path_edit_op_must_be_known(op: str) -> None:
    assert _body_cause(m.PathEdit, op=op) == "range"


@pytest.mark.parametrize("op", m.PATH_EDITS)
def test_path_edit_ops_that_are_valid(op: str) -> None:
    assert _decode_body(m.PathEdit, op=op).op == op


@pytest.mark.parametrize("command", ["", "Save", "delete", "exec"])
def test_teach_command_must_be_known(command: str) -> None:
    assert _body_cause(m.TeachCommand, command=command) == "range"


@pytest.mark.parametrize("command", m.TEACH_COMMANDS)
def test_teach_commands_that_are_valid(command: str) -> None:
    assert _decode_body(m.TeachCommand, command=command).command == command


def test_range_errors_name_the_field() -> None:
    with pytest.raises(WireError, match=r"farside\.CameraInfo\.fx"):
        _decode_body(m.CameraInfo, fx=0.0)
    with pytest.raises(WireError, match=r"farside\.JointTrajectory\.time_from_start_s"):
        _decode_body(m.JointTrajectory, time_from_start_s=np.array([2.0, 1.0, 3.0]))


# --- fuzzing --------------------------------------------------------------------------


def _check_decoded(result: m.Message, cls: type[m.Message]) -> None:
    assert isinstance(result, cls)
    result.check()
    again = m.decode(m.encode(result), cls)  # a decoded message is always valid to resend
    assert isinstance(again, cls)


@given(cls=st.sampled_from(CLASSES), data=st.data())
@FUZZ
def test_mutated_valid_messages_decode_or_raise_wire_error(cls: type[m.Message], data: st.DataObject) -> None:
    payload = bytearray(m.encode(FACTORIES[cls]()))
    for _ in range(data.draw(st.integers(1, 4), label="mutations")):
        kind = data.draw(st.sampled_from(["flip", "truncate", "insert", "overwrite"]), label="kind")
        at = data.draw(st.integers(0, max(len(payload) - 1, 0)), label="at")
        if kind == "flip" and payload:
            payload[at] ^= 1 << data.draw(st.integers(0, 7), label="bit")
        elif kind == "truncate":
            del payload[at:]
        elif kind == "insert":
            payload[at:at] = data.draw(st.binary(min_size=1, max_size=8), label="inserted")
        elif payload:
            payload[at] = data.draw(st.integers(0, 255), label="byte")
    try:
        result = m.decode(bytes(payload), cls)
    except WireError:
        return
    _check_decoded(result, cls)


_ints = st.one_of(st.integers(-(2**63), 2**64 - 1), st.sampled_from([2**64 - 1, 2**63, 2**63 - 1, -(2**63), -1, 0, 1]))
_leaves = st.one_of(
    st.none(),
    st.booleans(),
    _ints,
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.sampled_from(["open", "close", "main", "hold"]),
    st.builds(lambda n: np.full(n, 0.5), st.integers(0, 6)),
    st.builds(lambda r, c: np.zeros((r, c)), st.integers(0, 3), st.sampled_from([3, 4, 5])),
    st.builds(lambda n: np.ones(n, dtype="<i8"), st.integers(0, 6)),
)
JUNK = st.recursive(
    _leaves,
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(st.text(max_size=4), children, max_size=4)
    ),
    max_leaves=12,
)


@given(cls=st.sampled_from(CLASSES), data=st.data())
@FUZZ
def test_junk_body_values_decode_or_raise_wire_error(cls: type[m.Message], data: st.DataObject) -> None:
    env = _envelope(FACTORIES[cls]())
    for name in list(env["b"]):
        if data.draw(st.booleans(), label=f"replace {name}"):
            env["b"][name] = data.draw(JUNK, label=name)
    try:
        result = m.decode(pack(env), cls)
    except WireError:
        return
    _check_decoded(result, cls)


@pytest.mark.parametrize("cls", CLASSES, ids=ids)
def test_each_junk_value_in_each_field_is_a_wire_error_or_valid(cls: type[m.Message]) -> None:
    junk_values = [None, [[1, [2, [3]]]], 2**64 - 1, -(2**63), -1, {"a": {"b": 1}}, [], {}, "", b"", math.nan, True]
    for f, _ in _body_fields(cls):
        for junk in junk_values:
            try:
                result = _decode_body(cls, **{f.name: junk})
            except WireError:
                continue
            _check_decoded(result, cls)


def test_huge_ints_beyond_64_bits_cannot_be_put_on_the_wire_at_all() -> None:
    # msgpack has no encoding for 2**70, so such a value can never arrive to be validated.
    with pytest.raises(TypeError):
        pack({"x": 2**70})
    assert _body_cause(m.CameraInfo, width=2**64 - 1) == "type"
    assert _body_cause(m.SimTruth, robot_obstacle_contacts=-(2**63)) == "type"


@given(
    key=st.sampled_from(["schema", "v", "t", "n", "b"]),
    junk=st.recursive(
        st.one_of(st.none(), st.booleans(), _ints, st.floats(), st.text(max_size=8), st.binary(max_size=8)),
        lambda c: st.one_of(st.lists(c, max_size=3), st.dictionaries(st.text(max_size=3), c, max_size=3)),
        max_leaves=8,
    ),
)
@settings(FUZZ, max_examples=100)
def test_junk_envelope_values_raise_wire_error(key: str, junk: object) -> None:
    env = _envelope(_twist())
    env[key] = junk
    try:
        result = m.decode(pack(env), m.Twist)
    except WireError:
        return
    _check_decoded(result, m.Twist)


def test_raw_msgpack_with_duplicate_keys_is_still_validated() -> None:
    # A hand-written map with "b" twice: msgpack keeps the last one, which must still be validated.
    parts = list(_envelope(_twist()).items()) + [
        ("b", {"vx_m_s": "fast", "vy_m_s": 0.0, "wz_rad_s": 0.0, "ttl_ms": 0.0, "holder": ""})
    ]
    raw = bytes([0x80 | len(parts)]) + b"".join(pack(k) + pack(v) for k, v in parts)
    assert unpack(raw)["b"]["vx_m_s"] == "fast"
    assert _cause(lambda: m.decode(raw, m.Twist)) == "type"
