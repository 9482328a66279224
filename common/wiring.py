"""The wiring of farside, as data: every key with its message, kind and QoS, and which
service of which site publishes, subscribes, serves or requests it.

One table, read by everything that used to repeat it: the Node checks each declaration a
service makes against its entry here and takes the publisher's QoS from the key (so a key
has one priority, whoever sends it); the remote router's access control
(``common.security.acl``), ``Keys.command_keys()``, the key table in common/README.md and
``farside graph`` are all made from it, and tests fail when any of them, or the code,
disagrees.

Keys are written relative to ``farside/<robot>/``. ``{camera}``, ``{site}`` and ``{service}``
stand for one chunk; a service's port may also be a Zenoh key expression (``health/**``).
A Node whose (site, name) is not a service here (a tool, a script, a test) is not checked.
"""

from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, field

import zenoh

from common.keys import Keys

SITES_IN_ORDER = ("remote", "local")
KINDS = ("stream", "request", "token")
DIRECTIONS = ("publishes", "subscribes", "serves", "requests", "watches")


@dataclass(frozen=True)
class Qos:
    """How a key's samples travel. A request's priority is also its reply's."""

    priority: str = "DATA"  # a zenoh.Priority member name
    express: bool = False  # sent at once, not batched
    drop: bool = True  # DROP congestion control (newest wins) over BLOCK (must arrive)

    @property
    def zenoh_priority(self) -> zenoh.Priority:
        return getattr(zenoh.Priority, self.priority)


@dataclass(frozen=True)
class Key:
    template: str  # relative to farside/<robot>/
    message: str  # the message type (a request's: the request; its answer is a Reply)
    kind: str  # "stream", "request" or "token" (liveliness)
    note: str
    qos: Qos = field(default_factory=Qos)


REAL_TIME = Qos("REAL_TIME", express=True)  # commands, stop, presence of the operator
STATE = Qos("DATA_HIGH")  # the robot's state: the control link, never behind video
MUST_ARRIVE = Qos(drop=False)  # a path, a result: the newest is not enough if one is lost
EDGE = Qos(express=True, drop=False)  # button edges: at once, and every one

KEYS: tuple[Key, ...] = (
    Key("camera/{camera}/color", "ColorFrame", "stream", "H.264 or JPEG; every frame (H.264 decodes in order)"),
    Key(
        "camera/{camera}/depth",
        "DepthFrame",
        "stream",
        "uint16 mm, zstd or PNG; newest only, own rate",
        Qos("DATA_LOW"),
    ),
    Key("camera/{camera}/info", "CameraInfo", "stream", "intrinsics, 1 Hz"),
    Key(
        "camera/{camera}/feedback",
        "StreamFeedback",
        "stream",
        "how frames arrive, 5 Hz: the camera fits the link",
        Qos("DATA_HIGH"),
    ),
    Key("camera/{camera}/keyframe", "KeyframeRequest", "stream", "≤ 2/s per receiver, on joining or a lost picture"),
    Key("arm/state", "ArmState", "stream", "100 Hz", STATE),
    Key("arm/target", "JointTarget", "stream", "streaming; newest wins, the driver's deadman holds", REAL_TIME),
    Key(
        "arm/program",
        "JointTrajectory",
        "request",
        "a checked program; run at most once per id",
        Qos("INTERACTIVE_HIGH"),
    ),
    Key("arm/program/status", "ProgramStatus", "stream", "progress and end of each program", STATE),
    Key("arm/gripper", "GripperCommand", "request", "open or close", Qos("INTERACTIVE_HIGH")),
    Key("stop", "StopRequest", "request", "every replier (driver and base) stops", REAL_TIME),
    Key("base/cmd_vel", "Twist", "stream", "streaming; the base clamps to its limits", REAL_TIME),
    Key("base/odom", "Odometry", "stream", "100 Hz", STATE),
    Key("base/route", "BaseRoute", "request", "refreshed while the base drives it", Qos("INTERACTIVE_HIGH")),
    Key("base/route/status", "RouteStatus", "stream", "while a route runs", STATE),
    Key("base/wheel/cmd", "WheelCommand", "stream", "remote only: base service → simulator", Qos(express=True)),
    Key("base/wheel/state", "WheelState", "stream", "remote only: simulator → base service", Qos(express=True)),
    Key("sim/world", "SimWorld", "stream", "remote only: simulator → simulated cameras"),
    Key("sim/truth", "SimTruth", "stream", "ground truth for scoring; no service subscribes (tested)"),
    Key("imu/attitude", "ImuAttitude", "stream", "from the MAVLink bridge", Qos(express=True)),
    Key("imu/buttons", "ImuButtons", "stream", "button edges, from the bridge or the console", EDGE),
    Key(
        "registration/run",
        "RegistrationRequest",
        "request",
        'answered "started" with the run id',
        Qos("INTERACTIVE_HIGH"),
    ),
    Key(
        "registration/camera/{camera}",
        "RegistrationResult",
        "stream",
        "pose, residuals, RMS; repeated every 2 s",
        MUST_ARRIVE,
    ),
    Key("teach/edit", "PathEdit", "request", "an edit of the taught path", Qos("INTERACTIVE_HIGH")),
    Key("teach/command", "TeachCommand", "request", "check, execute, save, load, ...", Qos("INTERACTIVE_HIGH")),
    Key("teach/path", "TaughtPath", "stream", "on change and 1 Hz", MUST_ARRIVE),
    Key("teach/preview/{camera}", "ColorFrame", "stream", "the AR preview, JPEG, 10 Hz"),
    Key("perception/objects", "ObjectList", "stream", "objects tracked by the overhead camera"),
    Key("perception/base_pose", "BasePose", "stream", "the base as the overhead camera sees it"),
    Key(
        "perception/calibration",
        "FloorCalibration",
        "stream",
        "the overhead camera over the floor, from the surveyed markers; every 2 s",
        MUST_ARRIVE,
    ),
    Key(
        "planning/task",
        "TaskRequest",
        "request",
        "select, plan, confirm, cancel a pick-and-place task",
        Qos("INTERACTIVE_HIGH"),
    ),
    Key("planning/route", "PlannedRoute", "stream", "the planned base route"),
    Key("planning/status", "TaskStatus", "stream", "the task's stage and progress"),
    Key(
        "control/lease",
        "ControlRequest",
        "request",
        "claim, renew, release control (the driver holds the lease)",
        Qos("INTERACTIVE_HIGH"),
    ),
    Key("control/state", "ControlState", "stream", "who holds control; on change and 5 Hz", REAL_TIME),
    Key(
        "operator/heartbeat",
        "OperatorHeartbeat",
        "stream",
        "20 Hz, from the local supervisor: the robot holds when it stops",
        REAL_TIME,
    ),
    Key("health/{site}/{service}", "ServiceHealth", "stream", "counters, stats, CPU; 1 Hz"),
    Key("alive/{site}/{service}", "token", "token", "liveliness: presence of each service"),
)


@dataclass(frozen=True)
class Service:
    """What one service declares. ``name`` is as in deploy/*_site.toml (a glob: ``camera_*``)."""

    site: str
    name: str
    does: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    requests: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()  # liveliness tokens

    def ports(self, direction: str) -> tuple[str, ...]:
        return getattr(self, direction)


# Every Node publishes its health and holds its liveliness token: implied, not listed.
_ROBOT_STATE = ("arm/state", "base/odom", "arm/program/status", "control/state")  # what a RobotClient follows

SERVICES: tuple[Service, ...] = (
    Service(
        "remote",
        "driver",
        "the MuJoCo physics: the arm, the gripper, the wheels; the control lease",
        publishes=("arm/state", "arm/program/status", "control/state", "base/wheel/state", "sim/world", "sim/truth"),
        subscribes=("arm/target", "base/wheel/cmd", "operator/heartbeat"),
        serves=("arm/program", "arm/gripper", "stop", "control/lease"),
        watches=("alive/local/*",),
    ),
    Service(
        "remote",
        "base",
        "youBot base: cmd_vel and routes to mecanum wheel speeds, odometry",
        publishes=("base/odom", "base/route/status", "base/wheel/cmd"),
        subscribes=("base/cmd_vel", "base/wheel/state", "control/state", "operator/heartbeat"),
        serves=("base/route", "stop"),
    ),
    Service(
        "remote",
        "camera_*",
        "a simulated RGB-D camera: renders, encodes, fits its stream to the link",
        publishes=("camera/{camera}/color", "camera/{camera}/depth", "camera/{camera}/info"),
        subscribes=("sim/world", "camera/{camera}/feedback", "camera/{camera}/keyframe"),
    ),
    Service(
        "local",
        "supervisor",
        "the local site's supervisor: the operator's heartbeat",
        publishes=("operator/heartbeat",),
    ),
    Service(
        "local",
        "monitor",
        "decodes the streams, measures rate and latency, tells the cameras how frames arrive",
        publishes=("camera/{camera}/feedback", "camera/{camera}/keyframe"),
        subscribes=("camera/{camera}/color", "camera/{camera}/depth", "camera/{camera}/info", "arm/state", "base/odom"),
        watches=("alive/*/*",),
    ),
    Service(
        "local",
        "imu_bridge",
        "the handheld MAVLink attitude device",
        publishes=("imu/attitude", "imu/buttons"),
    ),
    Service(
        "local",
        "registration",
        "online camera-to-robot registration with the wrist marker",
        publishes=("registration/camera/{camera}", "camera/{camera}/keyframe"),
        subscribes=("camera/{camera}/color", "camera/{camera}/depth", "camera/{camera}/info", *_ROBOT_STATE),
        serves=("registration/run",),
        requests=("arm/program", "control/lease", "stop"),
    ),
    Service(
        "local",
        "teaching",
        "clicks to taught points, attitude teaching, AR preview, checked programs",
        publishes=("teach/path", "teach/preview/{camera}", "camera/{camera}/keyframe"),
        subscribes=(
            "camera/{camera}/color",
            "camera/{camera}/depth",
            "camera/{camera}/info",
            "registration/camera/{camera}",
            "imu/attitude",
            "imu/buttons",
            *_ROBOT_STATE,
        ),
        serves=("teach/edit", "teach/command"),
        requests=("arm/program", "arm/gripper", "control/lease", "stop"),
    ),
    Service(
        "local",
        "console",
        "the operator's web console: cameras, taught path, teleoperation, link health",
        publishes=("arm/target", "base/cmd_vel", "imu/buttons", "camera/{camera}/keyframe"),
        subscribes=(
            "camera/{camera}/color",
            "camera/{camera}/depth",
            "camera/{camera}/info",
            "registration/camera/{camera}",
            "teach/path",
            "teach/preview/{camera}",
            "perception/objects",
            "planning/route",
            "planning/status",
            "health/**",
            *_ROBOT_STATE,
            "imu/attitude",  # the handheld device's live mode (console/imu_live.py)
            "imu/buttons",
        ),
        requests=(
            "teach/edit",
            "teach/command",
            "registration/run",
            "planning/task",
            "arm/program",
            "arm/gripper",
            "control/lease",
            "stop",
        ),
        watches=("alive/*/*",),
    ),
    Service(
        "local",
        "perception",
        "overhead RGB-D to tracked objects and the base's pose",
        publishes=("perception/objects", "perception/base_pose", "perception/calibration", "camera/{camera}/keyframe"),
        subscribes=("camera/{camera}/color", "camera/{camera}/depth", "camera/{camera}/info", "base/odom"),
    ),
    Service(
        "local",
        "planning",
        "mobile pick-and-place: floor map, stand point, route, drive, pick, place",
        publishes=("planning/route", "planning/status", "arm/target", "base/cmd_vel", "camera/{camera}/keyframe"),
        subscribes=(
            "camera/{camera}/color",
            "camera/{camera}/depth",
            "camera/{camera}/info",
            "perception/objects",
            "perception/base_pose",
            "perception/calibration",
            "base/route/status",
            *_ROBOT_STATE,
        ),
        serves=("planning/task",),
        requests=("arm/program", "arm/gripper", "base/route", "control/lease", "stop"),
    ),
)

_IMPLIED = {"publishes": ("health/{site}/{service}",)}


# --- lookups ----------------------------------------------------------------------------


def key_entry(relative: str) -> Key | None:
    """The Key whose template includes ``relative`` (a concrete key or expression), or None."""
    for key in KEYS:
        if _includes(key.template, relative):
            return key
    return None


def service(site: str, name: str) -> Service | None:
    """The wiring of the service ``name`` of ``site``, or None (a tool, a script, a test)."""
    for entry in SERVICES:
        if entry.site == site and fnmatch.fnmatchcase(name, entry.name):
            return entry
    return None


def undeclared_reason(entry: Service, direction: str, relative: str, message: str | None) -> str | None:
    """Why ``entry`` may not declare ``relative`` in ``direction`` (with ``message``), or None."""
    ports = entry.ports(direction) + _IMPLIED.get(direction, ())
    if not any(_includes(port, relative) for port in ports):
        return (
            f"the {entry.site} service {entry.name!r} {direction} {relative!r}, which common/wiring.py does not "
            f"list for it (it {direction}: {', '.join(ports) or 'nothing'})"
        )
    key = key_entry(relative)
    if key is not None and message not in (None, "raw", key.message):
        return f"{relative!r} carries {key.message}, not {message} (common/wiring.py)"
    return None


# --- what is made from it ---------------------------------------------------------------


def crossing(keys: Keys, *, kind: str) -> list[str]:
    """Key expressions the local site sends to the remote one: streams a local service
    publishes and a remote one subscribes (kind="stream"), or requests a local service
    sends and a remote one serves (kind="request"). The remote router's ACL admits these."""
    return [f"{keys.root}/{as_expression(key.template)}" for key in _crossing_keys(kind)]


def command_names() -> dict[str, str]:
    """Name → template of every key the local site sends to the remote one (``Keys.command_keys``)."""
    crossing_keys = _crossing_keys("stream") + _crossing_keys("request")
    return {re.sub(r"/?\{[a-z]+\}", "", k.template).replace("/", "_"): k.template for k in KEYS if k in crossing_keys}


def _crossing_keys(kind: str) -> list[Key]:
    send, take = ("publishes", "subscribes") if kind == "stream" else ("requests", "serves")

    def ported(site: str, direction: str, key: Key) -> bool:
        return any(_intersects(p, key.template) for s in SERVICES if s.site == site for p in s.ports(direction))

    return [k for k in KEYS if k.kind == kind and ported("local", send, k) and ported("remote", take, k)]


def producers(key: Key) -> list[str]:
    """Who sends ``key``'s messages: its publishers, or for a request, who asks."""
    send = "requests" if key.kind == "request" else "publishes"
    return _who(key, send, implied=key.template == "health/{site}/{service}")


def consumers(key: Key) -> list[str]:
    """Who takes them: its subscribers, for a request who serves it, for a token who watches."""
    take = "serves" if key.kind == "request" else ("watches" if key.kind == "token" else "subscribes")
    return _who(key, take)


def _who(key: Key, direction: str, implied: bool = False) -> list[str]:
    if implied or (key.kind == "token" and direction == "publishes"):
        return ["every service"]
    return [f"{s.site}/{s.name}" for s in SERVICES if any(_intersects(p, key.template) for p in s.ports(direction))]


# --- key expressions --------------------------------------------------------------------


def as_expression(template: str) -> str:
    """The Zenoh key expression of a template: each ``{name}`` is one chunk, ``*``."""
    return re.sub(r"\{[a-z]+\}", "*", template)


def _includes(port: str, relative: str) -> bool:
    return zenoh.KeyExpr(as_expression(port)).includes(zenoh.KeyExpr(as_expression(relative)))


def _intersects(a: str, b: str) -> bool:
    return zenoh.KeyExpr(as_expression(a)).intersects(zenoh.KeyExpr(as_expression(b)))
