"""``farside bench --soak SECONDS``: both sites under a steady mixed load for a long time,
and whether anything grows (issue 17).

The load: the cameras stream as in the demo (the monitor decodes every frame) and every
service logs to a Rerun recording (saved in parts, as the demo's ``--rerun save``); a
simulated operator edits the taught path all along (a load of a 12-point path file, then a
delete and a reorder, every ``edit_period_s``), plans it (``simulate``) every
``plan_period_s`` and runs it on the arm (``execute``) every ``execute_period_s``; and with
``tasks`` > 0 the remote site is the seeded easy pick-place world with that many bottles, and
a pick-place task (one bottle into the box: plan, confirm, drive, pick, place) starts every
``duration / (tasks + 1)`` seconds, the arm shared with the executes one at a time.

Measured: per service (every child of both site launchers, by its ``--name``), RSS and CPU
seconds from /proc at the start, after the warm-up (the baseline: ``min(300 s, a quarter of
the run)``) and at the end, with restarts and mean CPU %; per interval (``interval_s``, 600 s
by default: per ten minutes) the camera's colour and RGB-D frame latency p50/p99 and fps
(the median of the monitor's once-a-second figures over the interval), the queues (the
link's queueing delay per stream, and the frames the camera sent that the monitor has not
decoded: in flight or lost), dropped samples (frames dropped before encoding, RGB-D frames
skipped by the newest-only receiver, messages refused by any service), the Rerun recording's
size and the summed RSS. The verdict on the issue's three criteria: every service's RSS
within +10 % of its baseline, no queue growing (the last interval's queueing delay within
1.2 x the first's + 20 ms, and the in-flight frames too), the colour latency p50 of the last
interval within 20 % of the first's. Prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from common.demo import pick_place_overrides
from common.health_watch import HealthWatch, stream_figures
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import ObjectList, PathEdit, Reply, TaskRequest, TaskStatus, TeachCommand
from common.node import Node, wait_for
from common.service_main import setup_logging
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from local_site.teaching import program_io
from local_site.teaching.tool import WELD_REFERENCE_WXYZ

log = logging.getLogger("farside.soak")
_PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024
_TICKS_S = os.sysconf("SC_CLK_TCK")
RSS_GROWTH_MAX = 0.10  # the criteria
LATENCY_CHANGE_MAX = 0.20
QUEUE_FACTOR, QUEUE_SLACK_MS = 1.2, 20.0  # "no queue growing", in numbers
BOX_INSIDE_M = 0.06  # a bottle this close to the box's centre is in it


def services_of(site_pids: dict[str, int]) -> dict[str, int]:
    """ "site/service" -> pid, for the children of each site launcher (its supervised services)."""
    found: dict[str, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            site = next((s for s, pid in site_pids.items() if pid == ppid), None)
            if site is None:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                args = f.read().split(b"\0")
            found[f"{site}/{args[args.index(b'--name') + 1].decode()}"] = int(entry)
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile, or not a service
    return found


def usage(pid: int) -> dict[str, float] | None:
    """RSS (MB) and CPU time (user + system, s) of ``pid``, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            rss_pages = int(f.read().split()[1])
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, ValueError, IndexError):
        return None
    return {
        "rss_mb": round(rss_pages * _PAGE_KB / 1024, 1),
        "cpu_s": round((int(fields[11]) + int(fields[12])) / _TICKS_S, 2),
    }


def snapshot(site_pids: dict[str, int]) -> dict[str, dict[str, float]]:
    out = {}
    for name, pid in sorted(services_of(site_pids).items()):
        u = usage(pid)
        if u is not None:
            out[name] = {**u, "pid": pid}
    return out


def folder_mb(folder: Path) -> float:
    return round(sum(f.stat().st_size for f in folder.glob("*") if f.is_file()) / 1e6, 2) if folder.is_dir() else 0.0


class Arm:
    """The arm, one user at a time: a teaching program or a pick-place task."""

    def __init__(self) -> None:
        self.lock = threading.Lock()


class Sampler:
    """Once a second, what the health says about the streams, the queues and what was dropped;
    each interval is summarised from its samples."""

    def __init__(self, health: HealthWatch, camera: str) -> None:
        self.health, self.camera = health, camera
        self.samples: list[dict[str, float]] = []

    def sample(self) -> None:
        latest = self.health.latest
        monitor, sender = latest.get("local/monitor"), latest.get(f"remote/camera_{self.camera}")
        s: dict[str, float] = {}
        if monitor is not None:
            for stream, f in stream_figures(monitor.stats, self.camera).items():
                s.update({f"{stream}_{k}": v for k, v in f.items() if k in ("fps", "latency_p50_ms", "latency_p99_ms")})
                s[f"{stream}_queue_delay_ms"] = f["queue_delay_ms"]
            prefix = f"camera/{self.camera}"
            s["rgbd_skipped"] = monitor.stats.get(f"{prefix}/frames_skipped", float("nan"))
            s["color_decoded"] = monitor.stats.get(f"{prefix}/color/frames", float("nan"))
        if sender is not None:
            s["dropped_before_encode"] = sender.stats.get("dropped_before_encode", float("nan"))
            s["color_sent"] = sender.stats.get("frames", float("nan"))
        s["refused_messages"] = float(sum(sum(h.rejected.values()) for h in latest.values()))
        self.samples.append(s)

    def interval(self, t_s: float, since: int, site_pids: dict[str, int], rerun_dir: Path) -> dict[str, Any]:
        """The samples from index ``since`` on, summarised."""
        window = self.samples[since:] or self.samples[-1:]

        def median(key: str) -> float | None:
            values = [w[key] for w in window if key in w and np.isfinite(w[key])]
            return round(statistics.median(values), 2) if values else None

        def last(key: str) -> float | None:
            values = [w[key] for w in window if key in w and np.isfinite(w[key])]
            return values[-1] if values else None

        sent, decoded = last("color_sent"), last("color_decoded")
        snap = snapshot(site_pids)
        return {
            "t_s": round(t_s, 1),
            **{
                f"{stream}_{k}": median(f"{stream}_{k}")
                for stream in ("color", "depth")
                for k in ("fps", "latency_p50_ms", "latency_p99_ms", "queue_delay_ms")
            },
            "color_in_flight": None if sent is None or decoded is None else sent - decoded,
            "dropped_before_encode": last("dropped_before_encode"),
            "rgbd_skipped": last("rgbd_skipped"),
            "refused_messages": last("refused_messages"),
            "rerun_mb": folder_mb(rerun_dir),
            "rss_mb_total": round(sum(s["rss_mb"] for s in snap.values()), 1),
        }


def verdict(services: dict[str, dict[str, Any]], intervals: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's three criteria, each pass or fail with its figures."""
    rss = {n: s["rss_growth_pct"] for n, s in services.items() if s["rss_growth_pct"] is not None}
    rss_bad = {n: g for n, g in rss.items() if g > 100 * RSS_GROWTH_MAX}
    first, end = intervals[0], intervals[-1]
    queues = {}
    for key in ("color_queue_delay_ms", "depth_queue_delay_ms", "color_in_flight"):
        a, b = first.get(key), end.get(key)
        if a is not None and b is not None:
            queues[key] = {"first": a, "last": b, "ok": b <= QUEUE_FACTOR * max(a, 0.0) + QUEUE_SLACK_MS}
    a, b = first.get("color_latency_p50_ms"), end.get("color_latency_p50_ms")
    latency_ok = a is not None and b is not None and b <= (1 + LATENCY_CHANGE_MAX) * a
    out = {
        "rss_within_10pct": {
            "ok": bool(rss) and not rss_bad,
            "over": rss_bad,
            "worst_pct": max(rss.values(), default=None),
        },
        "no_queue_growing": {"ok": bool(queues) and all(q["ok"] for q in queues.values()), **queues},
        "latency_p50_within_20pct": {"ok": latency_ok, "first_ms": a, "last_ms": b},
    }
    out["pass"] = all(v["ok"] for v in out.values())
    return out


def soak(
    *,
    duration_s: float,
    interval_s: float = 600.0,
    camera: str = "main",
    seed: int = 0,
    edit_period_s: float = 2.0,
    plan_period_s: float = 30.0,
    execute_period_s: float = 90.0,
    tasks: int = 0,
    rerun: bool = True,
    log_level: str = "warning",
) -> dict[str, Any]:
    counts: dict[str, Any] = {
        "edits_ok": 0,
        "edits_refused": 0,
        "plans_ok": 0,
        "plans_refused": 0,
        "executes_ok": 0,
        "executes_refused": 0,
        "programs_done": 0,
        "last_refusal": "",
    }
    task_log: list[dict[str, Any]] = []
    # One bottle per task, up to the world's four; the tasks after the fourth find none left ("skipped").
    world = pick_place_overrides(clutter="easy", objects=min(tasks, 4), seed=seed) if tasks else ()
    with tempfile.TemporaryDirectory() as files:
        rerun_dir = Path(files) / "rerun"
        rerun_dir.mkdir()
        recording = ("--rerun", "save", str(rerun_dir), "--rerun-id", uuid.uuid4().hex, "--rerun-no-blueprint")
        with (
            linked_sites(
                seed=seed,
                log_level=log_level,
                remote_args=(*(a for o in world for a in ("--set", o)), *(recording if rerun else ())),
                local_args=(
                    "--set",
                    f"teaching.files_dir={files}",
                    "--set",
                    "console.port=0",
                    *(recording if rerun else ()),
                ),
            ) as sites,
            open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
            Node(session, keys=Keys(), site="local", name="soak") as node,
        ):
            # A zigzag 3.6 cm over the workpiece, at the weld attitude: every subset of it plans.
            positions = np.array([[0.42 + 0.04 * (i % 2), -0.06 + 0.12 * i / 11, 0.15] for i in range(12)])
            program_io.save_json(
                Path(files) / "soak.json", program_io.SavedPath(positions, np.tile(WELD_REFERENCE_WXYZ, (12, 1)))
            )
            health = HealthWatch(session, node.keys)
            robot = RobotClient(node)
            site_pids = {"local": sites.local.pid, "remote": sites.remote.pid}
            if not wait_for(lambda: {"local/teaching", "local/monitor"} <= set(health.latest), 120.0):
                raise RuntimeError(f"the sites did not come up: services seen {sorted(health.latest)}")
            t0 = time.monotonic()
            warmup_s = min(300.0, duration_s / 4)
            start, baseline, intervals = snapshot(site_pids), None, []
            sampler, since = Sampler(health, camera), 0
            arm, stop = Arm(), threading.Event()
            workers = [threading.Thread(target=_programs, args=(node, robot, arm, counts, execute_period_s, stop))]
            if tasks:
                period_s = duration_s / (tasks + 1)
                workers.append(threading.Thread(target=_tasks, args=(node, arm, tasks, period_s, task_log, stop)))
            for w in workers:
                w.daemon = True
                w.start()
            next_edit = next_plan = next_sample = t0
            next_interval = t0 + interval_s
            step = 0
            while (now := time.monotonic()) - t0 < duration_s:
                if now >= next_edit:
                    next_edit += edit_period_s
                    msg: Any = [
                        TeachCommand(command="load", path="soak.json"),
                        PathEdit(op="delete", index=0),
                        PathEdit(op="reorder", order=list(range(10, -1, -1))),
                    ][step % 3]
                    key = node.keys.teach_command if isinstance(msg, TeachCommand) else node.keys.teach_edit
                    step += 1
                    _count(counts, "edits", node.request(key, msg, timeout_s=5.0))
                if now >= next_plan:
                    next_plan += plan_period_s
                    _count(
                        counts,
                        "plans",
                        node.request(node.keys.teach_command, TeachCommand(command="simulate"), timeout_s=30.0),
                    )
                if now >= next_sample:
                    next_sample += 1.0
                    sampler.sample()
                if baseline is None and now - t0 >= warmup_s:
                    baseline = snapshot(site_pids)
                if now >= next_interval:
                    next_interval += interval_s
                    intervals.append(sampler.interval(now - t0, since, site_pids, rerun_dir))
                    since = len(sampler.samples)
                time.sleep(0.05)
            if not intervals or intervals[-1]["t_s"] < duration_s - 1:
                intervals.append(sampler.interval(time.monotonic() - t0, since, site_pids, rerun_dir))
            end = snapshot(site_pids)
            stop.set()
            for w in workers:
                w.join(timeout=15.0)
            cpu = health.cpu_percent()
            health.close()
    baseline = baseline or start
    services = {}
    for name in sorted(set(start) | set(end)):
        b, e = baseline.get(name, {}), end.get(name, {})
        services[name] = {
            "rss_mb_start": start.get(name, {}).get("rss_mb"),
            "rss_mb_baseline": b.get("rss_mb"),
            "rss_mb_end": e.get("rss_mb"),
            "rss_growth_pct": round(100 * (e["rss_mb"] / b["rss_mb"] - 1), 1) if b and e else None,
            "cpu_s_start": start.get(name, {}).get("cpu_s"),
            "cpu_s_end": e.get("cpu_s"),
            "cpu_percent_mean": cpu.get(name),
            "restarted": bool(e and start.get(name) and e["pid"] != start[name]["pid"]),
        }
    return {
        "duration_s": duration_s,
        "interval_s": interval_s,
        "warmup_s": warmup_s,
        "load": {**counts, "pick_place_tasks": task_log},
        "services": services,
        "intervals": intervals,
        "rerun_growth_mb": round(intervals[-1]["rerun_mb"] - intervals[0]["rerun_mb"], 2),
        "verdict": verdict(services, intervals),
        "loadavg": os.getloadavg(),
    }


def _count(counts: dict[str, Any], what: str, reply: Reply) -> None:
    counts[f"{what}_ok" if reply.ok else f"{what}_refused"] += 1
    if not reply.ok:
        counts["last_refusal"] = reply.reason[:200]


def _programs(
    node: Node, robot: RobotClient, arm: Arm, counts: dict[str, Any], period_s: float, stop: threading.Event
) -> None:
    """The taught path run on the arm every ``period_s`` (when no pick-place task has it)."""
    while not stop.wait(period_s):
        with arm.lock:
            reply = node.request(node.keys.teach_command, TeachCommand(command="execute"), timeout_s=30.0)
            _count(counts, "executes", reply)
            if reply.ok:
                status = robot.wait_program(reply.request_id, 120.0)
                counts["programs_done"] += status is not None and status.state == "done"


def _tasks(
    node: Node, arm: Arm, tasks: int, period_s: float, task_log: list[dict[str, Any]], stop: threading.Event
) -> None:
    """One pick-place task (a bottle not yet in the box) every ``period_s``."""
    seen: dict[str, Any] = {}
    node.subscribe(node.keys.perception_objects, ObjectList, lambda m: seen.__setitem__("objects", m))
    node.subscribe(node.keys.planning_status, TaskStatus, lambda m: seen.__setitem__("status", m))
    for n in range(tasks):
        if stop.wait(period_s):  # the first after one period, each next one a period after the last ended
            return
        with arm.lock:
            task_log.append(_one_task(node, seen, stop))
            log.info("soak: pick-place task %d: %s", n + 1, task_log[-1])


def _one_task(node: Node, seen: dict[str, Any], stop: threading.Event) -> dict[str, Any]:
    began = time.monotonic()
    objects: ObjectList | None = seen.get("objects")
    if objects is None or "box" not in objects.labels:
        return {"state": "skipped", "reason": "the box and bottles are not perceived"}
    box = objects.labels.index("box")
    box_xy = objects.positions_in_world_m[box][:2]
    outside = [
        i
        for i, label, p in zip(objects.ids, objects.labels, objects.positions_in_world_m)
        if label != "box" and np.linalg.norm(p[:2] - box_xy) > BOX_INSIDE_M
    ]
    if not outside:
        return {"state": "skipped", "reason": "every bottle is in the box"}

    def ask(**kw: Any) -> Reply:
        return node.request(node.keys.planning_task, TaskRequest(**kw), timeout_s=30.0)

    for _ in range(30):  # a noisy map, a plan in progress: again, as a person would
        reply = ask(op="plan", object_ids=outside[:1], box_id=objects.ids[box])
        if reply.ok or stop.wait(2.0):
            break
    if not reply.ok:
        return {"state": "not planned", "reason": reply.reason[:200]}
    plan_id = reply.request_id
    reply = ask(op="confirm", plan_id=plan_id)
    if not reply.ok:
        return {"state": "not confirmed", "reason": reply.reason[:200]}
    ended = wait_for(
        lambda: (
            (s := seen.get("status")) is not None
            and s.plan_id == plan_id
            and s.state in ("done", "failed", "cancelled")
        ),
        600.0,
        period_s=0.5,
    )
    status = seen.get("status")
    if not ended:
        ask(op="cancel")
    return {
        "state": status.state if ended else "not finished in 600 s",
        "reason": status.reason[:200] if status else "",
        "seconds": round(time.monotonic() - began, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="farside bench --soak", description=__doc__.splitlines()[0])
    parser.add_argument("--soak", type=float, required=True, metavar="SECONDS", help="how long to run")
    parser.add_argument("--interval", type=float, default=600.0, help="seconds per reported interval")
    parser.add_argument("--tasks", type=int, default=4, help="pick-place tasks spread over the run (0: none)")
    parser.add_argument("--no-rerun", action="store_true", help="do not record to Rerun")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", help="write the JSON here")
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args(argv)
    setup_logging("info")
    result = soak(
        duration_s=args.soak,
        interval_s=min(args.interval, args.soak),
        seed=args.seed,
        tasks=args.tasks,
        rerun=not args.no_rerun,
        log_level=args.log_level,
    )
    text = json.dumps(result, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n")
    print(text)
    return 0 if result["verdict"]["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
