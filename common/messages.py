"""Every message that crosses a Zenoh key in farside, and their validation.

Each message is a dataclass with a schema name and version; on the wire it is a msgpack
map ``{"schema", "v", "t" (stamp_ns), "n" (seq), "b" (body)}``. ``decode`` checks the
schema, every field's type, array dtype/shape/finiteness, then the message's own
``check()`` for ranges, and raises ``WireError`` (with a cause tag) for the first problem.

Quaternions are (w, x, y, z); poses travel as position (3,) + quaternion (4,).
"""

from __future__ import annotations

import dataclasses
import math
import time
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

from common.codec import pack, unpack
from common.errors import WireError

M = TypeVar("M", bound="Message")

_INT64_MAX = 2**63 - 1


def array(shape: tuple[int | None, ...], *, dtype: str = "f8", finite: bool = True, max_elems: int = 1_000_000) -> Any:
    """Declare an ndarray field: dtype, shape (None = any length), finiteness."""
    return field(metadata={"shape": shape, "dtype": np.dtype(dtype), "finite": finite, "max_elems": max_elems})


def text(default: str | None = None, *, max_len: int = 256) -> Any:
    """Declare a bounded string field."""
    meta = {"max_len": max_len}
    return field(metadata=meta) if default is None else field(default=default, metadata=meta)


def blob(*, max_len: int) -> Any:
    """Declare a bounded bytes field (encoded images)."""
    return field(metadata={"max_len": max_len})


@dataclass(kw_only=True)
class Message:
    """Header shared by every message: stamp (wall clock, ns) and a per-publisher sequence."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 1024

    stamp_ns: int = 0
    seq: int = 0

    def check(self) -> None:
        """Range checks beyond types; raise WireError. Overridden where ranges matter."""


def _fail(cls: type, name: str, problem: str, cause: str) -> typing.NoReturn:
    raise WireError(f"{cls.SCHEMA}.{name}: {problem}", cause=cause)


def _convert(cls: type, f: dataclasses.Field, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType")):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else _convert(cls, f, args[0], value)
    if hint is bool:
        if not isinstance(value, bool):
            _fail(cls, f.name, f"expected bool, got {type(value).__name__}", "type")
        return value
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool) or abs(value) > _INT64_MAX:
            _fail(cls, f.name, f"expected int, got {type(value).__name__}", "type")
        return value
    if hint is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            _fail(cls, f.name, f"expected number, got {type(value).__name__}", "type")
        if not math.isfinite(value):
            _fail(cls, f.name, f"{value} is not finite", "nan")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            _fail(cls, f.name, f"expected str, got {type(value).__name__}", "type")
        if len(value) > f.metadata.get("max_len", 256):
            _fail(cls, f.name, f"string of {len(value)} chars is too long", "size")
        return value
    if hint is bytes:
        if not isinstance(value, bytes):
            _fail(cls, f.name, f"expected bytes, got {type(value).__name__}", "type")
        if len(value) > f.metadata["max_len"]:
            _fail(cls, f.name, f"{len(value)} bytes exceed {f.metadata['max_len']}", "size")
        return value
    if hint is np.ndarray:
        return _convert_array(cls, f, value)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list) or len(value) > 4096:
            _fail(cls, f.name, "expected a list (at most 4096 items)", "type")
        return [_convert(cls, f, item, v) for v in value]
    if origin is dict:
        key_t, val_t = typing.get_args(hint)
        if not isinstance(value, dict) or len(value) > 4096:
            _fail(cls, f.name, "expected a map (at most 4096 items)", "type")
        return {_convert(cls, f, key_t, k): _convert(cls, f, val_t, v) for k, v in value.items()}
    raise TypeError(f"{cls.__name__}.{f.name}: unsupported field type {hint}")  # a bug in this module


def _convert_array(cls: type, f: dataclasses.Field, value: Any) -> np.ndarray:
    meta = f.metadata
    if not isinstance(value, np.ndarray):
        _fail(cls, f.name, f"expected an array, got {type(value).__name__}", "type")
    want: np.dtype = meta["dtype"]
    if want.kind == "f" and value.dtype.kind in "fiu":
        value = value.astype(want)
    elif value.dtype != want:
        _fail(cls, f.name, f"dtype {value.dtype} is not {want}", "dtype")
    shape = meta["shape"]
    if value.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, value.shape)):
        _fail(cls, f.name, f"shape {value.shape} is not {shape}", "shape")
    if value.size > meta["max_elems"]:
        _fail(cls, f.name, f"{value.size} elements exceed {meta['max_elems']}", "size")
    if meta["finite"] and want.kind == "f" and not np.all(np.isfinite(value)):
        _fail(cls, f.name, "contains NaN or infinity", "nan")
    return value


def _body_fields(cls: type[Message]) -> list[tuple[dataclasses.Field, Any]]:
    cached = cls.__dict__.get("_wire_fields")
    if cached is None:
        hints = typing.get_type_hints(cls)
        cached = [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.name not in ("stamp_ns", "seq")]
        setattr(cls, "_wire_fields", cached)
    return cached


def encode(msg: Message) -> bytes:
    """Bytes for the wire. Stamps the message now if it has no stamp yet."""
    if msg.stamp_ns == 0:
        msg.stamp_ns = time.time_ns()
    body = {f.name: getattr(msg, f.name) for f, _ in _body_fields(type(msg))}
    return pack({"schema": msg.SCHEMA, "v": msg.VERSION, "t": msg.stamp_ns, "n": msg.seq, "b": body})


def decode(data: bytes, cls: type[M]) -> M:
    """Parse and validate one message of type ``cls``; raise WireError on any problem."""
    raw = unpack(data, max_bytes=cls.MAX_BYTES)
    if not isinstance(raw, dict) or set(raw) != {"schema", "v", "t", "n", "b"}:
        raise WireError(f"{cls.SCHEMA}: not a farside message envelope", cause="envelope")
    if not isinstance(raw["schema"], str) or raw["schema"] != cls.SCHEMA:
        raise WireError(f"expected schema {cls.SCHEMA}, got {str(raw['schema'])[:64]!r}", cause="schema")
    if type(raw["v"]) is not int or raw["v"] != cls.VERSION:
        raise WireError(f"{cls.SCHEMA}: version {raw['v']!r} is not {cls.VERSION}", cause="version")
    for name in ("t", "n"):
        if not isinstance(raw[name], int) or isinstance(raw[name], bool) or not 0 <= raw[name] <= _INT64_MAX:
            raise WireError(f"{cls.SCHEMA}: header field {name} is not a non-negative int", cause="envelope")
    body = raw["b"]
    fields = _body_fields(cls)
    if not isinstance(body, dict) or set(body) != {f.name for f, _ in fields}:
        got = sorted(map(str, body)) if isinstance(body, dict) else type(body).__name__
        raise WireError(f"{cls.SCHEMA}: fields {got} are not {sorted(f.name for f, _ in fields)}", cause="fields")
    values = {f.name: _convert(cls, f, hint, body[f.name]) for f, hint in fields}
    msg = cls(stamp_ns=raw["t"], seq=raw["n"], **values)
    msg.check()
    return msg


def _require(cls: type, ok: bool, name: str, problem: str) -> None:
    if not ok:
        _fail(cls, name, problem, "range")


MAX_TTL_MS = 60_000.0
HOLDER_MAX_CHARS = 128  # a control lease holder's name (common/control_lease.py)


def expired_reason(msg: Message, now_ns: int | None = None) -> str | None:
    """Why a command is too old to act on (its ``ttl_ms`` has passed since it was sent), or None.

    The age compares the sender's and the receiver's wall clocks: across hosts they must be
    synchronised (NTP) to well below the TTLs.
    """
    ttl_ms = getattr(msg, "ttl_ms", 0.0)
    if ttl_ms <= 0:
        return None
    age_ms = ((time.time_ns() if now_ns is None else now_ns) - msg.stamp_ns) / 1e6
    if age_ms > ttl_ms:
        return f"{msg.SCHEMA} arrived {age_ms:.0f} ms after it was sent, beyond its time to live of {ttl_ms:.0f} ms"
    return None


def _check_ttl(msg: Message) -> None:
    _require(type(msg), 0.0 <= msg.ttl_ms <= MAX_TTL_MS, "ttl_ms", f"must be in [0, {MAX_TTL_MS:.0f}] ms")


# --- replies to requests --------------------------------------------------------------


@dataclass(kw_only=True)
class Reply(Message):
    """The answer to every request: accepted, or rejected with the reason."""

    SCHEMA: ClassVar[str] = "farside.Reply"
    ok: bool
    reason: str = text("", max_len=1024)
    request_id: str = text("")


# --- arm ------------------------------------------------------------------------------

ARM_DOF = 5


@dataclass(kw_only=True)
class ArmState(Message):
    """What the arm is doing, published by the driver at >= 100 Hz."""

    SCHEMA: ClassVar[str] = "farside.ArmState"
    sim_time_s: float
    position_rad: np.ndarray = array((ARM_DOF,))
    velocity_rad_s: np.ndarray = array((ARM_DOF,))
    target_rad: np.ndarray = array((ARM_DOF,))
    gripper_width_m: float
    gripper_target_m: float
    ee_position_in_base_m: np.ndarray = array((3,))
    ee_quat_in_base_wxyz: np.ndarray = array((4,))
    mode: str = text()  # "hold" | "streaming" | "program"
    program_id: str = text("")


@dataclass(kw_only=True)
class JointTarget(Message):
    """A streaming joint target (newest wins); the driver holds if they stop coming."""

    SCHEMA: ClassVar[str] = "farside.JointTarget"
    VERSION: ClassVar[int] = 3  # v2: ttl_ms; v3: holder
    position_rad: np.ndarray = array((ARM_DOF,))
    ttl_ms: float = 0.0  # discarded if older than this on arrival (0 = no limit)
    holder: str = text("", max_len=HOLDER_MAX_CHARS)  # the control lease it is sent under ("" = none)

    def check(self) -> None:
        _check_ttl(self)


@dataclass(kw_only=True)
class JointTrajectory(Message):
    """A whole arm program: waypoints reached at times from the program's start."""

    SCHEMA: ClassVar[str] = "farside.JointTrajectory"
    VERSION: ClassVar[int] = 3  # v2: ttl_ms; v3: holder
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    program_id: str = text(max_len=128)
    time_from_start_s: np.ndarray = array((None,), max_elems=10_000)
    position_rad: np.ndarray = array((None, ARM_DOF), max_elems=50_000)
    ttl_ms: float = 0.0
    holder: str = text("", max_len=HOLDER_MAX_CHARS)

    def check(self) -> None:
        _check_ttl(self)
        n = len(self.time_from_start_s)
        _require(type(self), len(self.program_id) > 0, "program_id", "must not be empty")
        _require(type(self), n > 0, "time_from_start_s", "a program needs at least one waypoint")
        _require(
            type(self),
            self.position_rad.shape[0] == n,
            "position_rad",
            f"has {self.position_rad.shape[0]} rows for {n} times",
        )
        _require(type(self), bool(self.time_from_start_s[0] >= 0), "time_from_start_s", "must start at or after 0")
        _require(
            type(self), bool(np.all(np.diff(self.time_from_start_s) > 0)), "time_from_start_s", "must increase strictly"
        )


@dataclass(kw_only=True)
class ProgramStatus(Message):
    """Progress of the running program, then its end."""

    SCHEMA: ClassVar[str] = "farside.ProgramStatus"
    program_id: str = text(max_len=128)
    state: str = text()  # "running" | "paused" | "done" | "aborted"
    progress: float
    reason: str = text("", max_len=1024)


GRIPPER_COMMANDS = ("open", "close")


@dataclass(kw_only=True)
class GripperCommand(Message):
    SCHEMA: ClassVar[str] = "farside.GripperCommand"
    VERSION: ClassVar[int] = 3  # v2: ttl_ms; v3: holder
    command: str = text()
    ttl_ms: float = 0.0
    holder: str = text("", max_len=HOLDER_MAX_CHARS)

    def check(self) -> None:
        _check_ttl(self)
        _require(
            type(self),
            self.command in GRIPPER_COMMANDS,
            "command",
            f"{self.command!r} is not one of {GRIPPER_COMMANDS}",
        )


@dataclass(kw_only=True)
class StopRequest(Message):
    """Stop the arm (abort any program, hold) and the base."""

    SCHEMA: ClassVar[str] = "farside.StopRequest"
    reason: str = text("", max_len=256)


# --- base -----------------------------------------------------------------------------

WHEELS = 4


@dataclass(kw_only=True)
class Twist(Message):
    """Base velocity command in the base frame (x forward, y left, z up)."""

    SCHEMA: ClassVar[str] = "farside.Twist"
    VERSION: ClassVar[int] = 3  # v2: ttl_ms; v3: holder
    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float
    ttl_ms: float = 0.0
    holder: str = text("", max_len=HOLDER_MAX_CHARS)

    def check(self) -> None:
        _check_ttl(self)


@dataclass(kw_only=True)
class Odometry(Message):
    """Base pose in the odometry frame (where it started) and its velocity in the base frame."""

    SCHEMA: ClassVar[str] = "farside.Odometry"
    VERSION: ClassVar[int] = 2  # v2: cmd_vel_stamp_ns
    sim_time_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float
    commanded: np.ndarray = array((3,))  # the limited twist being applied
    cmd_vel_stamp_ns: int = 0  # the stamp of the cmd_vel in force (0: none yet): when a command took effect


@dataclass(kw_only=True)
class WheelCommand(Message):
    """Remote-internal: wheel speeds from the base service to the simulated hardware."""

    SCHEMA: ClassVar[str] = "farside.WheelCommand"
    wheel_rad_s: np.ndarray = array((WHEELS,))


@dataclass(kw_only=True)
class WheelState(Message):
    """Remote-internal: the simulated wheel encoders."""

    SCHEMA: ClassVar[str] = "farside.WheelState"
    sim_time_s: float
    wheel_rad_s: np.ndarray = array((WHEELS,))


# --- cameras --------------------------------------------------------------------------

MAX_IMAGE_BYTES = 8 * 1024 * 1024


@dataclass(kw_only=True)
class CameraInfo(Message):
    """Pinhole intrinsics of one camera; colour and depth are aligned (same pixel grid)."""

    SCHEMA: ClassVar[str] = "farside.CameraInfo"
    camera: str = text(max_len=64)
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale_m: float  # metres per depth unit

    def check(self) -> None:
        cls = type(self)
        _require(cls, 0 < self.width <= 8192 and 0 < self.height <= 8192, "width", "image size out of range")
        _require(cls, self.fx > 0 and self.fy > 0, "fx", "focal lengths must be positive")
        _require(cls, self.depth_scale_m > 0, "depth_scale_m", "must be positive")


COLOR_CODECS = ("jpeg", "h264")  # common.image_codec (JPEG) and common.video_codec (H.264)


@dataclass(kw_only=True)
class ColorFrame(Message):
    """A colour image, stamped with the sim time of the state it shows, in ``codec``: a
    JPEG in ``jpeg``, or one H.264 access unit in ``data`` (decoded in order: a picture may
    refer to the ones before it, back to the last ``keyframe``; the publisher's ``seq``
    tells a gap). The codec's field must hold the image; the other is ignored."""

    SCHEMA: ClassVar[str] = "farside.ColorFrame"
    VERSION: ClassVar[int] = 2  # 2: ``codec``, ``keyframe`` and ``data`` (H.264) added
    MAX_BYTES: ClassVar[int] = MAX_IMAGE_BYTES + 4096
    camera: str = text(max_len=64)
    frame_index: int
    sim_time_s: float
    capture_ns: int  # wall clock when the rendered state was taken
    jpeg: bytes = field(default=b"", metadata={"max_len": MAX_IMAGE_BYTES})
    codec: str = text("jpeg", max_len=16)
    keyframe: bool = True  # decodable on its own (every JPEG; an H.264 IDR)
    data: bytes = field(default=b"", metadata={"max_len": MAX_IMAGE_BYTES})

    def check(self) -> None:
        cls = type(self)
        _require(cls, self.codec in COLOR_CODECS, "codec", f"{self.codec!r} is not one of {COLOR_CODECS}")
        _require(
            cls,
            bool(self.image_bytes),
            "jpeg" if self.codec == "jpeg" else "data",
            f"a {self.codec} frame without its image",
        )

    @property
    def image_bytes(self) -> bytes:
        """The encoded image, whichever the codec."""
        return self.jpeg if self.codec == "jpeg" else self.data


DEPTH_CODECS = ("zstd", "png")  # common.image_codec encodes and decodes them
DEPTH_SCALES = (1, 2, 4)  # a depth frame's block size (DepthFrame.scale)


@dataclass(kw_only=True)
class DepthFrame(Message):
    """A lossless uint16 depth image (units of CameraInfo.depth_scale_m, 0 = no reading),
    encoded as ``codec`` says (zstd: Blosc2 byte shuffle + zstd; png: 16-bit grayscale).
    ``scale`` > 1: the camera's image in blocks of scale x scale pixels, (H / scale, W / scale)
    (common.image_codec.downscale_depth_mm: a thin link's depth)."""

    SCHEMA: ClassVar[str] = "farside.DepthFrame"
    VERSION: ClassVar[int] = 3  # 2: ``codec`` added, the image moved from ``png`` to ``data``; 3: ``scale``
    MAX_BYTES: ClassVar[int] = MAX_IMAGE_BYTES + 4096
    camera: str = text(max_len=64)
    frame_index: int
    sim_time_s: float
    capture_ns: int
    codec: str = text("zstd", max_len=16)
    data: bytes = blob(max_len=MAX_IMAGE_BYTES)
    scale: int = 1

    def check(self) -> None:
        _require(type(self), self.codec in DEPTH_CODECS, "codec", f"{self.codec!r} is not one of {DEPTH_CODECS}")
        _require(type(self), self.scale in DEPTH_SCALES, "scale", f"{self.scale!r} is not one of {DEPTH_SCALES}")


CAMERA_STREAMS = ("color", "depth")


@dataclass(kw_only=True)
class StreamFeedback(Message):
    """How one camera's stream arrives at the local site, for the camera to fit the link.

    ``queue_delay_ms`` is the newest frames' latency above the least latency seen lately:
    a queue building somewhere on the path, measured without trusting the two clocks.
    """

    SCHEMA: ClassVar[str] = "farside.StreamFeedback"
    camera: str = text(max_len=64)
    window_s: float  # the span these figures cover
    frames: int  # frames of this stream received in the window
    frames_lost: int  # frames of this stream in the window that never arrived (gaps in its publisher's seq)
    bytes_received: int
    latency_p50_ms: float
    queue_delay_ms: float
    stream: str = text("color", max_len=16)  # which of the camera's streams: colour and depth have their own rates

    def check(self) -> None:
        cls = type(self)
        _require(cls, self.stream in CAMERA_STREAMS, "stream", f"{self.stream!r} is not one of {CAMERA_STREAMS}")
        _require(cls, 0 < self.window_s <= 60, "window_s", "must be in (0, 60] s")
        _require(
            cls,
            self.frames >= 0 and self.frames_lost >= 0 and self.bytes_received >= 0,
            "frames",
            "counts must be >= 0",
        )
        _require(cls, self.queue_delay_ms >= 0, "queue_delay_ms", "must be >= 0")


@dataclass(kw_only=True)
class KeyframeRequest(Message):
    """A receiver asks a camera for an H.264 keyframe: it joined the stream, or lost a
    picture (or could not decode one) and refuses the rest until a keyframe comes. With
    ``whole_depth`` it asks for a depth frame at full resolution instead (a consumer that
    needs one waits while a thin link's depth comes in pixel blocks), not for a keyframe."""

    SCHEMA: ClassVar[str] = "farside.KeyframeRequest"
    VERSION: ClassVar[int] = 2  # 2: ``whole_depth``
    camera: str = text(max_len=64)
    reason: str = text("", max_len=256)
    whole_depth: bool = False


# --- simulation (remote site internal) ------------------------------------------------


@dataclass(kw_only=True)
class SimWorld(Message):
    """The full simulator state, for the remote site's simulated sensors (the cameras) only."""

    SCHEMA: ClassVar[str] = "farside.SimWorld"
    MAX_BYTES: ClassVar[int] = 256 * 1024
    sim_time_s: float
    qpos: np.ndarray = array((None,), max_elems=10_000)
    realtime_factor: float


@dataclass(kw_only=True)
class SimTruth(Message):
    """Ground truth for scoring and the scenarios' simulated operator; no service reads it."""

    SCHEMA: ClassVar[str] = "farside.SimTruth"
    VERSION: ClassVar[int] = 2  # v2: camera_fovy_deg
    MAX_BYTES: ClassVar[int] = 256 * 1024
    sim_time_s: float
    base_pose: np.ndarray = array((3,))  # world x, y, yaw
    body_names: list[str] = field(default_factory=list)
    body_positions_m: np.ndarray = array((None, 3))
    body_quats_wxyz: np.ndarray = array((None, 4))
    camera_names: list[str] = field(default_factory=list)
    world_from_cameras: np.ndarray = array((None, 4, 4))  # OpenCV camera convention
    # The render's true vertical field of view per camera (the published intrinsics may be a factory calibration's).
    camera_fovy_deg: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata=array((None,)).metadata)
    box_names: list[str] = field(default_factory=list)  # static boxes: workpiece, table, obstacles
    world_from_boxes: np.ndarray = array((None, 4, 4))
    box_half_sizes_m: np.ndarray = array((None, 3))
    robot_obstacle_contacts: int = 0


# --- handheld attitude device (local site) -------------------------------------------


@dataclass(kw_only=True)
class ImuAttitude(Message):
    """Attitude of the operator's handheld device in its own geographic frame."""

    SCHEMA: ClassVar[str] = "farside.ImuAttitude"
    quat_wxyz: np.ndarray = array((4,))
    stale: bool  # no data from the device for longer than the stale timeout
    age_ms: float  # since the last attitude message from the device
    source: str = text("", max_len=128)  # e.g. "udpin:0.0.0.0:14550"

    def check(self) -> None:
        _require(
            type(self), abs(float(np.linalg.norm(self.quat_wxyz)) - 1.0) < 1e-3, "quat_wxyz", "is not a unit quaternion"
        )


IMU_BUTTONS = ("start", "stop", "faster", "slower", "clutch")  # clutch: held, the tool follows the device live


@dataclass(kw_only=True)
class ImuButtons(Message):
    """The device's four buttons: what is held now, and what was pressed since the last message."""

    SCHEMA: ClassVar[str] = "farside.ImuButtons"
    held: list[str] = field(default_factory=list)
    pressed: list[str] = field(default_factory=list)  # rising edges

    def check(self) -> None:
        for name in (*self.held, *self.pressed):
            _require(type(self), name in IMU_BUTTONS, "held", f"{name!r} is not one of {IMU_BUTTONS}")


# --- registration (local site) --------------------------------------------------------


@dataclass(kw_only=True)
class RegistrationRequest(Message):
    """Run the online camera-to-robot registration for these cameras (empty = all)."""

    SCHEMA: ClassVar[str] = "farside.RegistrationRequest"
    cameras: list[str] = field(default_factory=list)


@dataclass(kw_only=True)
class RegistrationResult(Message):
    """The registered pose of one camera in the robot base frame, with its quality."""

    SCHEMA: ClassVar[str] = "farside.RegistrationResult"
    camera: str = text(max_len=64)
    ok: bool
    reason: str = text("", max_len=1024)
    base_from_camera: np.ndarray = array((4, 4))
    marker_in_base_m: np.ndarray = array((None, 3))  # the stops, from forward kinematics
    marker_in_camera_m: np.ndarray = array((None, 3))  # the same stops, seen by the camera
    residuals_mm: np.ndarray = array((None,))
    inliers: np.ndarray = array((None,), dtype="|b1")
    rms_mm: float
    sim_time_s: float


# --- teaching (local site) ------------------------------------------------------------

PATH_EDITS = ("add", "insert", "move", "delete", "reorder", "clear")


@dataclass(kw_only=True)
class PathEdit(Message):
    """Edit the taught path. add/insert/move take a click (camera, u, v) on a colour image;
    insert/move/delete take ``index``; reorder takes ``order`` (a permutation)."""

    SCHEMA: ClassVar[str] = "farside.PathEdit"
    op: str = text(max_len=16)
    camera: str = text("", max_len=64)
    u: float = 0.0
    v: float = 0.0
    index: int = -1
    order: list[int] = field(default_factory=list)

    def check(self) -> None:
        _require(type(self), self.op in PATH_EDITS, "op", f"{self.op!r} is not one of {PATH_EDITS}")


@dataclass(kw_only=True)
class TaughtPath(Message):
    """The taught path as it stands: positions in the base frame and attitudes per point."""

    SCHEMA: ClassVar[str] = "farside.TaughtPath"
    revision: int
    positions_m: np.ndarray = array((None, 3))
    quats_wxyz: np.ndarray = array((None, 4))
    attitude_residual_deg: np.ndarray = array((None,))  # requested vs reachable attitude
    speed_scale: float = 1.0
    status: str = text("", max_len=1024)


TEACH_COMMANDS = ("calibrate_imu", "teach_attitude", "simulate", "execute", "save", "load", "export_xml", "import_xml")


@dataclass(kw_only=True)
class TeachCommand(Message):
    SCHEMA: ClassVar[str] = "farside.TeachCommand"
    command: str = text(max_len=32)
    path: str = text("", max_len=1024)  # file for save/load/export/import
    # simulate/execute: the path revision the operator saw; another is refused, so what
    # runs is what was shown. -1: not checked (scripts that just taught the path).
    revision: int = -1
    overwrite: bool = False  # save/export: replace a file this service did not write

    def check(self) -> None:
        _require(
            type(self), self.command in TEACH_COMMANDS, "command", f"{self.command!r} is not one of {TEACH_COMMANDS}"
        )


# --- operator presence --------------------------------------------------------------


@dataclass(kw_only=True)
class OperatorHeartbeat(Message):
    """The local site is there: sent by its supervisor; its absence makes the robot hold."""

    SCHEMA: ClassVar[str] = "farside.OperatorHeartbeat"
    period_ms: float


# --- diagnostics ----------------------------------------------------------------------


@dataclass(kw_only=True)
class ServiceHealth(Message):
    """Per-service counters, published about once a second."""

    SCHEMA: ClassVar[str] = "farside.ServiceHealth"
    site: str = text(max_len=32)
    service: str = text(max_len=64)
    rejected: dict[str, int] = field(default_factory=dict)  # "<key>: <cause>" -> count
    stats: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)  # what a number cannot say, e.g. "journal": why not on disk


# --- mobile manipulation (issue 4) -------------------------------------------------

ROUTE_OPS = ("follow", "cancel")
MAX_ROUTE_POINTS = 512


def _empty_array(shape: tuple[int | None, ...], **kw: Any) -> Any:
    """An ``array`` field that defaults to empty (0 rows)."""
    meta = array(shape, **kw).metadata
    zero = tuple(0 if s is None else s for s in shape)
    return field(default_factory=lambda: np.zeros(zero), metadata=meta)


@dataclass(kw_only=True)
class BaseRoute(Message):
    """A checked route for the remote base to follow (query on base/route). "follow" with
    the same ``route_id`` again refreshes it: the base stops when refreshes stop for its
    ``route_timeout_ms``. Waypoints in the base's odometry frame (the planner re-expresses
    its world route through its odometry correction); ``headings_rad`` per segment;
    ``goal_yaw_rad`` is used if ``has_goal_yaw``. ``continues``: the id of the active route
    this one re-expresses after the correction changed (the base keeps its progress)."""

    SCHEMA: ClassVar[str] = "farside.BaseRoute"
    route_id: str = text(max_len=64)
    op: str = text("follow", max_len=16)
    waypoints_xy_m: np.ndarray = _empty_array((None, 2), max_elems=2 * MAX_ROUTE_POINTS)
    headings_rad: np.ndarray = _empty_array((None,), max_elems=MAX_ROUTE_POINTS)
    has_goal_yaw: bool = False
    goal_yaw_rad: float = 0.0
    ttl_ms: float = 0.0
    continues: str = text("", max_len=64)

    def check(self) -> None:
        _check_ttl(self)
        _require(type(self), self.op in ROUTE_OPS, "op", f"{self.op!r} is not one of {ROUTE_OPS}")
        _require(type(self), len(self.route_id) > 0, "route_id", "must not be empty")
        if self.op == "follow":
            n = len(self.waypoints_xy_m)
            _require(type(self), n >= 2, "waypoints_xy_m", "a route needs at least 2 waypoints")
            _require(type(self), len(self.headings_rad) == n - 1, "headings_rad", f"needs {n - 1} segment headings")


@dataclass(kw_only=True)
class RouteStatus(Message):
    """What the base's route follower is doing (base/route/status, 10 Hz)."""

    SCHEMA: ClassVar[str] = "farside.RouteStatus"
    route_id: str = text("", max_len=64)
    state: str = text(max_len=16)  # idle | following | stale | done | cancelled
    segment: int = 0
    remaining_m: float = 0.0
    reason: str = text("", max_len=512)


@dataclass(kw_only=True)
class ObjectList(Message):
    """Tracked objects (perception/objects): stable ids, class labels, positions in the
    world (odometry) frame and in the base frame at the time of the frame."""

    SCHEMA: ClassVar[str] = "farside.ObjectList"
    camera: str = text(max_len=64)
    frame_sim_time_s: float = 0.0
    ids: list[int] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    positions_in_world_m: np.ndarray = _empty_array((None, 3), max_elems=3 * 256)
    positions_in_base_m: np.ndarray = _empty_array((None, 3), max_elems=3 * 256)
    hits: list[int] = field(default_factory=list)  # frames the track was seen in
    yaws_rad: np.ndarray = _empty_array((None,), max_elems=256)  # about z, mod pi/2 (square outlines), 0 where unknown
    position_std_m: np.ndarray = _empty_array((None,), max_elems=256)  # spread of each track's detections (x, y), m

    def check(self) -> None:
        n = len(self.ids)
        for name in ("labels", "hits"):
            _require(type(self), len(getattr(self, name)) == n, name, f"needs {n} entries")
        _require(type(self), len(self.yaws_rad) in (0, n), "yaws_rad", f"needs 0 or {n} entries")
        _require(type(self), len(self.position_std_m) in (0, n), "position_std_m", f"needs 0 or {n} entries")
        for name in ("positions_in_world_m", "positions_in_base_m"):
            _require(type(self), len(getattr(self, name)) == n, name, f"needs {n} rows")


@dataclass(kw_only=True)
class BasePose(Message):
    """The base's planar pose in the world as the overhead camera sees it (perception/base_pose,
    per frame): a rectangle fitted to the platform in the depth image, at ``sim_time_s`` of
    the frame. ``ok`` False with ``reason`` when the fit was refused (hidden, absent, the
    wrong size); the planner corrects its odometry with the ok ones only."""

    SCHEMA: ClassVar[str] = "farside.BasePose"
    camera: str = text(max_len=64)
    sim_time_s: float = 0.0
    ok: bool = False
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    length_m: float = 0.0  # the fitted rectangle (the footprint is 0.58 x 0.38 m)
    width_m: float = 0.0
    fill: float = 0.0  # share of the rectangle the blob covers
    reason: str = text("", max_len=512)

    def check(self) -> None:
        cls = type(self)
        _require(cls, self.sim_time_s >= 0, "sim_time_s", "must be >= 0")
        _require(
            cls, abs(self.x_m) <= 1e3 and abs(self.y_m) <= 1e3, "x_m", "position out of range (|x|, |y| <= 1000 m)"
        )
        _require(cls, abs(self.yaw_rad) <= math.pi + 1e-6, "yaw_rad", "must be in [-pi, pi]")
        _require(cls, 0 <= self.length_m <= 10 and 0 <= self.width_m <= 10, "length_m", "extent must be in [0, 10] m")
        _require(cls, 0 <= self.fill <= 1.5, "fill", "must be in [0, 1.5]")


@dataclass(kw_only=True)
class FloorCalibration(Message):
    """The overhead camera's pose over the floor, calibrated once by perception from the
    surveyed floor markers (perception/calibration, repeated every 2 s for late joiners):
    ``world_from_camera`` (OpenCV camera axes) lifts depth to the world, ``floor_from_image``
    maps pixels to floor metres. Planning uses it instead of calibrating again."""

    SCHEMA: ClassVar[str] = "farside.FloorCalibration"
    camera: str = text(max_len=64)
    world_from_camera: np.ndarray = array((4, 4))
    floor_from_image: np.ndarray = array((3, 3))
    rms_px: float = 0.0
    marker_px: np.ndarray = array((None, 2), max_elems=64)

    def check(self) -> None:
        cls = type(self)
        _require(
            cls, np.allclose(self.world_from_camera[3], [0, 0, 0, 1]), "world_from_camera", "not a rigid transform"
        )
        _require(cls, 0 <= self.rms_px <= 100, "rms_px", "must be in [0, 100] px")


TASK_OPS = ("plan", "confirm", "edit", "cancel")
ROUTE_EDIT_OPS = ("insert", "move", "delete")


@dataclass(kw_only=True)
class TaskRequest(Message):
    """The operator's intent for the mobile pick-and-place (query on planning/task):
    plan (objects by track id, the box by id; algorithm astar|dijkstra), edit the planned
    route's via points (insert/move/delete at ``index``, ``xy_m``), confirm (drive, pick and
    place), cancel."""

    SCHEMA: ClassVar[str] = "farside.TaskRequest"
    op: str = text(max_len=16)
    object_ids: list[int] = field(default_factory=list)
    box_id: int = -1
    algorithm: str = text("astar", max_len=16)
    plan_id: str = text("", max_len=64)
    edit_op: str = text("", max_len=16)
    index: int = 0
    xy_m: np.ndarray = _empty_array((None,), max_elems=2)

    def check(self) -> None:
        cls = type(self)
        _require(cls, self.op in TASK_OPS, "op", f"{self.op!r} is not one of {TASK_OPS}")
        _require(
            cls, self.algorithm in ("astar", "dijkstra"), "algorithm", f"{self.algorithm!r} is not astar or dijkstra"
        )
        if self.op == "plan":
            _require(cls, 0 < len(self.object_ids) <= 16, "object_ids", "select 1..16 objects")
            _require(cls, len(set(self.object_ids)) == len(self.object_ids), "object_ids", "has repeated ids")
        if self.op == "edit":
            _require(cls, self.edit_op in ROUTE_EDIT_OPS, "edit_op", f"{self.edit_op!r} is not one of {ROUTE_EDIT_OPS}")
            _require(cls, self.edit_op == "delete" or len(self.xy_m) == 2, "xy_m", "insert and move need (x, y)")


@dataclass(kw_only=True)
class PlannedRoute(Message):
    """The planner's current route (planning/route): for the operator to see, edit, confirm."""

    SCHEMA: ClassVar[str] = "farside.PlannedRoute"
    plan_id: str = text(max_len=64)
    algorithm: str = text(max_len=16)
    waypoints_xy_m: np.ndarray = array((None, 2), max_elems=2 * MAX_ROUTE_POINTS)
    headings_rad: np.ndarray = array((None,), max_elems=MAX_ROUTE_POINTS)
    via_xy_m: np.ndarray = array((None, 2), max_elems=2 * 64)
    stand_xy_m: np.ndarray = array((2,))
    stand_yaw_rad: float = 0.0
    length_m: float = 0.0
    min_clearance_m: float = 0.0  # on the planner's grid, a lower bound
    revision: int = 0


@dataclass(kw_only=True)
class TaskStatus(Message):
    """Progress of the mobile pick-and-place (planning/status, on change and 2 Hz)."""

    SCHEMA: ClassVar[str] = "farside.TaskStatus"
    plan_id: str = text("", max_len=64)
    state: str = text(max_len=32)  # idle | planned | driving | picking | done | failed | cancelled
    objects_total: int = 0
    objects_placed: int = 0
    grasp_retries: int = 0
    replans: int = 0
    path_length_m: float = 0.0
    reason: str = text("", max_len=1024)
    pose_corrections: int = 0  # routes re-sent because the camera moved the odometry correction
    objects_verified: int = 0  # placed objects the overhead camera sees in the box once the arm is clear


# --- the control lease (issue 13) ----------------------------------------------------

CONTROL_OPS = ("claim", "renew", "release")


@dataclass(kw_only=True)
class ControlRequest(Message):
    """Claim, renew or release the robot's control lease (control/lease, served by the
    driver). While a holder has it, the robot obeys motion commands only from that holder."""

    SCHEMA: ClassVar[str] = "farside.ControlRequest"
    op: str = text(max_len=16)
    holder: str = text(max_len=HOLDER_MAX_CHARS)
    ttl_ms: float = 0.0

    def check(self) -> None:
        _check_ttl(self)
        _require(type(self), self.op in CONTROL_OPS, "op", f"{self.op!r} is not one of {CONTROL_OPS}")
        _require(type(self), len(self.holder) > 0, "holder", "must not be empty")


@dataclass(kw_only=True)
class ControlState(Message):
    """Who holds the robot's control lease (control/state), on each change and a few times a second."""

    SCHEMA: ClassVar[str] = "farside.ControlState"
    holder: str = text("", max_len=HOLDER_MAX_CHARS)  # "" = free
    held_s: float = 0.0
    timeout_ms: float = 0.0
    refused: int = 0  # motion commands refused because another client held control, since start
