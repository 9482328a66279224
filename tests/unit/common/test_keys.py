"""The Zenoh key space: every key as documented, strict names, no collisions."""

from __future__ import annotations

import itertools

import pytest

from common.keys import SITES, Keys, parse_alive_key

K = Keys()
CAMERA_BUILDERS = (
    "camera_color",
    "camera_depth",
    "camera_info",
    "camera_feedback",
    "camera_keyframe",
    "registration",
    "teach_preview",
)

BAD_NAMES = ["", "a/b", "/", "cam/", "*", "**", "cam*", "a b", " ", "cam ", "$*", "a?b", "a#b", "ü", "a.b", "a\tb"]


def _all_keys(keys: Keys) -> dict[str, str]:
    """Every key one robot uses, by a readable name of the builder and its arguments."""
    out = {
        name: getattr(keys, name)
        for name in (
            "arm_state",
            "arm_target",
            "arm_program",
            "arm_program_status",
            "arm_gripper",
            "stop",
            "base_cmd_vel",
            "base_odom",
            "base_wheel_cmd",
            "base_wheel_state",
            "sim_world",
            "sim_truth",
            "imu_attitude",
            "imu_buttons",
            "registration_run",
            "teach_edit",
            "teach_command",
            "teach_path",
            "operator_heartbeat",
            "base_route",
            "base_route_status",
            "perception_objects",
            "perception_base_pose",
            "perception_calibration",
            "planning_task",
            "planning_route",
            "planning_status",
            "control_lease",
            "control_state",
        )
    }
    for cam in ("main", "wrist", "run", "info"):  # also camera names equal to other key words
        for builder in CAMERA_BUILDERS:
            out[f"{builder}({cam})"] = getattr(keys, builder)(cam)
    for site in SITES:
        for service in ("driver", "base", "camera_main"):
            out[f"health({site},{service})"] = keys.health(site, service)
            out[f"alive({site},{service})"] = keys.alive(site, service)
    return out


def test_default_robot_and_root() -> None:
    assert K.robot == "youbot"
    assert K.root == "farside/youbot"
    assert Keys("rb-2_x").root == "farside/rb-2_x"


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        (K.camera_color("main"), "farside/youbot/camera/main/color"),
        (K.camera_depth("main"), "farside/youbot/camera/main/depth"),
        (K.camera_info("wrist"), "farside/youbot/camera/wrist/info"),
        (K.camera_feedback("main"), "farside/youbot/camera/main/feedback"),
        (K.arm_state, "farside/youbot/arm/state"),
        (K.arm_target, "farside/youbot/arm/target"),
        (K.arm_program, "farside/youbot/arm/program"),
        (K.arm_program_status, "farside/youbot/arm/program/status"),
        (K.arm_gripper, "farside/youbot/arm/gripper"),
        (K.stop, "farside/youbot/stop"),
        (K.base_cmd_vel, "farside/youbot/base/cmd_vel"),
        (K.base_odom, "farside/youbot/base/odom"),
        (K.base_wheel_cmd, "farside/youbot/base/wheel/cmd"),
        (K.base_wheel_state, "farside/youbot/base/wheel/state"),
        (K.sim_world, "farside/youbot/sim/world"),
        (K.sim_truth, "farside/youbot/sim/truth"),
        (K.imu_attitude, "farside/youbot/imu/attitude"),
        (K.imu_buttons, "farside/youbot/imu/buttons"),
        (K.registration_run, "farside/youbot/registration/run"),
        (K.registration("main"), "farside/youbot/registration/camera/main"),
        (K.teach_edit, "farside/youbot/teach/edit"),
        (K.teach_command, "farside/youbot/teach/command"),
        (K.teach_path, "farside/youbot/teach/path"),
        (K.operator_heartbeat, "farside/youbot/operator/heartbeat"),
        (K.base_route, "farside/youbot/base/route"),
        (K.base_route_status, "farside/youbot/base/route/status"),
        (K.perception_objects, "farside/youbot/perception/objects"),
        (K.perception_base_pose, "farside/youbot/perception/base_pose"),
        (K.perception_calibration, "farside/youbot/perception/calibration"),
        (K.planning_task, "farside/youbot/planning/task"),
        (K.planning_route, "farside/youbot/planning/route"),
        (K.planning_status, "farside/youbot/planning/status"),
        (K.teach_preview("wrist"), "farside/youbot/teach/preview/wrist"),
        (K.health("remote", "driver"), "farside/youbot/health/remote/driver"),
        (K.health("local", "monitor"), "farside/youbot/health/local/monitor"),
        (K.alive("remote", "camera_main"), "farside/youbot/alive/remote/camera_main"),
        (K.alive("local", "demo-check"), "farside/youbot/alive/local/demo-check"),
        (K.alive_pattern(), "farside/youbot/alive/*/*"),
        (K.alive_pattern("*"), "farside/youbot/alive/*/*"),
        (K.alive_pattern("remote"), "farside/youbot/alive/remote/*"),
        (K.alive_pattern("local"), "farside/youbot/alive/local/*"),
        (K.camera_feedback_pattern, "farside/youbot/camera/*/feedback"),
        (K.camera_keyframe("main"), "farside/youbot/camera/main/keyframe"),
        (K.camera_keyframe_pattern, "farside/youbot/camera/*/keyframe"),
    ],
)
def test_documented_keys(key: str, expected: str) -> None:
    assert key == expected


def test_every_public_builder_is_covered() -> None:
    public = {n for n in dir(Keys) if not n.startswith("_")} - {
        "robot",
        "root",
        "alive_pattern",
        "camera_feedback_pattern",
        "camera_keyframe_pattern",
        "command_keys",
    }
    covered = set(CAMERA_BUILDERS) | {"health", "alive"} | {n for n in _all_keys(K) if "(" not in n}
    assert public == covered


def test_keys_follow_the_robot_name() -> None:
    other = Keys("kuka2")
    for name, key in _all_keys(other).items():
        assert key.startswith("farside/kuka2/"), name
        assert "youbot" not in key, name


def test_keys_are_plain_key_expressions() -> None:
    for name, key in _all_keys(K).items():
        assert "*" not in key and "$" not in key and " " not in key, name
        assert not key.startswith("/") and not key.endswith("/") and "//" not in key, name


@pytest.mark.parametrize("bad", BAD_NAMES, ids=repr)
def test_bad_robot_names_are_rejected(bad: str) -> None:
    with pytest.raises(ValueError, match="robot"):
        Keys(bad)


@pytest.mark.parametrize("bad", BAD_NAMES, ids=repr)
def test_bad_camera_names_are_rejected(bad: str) -> None:
    for builder in CAMERA_BUILDERS:
        with pytest.raises(ValueError, match="camera"):
            getattr(K, builder)(bad)


@pytest.mark.parametrize("bad", BAD_NAMES, ids=repr)
def test_bad_service_names_are_rejected(bad: str) -> None:
    for builder in (K.health, K.alive):
        for site in SITES:
            with pytest.raises(ValueError, match="service"):
                builder(site, bad)


@pytest.mark.parametrize("bad", ["", "Remote", "both", "*", "remote/", "local ", "a/b"], ids=repr)
def test_bad_sites_are_rejected(bad: str) -> None:
    with pytest.raises(ValueError, match="site"):
        K.health(bad, "driver")
    with pytest.raises(ValueError, match="site"):
        K.alive(bad, "driver")
    if bad != "*":  # "*" is the documented wildcard of alive_pattern
        with pytest.raises(ValueError, match="site"):
            K.alive_pattern(bad)


@pytest.mark.parametrize("bad", ["main\n", "youbot\n"], ids=repr)
def test_names_with_a_trailing_newline_are_rejected(bad: str) -> None:
    for builder in CAMERA_BUILDERS:
        with pytest.raises(ValueError):
            getattr(K, builder)(bad)
    with pytest.raises(ValueError):
        Keys(bad)
    with pytest.raises(ValueError):
        K.alive("remote", bad)


def test_keys_is_frozen() -> None:
    with pytest.raises(AttributeError):
        K.robot = "other"  # type: ignore[misc]


@pytest.mark.parametrize("site", SITES)
@pytest.mark.parametrize("service", ["driver", "camera_main", "demo-check", "x"])
@pytest.mark.parametrize("robot", ["youbot", "r2"])
def test_alive_keys_parse_back(site: str, service: str, robot: str) -> None:
    assert parse_alive_key(Keys(robot).alive(site, service)) == (site, service)


@pytest.mark.parametrize(
    "key",
    [
        "",
        "alive",
        "farside/youbot/alive/remote",
        "alive/remote/driver",
        "farside/youbot/health/remote/driver",
        "farside/youbot/arm/state",
        "farside/youbot/alive/remote/driver/extra",
        K.health("remote", "driver"),
        K.camera_info("main"),
    ],
)
def test_non_alive_keys_do_not_parse(key: str) -> None:
    with pytest.raises(ValueError):
        parse_alive_key(key)


def test_command_keys_are_exactly_the_local_to_remote_commands() -> None:
    keys = K.command_keys()
    assert keys == {
        "arm_target": "farside/youbot/arm/target",
        "arm_program": "farside/youbot/arm/program",
        "arm_gripper": "farside/youbot/arm/gripper",
        "stop": "farside/youbot/stop",
        "base_cmd_vel": "farside/youbot/base/cmd_vel",
        "base_route": "farside/youbot/base/route",
        "control_lease": "farside/youbot/control/lease",
        "operator_heartbeat": "farside/youbot/operator/heartbeat",
        "camera_feedback": "farside/youbot/camera/*/feedback",
        "camera_keyframe": "farside/youbot/camera/*/keyframe",
    }
    assert Keys("r2").command_keys()["stop"] == "farside/r2/stop"


def test_no_two_builders_produce_the_same_key() -> None:
    keys = _all_keys(K)
    by_key: dict[str, list[str]] = {}
    for name, key in keys.items():
        by_key.setdefault(key, []).append(name)
    duplicates = {k: v for k, v in by_key.items() if len(v) > 1}
    assert not duplicates


def test_keys_of_different_robots_never_collide() -> None:
    a, b = set(_all_keys(Keys("a")).values()), set(_all_keys(Keys("b")).values())
    assert a.isdisjoint(b)


def test_health_and_alive_keys_do_not_collide_across_sites_and_services() -> None:
    made = [
        builder(site, service)
        for builder, site, service in itertools.product((K.health, K.alive), SITES, ("driver", "base", "camera_main"))
    ]
    assert len(set(made)) == len(made)
