"""``farside demo``: both sites on this machine, the same way as on two hosts, plus a check.

The remote and the local site each run as their own ``farside remote`` / ``farside local``
process tree with their own Zenoh router (``common.linked_sites``); the local router connects
to the remote one over loopback on the ``--link`` (TCP or reliable UDP; TLS or QUIC with
``--secure``). The scripted check then drives the robot from the local site and reports.
"""

from __future__ import annotations

import json
import logging
import os
import random
import secrets
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common.health_watch import HealthWatch, stream_figures
from common.keys import Keys
from common.linked_sites import linked_sites
from common.processes import free_port, port_or_free, start_child
from common.signals import stop_on_signals
from common.impairment.profile import ImpairmentProfile
from common.rerun.launcher import RerunLauncher, cameras_of
from common.rerun.spec import RerunSpec
from common.security.certs import CertDir
from common.paths import DEPLOY_DIR
from common.supervisor import load_site
from common.zenoh_session import ZenohConfig, open_session

log = logging.getLogger("farside.demo")

# A backstop for a hung process, not the way the demo stops in time: each process honours
# SIGTERM at once (1-2 s for all), and killing a site early would orphan its services,
# still writing their Rerun parts, for PDEATHSIG to end.
STOP_TIMEOUT_S = 10.0

# What each scenario runs as its operator; it reports on the demo's behalf.
SCENARIOS = {
    "check": "local_site.scenarios.check",
    "weld-path": "local_site.scenarios.weld_path",
    "pick-place": "local_site.scenarios.pick_place",
    "drive": "local_site.scenarios.drive",
}


def pick_place_overrides(*, clutter: str, objects: int, seed: int, disturb: tuple[str, ...] = ()) -> tuple[str, ...]:
    """Remote settings for ``--scenario pick-place``: every service that loads the scene
    builds the same seeded world; the overhead camera streams faster, the side camera
    (which sees nothing of this task) slower, to leave the CPU to the task. ``disturb``
    "slip": the base's odometry drifts, seeded: a 2-4 % scale error and a 0.005-0.015 rad/s
    yaw bias while moving, either sign (constant through the run); "nudge": an object slides
    a few cm once the base drives; "obstacle": a box lands ahead of the base on its route."""
    world = json.dumps(f"pick-place:{clutter}:{objects}:{seed}")
    out = (
        f"driver.world={world}",
        f"camera_main.world={world}",
        f"camera_overhead.world={world}",
        "camera_overhead.fps=2.0",
        "camera_main.fps=5.0",
    )
    if {"nudge", "obstacle"} & set(disturb):  # the world changes under the planner (remote_site/disturbances.py)
        out += (f"driver.disturb={json.dumps([d for d in disturb if d in ('nudge', 'obstacle')])}",)
    if "slip" in disturb:
        rng = random.Random(f"slip:{seed}")
        scale = rng.uniform(0.02, 0.04) * rng.choice((-1, 1))
        bias = rng.uniform(0.005, 0.015) * rng.choice((-1, 1))
        out += (f"base.odometry_scale_error={scale:.4f}", f"base.odometry_yaw_bias_rad_s={bias:.4f}")
    return out


def drive_overrides(*, clutter: str, seed: int) -> tuple[str, ...]:
    """Remote settings for ``--scenario drive``: the pick-place course (one bottle: the box
    marks the goal); the person steers by odometry, so the cameras stream slowly."""
    world = json.dumps(f"pick-place:{clutter}:1:{seed}")
    return (
        f"driver.world={world}",
        f"camera_main.world={world}",
        f"camera_overhead.world={world}",
        "camera_overhead.fps=2.0",
        "camera_main.fps=5.0",
    )


def console_login(tmp: Path) -> tuple[tuple[str, ...], dict[str, str]]:
    """A console on a free port with a login token in an owner-only file, for a scenario that
    uses the console as a person would: the local site's --set flags and the scenario's settings."""
    token_file = tmp / "console.token"
    token_file.write_text(secrets.token_urlsafe(32))
    token_file.chmod(0o600)
    return (
        ("--set", f"console.port={free_port()}", "--set", f"console.token_file={token_file}"),
        {"console_token_file": str(token_file)},
    )


def _console_port() -> int:
    """The console's port as the shipped local site file sets it."""
    spec = load_site(DEPLOY_DIR / "local_site.toml")
    return int(next((s.settings.get("port", 8080) for s in spec.services if s.name == "console"), 8080))


def run_demo(*, rerun: RerunSpec | None = None, **kwargs: Any) -> int:
    """Both sites and the scenario, all logging into one Rerun recording (sent its blueprint
    here); with ``save``, the parts are merged once everything has stopped."""
    spec = rerun or RerunSpec()
    with RerunLauncher(
        spec, cameras=cameras_of([s.settings for s in load_site(DEPLOY_DIR / "remote_site.toml").services]), name="demo"
    ) as launcher:
        return _run_demo(**kwargs, rerun=launcher)


def _run_demo(
    *,
    rerun: RerunLauncher,
    duration_s: float | None,
    seed: int,
    report_path: str | None,
    log_level: str = "info",
    scenario: str = "check",
    scenario_settings: dict | None = None,
    remote_overrides: tuple[str, ...] = (),
    impairment: ImpairmentProfile | None = None,
    secure: CertDir | None = None,
    link: str | None = None,
) -> int:
    stop = stop_on_signals()
    start_s = time.monotonic()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    sets = tuple(arg for o in remote_overrides for arg in ("--set", o))
    if impairment is not None:  # between the two routers, as on a real link
        log.info("demo: link impaired by %s", impairment.describe())
    with tempfile.TemporaryDirectory() as tmp:
        check_report = Path(tmp) / "check.json"
        settings = {"report_path": str(check_report), **(scenario_settings or {})}
        # The console on its usual port, or on a free one when that is taken (another demo):
        # it prints its URL either way. A scenario that drives through the page logs in itself.
        local_sets: tuple[str, ...] = ("--set", f"console.port={port_or_free(_console_port())}")
        if scenario == "drive":  # the person drives through the console's page
            local_sets, login = console_login(Path(tmp))
            settings.update(login)
        with linked_sites(
            impairment=impairment,
            seed=seed,
            log_level=log_level,
            link=link,
            secure=secure,
            stop_timeout_s=STOP_TIMEOUT_S,
            remote_args=(*sets, *rerun.site_args()),
            local_args=(*local_sets, *rerun.site_args()),
        ) as sites:
            proxy, local_ep = sites.proxy, sites.local_endpoint
            log.info("demo: remote site router on %s, local site router on %s", sites.remote_endpoint, local_ep)
            check = start_child([
                sys.executable, "-m", SCENARIOS[scenario], "--connect", local_ep, "--site", "local",
                "--name", f"scenario_{scenario.replace('-', '_')}", "--seed", str(seed), "--log-level", log_level,
                "--settings", json.dumps(settings), *rerun.child.args(),
            ], env=env)  # fmt: skip
            # All at once on leaving: the operator writes its report from what it holds, and
            # neither site needs the other to stop. Each honours SIGTERM in well under a second.
            sites.companions["check"] = check
            watch_session = health = None
            try:
                # CPU per service for the report, from every service's health (a listener, not a service).
                watch_session = open_session(ZenohConfig(mode="client", connect=(local_ep,)))
                health = HealthWatch(watch_session, Keys())
                while check.poll() is None and not stop.wait(0.2):
                    if proxy is not None:
                        rerun.link_stats(proxy.stats())
                if duration_s is None:
                    log.info("demo: check finished; both sites keep running until Ctrl-C")
                    stop.wait()
                else:
                    stop.wait(max(0.0, duration_s - (time.monotonic() - start_s)))
            finally:
                cpu_percent = health.cpu_percent() if health is not None else {}
                monitor = health.latest.get("local/monitor") if health is not None else None
                streams = (
                    {
                        cam: stream_figures(monitor.stats, cam)
                        for cam in cameras_of([s.settings for s in load_site(DEPLOY_DIR / "remote_site.toml").services])
                        if f"camera/{cam}/frames" in monitor.stats
                    }
                    if monitor
                    else {}
                )
                if health is not None:
                    health.close()
                if watch_session is not None:
                    watch_session.close()
        link_stats = proxy.stats() if proxy is not None else None  # the proxy is stopped; its counts stay
        report = (
            json.loads(check_report.read_text())
            if check_report.exists()
            else {"success": False, "error": "the check wrote no report"}
        )
    # Stopped before the scenario finished: its own report says so, or there is none.
    report.setdefault("interrupted", stop.is_set())
    report["duration_s"] = round(time.monotonic() - start_s, 1)
    report["seed"] = seed
    report["cpu_percent"] = cpu_percent  # per "site/service", % of one core, mean over the run
    report["streams"] = streams  # per camera: colour and depth fps, Mbit/s, latency (the monitor's)
    report["scenario"] = scenario
    report["remote_overrides"] = list(remote_overrides)
    report["secure"] = secure is not None
    report["link"] = sites.remote_endpoint.partition("/")[0]  # tcp, tls, udp or quic
    report["rerun"] = {
        "mode": rerun.spec.mode,
        "target": rerun.spec.target or rerun.url,
        "recording_id": rerun.spec.recording_id,
    }
    if proxy is not None:
        report["impairment"] = {"profile": impairment.describe(), "realised": link_stats}
    text = json.dumps(report, indent=2)
    if report_path:
        Path(report_path).write_text(text + "\n")
        log.info("demo: report written to %s", report_path)
    print(text)
    if report["interrupted"]:
        return 130  # as a shell reports a program ended by Ctrl-C
    return 0 if report.get("success") else 1
