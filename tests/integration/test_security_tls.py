"""Both sites with ``--secure``: TLS with mutual authentication, default-deny access control.

The authorised local site runs a program over TLS. Unauthorised peers dial the remote
router's TLS endpoint directly: without a certificate, with a certificate from another
authority (with the local site's very name in it), and with a valid certificate without
permission (the monitoring identity). None of them moves the arm or the base; what they
try is refused (the connection, or the router drops what the ACL does not allow), while
the monitor can still read the state it is allowed to read.
"""

from __future__ import annotations

import math
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.keys import Keys, parse_alive_key
from common.messages import ArmState, GripperCommand, JointTarget, JointTrajectory, StopRequest, Twist, decode, encode
from common.node import Node, wait_for
from common.processes import free_port
from common.security.acl import command_puts, command_queries, remote_acl
from common.security.certs import IDENTITIES, CertDir, make_certs
from common.security.zenoh_tls import client_settings, local_router_settings, relay_router_settings
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from tests.sites import farside, stop_process


KEYS = Keys()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> CertDir:
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> CertDir:
    """Another authority issuing certificates with the same names."""
    return make_certs(tmp_path_factory.mktemp("other_ca"), ca_name="intruder-ca")


class SecureSites:
    def __init__(self, tls_endpoint: str, node: Node) -> None:
        self.tls_endpoint, self.node = tls_endpoint, node
        self.robot = RobotClient(node)
        self.alive: set[str] = set()

    def on_alive(self, key: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)("/".join(parse_alive_key(key)))


@pytest.fixture(scope="module")
def sites(certs: CertDir) -> Iterator[SecureSites]:
    tls_ep, local_ep = f"tls/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    procs = [
        subprocess.Popen(
            farside("remote", "--secure", str(certs.path), "--listen", tls_ep, "--set", "camera_main.fps=5"), env=env
        )
    ]
    procs.append(
        subprocess.Popen(
            farside("local", "--secure", str(certs.path), "--connect", tls_ep, "--listen", local_ep), env=env
        )
    )
    try:
        # The test is a local-site program: a client of the local router, as any script is.
        with (
            open_session(ZenohConfig(mode="client", connect=(local_ep,))) as session,
            Node(session, keys=KEYS, site="local", name="test_secure") as node,
        ):
            s = SecureSites(tls_ep, node)
            node.watch_liveliness(KEYS.alive_pattern("*"), s.on_alive)
            wanted = {"remote/driver", "remote/base", "local/monitor"}
            assert wait_for(lambda: wanted <= s.alive, 60.0), f"not up over TLS: {sorted(wanted - s.alive)}"
            assert s.robot.wait_arm_state(20.0) is not None
            yield s
    finally:
        for p in reversed(procs):
            stop_process(p)


def still(sites: SecureSites) -> tuple[np.ndarray, tuple[float, float]]:
    robot = sites.robot
    robot.stop("before an intruder")
    assert robot.wait_settled(robot.arm_state.position_rad, tolerance_rad=0.01, timeout_s=5.0)
    assert wait_for(lambda: robot.odom is not None, 5.0)
    return robot.arm_state.position_rad.copy(), (robot.odom.x_m, robot.odom.y_m)


def assert_unmoved(sites: SecureSites, arm_before: np.ndarray, base_before: tuple[float, float]) -> None:
    time.sleep(1.0)  # anything that got through would have started moving by now
    robot = sites.robot
    assert np.max(np.abs(robot.arm_state.position_rad - arm_before)) < 1e-3
    assert math.hypot(robot.odom.x_m - base_before[0], robot.odom.y_m - base_before[1]) < 0.005
    assert robot.arm_state.mode == "hold"


def attack(session: zenoh.Session, arm_now: np.ndarray, program_id: str) -> list[zenoh.Reply]:
    """Try every command the remote site takes, each a well-formed message; the replies got."""
    goal = arm_now + 0.3
    for _ in range(25):
        session.put(KEYS.arm_target, encode(JointTarget(position_rad=goal)))
        session.put(KEYS.base_cmd_vel, encode(Twist(vx_m_s=0.3, vy_m_s=0.0, wz_rad_s=0.0)))
        time.sleep(0.02)
    replies = []
    for key, msg in (
        (
            KEYS.arm_program,
            JointTrajectory(program_id=program_id, time_from_start_s=np.array([1.0]), position_rad=goal[None, :]),
        ),
        (KEYS.arm_gripper, GripperCommand(command="close")),
        (KEYS.stop, StopRequest(reason="intruder")),
    ):
        replies += list(session.get(key, payload=encode(msg), timeout=2.0, target=zenoh.QueryTarget.ALL))
    return replies


def test_acl_allows_every_key_the_local_site_commands() -> None:
    """A key added to Keys.command_keys() must be added to the ACL, or secure mode breaks it."""
    allowed = set(command_puts(KEYS)) | set(command_queries(KEYS))
    assert set(KEYS.command_keys().values()) <= allowed
    acl = remote_acl(KEYS)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    names = {n for s in acl["subjects"] for n in s.get("cert_common_names", [])}
    # The remote's own cert grants nothing; the relay forwards for the local site (its ACL admits the sites only).
    assert names == {IDENTITIES["local"], IDENTITIES["relay"], IDENTITIES["monitor"]}


def test_authorised_local_site_runs_a_program_over_tls(sites: SecureSites) -> None:
    robot = sites.robot
    start = robot.arm_state.position_rad.copy()
    goal = np.clip(start + np.array([0.2, 0.15, -0.15, 0.1, 0.2]), -1.0, 1.0)
    pid, reply = robot.run_program(np.array([1.0, 1.5]), np.vstack([(start + goal) / 2, goal]))
    assert reply.ok, reply.reason
    status = robot.wait_program(pid, 30.0)  # generous: on a loaded machine a lapsed heartbeat pauses it
    assert status is not None and status.state == "done"
    assert robot.wait_settled(goal, tolerance_rad=0.01, timeout_s=15.0)
    assert robot.gripper("close").ok


def test_monitor_identity_reads_state_but_cannot_command(sites: SecureSites, certs: CertDir) -> None:
    arm_before, base_before = still(sites)
    conf = ZenohConfig(mode="client", connect=(sites.tls_endpoint,), extra=client_settings(certs, "monitor"))
    impostor_calls: list[str] = []
    with open_session(conf) as monitor:
        states: list[ArmState] = []
        monitor.declare_subscriber(KEYS.arm_state, lambda s: states.append(decode(s.payload.to_bytes(), ArmState)))
        assert wait_for(lambda: len(states) >= 10, 10.0), "the monitor may read the arm state"
        # Posing as the driver: a queryable on the program key must never see the operator's programs.
        monitor.declare_queryable(KEYS.arm_program, lambda q: impostor_calls.append(str(q.key_expr)))
        replies = attack(monitor, arm_before, "monitor-program")
        assert replies == [] or all(r.ok is None for r in replies), "the driver must not answer the monitor"
        assert_unmoved(sites, arm_before, base_before)
        assert "monitor-program" not in sites.robot.program_status
        impostor_calls.clear()  # its own query reached its own queryable, inside its session
        _, reply = sites.robot.run_program(np.array([0.5]), arm_before[None, :])  # the operator still gets the driver
        assert reply.ok, reply.reason
        time.sleep(0.5)
        assert impostor_calls == [], "the operator's request reached the monitor's queryable"


@pytest.mark.parametrize("who", ["no certificate", "another authority"])
def test_peers_without_a_valid_certificate_cannot_connect_or_move_anything(
    sites: SecureSites, certs: CertDir, other_ca: CertDir, who: str
) -> None:
    arm_before, base_before = still(sites)
    if who == "no certificate":  # trusts the server, shows no client certificate
        extra = {"transport/link/tls": {"root_ca_certificate": str(certs.ca_certificate)}}
    else:  # a certificate naming itself the local site, from an authority the robot does not trust
        extra = client_settings(other_ca, "local")
    conf = ZenohConfig(mode="client", connect=(sites.tls_endpoint,), extra=extra)
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf.to_zenoh())
    # As a peer it opens without a link; whatever it sends goes nowhere.
    peer = zenoh.open(ZenohConfig(mode="peer", connect=(sites.tls_endpoint,), extra=extra).to_zenoh())
    try:
        replies = attack(peer, arm_before, f"{who}-program")
    finally:
        peer.close()
    assert replies == [] or all(r.ok is None for r in replies)
    assert_unmoved(sites, arm_before, base_before)


def test_plain_tcp_to_the_tls_endpoint_is_refused(sites: SecureSites) -> None:
    tcp = "tcp/" + sites.tls_endpoint.split("/", 1)[1]
    with pytest.raises(zenoh.ZError):
        zenoh.open(ZenohConfig(mode="client", connect=(tcp,)).to_zenoh())


def test_certs_command_writes_identities_and_refuses_to_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "c"
    made = subprocess.run(
        farside("certs", str(out), "--host", "robot.example", "--host", "10.1.2.3"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    certs = CertDir(out)  # every file there
    assert (out / "remote_router.json5").is_file() and (out / "local_router.json5").is_file()
    assert oct(certs.identity("local").private_key.stat().st_mode & 0o777) == "0o600"
    zenoh.Config.from_file(str(out / "remote_router.json5"))  # Zenoh reads what we wrote
    again = subprocess.run(farside("certs", str(out)), capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--force" in again.stderr
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(certs.identity("remote").certificate.read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot.example" in names.get_values_for_type(x509.DNSName)
    assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == IDENTITIES["remote"]
    # A host holds the CA certificate and its own identity only.
    for name in ("ca.key", "local.pem", "local.key", "monitor.pem", "monitor.key"):
        (out / name).unlink()
    CertDir(out).identity("remote")
    with pytest.raises(ValueError, match="local.pem is missing"):
        CertDir(out).identity("local")


def test_a_missing_certificate_is_a_clear_error(tmp_path: Path) -> None:
    result = subprocess.run(farside("remote", "--secure", str(tmp_path)), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "farside certs" in result.stderr


@pytest.mark.parametrize("router", ["local", "relay"])
def test_the_router_a_site_dials_admits_only_the_sites(certs: CertDir, router: str) -> None:
    """A robot dialling out to the operator's router, or both sites dialling a relay: that router
    listens on TLS and admits only the sites. The monitor's identity, from the same CA, sends
    nothing through it to the robot and reads nothing of it."""
    settings = local_router_settings(certs) if router == "local" else relay_router_settings(certs)
    tls_ep, plain_ep = f"tls/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    listen = (tls_ep, plain_ep) if router == "local" else (tls_ep,)  # the local site's services: loopback TCP
    # The operator: a local service on the plain listener, or the local site's identity at the relay.
    operator_conf = (
        ZenohConfig(mode="client", connect=(plain_ep,))
        if router == "local"
        else ZenohConfig(mode="client", connect=(tls_ep,), extra=client_settings(certs, "local"))
    )
    target, state = KEYS.arm_target, KEYS.arm_state
    with (
        open_session(ZenohConfig(mode="router", listen=listen, extra=settings)),
        open_session(ZenohConfig(mode="client", connect=(tls_ep,), extra=client_settings(certs, "remote"))) as robot,
        open_session(operator_conf) as operator,
        open_session(
            ZenohConfig(mode="client", connect=(tls_ep,), extra=client_settings(certs, "monitor"))
        ) as intruder,
    ):
        to_robot: list[bytes] = []
        robot.declare_subscriber(target, lambda smp: to_robot.append(smp.payload.to_bytes()))
        seen = {"operator": 0, "intruder": 0}
        operator.declare_subscriber(state, lambda _smp: seen.__setitem__("operator", seen["operator"] + 1))
        intruder.declare_subscriber(state, lambda _smp: seen.__setitem__("intruder", seen["intruder"] + 1))

        def both_ways() -> bool:
            operator.put(target, b"operator")
            intruder.put(target, b"intruder")
            robot.put(state, b"state")
            return b"operator" in to_robot and seen["operator"] > 0

        assert wait_for(both_ways, 15.0, period_s=0.1), "the sites did not reach each other through the router"
        for _ in range(20):  # the intruder keeps trying while the sites talk
            both_ways()
            time.sleep(0.05)
    assert b"intruder" not in to_robot and seen["intruder"] == 0, (to_robot.count(b"intruder"), seen)
