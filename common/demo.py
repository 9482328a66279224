"""``farside demo``: both sites on this machine, the same way as on two hosts, plus a check.

The remote and the local site each run as their own ``farside remote`` / ``farside local``
process tree with their own Zenoh router; the local router connects to the remote one over
loopback TCP. The scripted check then drives the robot from the local site and reports.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.processes import farside_command, free_port, stop_process
from common.signals import stop_on_signals
from common.impairment.profile import ImpairmentProfile
from common.impairment.proxy import ImpairmentProxy

log = logging.getLogger("farside.demo")

# What each scenario runs as its operator; it reports on the demo's behalf.
SCENARIOS = {
    "check": "local_site.scenarios.check",
    "weld-path": "local_site.scenarios.weld_path",
}


def run_demo(*, duration_s: float | None, seed: int, report_path: str | None, log_level: str = "info",
             scenario: str = "check", scenario_settings: dict | None = None,
             remote_overrides: tuple[str, ...] = (), impairment: ImpairmentProfile | None = None) -> int:
    stop = stop_on_signals()
    remote_ep = f"tcp/127.0.0.1:{free_port()}"
    local_ep = f"tcp/127.0.0.1:{free_port()}"
    start_s = time.monotonic()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    sets = [arg for o in remote_overrides for arg in ("--set", o)]
    remote = subprocess.Popen(farside_command("remote", "--listen", remote_ep, "--seed", str(seed), *sets, log_level=log_level), env=env)
    proxy = None
    link_ep = remote_ep
    if impairment is not None:  # between the two routers, as on a real link
        port = int(remote_ep.rsplit(":", 1)[1])
        proxy = ImpairmentProxy(listen=("127.0.0.1", 0), upstream=("127.0.0.1", port), profile=impairment).start()
        link_ep = proxy.endpoint
        log.info("demo: link impaired by %s", impairment.describe())
    local = subprocess.Popen(farside_command("local", "--connect", link_ep, "--listen", local_ep, "--seed", str(seed), log_level=log_level), env=env)
    log.info("demo: remote site router on %s, local site router on %s", remote_ep, local_ep)
    with tempfile.TemporaryDirectory() as tmp:
        check_report = Path(tmp) / "check.json"
        settings = {"report_path": str(check_report), **(scenario_settings or {})}
        check = subprocess.Popen([
            sys.executable, "-m", SCENARIOS[scenario], "--connect", local_ep, "--site", "local",
            "--name", f"scenario_{scenario.replace('-', '_')}", "--seed", str(seed), "--log-level", log_level,
            "--settings", json.dumps(settings),
        ], env=env)  # fmt: skip
        try:
            while check.poll() is None and not stop.wait(0.2):
                pass
            if duration_s is None:
                log.info("demo: check finished; both sites keep running until Ctrl-C")
                stop.wait()
            else:
                stop.wait(max(0.0, duration_s - (time.monotonic() - start_s)))
        finally:
            stop_process(check, name="check")
            stop_process(local, name="local site")
            stop_process(remote, name="remote site")
            if proxy is not None:
                link_stats = proxy.stats()
                proxy.stop()
        report = json.loads(check_report.read_text()) if check_report.exists() else {"success": False, "error": "the check wrote no report"}
    report["duration_s"] = round(time.monotonic() - start_s, 1)
    report["seed"] = seed
    report["scenario"] = scenario
    report["remote_overrides"] = list(remote_overrides)
    if proxy is not None:
        report["impairment"] = {"profile": impairment.describe(), "realised": link_stats}
    text = json.dumps(report, indent=2)
    if report_path:
        Path(report_path).write_text(text + "\n")
        log.info("demo: report written to %s", report_path)
    print(text)
    return 0 if report.get("success") else 1
