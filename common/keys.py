"""Every Zenoh key farside uses is built here, so a key is spelled in one place.

What each key carries, who publishes and who subscribes it, and its QoS are in
``common.wiring`` (``farside graph`` prints them, common/README.md tabulates them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
SITES = ("remote", "local")


def _checked(kind: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"{kind} name {name!r} must be letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True)
class Keys:
    """The key space of one robot."""

    robot: str = "youbot"

    def __post_init__(self) -> None:
        _checked("robot", self.robot)

    @property
    def root(self) -> str:
        return f"farside/{self.robot}"

    def camera_color(self, camera: str) -> str:
        return f"{self.root}/camera/{_checked('camera', camera)}/color"

    def camera_depth(self, camera: str) -> str:
        return f"{self.root}/camera/{_checked('camera', camera)}/depth"

    def camera_info(self, camera: str) -> str:
        return f"{self.root}/camera/{_checked('camera', camera)}/info"

    def camera_feedback(self, camera: str) -> str:
        return f"{self.root}/camera/{_checked('camera', camera)}/feedback"

    @property
    def camera_feedback_pattern(self) -> str:
        """Key expression matching every camera's feedback key."""
        return f"{self.root}/camera/*/feedback"

    def camera_keyframe(self, camera: str) -> str:
        return f"{self.root}/camera/{_checked('camera', camera)}/keyframe"

    @property
    def camera_keyframe_pattern(self) -> str:
        """Key expression matching every camera's keyframe-request key."""
        return f"{self.root}/camera/*/keyframe"

    @property
    def arm_state(self) -> str:
        return f"{self.root}/arm/state"

    @property
    def arm_target(self) -> str:
        return f"{self.root}/arm/target"

    @property
    def arm_program(self) -> str:
        return f"{self.root}/arm/program"

    @property
    def arm_program_status(self) -> str:
        return f"{self.root}/arm/program/status"

    @property
    def arm_gripper(self) -> str:
        return f"{self.root}/arm/gripper"

    @property
    def stop(self) -> str:
        return f"{self.root}/stop"

    @property
    def base_cmd_vel(self) -> str:
        return f"{self.root}/base/cmd_vel"

    @property
    def base_odom(self) -> str:
        return f"{self.root}/base/odom"

    @property
    def base_wheel_cmd(self) -> str:
        return f"{self.root}/base/wheel/cmd"

    @property
    def base_wheel_state(self) -> str:
        return f"{self.root}/base/wheel/state"

    @property
    def sim_world(self) -> str:
        return f"{self.root}/sim/world"

    @property
    def sim_truth(self) -> str:
        return f"{self.root}/sim/truth"

    @property
    def operator_heartbeat(self) -> str:
        return f"{self.root}/operator/heartbeat"

    @property
    def imu_attitude(self) -> str:
        return f"{self.root}/imu/attitude"

    @property
    def imu_buttons(self) -> str:
        return f"{self.root}/imu/buttons"

    @property
    def registration_run(self) -> str:
        return f"{self.root}/registration/run"

    def registration(self, camera: str) -> str:
        return f"{self.root}/registration/camera/{_checked('camera', camera)}"

    @property
    def teach_edit(self) -> str:
        return f"{self.root}/teach/edit"

    @property
    def teach_command(self) -> str:
        return f"{self.root}/teach/command"

    @property
    def teach_path(self) -> str:
        return f"{self.root}/teach/path"

    def teach_preview(self, camera: str) -> str:
        return f"{self.root}/teach/preview/{_checked('camera', camera)}"

    @property
    def base_route(self) -> str:
        return f"{self.root}/base/route"

    @property
    def base_route_status(self) -> str:
        return f"{self.root}/base/route/status"

    @property
    def perception_objects(self) -> str:
        return f"{self.root}/perception/objects"

    @property
    def perception_base_pose(self) -> str:
        return f"{self.root}/perception/base_pose"

    @property
    def perception_calibration(self) -> str:
        return f"{self.root}/perception/calibration"

    @property
    def planning_task(self) -> str:
        return f"{self.root}/planning/task"

    @property
    def planning_route(self) -> str:
        return f"{self.root}/planning/route"

    @property
    def planning_status(self) -> str:
        return f"{self.root}/planning/status"

    @property
    def control_lease(self) -> str:
        return f"{self.root}/control/lease"

    @property
    def control_state(self) -> str:
        return f"{self.root}/control/state"

    def health(self, site: str, service: str) -> str:
        return f"{self.root}/health/{_site(site)}/{_checked('service', service)}"

    def alive(self, site: str, service: str) -> str:
        return f"{self.root}/alive/{_site(site)}/{_checked('service', service)}"

    def alive_pattern(self, site: str = "*") -> str:
        """Key expression matching the liveliness tokens of one site (or both)."""
        return f"{self.root}/alive/{site if site == '*' else _site(site)}/*"

    def command_keys(self) -> dict[str, str]:
        """Key expressions the local site sends to the remote robot, by name: the streams and
        requests that cross from a local service to a remote one in ``common.wiring`` (the
        remote router's ACL admits exactly these; robustness tests attack each)."""
        from common import wiring  # wiring builds on Keys

        return {name: f"{self.root}/{wiring.as_expression(t)}" for name, t in wiring.command_names().items()}


def _site(site: str) -> str:
    if site not in SITES:
        raise ValueError(f"site must be one of {SITES}, not {site!r}")
    return site


def parse_alive_key(key: str) -> tuple[str, str]:
    """(site, service) of a liveliness token key."""
    parts = key.split("/")
    if len(parts) < 5 or parts[-3] != "alive":
        raise ValueError(f"{key!r} is not a liveliness key")
    return parts[-2], parts[-1]
