"""The browser's requests: JSON text from the page's websocket, validated into messages.

Each request is an object with a ``type`` and an optional ``id`` (echoed in the answer).
Requests for services become the farside messages the scripted operators send
(PathEdit, TeachCommand, ImuButtons, StopRequest, RegistrationRequest, TaskRequest,
GripperCommand) and are checked with those messages' own ``check()``; direct teleoperation
streams (drive, jog) and the control lease (control) become Drive, Jog and Control; the
rest steer this page's video. Anything else raises BadRequest with the reason, before
anything is sent.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import WireError
from common.messages import (
    GRIPPER_COMMANDS,
    IMU_BUTTONS,
    GripperCommand,
    ImuButtons,
    Message,
    PathEdit,
    RegistrationRequest,
    StopRequest,
    TaskRequest,
    TeachCommand,
)

LAYERS = ("color", "preview")  # the live camera image, or the teaching service's AR preview of it
SERVICE_REQUESTS = ("edit", "teach", "button", "stop", "register", "task", "gripper")
TELEOP = ("drive", "jog", "control")  # streamed by a held key or button: their own path, not the request budget
TYPES = (*SERVICE_REQUESTS, *TELEOP, "view", "frame_ack")
# Jog axes per frame, and how many a message may carry: the five joints; or the tool's x, y, z
# in the base or the tool frame, optionally followed by its tilt (in the arm plane) and roll.
JOG_FRAMES = {"joint": (5,), "base": (3, 5), "tool": (3, 5)}
CONTROL_OPS = ("take", "release", "heartbeat")
# The page's set of the device's buttons: not the clutch, which acts while held on the device.
PAGE_BUTTONS = tuple(b for b in IMU_BUTTONS if b != "clutch")
ID_MAX_CHARS = 64


class BadRequest(ValueError):
    """A browser request that is refused; ``cause`` tags it in the rejection counters."""

    def __init__(self, reason: str, *, cause: str, request_id: str = "") -> None:
        super().__init__(reason)
        self.cause, self.request_id = cause, request_id


@dataclass(frozen=True)
class ServiceRequest:
    """A request to send on to the services: ``kind`` is one of SERVICE_REQUESTS."""

    request_id: str
    kind: str
    message: Message


@dataclass(frozen=True)
class ViewChange:
    request_id: str
    camera: str
    layer: str


@dataclass(frozen=True)
class FrameAck:
    """The page drew a frame: when (its wall clock, ms) and which one."""

    frame_index: int
    capture_ns: int
    shown_ms: float


@dataclass(frozen=True)
class Drive:
    """The page's held drive keys as a base twist (m/s, rad/s; base frame); all zero = released."""

    request_id: str
    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float

    @property
    def moving(self) -> bool:
        return any((self.vx_m_s, self.vy_m_s, self.wz_rad_s))


@dataclass(frozen=True)
class Jog:
    """The page's held jog buttons: per axis a share of the jog speed in [-1, 1]; all zero = released."""

    request_id: str
    frame: str  # one of JOG_FRAMES
    velocity: tuple[float, ...]

    @property
    def moving(self) -> bool:
        return any(self.velocity)


@dataclass(frozen=True)
class Control:
    """Take or release the control lease, or keep it (heartbeat; ``sent_ms`` is echoed)."""

    request_id: str
    op: str
    sent_ms: float


TeleopInput = Drive | Jog | Control  # the page's live inputs: handled inline, never queued
Inbound = ServiceRequest | ViewChange | FrameAck | TeleopInput


def parse(text: str | bytes, *, cameras: tuple[str, ...], max_bytes: int) -> Inbound:
    """One websocket message from the page → what it asks for; BadRequest if it is not valid."""
    if len(text) > max_bytes:
        raise BadRequest(f"request of {len(text)} bytes exceeds {max_bytes}", cause="size")
    try:
        raw = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadRequest(f"malformed JSON: {exc}", cause="json") from None
    except (RecursionError, ValueError) as exc:  # nested too deep, or an integer of too many digits
        raise BadRequest(f"malformed JSON: {str(exc)[:80]}", cause="json") from None
    if not isinstance(raw, dict):
        raise BadRequest(f"a request must be a JSON object, got {type(raw).__name__}", cause="type")
    request_id = raw.get("id", "")
    if isinstance(request_id, int) and not isinstance(request_id, bool):
        request_id = str(request_id)
    if not isinstance(request_id, str) or len(request_id) > ID_MAX_CHARS:
        raise BadRequest(f"id must be a string of at most {ID_MAX_CHARS} chars", cause="type")
    kind = raw.get("type")
    if kind not in TYPES:
        raise BadRequest(f"type {str(kind)[:32]!r} is not one of {TYPES}", cause="type", request_id=request_id)
    fields = _Fields(raw, request_id)
    if kind == "frame_ack":
        return FrameAck(
            fields.integer("frame_index", 0), fields.integer("capture_ns", 0), fields.number("shown_ms", 0.0)
        )
    if kind == "view":
        return ViewChange(request_id, fields.choice("camera", cameras), fields.choice("layer", LAYERS))
    if kind == "drive":
        return Drive(request_id, fields.number("vx", 0.0), fields.number("vy", 0.0), fields.number("wz", 0.0))
    if kind == "jog":
        frame = fields.choice("frame", tuple(JOG_FRAMES))
        sizes = JOG_FRAMES[frame]
        velocity = fields.numbers("velocity", max_len=max(sizes))
        if len(velocity) not in sizes or max(abs(v) for v in velocity) > 1.0:
            raise BadRequest(
                f"jog.velocity: expected {' or '.join(map(str, sizes))} numbers in [-1, 1] for frame {frame!r}, "
                f"got {velocity}",
                cause="range",
                request_id=request_id,
            )
        return Jog(request_id, frame, tuple(velocity))
    if kind == "control":
        return Control(request_id, fields.choice("op", CONTROL_OPS), fields.number("sent_ms", 0.0))
    message = _service_message(kind, fields, cameras)
    try:
        message.check()  # the same range checks the receiving service applies
    except WireError as exc:
        raise BadRequest(str(exc), cause="range", request_id=request_id) from None
    return ServiceRequest(request_id, kind, message)


def _service_message(kind: str, f: _Fields, cameras: tuple[str, ...]) -> Message:
    if kind == "edit":
        return PathEdit(
            op=f.text("op", ""),
            camera=f.text("camera", ""),
            u=f.number("u", 0.0),
            v=f.number("v", 0.0),
            index=f.integer("index", -1),
            order=f.integers("order"),
        )
    if kind == "teach":
        return TeachCommand(
            command=f.text("command", ""), path=f.text("path", "", max_len=1024), revision=f.integer("revision", -1)
        )
    if kind == "button":
        return ImuButtons(held=[], pressed=[f.choice("name", PAGE_BUTTONS)])
    if kind == "stop":
        return StopRequest(reason=f.text("reason", "operator stop from the console"))
    if kind == "gripper":
        return GripperCommand(command=f.choice("command", GRIPPER_COMMANDS))
    if kind == "task":
        return TaskRequest(
            op=f.text("op", ""),
            object_ids=f.integers("object_ids"),
            box_id=f.integer("box_id", -1),
            algorithm=f.text("algorithm", "astar"),
            plan_id=f.text("plan_id", ""),
            edit_op=f.text("edit_op", ""),
            index=f.integer("index", 0),
            xy_m=np.array(f.numbers("xy_m", max_len=2), float),
        )
    cams = f.texts("cameras")
    unknown = sorted(set(cams) - set(cameras))
    if unknown:
        raise BadRequest(f"unknown cameras {unknown}; known: {list(cameras)}", cause="range", request_id=f.request_id)
    return RegistrationRequest(cameras=cams)


class _Fields:
    """Typed reads of a request's fields, each refusing with the field's name."""

    def __init__(self, raw: dict[str, Any], request_id: str) -> None:
        self.raw, self.request_id = raw, request_id

    def _bad(self, name: str, problem: str) -> BadRequest:
        return BadRequest(f"{self.raw['type']}.{name}: {problem}", cause="type", request_id=self.request_id)

    def number(self, name: str, default: float) -> float:
        value = self.raw.get(name, default)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise self._bad(name, f"expected a number, got {json.dumps(value)[:32]}")
        if not _finite(value):
            raise self._bad(name, f"{str(value)[:32]} is not finite")
        return float(value)

    def integer(self, name: str, default: int) -> int:
        value = self.raw.get(name, default)
        if not isinstance(value, int) or isinstance(value, bool) or abs(value) > 2**63 - 1:
            raise self._bad(name, f"expected an integer, got {json.dumps(value)[:32]}")
        return value

    def text(self, name: str, default: str, *, max_len: int = 256) -> str:
        value = self.raw.get(name, default)
        if not isinstance(value, str) or len(value) > max_len:
            raise self._bad(name, f"expected a string of at most {max_len} chars")
        return value

    def choice(self, name: str, choices: tuple[str, ...]) -> str:
        value = self.raw.get(name)
        if value not in choices:
            raise self._bad(name, f"{json.dumps(value)[:32]} is not one of {list(choices)}")
        return value

    def integers(self, name: str) -> list[int]:
        value = self.raw.get(name, [])
        if not isinstance(value, list) or len(value) > 4096:
            raise self._bad(name, "expected a list of integers")
        for v in value:
            if not isinstance(v, int) or isinstance(v, bool) or abs(v) > 2**63 - 1:
                raise self._bad(name, "expected a list of integers")
        return value

    def numbers(self, name: str, *, max_len: int) -> list[float]:
        value = self.raw.get(name, [])
        if not isinstance(value, list) or len(value) > max_len:
            raise self._bad(name, f"expected a list of at most {max_len} numbers")
        for v in value:
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not _finite(v):
                raise self._bad(name, f"expected a list of at most {max_len} finite numbers")
        return [float(v) for v in value]

    def texts(self, name: str) -> list[str]:
        value = self.raw.get(name, [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self._bad(name, "expected a list of strings")
        return value


def _finite(value: int | float) -> bool:
    """Finite as a float: an integer too large for one (JSON allows any) is not."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False
