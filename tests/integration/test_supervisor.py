"""The site supervisor: crashed services come back; a stop leaves no process behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


from common.node import wait_for
from common.supervisor import load_site
from tests.sites import children_of, farside, free_port, pid_alive, running_sites, wait_gone
from tests.paths import REPO_ROOT


REMOTE_SERVICES = len(load_site(REPO_ROOT / "deploy" / "remote_site.toml").services)


def _service_pid(supervisor_pid: int, module: str) -> int:
    for pid in children_of(supervisor_pid):
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if module.encode() in f.read():
                return pid
    raise AssertionError(f"no child running {module}")


def test_a_killed_service_is_reported_gone_and_restarted():
    with running_sites(local=False) as sites:
        supervisor = sites.processes["remote"].pid
        victim = _service_pid(supervisor, "remote_site.base")
        os.kill(victim, signal.SIGKILL)
        assert wait_for(lambda: "remote/base" not in sites.alive, 2.0), "liveliness did not report the loss"
        assert wait_for(lambda: "remote/base" in sites.alive, 20.0), "the base service was not restarted"
        assert _service_pid(supervisor, "remote_site.base") != victim


def test_sigterm_stops_every_service_cleanly():
    with running_sites(local=False) as sites:
        supervisor = sites.processes["remote"]
        kids = children_of(supervisor.pid)
        assert len(kids) == REMOTE_SERVICES
        supervisor.send_signal(signal.SIGTERM)
        assert supervisor.wait(15.0) == 0
        assert wait_gone(kids, 5.0)


def test_children_die_with_a_killed_supervisor():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(farside("remote", "--listen", ep))
    try:
        assert wait_for(lambda: len(children_of(proc.pid)) == REMOTE_SERVICES, 20.0)
        kids = children_of(proc.pid)
        time.sleep(1.0)
        proc.kill()
        proc.wait()
        assert wait_gone(kids, 10.0), [k for k in kids if pid_alive(k)]
    finally:
        if proc.poll() is None:
            proc.kill()


def test_farside_help_runs():
    for args in ((), ("remote",), ("local",), ("demo",)):
        out = subprocess.run(farside(*args, "--help"), capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and "usage" in out.stdout


def test_local_needs_a_remote_endpoint():
    out = subprocess.run(farside("local"), capture_output=True, text=True, timeout=30)
    assert out.returncode != 0 and "--connect" in out.stderr


def test_a_broken_site_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "site.toml"
    bad.write_text('site = "remote"\n[[service]]\nname = "x"\n')
    out = subprocess.run(farside("remote", "--config", str(bad)), capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "module" in out.stderr and "Traceback" not in out.stderr


def test_a_burst_of_signals_still_stops_a_service():
    """Several SIGTERMs at once (a dying parent, then the supervisor) must not deadlock it."""
    from common.zenoh_session import ZenohConfig, open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=(ep,))):
        service = subprocess.Popen([sys.executable, "-m", "local_site.monitor", "--connect", ep, "--name", "burst"])
        time.sleep(3.0)  # past start-up: the signal handlers are in place
        for _ in range(20):
            service.send_signal(signal.SIGTERM)
        assert service.wait(10.0) == 0


def test_a_bad_set_stops_the_site_with_the_setting_named():
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run(
        farside("remote", "--listen", ep, "--set", "base.rate_hz=fast"), capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2, out.stderr[-2000:]
    assert "remote/base: bad settings" in out.stderr and "rate_hz" in out.stderr, out.stderr[-2000:]
    assert "check the --set" in out.stderr and "Traceback" not in out.stderr


def test_a_service_that_refuses_its_site_files_settings_is_not_restarted(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text(
        'site = "remote"\n[[service]]\nname = "base"\nmodule = "remote_site.base"\n'
        "[service.settings]\nno_such_setting = 1\n"
    )
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(farside("remote", "--config", str(site), "--listen", ep), stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(12.0)  # a restarted service would have been started again in 0.5 s, 1 s, 2 s ...
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert "remote/base: bad settings" in err and "no_such_setting" in err, err[-3000:]
    assert err.count("refused its settings") == 1 and "restarting" not in err, err[-3000:]
