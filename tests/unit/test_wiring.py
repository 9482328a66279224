"""common/wiring.py agrees with the code and with everything made from it: the keys Keys
builds, the message types, the services of the shipped site files, the remote router's
access control, Keys.command_keys(), common/README.md's key table and `farside graph`."""

from __future__ import annotations

import inspect
import re
import tomllib

import pytest

from common import messages, wiring
from common.graph import mermaid, render, table, table_in, text
from common.keys import Keys
from common.security.acl import remote_acl
from tests.paths import REPO_ROOT
from tests.unit.test_docs import code_keys

KEYS = Keys()


def _as_table_key(template: str) -> str:
    return "farside/<robot>/" + re.sub(r"\{([a-z]+)\}", r"<\1>", template).replace("<camera>", "<cam>")


def test_every_key_keys_builds_is_wired_and_nothing_else() -> None:
    wired = {_as_table_key(k.template) for k in wiring.KEYS}
    assert code_keys() - wired == set(), "keys common/keys.py builds that common/wiring.py lacks"
    assert wired - code_keys() == set(), "keys in common/wiring.py that common/keys.py does not build"


def test_every_wired_message_is_a_message_type_and_kinds_are_known() -> None:
    types = {name for name, cls in inspect.getmembers(messages, inspect.isclass) if issubclass(cls, messages.Message)}
    for key in wiring.KEYS:
        assert key.kind in wiring.KINDS, key
        assert key.message in types or (key.kind == "token" and key.message == "token"), key
        assert hasattr(__import__("zenoh").Priority, key.qos.priority), key


def test_every_service_of_the_shipped_sites_is_wired_and_every_wired_service_ships() -> None:
    shipped = set()
    for site in wiring.SITES_IN_ORDER:
        config = tomllib.loads((REPO_ROOT / "deploy" / f"{site}_site.toml").read_text())
        for entry in config["service"]:
            assert wiring.service(site, entry["name"]) is not None, f"{site}/{entry['name']} is not in common/wiring.py"
            shipped.add((site, wiring.service(site, entry["name"]).name))
    wired = {(s.site, s.name) for s in wiring.SERVICES} - {("local", "supervisor")}  # the supervisor is no service
    assert wired - shipped == set(), "services in common/wiring.py that no site file starts"


def test_every_port_names_a_wired_key_in_the_right_kind() -> None:
    kinds = {"publishes": "stream", "subscribes": "stream", "serves": "request", "requests": "request"}
    for service in wiring.SERVICES:
        for direction, kind in kinds.items():
            for port in service.ports(direction):
                matches = [k for k in wiring.KEYS if wiring._intersects(port, k.template)]
                assert matches, f"{service.name} {direction} {port!r}: no such key"
                assert all(k.kind == kind for k in matches), f"{service.name} {direction} {port!r}: not a {kind}"


def test_what_is_taken_is_sent_by_someone() -> None:
    for key in wiring.KEYS:
        if wiring.consumers(key):
            assert wiring.producers(key), f"{key.template} is taken by {wiring.consumers(key)} but nobody sends it"
    truth = wiring.key_entry("sim/truth")
    assert truth is not None and wiring.consumers(truth) == [], "ground truth is for scoring only"


def test_a_service_may_declare_only_what_it_lists() -> None:
    driver = wiring.service("remote", "driver")
    assert wiring.undeclared_reason(driver, "serves", "arm/program", "JointTrajectory") is None
    assert wiring.undeclared_reason(driver, "publishes", "health/remote/driver", None) is None  # implied
    assert "does not list" in wiring.undeclared_reason(driver, "publishes", "base/cmd_vel", None)
    assert "carries JointTrajectory" in wiring.undeclared_reason(driver, "serves", "arm/program", "Twist")
    camera = wiring.service("remote", "camera_overhead")
    assert camera is not None and camera.name == "camera_*"
    assert wiring.undeclared_reason(camera, "publishes", "camera/overhead/color", None) is None
    assert wiring.service("local", "a_script") is None  # tools and tests are not checked


def test_the_access_control_admits_exactly_the_keys_that_cross_to_the_robot() -> None:
    rules = {r["id"]: r for r in remote_acl(KEYS)["rules"]}
    assert set(rules["local_commands"]["key_exprs"]) == set(wiring.crossing(KEYS, kind="stream"))
    assert set(rules["local_requests"]["key_exprs"]) == set(wiring.crossing(KEYS, kind="request"))
    crossing = set(wiring.crossing(KEYS, kind="stream")) | set(wiring.crossing(KEYS, kind="request"))
    assert set(KEYS.command_keys().values()) == crossing
    assert {KEYS.arm_target, KEYS.stop, KEYS.base_cmd_vel, KEYS.operator_heartbeat} <= crossing
    assert KEYS.teach_edit not in crossing and KEYS.arm_state not in crossing  # local-only, or robot → operator


def test_the_readme_key_table_is_the_generated_one() -> None:
    written = table_in((REPO_ROOT / "common" / "README.md").read_text())
    assert written, "common/README.md lost its key table markers"
    assert written == table(), "common/README.md's key table was edited by hand: run `farside graph --format table`"


def test_the_graph_names_every_service_and_key() -> None:
    out, chart = text(), mermaid()
    for key in wiring.KEYS:
        assert key.template in out
    for service in wiring.SERVICES:
        assert service.name in out and f"[{service.name}]" in chart
    assert chart.startswith("flowchart LR")
    assert '-->|"arm/target"| remote_driver' in chart
    with pytest.raises(ValueError, match="format"):
        render("dot")


def test_services_take_their_publishers_qos_from_the_wiring() -> None:
    """A key's priority, express flag and congestion control live in common/wiring.py only:
    no publisher in the sites' code repeats (and so could contradict) them."""
    offenders = [
        f"{path.relative_to(REPO_ROOT)}:{n}"
        for package in ("remote_site", "local_site")
        for path in (REPO_ROOT / package).rglob("*.py")
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if re.search(r"\.publisher\([^)]*\b(priority|express|drop)=", line)
    ]
    assert offenders == [], "set the key's QoS in common/wiring.py instead"
