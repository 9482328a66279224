"""Chaos in the middle of a task (issue 17): one seeded fault at a seeded moment of a
weld-path or pick-place run on both sites, what the run made of it, and the operator's
word afterwards.

Each seed draws one fault: SIGKILL of one service (the supervisor restarts it), SIGSTOP of
one service for a few seconds (then SIGCONT), or a cut of the link between the sites for a
few seconds (then restored), at a moment uniformly drawn within ``window_s`` of the
operator's start. The run is the demo's: both sites through ``linked_sites`` (a pass-through
impairment proxy on the link, which is what is cut; pick-place in the seeded easy world)
and the scenario's simulated operator.

The harness plays the operator too: a restored pick-place task waiting for the operator's
confirm (``awaiting_confirm``) is confirmed; a run that stopped (the scenario failed with its
reason, or did not finish in time) is resumed once from the journaled state: pick-place by
confirming the stopped task again (it resumes from its journal; a run stopped before any
task was confirmed is run again, nothing having moved), weld-path by ``WeldPathResume``
(the restored path, calibration and registration kept, what is missing done again; never a
second weld once one is done).

Per run: ``completed`` (the scenario succeeded), ``resumed`` (stopped with the reason, then
completed on the operator's confirm), ``stopped`` (the resume did not complete either, its
reason given) or ``hung``; programs that ran twice (an id running again after it ended, or a
second weld done), collision samples (ground truth), motion started while no task ran (the
base moving, or an arm program starting, more than 2 s after planning's task stopped), and
for pick-place the objects in the box at the end and any that left it.

    python -m local_site.chaos --scenario weld-path|pick-place --seeds 0 1 2 [--report chaos.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.demo import SCENARIOS, pick_place_overrides
from common.health_watch import HealthWatch
from common.impairment.profile import parse_profile
from common.keys import Keys
from common.linked_sites import LinkedSites, linked_sites
from common.messages import (
    Odometry,
    PathEdit,
    ProgramStatus,
    RegistrationRequest,
    SimTruth,
    TaskRequest,
    TaskStatus,
    TeachCommand,
)
from common.node import NO_ANSWER, Node, wait_for
from common.processes import start_child, stop_process
from common.service_main import setup_logging
from common.supervisor import load_site
from common.paths import DEPLOY_DIR
from common.zenoh_session import ZenohConfig, open_session
from local_site.planning.task_journal import AWAITING_CONFIRM
from local_site.scenarios.pick_place import objects_in_box
from local_site.scenarios.runner import Pace
from local_site.scenarios.weld_path import LOCAL as WELD_LOCAL
from local_site.scenarios.weld_path import REMOTE as WELD_REMOTE
from local_site.scenarios.weld_path import WeldPath, WeldPathConfig
from local_site.soak import services_of

log = logging.getLogger("farside.chaos")

FAULTS = ("sigkill", "sigstop", "cut")
# The services whose loss matters to a weld-path run (the console and monitor only watch).
TARGETS = {
    "weld-path": ("local/teaching", "local/registration", "local/imu_bridge", "remote/driver", "remote/camera_main"),
    "pick-place": ("local/planning", "local/perception", "remote/driver", "remote/base", "remote/camera_overhead"),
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


RESUMES = 2  # the operator's tries after a stop
HELD_AFTER_S = 2.0  # a base or arm still moving this long after the task stopped is moving on its own
MOVING_M_S = 0.03  # base speed (m/s, plus 0.3 m per rad/s of turn) that counts as motion


def _speed(odom: Odometry) -> float:
    return float(math.hypot(odom.vx_m_s, odom.vy_m_s) + 0.3 * abs(odom.wz_rad_s))


class RunWatch:
    """What the harness sees of a run through its own session: every program's states, the
    ground truth (contacts, the objects in the box), and motion while no task is running."""

    def __init__(self, node: Node, scenario: str) -> None:
        self.arm_by_planning = scenario == "pick-place"  # the arm moves for planning's task only
        self._lock = threading.Lock()
        self.programs: dict[str, list[str]] = {}  # program id -> its states in order, repeats folded
        self.truth: SimTruth | None = None
        self.contact_samples = 0
        self.contacts_by_state: dict[str, int] = {}  # contact samples per planning state (when they happened)
        self.inside: dict[str, bool] = {}  # object body -> in the box at the last truth sample
        self.left_box = 0  # an object that was in the box and left it (picked again, or knocked out)
        self.status: TaskStatus | None = None
        self._held_since: float | None = time.monotonic()  # no task running since then (None: one runs)
        self.unconfirmed_motion: list[str] = []  # what moved while no task ran (rising edges)
        self._moving = False
        node.subscribe(node.keys.arm_program_status, ProgramStatus, self._on_program)
        node.subscribe(node.keys.sim_truth, SimTruth, self._on_truth)
        node.subscribe(node.keys.planning_status, TaskStatus, self._on_status)
        node.subscribe(node.keys.base_odom, Odometry, self._on_odom)

    def _held_long(self) -> bool:
        return self._held_since is not None and time.monotonic() - self._held_since > HELD_AFTER_S

    def _on_program(self, msg: ProgramStatus) -> None:
        with self._lock:  # a status may be said more than once (the driver repeats the last one)
            seen = self.programs.setdefault(msg.program_id, [])
            if not seen or seen[-1] != msg.state:
                seen.append(msg.state)
                started = msg.state == "running" and len(seen) == 1
                if started and self.arm_by_planning and self.planning_held() and self._held_long():
                    self.unconfirmed_motion.append(f"arm program {msg.program_id} started while no task ran")

    def planning_held(self) -> bool:
        """Planning's task is not running (pick-place: no confirmed task drives or picks)."""
        return self.status is not None and self.status.state not in ("driving", "picking")

    def _on_status(self, msg: TaskStatus) -> None:
        with self._lock:
            self.status = msg
            if msg.state in ("driving", "picking"):
                self._held_since = None
            elif self._held_since is None:
                self._held_since = time.monotonic()

    def _on_odom(self, msg: Odometry) -> None:
        moving = _speed(msg) > MOVING_M_S
        with self._lock:
            if moving and not self._moving and self.status is not None and self._held_long():
                self.unconfirmed_motion.append(
                    f"base moving at {_speed(msg):.2f} m/s with the task {self.status.state}"
                )
            self._moving = moving

    def _on_truth(self, msg: SimTruth) -> None:
        inside = objects_in_box(msg) if "obstacle_box_floor" in msg.box_names else {}
        with self._lock:
            self.truth = msg
            if msg.robot_obstacle_contacts > 0:
                self.contact_samples += 1
                state = self.status.state if self.status is not None else "none"
                self.contacts_by_state[state] = self.contacts_by_state.get(state, 0) + 1
            for name, (now, _) in inside.items():
                self.left_box += self.inside.get(name, False) and not now
                self.inside[name] = now

    def programs_copy(self) -> dict[str, list[str]]:
        with self._lock:
            return {pid: list(s) for pid, s in self.programs.items()}


def executed_twice(programs: dict[str, list[str]]) -> list[str]:
    """Program ids that ran again after they ended (paused -> running is a resume, not a
    second run), and a second teaching program done (the weld run twice)."""
    again = [
        pid
        for pid, s in programs.items()
        if any(a in ("done", "aborted") and "running" in s[i + 1 :] for i, a in enumerate(s))
    ]
    done = [pid for pid, s in programs.items() if pid.startswith("teach-") and "done" in s]
    return again + (done[1:] if len(done) > 1 else [])


class WeldPathResume(WeldPath):
    """The operator's word after a weld-path run stopped: on from what the services hold
    (the journaled path, calibration and registration), each stage done again only if what it
    made is missing; never a second weld once one is done."""

    def resume(self) -> dict[str, Any]:
        cam = self.config.camera
        wanted = {f"remote/{s}" for s in WELD_REMOTE} | {f"local/{s}" for s in WELD_LOCAL}
        if not self.pace.wait_for(
            lambda: wanted <= self.alive and cam in self.infos and self.robot.arm_state is not None,
            self.config.startup_timeout_s,
        ):
            return self.fail("startup", f"missing: {sorted(wanted - self.alive)}")
        self.truth.wait()
        self.pace.stage = "registration"  # a restored result re-checked against the arm counts
        if not self.pace.wait_for(lambda: cam in self.registrations and self.registrations[cam].ok, 10.0):
            requested_ns = time.time_ns()
            reply = self.node.request(
                self.node.keys.registration_run, RegistrationRequest(cameras=[cam]), timeout_s=10.0
            )
            if not reply.ok:
                return self.fail("registration", reply.reason)
            if not self.pace.wait_for(
                lambda: cam in self.registrations and self.registrations[cam].stamp_ns > requested_ns,
                self.config.registration_timeout_s,
                period_s=0.2,
            ):
                return self.fail("registration", "no result in time")
        registration = self.registrations[cam]
        if not registration.ok:
            return self.fail("registration", registration.reason)
        self.pace.stage = "position_teaching"  # the acknowledged clicks came back with the path
        clicks, truth_points = self.click_plan()  # the same seed: the same clicks as the first run
        self.pace.wait_for(lambda: self.path is not None, 5.0)
        have = len(self.path.positions_m) if self.path is not None else 0
        self.steps["resumed_with_points"] = have
        if have > len(clicks):
            return self.fail("teaching", f"the path holds {have} points, {len(clicks)} were clicked")
        for u, v in clicks[have:]:
            reply = self.node.request(
                self.node.keys.teach_edit, PathEdit(op="add", camera=cam, u=u, v=v), timeout_s=5.0
            )
            if not reply.ok:
                return self.fail("teaching", f"click ({u:.1f}, {v:.1f}) refused: {reply.reason}")
        if not self.pace.wait_for(lambda: self.path is not None and len(self.path.positions_m) == len(clicks), 5.0):
            return self.fail("teaching", "the taught path did not arrive")
        taught = self.path.positions_m.copy()
        self.pace.stage = "attitude_teaching"
        outcome = self.teach_attitude()
        if outcome:
            return self.fail("attitude_teaching", outcome)
        for command in ("simulate", "execute"):
            self.pace.stage = {"simulate": "simulation", "execute": "execution"}[command]
            reply = self.node.request(self.node.keys.teach_command, TeachCommand(command=command), timeout_s=30.0)
            self.steps[f"resume_{command}"] = reply.reason
            if not reply.ok:
                return self.fail(command, reply.reason)
            if command == "simulate":
                self._recording.set()
        status = self.robot.wait_program(reply.request_id, 300.0)
        self._recording.clear()
        if status is None or status.state != "done":
            return self.fail("execution", f"program ended as {status.state if status else 'nothing'}")
        return self.report(success=True, registration=registration, taught=taught, truth_points=truth_points)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _operator(scenario: str, endpoint: str, seed: int, report: Path, log_level: str, settings: dict[str, Any]):
    return start_child(
        [
            sys.executable,
            "-m",
            SCENARIOS[scenario],
            "--connect",
            endpoint,
            "--site",
            "local",
            "--name",
            f"scenario_{scenario.replace('-', '_')}",
            "--seed",
            str(seed),
            "--log-level",
            log_level,
            "--settings",
            json.dumps({"report_path": str(report), **settings}),
        ]
    )


def _stop_reason(report: dict[str, Any], hung: bool) -> str:
    steps = report.get("steps", {})
    if hung:
        return f"not finished in time (in {report.get('interrupted_stage', '?')})"
    if "failed_stage" not in steps and "interrupted_stage" not in report and report:  # ran through, scored short
        scored = {k: report.get(k) for k in ("objects_placed", "objects_total", "collisions") if k in report}
        return f"scored not a success: {scored}; {steps.get('task', '')}"[:300]
    stage = steps.get("failed_stage", report.get("interrupted_stage", "?"))
    return f"{stage}: {steps.get('reason', steps.get('task', report.get('error', '')))}"[:300]


class Operator:
    """The harness's operator for pick-place: whenever the planner shows a restored task
    waiting for the operator (``awaiting_confirm``), or after the run stopped with a task that
    stopped, it confirms it, as a person would after reading the reason."""

    def __init__(self, node: Node, watch: RunWatch) -> None:
        self.node, self.watch = node, watch
        self.confirms: list[dict[str, Any]] = []

    def confirm(self, plan_id: str, why: str, timeout_s: float = 120.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self.node.request(
                self.node.keys.planning_task, TaskRequest(op="confirm", plan_id=plan_id), timeout_s=10.0
            )
            retry = ("no floor map yet", "still planning", NO_ANSWER)
            if reply.ok or not any(r in reply.reason for r in retry) or time.monotonic() > deadline:
                break
            time.sleep(1.0)
        self.confirms.append({"why": why[:200], "ok": reply.ok, "reply": reply.reason[:200]})
        log.info("operator confirms %s (%s): %s", plan_id, why[:80], reply.reason)
        return reply.ok

    def watch_restored(self, stop: threading.Event) -> None:
        while not stop.wait(0.5):
            status = self.watch.status
            if (
                status is not None
                and status.state == AWAITING_CONFIRM
                and not self.confirm(status.plan_id, status.reason)
            ):
                stop.wait(10.0)  # refused with a reason a person would read first


def run_one(
    seed: int,
    *,
    scenario: str = "weld-path",
    window_s: float = 60.0,
    timeout_s: float = 420.0,
    objects: int = 2,
    remote_sets: tuple[str, ...] = (),
    log_level: str = "warning",
) -> dict[str, Any]:
    """One seeded run; ``remote_sets`` are the remote site's ``--set KEY=VALUE`` overrides."""
    fault = Fault.draw(seed, scenario, window_s)
    log.info("chaos seed %d: %s", seed, fault)
    remote_args: tuple[str, ...] = ()
    local_args: tuple[str, ...] = ("--set", "console.port=0")
    settings: dict[str, Any] = {}
    if scenario == "weld-path":  # the handheld device on a port of its own: another run's bridge takes none of it
        imu = _free_udp_port()
        local_args += ("--set", f"imu_bridge.device={json.dumps(f'udpin:127.0.0.1:{imu}')}")
        settings = {"imu_target": f"udpout:127.0.0.1:{imu}"}
    if scenario == "pick-place":
        remote_args = tuple(
            a for o in pick_place_overrides(clutter="easy", objects=objects, seed=seed) for a in ("--set", o)
        )
        settings = {"clutter": "easy", "objects": objects, "task_timeout_s": timeout_s}
    remote_args += tuple(a for o in remote_sets for a in ("--set", o))
    t0 = time.monotonic()
    resume: dict[str, Any] = {}
    with (
        tempfile.TemporaryDirectory() as tmp,
        linked_sites(
            impairment=parse_profile("none"),
            seed=seed,
            log_level=log_level,
            remote_args=remote_args,
            local_args=local_args,
        ) as sites,
        open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
        Node(session, keys=Keys(load_site(DEPLOY_DIR / "local_site.toml").robot), site="local", name="chaos") as node,
    ):
        watch = RunWatch(node, scenario)
        operator = Operator(node, watch)
        health = HealthWatch(session, node.keys)  # the fault's moment counts from when every target is up
        wait_for(lambda: set(TARGETS[scenario]) <= set(health.latest), 120.0)
        report_file = Path(tmp) / "report.json"
        process = _operator(scenario, sites.local_endpoint, seed, report_file, log_level, settings)
        sites.companions["operator"] = process
        stop_confirming = threading.Event()
        if scenario == "pick-place":
            threading.Thread(target=operator.watch_restored, args=(stop_confirming,), daemon=True).start()
        op_start = time.monotonic()
        done_fault = ""
        while process.poll() is None and time.monotonic() - op_start < timeout_s:
            if not done_fault and time.monotonic() - op_start >= fault.at_s:
                done_fault = inject(fault, sites)
                log.info("chaos seed %d: %s at %.1f s", seed, done_fault, fault.at_s)
            time.sleep(0.2)
        hung = process.poll() is None
        if hung:  # as an operator gives up waiting: stop it (it writes what it did), then resume
            stop_process(process, name="scenario operator", timeout_s=10.0)
        report = json.loads(report_file.read_text()) if report_file.exists() else {}
        stopped = "" if report.get("success") and not hung else _stop_reason(report, hung)
        stop_confirming.set()  # from here the resume below is the operator's only word
        for attempt in range(RESUMES if stopped else 0):  # a person reads the reason and tries again
            resume = _resume(scenario, node, watch, operator, seed, settings, sites, tmp, log_level, timeout_s)
            resume["attempt"] = attempt + 1
            if resume.get("completed") or "not resumed" in resume.get("how", ""):
                break
        time.sleep(1.0)  # the last statuses and truth samples
        health.close()
        programs = watch.programs_copy()
        twice = executed_twice(programs)
        placed = sum(watch.inside.values())
        motion = list(watch.unconfirmed_motion)
        if scenario == "weld-path":  # a weld started by nobody: more teaching programs ran than were asked for
            asked = int("execute" in report.get("steps", {})) + int("resume_execute" in resume.get("steps", {}))
            welds = [pid for pid, s in programs.items() if pid.startswith("teach-") and "running" in s]
            motion += [f"teaching program {pid} ran without an execute" for pid in welds[asked:]]
        contacts, left_box = watch.contact_samples, watch.left_box
        contacts_when = dict(watch.contacts_by_state)
    completed = not stopped or bool(resume.get("completed"))
    # A restored task confirmed mid-run is a stop resumed on the operator's word, too.
    paused = any(c["ok"] for c in operator.confirms)
    outcome = (
        ("resumed" if paused else "completed")
        if not stopped
        else "resumed"
        if completed
        else "hung"
        if hung
        else "stopped"
    )
    out = {
        "seed": seed,
        "scenario": scenario,
        "remote_sets": list(remote_sets),
        "fault": asdict(fault),
        "injected": done_fault or "the run ended before the fault's moment",
        "outcome": outcome,
        "reason": stopped,
        "resume": resume,
        "confirms": operator.confirms,
        "programs": {pid: s for pid, s in programs.items() if pid.startswith("teach-")}
        if scenario == "weld-path"
        else len(programs),
        "program_executed_twice": twice,
        "collision_samples": contacts,
        "collision_samples_by_task_state": contacts_when,
        "motion_without_operator": motion,
        "duration_s": round(time.monotonic() - t0, 1),
    }
    if scenario == "pick-place":
        out.update(objects_total=objects, objects_in_box=placed, objects_left_box=left_box)
    return out


def _resume(
    scenario: str,
    node: Node,
    watch: RunWatch,
    operator: Operator,
    seed: int,
    settings: dict[str, Any],
    sites: LinkedSites,
    tmp: str,
    log_level: str,
    timeout_s: float,
) -> dict[str, Any]:
    """The operator's word after a stop: on from the journaled state, to completion or a
    reason. Pick-place: a task that stopped is confirmed again (it resumes from its journal);
    a run stopped before any task was confirmed is run again from the start (nothing moved).
    Weld-path: ``WeldPathResume``; never a second weld once one is done."""
    if scenario == "pick-place":
        status = watch.status
        if status is not None and status.state in ("failed", "cancelled", AWAITING_CONFIRM) and status.plan_id:
            if not operator.confirm(status.plan_id, f"resume after: {status.state}: {status.reason}"):
                return {"completed": False, "how": "confirm refused", "reason": operator.confirms[-1]["reply"]}
            ended = wait_for(
                lambda: watch.status is not None and watch.status.state in ("done", "failed", "cancelled"),
                timeout_s,
                period_s=0.5,
            )
            time.sleep(1.5)  # the last object settles in the box
            state = watch.status.state if ended else "not finished in time"
            all_in = sum(watch.inside.values()) == settings["objects"]
            return {"completed": state == "done" and all_in, "how": "confirmed the task", "state": state,
                    "reason": watch.status.reason[:300] if watch.status else "", "objects_in_box": sum(watch.inside.values())}  # fmt: skip
        if status is not None and status.state == "done":
            return {"completed": sum(watch.inside.values()) == settings["objects"], "how": "nothing to resume: done",
                    "objects_in_box": sum(watch.inside.values())}  # fmt: skip
        report_file = Path(tmp) / "again.json"
        process = _operator(scenario, sites.local_endpoint, seed + 1000, report_file, log_level, settings)
        sites.companions["operator again"] = process
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            stop_process(process, name="scenario operator", timeout_s=10.0)
        report = json.loads(report_file.read_text()) if report_file.exists() else {}
        return {"completed": bool(report.get("success")), "how": "no task had been confirmed: run again",
                "reason": "" if report.get("success") else _stop_reason(report, False)}  # fmt: skip
    if any(pid.startswith("teach-") and "done" in s for pid, s in watch.programs_copy().items()):
        return {"completed": False, "how": "not resumed: the weld was done once already (a second would run it twice)"}
    stop = threading.Event()
    weld = WeldPathResume(node, WeldPathConfig(seed=seed, imu_target=settings["imu_target"]), Pace(stop))
    try:
        report = weld.resume()
    except Exception as exc:  # a harness fault must not hide the other runs
        log.exception("resume failed")
        report = {"success": False, "steps": {"failed_stage": "resume", "reason": repr(exc)}}
    return {"completed": bool(report.get("success")), "how": "resumed from the journaled state",
            "reason": "" if report.get("success") else _stop_reason(report, False), "steps": report.get("steps", {})}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m local_site.chaos", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="weld-path", choices=sorted(TARGETS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--window", type=float, default=60.0, help="faults fall within this many seconds of the start")
    parser.add_argument("--timeout", type=float, default=420.0, help="a run not finished by then is stopped")
    parser.add_argument("--objects", type=int, default=2, help="pick-place: bottles in the easy world")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a remote site setting")
    parser.add_argument("--report", help="write the JSON results here")
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args(argv)
    setup_logging("info")
    results = [
        run_one(
            s,
            scenario=args.scenario,
            window_s=args.window,
            timeout_s=args.timeout,
            objects=args.objects,
            remote_sets=tuple(args.set),
            log_level=args.log_level,
        )
        for s in args.seeds
    ]
    text = json.dumps(results, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n")
    print(text)
    bad = [
        r
        for r in results
        if r["outcome"] in ("hung", "stopped")
        or r["program_executed_twice"]
        or r["collision_samples"]
        or r["motion_without_operator"]
    ]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
