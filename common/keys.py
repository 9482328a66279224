"""Every Zenoh key farside uses is built here, so the key space is one readable list.

farside/<robot>/camera/<cam>/{color,depth,info}   remote → local   frames, intrinsics
farside/<robot>/camera/<cam>/feedback            local → remote   StreamFeedback (the camera fits the link)
farside/<robot>/camera/<cam>/keyframe            local → remote   KeyframeRequest (an H.264 receiver joined or lost a picture)
farside/<robot>/arm/state                        remote → local   ArmState
farside/<robot>/arm/target                       local → remote   JointTarget (stream)
farside/<robot>/arm/program                      local → remote   JointTrajectory (query)
farside/<robot>/arm/program/status               remote → local   ProgramStatus
farside/<robot>/arm/gripper                      local → remote   GripperCommand (query)
farside/<robot>/stop                             local → remote   StopRequest (query)
farside/<robot>/base/cmd_vel                     local → remote   Twist (stream)
farside/<robot>/base/odom                        remote → local   Odometry
farside/<robot>/base/wheel/{cmd,state}           remote only      wheel speeds ↔ simulator
farside/<robot>/sim/world                        remote only      SimWorld (simulated sensors)
farside/<robot>/sim/truth                        scoring only     SimTruth (no service reads it)
farside/<robot>/imu/{attitude,buttons}           local only       ImuAttitude, ImuButtons
farside/<robot>/registration/run                 any → local      RegistrationRequest (query)
farside/<robot>/registration/camera/<cam>        local            RegistrationResult
farside/<robot>/teach/edit                       any → local      PathEdit (query)
farside/<robot>/teach/command                    any → local      TeachCommand (query)
farside/<robot>/teach/path                       local            TaughtPath
farside/<robot>/teach/preview/<cam>              local            ColorFrame (AR preview)
farside/<robot>/operator/heartbeat               local → remote   OperatorHeartbeat (20 Hz)
farside/<robot>/base/route                       local → remote   BaseRoute (query, refreshed)
farside/<robot>/base/route/status                remote → local   RouteStatus
farside/<robot>/perception/objects               local            ObjectList (tracked objects)
farside/<robot>/perception/base_pose             local            BasePose (the base seen by the overhead camera)
farside/<robot>/planning/task                    any → local      TaskRequest (query)
farside/<robot>/planning/route                   local            PlannedRoute
farside/<robot>/planning/status                  local            TaskStatus
farside/<robot>/control/lease                    local → remote   ControlRequest (query: claim, renew, release)
farside/<robot>/control/state                    remote → local   ControlState (who holds control)
farside/<robot>/health/<site>/<service>          both             ServiceHealth
farside/<robot>/alive/<site>/<service>           both             liveliness tokens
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
        """Keys the local site writes to the remote robot, by name (used by robustness tests)."""
        return {
            "arm_target": self.arm_target,
            "arm_program": self.arm_program,
            "arm_gripper": self.arm_gripper,
            "stop": self.stop,
            "base_cmd_vel": self.base_cmd_vel,
        }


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
