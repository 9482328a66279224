"""The console's validation of what a browser sends: each request becomes the farside
message the scripted operators send, or is refused with its reason before anything is sent."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.messages import ImuButtons, PathEdit, RegistrationRequest, Reply, StopRequest, TeachCommand, decode, encode
from local_site.console.config import ConsoleConfig
from local_site.console.inbound import (
    TYPES,
    BadRequest,
    Control,
    Drive,
    FrameAck,
    Jog,
    ServiceRequest,
    ViewChange,
    parse,
)
from tests.fuzzing import over_the_wire

CAMERAS = ("main",)


def _parse(data: object) -> object:
    return parse(data if isinstance(data, str) else json.dumps(data), cameras=CAMERAS, max_bytes=4096)


@pytest.mark.parametrize(
    "request_, kind, msg_type",
    [
        ({"type": "edit", "op": "add", "camera": "main", "u": 320.5, "v": 200}, "edit", PathEdit),
        ({"type": "edit", "op": "move", "index": 2, "camera": "main", "u": 1, "v": 2}, "edit", PathEdit),
        ({"type": "edit", "op": "reorder", "order": [1, 0]}, "edit", PathEdit),
        ({"type": "teach", "command": "execute"}, "teach", TeachCommand),
        ({"type": "button", "name": "faster"}, "button", ImuButtons),
        ({"type": "stop"}, "stop", StopRequest),
        ({"type": "register", "cameras": ["main"]}, "register", RegistrationRequest),
    ],
)
def test_valid_requests_become_messages_that_survive_the_wire(request_, kind, msg_type):
    request_ = {**request_, "id": "7"}
    parsed = _parse(request_)
    assert isinstance(parsed, ServiceRequest) and parsed.kind == kind and parsed.request_id == "7"
    assert isinstance(parsed.message, msg_type)
    decoded = decode(encode(parsed.message), msg_type)  # what the receiving service will decode
    for name in ("op", "u", "v", "index", "order", "command"):
        if name in request_:
            assert getattr(decoded, name) == request_[name]


def test_view_and_frame_ack():
    assert _parse({"type": "view", "camera": "main", "layer": "preview"}) == ViewChange("", "main", "preview")
    ack = _parse({"type": "frame_ack", "frame_index": 12, "capture_ns": 5, "shown_ms": 1.5})
    assert ack == FrameAck(12, 5, 1.5)


@pytest.mark.parametrize(
    "raw, cause, why",
    [
        ('{"type": "edit", "op": ', "json", "malformed JSON"),
        ("[1, 2]", "type", "JSON object"),
        ('"edit"', "type", "JSON object"),
        ({"type": "launch"}, "type", "is not one of"),
        ({"type": "edit", "op": "explode"}, "range", "is not one of"),
        ({"type": "edit", "op": "add", "camera": "main", "u": "12", "v": 3}, "type", "expected a number"),
        ({"type": "edit", "op": "add", "camera": "main", "u": True, "v": 3}, "type", "expected a number"),
        ('{"type": "edit", "op": "add", "camera": "main", "u": NaN, "v": 3}', "type", "not finite"),
        ('{"type": "edit", "op": "add", "camera": "main", "u": Infinity, "v": 3}', "type", "not finite"),
        ({"type": "edit", "op": "delete", "index": 1.5}, "type", "expected an integer"),
        ({"type": "edit", "op": "reorder", "order": [0, "1"]}, "type", "list of integers"),
        ({"type": "button", "name": "eject"}, "type", "is not one of"),
        ({"type": "teach", "command": "rm -rf"}, "range", "is not one of"),
        ({"type": "register", "cameras": ["side"]}, "range", "unknown cameras"),
        ({"type": "view", "camera": "main", "layer": "xray"}, "type", "is not one of"),
        ({"type": "stop", "id": {"a": 1}}, "type", "id must be"),
        ({"type": "frame_ack", "frame_index": "x"}, "type", "expected an integer"),
    ],
)
def test_bad_requests_are_refused_with_the_reason(raw, cause, why):
    with pytest.raises(BadRequest) as info:
        _parse(raw)
    assert info.value.cause == cause and why in str(info.value), str(info.value)


def test_a_refusal_keeps_the_request_id_so_the_page_can_match_it():
    with pytest.raises(BadRequest) as info:
        _parse({"type": "edit", "op": "explode", "id": "42"})
    assert info.value.request_id == "42"


def test_oversized_requests_are_refused_before_parsing():
    with pytest.raises(BadRequest) as info:
        parse(json.dumps({"type": "stop", "reason": "x" * 5000}), cameras=CAMERAS, max_bytes=4096)
    assert info.value.cause == "size"


def test_config_checks():
    with pytest.raises(ValueError):
        ConsoleConfig(port=70000)
    with pytest.raises(ValueError):
        ConsoleConfig(cameras=())
    with pytest.raises(ValueError):
        ConsoleConfig(state_rate_hz=0)


# --- fuzzing: any JSON at all is parsed or refused with its reason, nothing else --------------

MAX_BYTES = ConsoleConfig().max_request_bytes
FIELDS = (
    "id",
    "type",
    "op",
    "camera",
    "u",
    "v",
    "index",
    "order",
    "command",
    "path",
    "name",
    "reason",
    "cameras",
    "object_ids",
    "box_id",
    "algorithm",
    "plan_id",
    "edit_op",
    "xy_m",
    "layer",
    "frame_index",
    "capture_ns",
    "shown_ms",
    "vx",
    "vy",
    "wz",
    "frame",
    "velocity",
    "sent_ms",
)
_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.sampled_from([2**63, -(2**63) - 1, 10**400, -(10**400)])
    | st.floats()
    | st.text(max_size=20)
    | st.sampled_from(["main", "add", "plan", "x" * 5000, "", "é☃"])
)
_json = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)
_requests = st.dictionaries(st.sampled_from(FIELDS), _json, max_size=8).flatmap(
    lambda d: st.sampled_from([*TYPES, "launch", 7, None]).map(lambda t: {**d, "type": t} if t != 7 else d)
)
_raw = st.sampled_from(
    [
        "[" * 3000 + "]" * 3000,
        '{"type": "stop", "id": ' + "1" * 5000 + "}",
        "{" * 2000,
        "NaN",
        "-Infinity",
        '{"type": "edit", "u": 1e999}',
        "\ud800",
        '{"type": "task", "xy_m": [1' + "0" * 400 + ", 0]}",
        json.dumps({"type": "register", "cameras": ["main"] * 1900}),
        json.dumps({"type": "edit", "op": "reorder", "order": [0] * 4000}),
        json.dumps({"type": "task", "op": "plan", "object_ids": [2**64, 1]}),
    ]
)
console_requests = st.one_of(
    _requests.map(lambda d: json.dumps(d)),  # NaN and Infinity are written as the bare words JSON does not have
    _json.map(lambda v: json.dumps(v)),
    _raw,
    st.text(max_size=200),
    st.binary(max_size=200),
)


def check_parse(text: Any) -> Reply:
    """Parse ``text`` as the console does: a request (that survives the wire) or its BadRequest."""
    try:
        parsed = parse(text, cameras=CAMERAS, max_bytes=MAX_BYTES)
    except BadRequest as exc:
        assert str(exc).strip() and exc.cause in ("size", "json", "type", "range"), (exc, exc.cause)
        return Reply(ok=False, reason=f"{exc.cause}: {exc}")
    assert isinstance(parsed, (ServiceRequest, ViewChange, FrameAck, Drive, Jog, Control))
    if isinstance(parsed, ServiceRequest):
        assert over_the_wire(parsed.message) is not None, parsed  # what is sent on is decoded by the service
    return Reply(ok=True, reason=type(parsed).__name__)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=console_requests)
def test_any_json_is_parsed_or_refused_with_the_reason(text: Any) -> None:
    check_parse(text)
