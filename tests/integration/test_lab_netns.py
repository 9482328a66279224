"""deploy/lab/two_hosts.sh: two namespaces, a veth link, cut/restore, kill/restart a site.

Needs root and ``ip netns``; skips with the reason otherwise. Only the namespaces and
addresses the script makes are touched; ``down`` runs first to clear leftovers.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.security.certs import make_certs
from common.zenoh_session import UDP_LINK_OPTIONS
from tests.sites import pid_alive, wait_gone
from tests.paths import REPO_ROOT

SCRIPT = REPO_ROOT / "deploy" / "lab" / "two_hosts.sh"
NAMESPACES = ("farside-remote", "farside-local")


def _unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    probe = f"farside-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns unavailable here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], check=True)
    return None


pytestmark = pytest.mark.skipif((reason := _unavailable()) is not None, reason=reason or "")


@pytest.fixture
def lab(tmp_path):
    fake = tmp_path / "fake_farside.py"  # stands in for `farside`: records its arguments, then waits
    fake.write_text("import sys, time\nopen(sys.argv[1], 'a').write(' '.join(sys.argv[2:]) + '\\n')\ntime.sleep(120)\n")
    env = {
        **os.environ,
        "STATE_DIR": str(tmp_path / "state"),
        "PYTHON": sys.executable,
        "FARSIDE": f"{sys.executable} {fake} {tmp_path / 'calls.txt'}",
    }

    def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run([str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=30)
        if check:
            assert done.returncode == 0, f"{args}: {done.stdout}{done.stderr}"
        return done

    run("down")
    try:
        yield run, tmp_path
    finally:
        run("down", check=False)


def reachable(run, side: str = "local", timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if run("ping", side, check=False).returncode == 0:
            return True
        if time.monotonic() >= deadline:
            return False


def namespace_of(pid: int) -> int:
    return os.stat(f"/proc/{pid}/ns/net").st_ino


def netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def test_up_ping_cut_restore_down(lab):
    run, _ = lab
    assert "10.77.0.1/30" in run("up").stdout
    assert set(NAMESPACES) <= netns_names()
    assert reachable(run, "local") and reachable(run, "remote")
    run("cut")
    assert not reachable(run, "local", timeout_s=0) and not reachable(run, "remote", timeout_s=0)
    assert "NOT reachable" in run("status").stdout
    run("restore")
    assert reachable(run, "local") and reachable(run, "remote")
    run("up")  # again, over a live lab: starts clean
    assert reachable(run, "local")
    run("down")
    assert not set(NAMESPACES) & netns_names()
    link = subprocess.run(["ip", "link", "show", "fs-remote"], capture_output=True)
    assert link.returncode != 0  # no veth end left behind in the root namespace


def test_sites_run_in_their_namespaces_and_restart(lab):
    run, tmp = lab
    run("up")
    run("run-remote", "-d", "--seed", "3")
    run("run-local", "-d")
    state = tmp / "state"
    remote_pid = int((state / "remote.pid").read_text())
    local_pid = int((state / "local.pid").read_text())
    calls = tmp / "calls.txt"
    deadline = time.monotonic() + 10
    while (not calls.exists() or len(calls.read_text().splitlines()) < 2) and time.monotonic() < deadline:
        time.sleep(0.05)
    lines = set(calls.read_text().splitlines())
    # Plain TCP on the lab's private veth needs --insecure (the real-sites test runs --secure).
    assert lines == {"remote --listen tcp/10.77.0.1:7447 --insecure --seed 3", "local --connect tcp/10.77.0.1:7447"}
    assert namespace_of(remote_pid) == os.stat("/run/netns/farside-remote").st_ino
    assert namespace_of(local_pid) == os.stat("/run/netns/farside-local").st_ino

    run("kill-router", "remote")
    assert wait_gone([remote_pid], timeout_s=3)
    assert pid_alive(local_pid)  # the other site is untouched
    run("restart-router", "remote")
    new_pid = int((state / "remote.pid").read_text())
    deadline = time.monotonic() + 10
    while calls.read_text().count("--seed 3") < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert calls.read_text().count("remote --listen tcp/10.77.0.1:7447 --insecure --seed 3") == 2  # same arguments
    # The recorded PID went through setsid and `ip netns exec` by exec: it is the site's process.
    assert new_pid != remote_pid and namespace_of(new_pid) == os.stat("/run/netns/farside-remote").st_ino

    run("down")
    assert wait_gone([new_pid, local_pid], timeout_s=3)


def test_bad_usage_says_why(lab):
    run, _ = lab
    assert "unknown command" in run("frobnicate", check=False).stderr
    assert "expected 'remote' or 'local'" in run("kill-router", "moon", check=False).stderr
    assert "run 'deploy/lab/two_hosts.sh up' first" in run("run-remote", check=False).stderr.replace(
        str(SCRIPT), "deploy/lab/two_hosts.sh"
    )


PROBE = r"""
import json, sys, threading, time
import numpy as np
from pathlib import Path
from common.keys import Keys
from common.messages import ColorFrame, ProgramStatus
from common.node import Node, wait_for
from common.security.certs import CertDir
from common.security.zenoh_tls import client_settings
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient

endpoint, site, action = sys.argv[1:4]
# With a certificate directory: a TLS client with the read-only monitor identity.
extra = client_settings(CertDir(Path(sys.argv[4])), "monitor") if len(sys.argv) > 4 else {}
with open_session(ZenohConfig(mode="client", connect=(endpoint,), extra=extra)) as session, \
        Node(session, keys=Keys(), site=site, name=f"lab_probe_{site}") as node:
    robot = RobotClient(node)
    ends, frames = set(), [0]
    node.subscribe(node.keys.camera_color("main"), ColorFrame, lambda f: frames.__setitem__(0, frames[0] + 1))
    node.subscribe(node.keys.arm_program_status, ProgramStatus,
                   lambda s: ends.add((s.program_id, s.stamp_ns, s.state)) if s.state in ("done", "aborted") else None)
    wait_for(lambda: robot.arm_state is not None, 120.0)
    if action == "program":
        alive = set()
        for side in ("remote", "local"):
            node.watch_liveliness(node.keys.alive_pattern(side), lambda key, up: alive.add(key) if up else alive.discard(key))
        wait_for(lambda: node.keys.alive("remote", "driver") in alive, 60.0)
        # The local site's last service up: its start-up (seconds of CPU on a loaded host) is over
        # before the link is cut, so the cut measures the link, not a starved router.
        wait_for(lambda: node.keys.alive("local", "planning") in alive, 60.0)
        time.sleep(1.5)  # the operator's heartbeats reach the robot first
        goal = robot.arm_state.position_rad + np.array([0.6, 0, 0, 0, 0])
        pid, reply = robot.run_program(np.array([5.0]), goal[None, :])
        # The driver's liveliness token is declared before its queryables (common/node.py): until
        # the program queryable's declaration has crossed the link, a request finds no service.
        # The same program id again is safe: the driver runs an id at most once.
        deadline = time.monotonic() + 30.0
        while not reply.ok and "no service reachable" in reply.reason and time.monotonic() < deadline:
            time.sleep(0.5)
            pid, reply = robot.run_program(np.array([5.0]), goal[None, :], program_id=pid)
        print(json.dumps({"program": pid, "ok": reply.ok, "reason": reply.reason}), flush=True)
    while True:
        print(json.dumps({"t": time.time(), "count": robot.arm_state_count, "mode": robot.arm_state.mode,
                          "frames": frames[0], "ends": sorted(ends)}), flush=True)
        time.sleep(0.02)
"""


class Probe:
    """A farside client inside one of the lab's namespaces, reporting what it sees as JSON lines."""

    def __init__(self, run_env: dict, tmp_path: Path, site: str, endpoint: str, action: str, *extra: str) -> None:
        script = tmp_path / "probe.py"
        script.write_text(PROBE)
        self.proc = subprocess.Popen(
            [str(SCRIPT), "exec", site, sys.executable, str(script), endpoint, site, action, *extra],
            env=run_env,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.lines: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.lines.append(json.loads(line))
            except ValueError:
                pass

    def first(self, predicate, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if predicate(line):
                    return line
            time.sleep(0.02)
        return None

    def stop(self) -> None:
        self.proc.kill()
        self.proc.wait(10)


def test_loss_drops_packets_on_the_veth_only(lab):
    run, _ = lab
    if shutil.which("nft") is None:
        pytest.skip("nftables (nft) is not installed: apt-get install nftables")
    run("up")
    run("loss", "100")
    assert not reachable(run, "local", timeout_s=0)
    assert (
        run(
            "exec",
            "local",
            sys.executable,
            "-c",
            "import socket; socket.create_server(('127.0.0.1', 0)).close()",
            check=False,
        ).returncode
        == 0
    )  # loopback inside the namespace is untouched
    run("loss", "off")
    assert reachable(run, "local")
    assert "integer percentage" in run("loss", "12.5", check=False).stderr


LINKS = {
    # Both sites --secure, as on two real hosts: TLS with mutual authentication over the veth.
    "tls": {"loss_pct": 0},
    # Real kernel loss (nftables, 10 % of the packets each way) on TCP, and reliable UDP
    # without loss; plain, on the lab's private /30 (UDP has no TLS; quic/ would).
    "tcp-loss": {"loss_pct": 10, "LAB_LINK": "tcp"},
    "udp": {"loss_pct": 0, "LAB_LINK": "udp"},
    # Reliable UDP (QUIC streams) with 10 % loss each way.
    "udp-loss": {"loss_pct": 10, "LAB_LINK": "udp"},
}


def _keep_logs(state_dir: str, to: Path) -> None:
    """The sites' logs, kept beside the test's files (``down`` removes the lab's state)."""
    to.mkdir(exist_ok=True)
    for log in Path(state_dir).glob("*.log"):
        shutil.copy(log, to / log.name)


PLAIN_LISTEN = {"tcp": "tcp/10.77.0.1:7447", "udp": f"udp/10.77.0.1:7447?{UDP_LINK_OPTIONS}"}


@pytest.mark.parametrize("link", list(LINKS))
def test_real_sites_across_the_veth_hold_on_a_cut_and_resume_after_restore(tmp_path, link):
    settings = dict(LINKS[link])
    loss_pct = settings.pop("loss_pct")
    if loss_pct and shutil.which("nft") is None:
        pytest.skip("nftables (nft) is not installed: apt-get install nftables")
    env = {
        **os.environ,
        "STATE_DIR": str(tmp_path / "state"),
        "PYTHON": sys.executable,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        **settings,
    }
    certs = None
    if link == "tls":
        certs = make_certs(tmp_path / "certs", hosts=("10.77.0.1",))  # the name the local site dials
        env["LAB_SECURE"] = str(certs.path)
    env.pop("FARSIDE", None)  # the real `python -m common.cli`

    def run(*args: str) -> None:
        done = subprocess.run([str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, f"{args}: {done.stdout}{done.stderr}"

    run("down")
    probes: list[Probe] = []
    try:
        run("up")
        if loss_pct:
            run("loss", str(loss_pct))
        run("run-remote", "-d", "--set", "camera_main.fps=5")
        run("run-local", "-d")
        # Beside the robot: over the TLS listener as the read-only monitor (the site's own
        # plain listener is on a loopback port of its choosing), or the plain one.
        robot = (
            Probe(env, tmp_path, "remote", "tls/10.77.0.1:7447", "watch", str(certs.path))
            if certs
            else Probe(env, tmp_path, "remote", PLAIN_LISTEN[env["LAB_LINK"]], "watch")
        )
        operator = Probe(env, tmp_path, "local", "tcp/127.0.0.1:7448", "program")
        probes += [robot, operator]
        submitted = operator.first(lambda line: "program" in line, 150.0)
        assert submitted and submitted["ok"], submitted
        pid = submitted["program"]
        assert robot.first(lambda line: line.get("mode") == "program", 10.0), "the program never started"
        run("cut")
        cut_at = time.time()
        held = robot.first(lambda line: line.get("t", 0) > cut_at and line["mode"] == "paused", 5.0)
        assert held, "the arm did not hold after the cut"
        time.sleep(1.0)  # shorter than the driver's 3 s grace: the program may resume
        run("restore")
        restored_at = time.time()
        before = max(line["count"] for line in operator.lines if "count" in line and line["t"] < restored_at)
        back = operator.first(lambda line: line.get("t", 0) > restored_at and line["count"] > before + 5, 10.0)
        assert back, "arm state did not flow across the veth again"
        reconnect_s = back["t"] - restored_at
        done = robot.first(lambda line: any(e[0] == pid for e in line.get("ends", [])), 15.0)
        assert done, "the program never ended"
        time.sleep(1.5)  # an end is repeated each second: a second run would show here
        ends = {tuple(e) for e in robot.lines[-1]["ends"] if e[0] == pid}
    finally:
        for p in probes:
            p.stop()
        _keep_logs(env["STATE_DIR"], tmp_path / "logs")
        run("down")
    # 250 ms plus the link's latency (none on the veth), with slack for a loaded CI machine.
    assert held["t"] - cut_at < 0.25 + 0.2, f"held {1000 * (held['t'] - cut_at):.0f} ms after the cut"
    # Reconnecting: the routers dial again within their retry period once the link is up; with
    # loss a lost SYN costs TCP 1 s and a lost QUIC Initial 1 s, then 2 s (an open attempt is
    # given up after 4 s over UDP, zenoh_session.UDP_OPEN_TIMEOUT_MS), so only a bound here.
    assert reconnect_s < (3.0 if not loss_pct else 8.0), f"reconnected {reconnect_s:.2f} s after the restore"
    # Ran once, and ended once, never twice and never without an end. The driver resumes a
    # program whose operator is back within its 3 s grace and aborts it after (said once): the
    # operator back well within the grace (state flowing again 2 s after the cut) must find it
    # done; later (a loaded host, a lost SYN or Initial), done or aborted.
    outage_s = back["t"] - cut_at
    expected = ("done",) if outage_s < 2.0 else ("done", "aborted")
    assert len(ends) == 1 and next(iter(ends))[2] in expected, (ends, f"state back {outage_s:.2f} s after the cut")


# Who dials whom (LAB_TOPOLOGY): the remote's namespace refuses every inbound connection in
# both, so the robot must dial out; with the relay, the direct veth is down too, so every
# byte goes through the relay's router in its own namespace. Plain, and --secure: TLS with
# mutual authentication on every link (the robot dialling out presents its identity, the local
# router and the relay admit only the sites; the relay has an identity of its own).
TOPOLOGIES = {
    "dial-out": {"relay": False, "secure": False},
    "relay": {"relay": True, "secure": False},
    "dial-out-tls": {"relay": False, "secure": True},
    "relay-tls": {"relay": True, "secure": True},
}
LAB_ADDRESSES = ("10.77.0.1", "10.77.0.2", "10.77.1.1", "10.77.2.1")  # every address a router dials in the lab


@pytest.mark.parametrize("topology", list(TOPOLOGIES))
def test_topologies_stream_and_command_end_to_end(tmp_path, topology):
    if shutil.which("nft") is None:
        pytest.skip("nftables (nft) is not installed: apt-get install nftables")
    env = {
        **os.environ,
        "STATE_DIR": str(tmp_path / "state"),
        "PYTHON": sys.executable,
        "LAB_TOPOLOGY": topology.removesuffix("-tls"),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    env.pop("FARSIDE", None)
    env.pop("LAB_LINK", None)
    certs = make_certs(tmp_path / "certs", hosts=LAB_ADDRESSES) if TOPOLOGIES[topology]["secure"] else None
    if certs:
        env["LAB_SECURE"] = str(certs.path)

    def run(*args: str) -> subprocess.CompletedProcess:
        done = subprocess.run([str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, f"{args}: {done.stdout}{done.stderr}"
        return done

    run("down")
    probes: list[Probe] = []
    try:
        run("up")
        run("outbound-only", "on")
        # Nothing reaches the robot's namespace unasked: a connection attempt is dropped, not refused.
        dial_in = run(
            "exec",
            "local",
            sys.executable,
            "-c",
            "import socket\ntry:\n socket.create_connection(('10.77.0.1', 7447), 1.0)\n"
            "except TimeoutError:\n print('dropped')\nexcept OSError as e:\n print(e)",
        )
        assert dial_in.stdout.strip() == "dropped", dial_in.stdout
        if TOPOLOGIES[topology]["relay"]:
            run("cut")  # no direct path between the sites
            run("run-relay", "-d")
        run("run-remote", "-d", "--set", "camera_main.fps=5")
        run("run-local", "-d")
        # Beside the robot: its loopback listener is TLS too when secure (the services get a
        # plain one of their own): there as the read-only monitor.
        robot = (
            Probe(env, tmp_path, "remote", "tls/127.0.0.1:7447", "watch", str(certs.path))
            if certs
            else Probe(env, tmp_path, "remote", "tcp/127.0.0.1:7447", "watch")
        )
        operator = Probe(env, tmp_path, "local", "tcp/127.0.0.1:7448", "program")
        probes += [robot, operator]
        submitted = operator.first(lambda line: "program" in line, 150.0)
        assert submitted and submitted["ok"], submitted
        pid = submitted["program"]
        done = robot.first(lambda line: any(e[0] == pid for e in line.get("ends", [])), 30.0)
        streamed = operator.first(lambda line: line.get("frames", 0) >= 3, 30.0)
    finally:
        for p in probes:
            p.stop()
        _keep_logs(env["STATE_DIR"], tmp_path / "logs")
        run("down")
    assert done, "the program never ended"
    assert {tuple(e)[2] for e in done["ends"] if e[0] == pid} == {"done"}
    assert streamed, "no colour frames reached the operator"
