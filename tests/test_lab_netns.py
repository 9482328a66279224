"""deploy/lab/two_hosts.sh: two namespaces, a veth link, cut/restore, kill/restart a site.

Needs root and ``ip netns``; skips with the reason otherwise. Only the namespaces and
addresses the script makes are touched; ``down`` runs first to clear leftovers.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.sites import pid_alive, wait_gone

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "lab" / "two_hosts.sh"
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
    env = {**os.environ, "STATE_DIR": str(tmp_path / "state"), "PYTHON": sys.executable,
           "FARSIDE": f"{sys.executable} {fake} {tmp_path / 'calls.txt'}"}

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
    assert lines == {"remote --listen tcp/10.77.0.1:7447 --seed 3", "local --connect tcp/10.77.0.1:7447"}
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
    assert calls.read_text().count("remote --listen tcp/10.77.0.1:7447 --seed 3") == 2  # same arguments
    # The recorded PID went through setsid and `ip netns exec` by exec: it is the site's process.
    assert new_pid != remote_pid and namespace_of(new_pid) == os.stat("/run/netns/farside-remote").st_ino

    run("down")
    assert wait_gone([new_pid, local_pid], timeout_s=3)


def test_bad_usage_says_why(lab):
    run, _ = lab
    assert "unknown command" in run("frobnicate", check=False).stderr
    assert "expected 'remote' or 'local'" in run("kill-router", "moon", check=False).stderr
    assert "run 'deploy/lab/two_hosts.sh up' first" in run("run-remote", check=False).stderr.replace(str(SCRIPT), "deploy/lab/two_hosts.sh")
