"""Chaos in the middle of a task (issue 17): one seeded fault at a seeded moment of a
weld-path (or pick-place) run on both sites, and what the run made of it.

Each seed draws one fault: SIGKILL of one service (the supervisor restarts it), SIGSTOP of
one service for a few seconds (then SIGCONT), or a cut of the link between the sites for a
few seconds (then restored), at a moment uniformly drawn within ``window_s`` of the
operator's start. The run is the demo's: both sites through ``linked_sites`` (a pass-through
impairment proxy on the link, which is what is cut) and the scenario's simulated operator.

Outcome per run, from the operator's report and the robot's program statuses:
``completed`` (success), ``stopped`` (no success, a reason given: the failed stage and why),
``hung`` (the operator had not finished by ``timeout_s``); and, whatever the outcome, each
teaching program's states as the driver reported them: two programs done, or one running
again after it ended, is a program executed twice.

    python -m local_site.chaos --scenario weld-path --seeds 0 1 2 [--report chaos.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.demo import SCENARIOS
from common.health_watch import HealthWatch
from common.impairment.profile import parse_profile
from common.keys import Keys
from common.linked_sites import LinkedSites, linked_sites
from common.messages import ProgramStatus
from common.node import Node, wait_for
from common.processes import start_child
from common.service_main import setup_logging
from common.supervisor import load_site
from common.paths import DEPLOY_DIR
from common.zenoh_session import ZenohConfig, open_session
from local_site.soak import services_of

log = logging.getLogger("farside.chaos")

FAULTS = ("sigkill", "sigstop", "cut")
# The services whose loss matters to a weld-path run (the console and monitor only watch).
TARGETS = {
    "weld-path": ("local/teaching", "local/registration", "local/imu_bridge", "remote/driver", "remote/camera_main"),
    "pick-place": ("local/planning", "local/perception", "remote/driver", "remote/base", "remote/camera_main"),
}


@dataclass(frozen=True)
class Fault:
    kind: str  # sigkill | sigstop | cut
    target: str  # "site/service", or "link"
    at_s: float  # after the operator started
    hold_s: float  # sigstop and cut: how long before SIGCONT / the link is back

    @classmethod
    def draw(cls, seed: int, scenario: str, window_s: float) -> Fault:
        rng = random.Random(seed)
        kind = FAULTS[rng.randrange(len(FAULTS))]
        target = "link" if kind == "cut" else rng.choice(TARGETS[scenario])
        return cls(
            kind=kind, target=target, at_s=round(rng.uniform(3.0, window_s), 1), hold_s=round(rng.uniform(1.0, 5.0), 1)
        )


def inject(fault: Fault, sites: LinkedSites) -> str:
    """Apply ``fault`` now and undo it after its hold (sigstop, cut); what was done, in words."""
    if fault.kind == "cut":
        assert sites.proxy is not None
        sites.proxy.cut()
        time.sleep(fault.hold_s)
        sites.proxy.restore()
        return f"link cut for {fault.hold_s} s"
    site = fault.target.split("/")[0]
    pid = services_of({site: (sites.local if site == "local" else sites.remote).pid}).get(fault.target)
    if pid is None:
        return f"{fault.target} was not running (restarting?): nothing done"
    if fault.kind == "sigkill":
        os.kill(pid, signal.SIGKILL)
        return f"{fault.target} (pid {pid}) SIGKILLed"
    os.kill(pid, signal.SIGSTOP)
    time.sleep(fault.hold_s)
    os.kill(pid, signal.SIGCONT)
    return f"{fault.target} (pid {pid}) SIGSTOPped for {fault.hold_s} s"


def run_one(
    seed: int,
    *,
    scenario: str = "weld-path",
    window_s: float = 60.0,
    timeout_s: float = 300.0,
    log_level: str = "warning",
) -> dict[str, Any]:
    fault = Fault.draw(seed, scenario, window_s)
    log.info("chaos seed %d: %s", seed, fault)
    states: dict[str, list[str]] = {}  # program id -> its states in order, repeats folded
    lock = threading.Lock()

    def on_status(msg: ProgramStatus) -> None:
        with lock:  # a status may be said more than once (the driver repeats the last one)
            seen = states.setdefault(msg.program_id, [])
            if not seen or seen[-1] != msg.state:
                seen.append(msg.state)

    t0 = time.monotonic()
    with (
        tempfile.TemporaryDirectory() as tmp,
        linked_sites(
            impairment=parse_profile("none"), seed=seed, log_level=log_level, local_args=("--set", "console.port=0")
        ) as sites,
        open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
        Node(session, keys=Keys(load_site(DEPLOY_DIR / "local_site.toml").robot), site="local", name="chaos") as node,
    ):
        node.subscribe(node.keys.arm_program_status, ProgramStatus, on_status)
        health = HealthWatch(session, node.keys)  # the fault's moment counts from when every target is up
        wait_for(lambda: set(TARGETS[scenario]) <= set(health.latest), 120.0)
        health.close()
        report_file = Path(tmp) / "report.json"
        operator = start_child(
            [
                sys.executable,
                "-m",
                SCENARIOS[scenario],
                "--connect",
                sites.local_endpoint,
                "--site",
                "local",
                "--name",
                f"scenario_{scenario.replace('-', '_')}",
                "--seed",
                str(seed),
                "--log-level",
                log_level,
                "--settings",
                json.dumps({"report_path": str(report_file)}),
            ]
        )
        sites.companions["operator"] = operator
        op_start = time.monotonic()
        done_fault = ""
        while operator.poll() is None and time.monotonic() - op_start < timeout_s:
            if not done_fault and time.monotonic() - op_start >= fault.at_s:
                done_fault = inject(fault, sites)
                log.info("chaos seed %d: %s at %.1f s", seed, done_fault, fault.at_s)
            time.sleep(0.2)
        hung = operator.poll() is None
        report = json.loads(report_file.read_text()) if report_file.exists() else {}
    with lock:
        teach = {pid: list(s) for pid, s in states.items() if pid.startswith("teach-")}
    # Running again after it ended (paused -> running is a resume, not a second run).
    again = [
        pid
        for pid, s in teach.items()
        if any(a in ("done", "aborted") and "running" in s[i + 1 :] for i, a in enumerate(s))
    ]
    done_ids = [pid for pid, s in teach.items() if "done" in s]
    steps = report.get("steps", {})
    outcome = "hung" if hung else "completed" if report.get("success") else "stopped"
    return {
        "seed": seed,
        "fault": asdict(fault),
        "injected": done_fault or "the run ended before the fault's moment",
        "outcome": outcome,
        "reason": ""
        if outcome == "completed"
        else f"{steps.get('failed_stage', report.get('interrupted_stage', '?'))}: {steps.get('reason', report.get('error', ''))}"[
            :300
        ],
        "teach_programs": teach,
        "teach_programs_done": len(done_ids),
        "program_executed_twice": len(done_ids) > 1 or bool(again),
        "duration_s": round(time.monotonic() - t0, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m local_site.chaos", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="weld-path", choices=sorted(TARGETS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--window", type=float, default=60.0, help="faults fall within this many seconds of the start")
    parser.add_argument("--timeout", type=float, default=300.0, help="a run not finished by then is 'hung'")
    parser.add_argument("--report", help="write the JSON results here")
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args(argv)
    setup_logging("info")
    results = [
        run_one(s, scenario=args.scenario, window_s=args.window, timeout_s=args.timeout, log_level=args.log_level)
        for s in args.seeds
    ]
    text = json.dumps(results, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n")
    print(text)
    bad = [r for r in results if r["outcome"] == "hung" or r["program_executed_twice"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
