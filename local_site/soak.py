"""``farside bench --soak SECONDS``: both sites under a steady mixed load for a long time,
and whether anything grows (issue 17).

The load: the cameras stream as in the demo (the monitor decodes every frame), and a
simulated operator edits the taught path all along (a load of a 12-point path file, then a
delete and a reorder, every ``edit_period_s``) and plans it (``simulate``) every
``plan_period_s``. Measured: per service (every child of both site launchers, by its
``--name``), RSS and CPU seconds from /proc at the start, after the warm-up (the baseline:
``min(300 s, a quarter of the run)``) and at the end, with restarts; per interval, the
camera's frame latency p50/p99 (capture → decoded at the local site) and fps and queueing
delay from the monitor's health, and the summed RSS. Prints and writes JSON.

Not in the load yet: program execution and pick-place tasks (the soak plans; it does not
move the arm), Rerun recording.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.health_watch import HealthWatch, stream_figures
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import PathEdit, Reply, TeachCommand
from common.node import Node, wait_for
from common.service_main import setup_logging
from common.zenoh_session import ZenohConfig, open_session
from local_site.teaching import program_io
from local_site.teaching.taught_path import TOOL_DOWN_WXYZ

log = logging.getLogger("farside.soak")
_PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024
_TICKS_S = os.sysconf("SC_CLK_TCK")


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


def soak(
    *,
    duration_s: float,
    interval_s: float = 600.0,
    camera: str = "main",
    seed: int = 0,
    edit_period_s: float = 2.0,
    plan_period_s: float = 30.0,
    log_level: str = "warning",
) -> dict[str, Any]:
    counts: dict[str, Any] = {"edits_ok": 0, "edits_refused": 0, "plans_ok": 0, "plans_refused": 0, "last_refusal": ""}
    with (
        tempfile.TemporaryDirectory() as files,
        linked_sites(
            seed=seed,
            log_level=log_level,
            local_args=("--set", f"teaching.files_dir={files}", "--set", "console.port=0"),
        ) as sites,
        open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
        Node(session, keys=Keys(), site="local", name="soak") as node,
    ):
        positions = np.array([[0.32 + 0.1 * (i % 2), -0.12 + 0.24 * i / 11, 0.2] for i in range(12)])
        program_io.save_json(
            Path(files) / "soak.json", program_io.SavedPath(positions, np.tile(TOOL_DOWN_WXYZ, (12, 1)))
        )
        health = HealthWatch(session, node.keys)
        site_pids = {"local": sites.local.pid, "remote": sites.remote.pid}
        if not wait_for(lambda: {"local/teaching", "local/monitor"} <= set(health.latest), 120.0):
            raise RuntimeError(f"the sites did not come up: services seen {sorted(health.latest)}")
        t0 = time.monotonic()
        warmup_s = min(300.0, duration_s / 4)
        start, baseline, intervals = snapshot(site_pids), None, []
        next_edit = next_plan = next_interval = t0
        next_interval += interval_s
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
            if baseline is None and now - t0 >= warmup_s:
                baseline = snapshot(site_pids)
            if now >= next_interval:
                next_interval += interval_s
                intervals.append(_interval(now - t0, health, camera, site_pids))
            time.sleep(0.05)
        if not intervals or intervals[-1]["t_s"] < duration_s - 1:
            intervals.append(_interval(time.monotonic() - t0, health, camera, site_pids))
        end = snapshot(site_pids)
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
        "load": counts,
        "services": services,
        "intervals": intervals,
        "loadavg": os.getloadavg(),
    }


def _count(counts: dict[str, Any], what: str, reply: Reply) -> None:
    counts[f"{what}_ok" if reply.ok else f"{what}_refused"] += 1
    if not reply.ok:
        counts["last_refusal"] = reply.reason[:200]


def _interval(t_s: float, health: HealthWatch, camera: str, site_pids: dict[str, int]) -> dict[str, Any]:
    monitor = health.latest.get("local/monitor")
    figures = stream_figures(monitor.stats, camera) if monitor else {}
    snap = snapshot(site_pids)
    return {
        "t_s": round(t_s, 1),
        "rss_mb_total": round(sum(s["rss_mb"] for s in snap.values()), 1),
        **{
            f"{stream}_{k}": v
            for stream, f in figures.items()
            for k, v in f.items()
            if k in ("fps", "latency_p50_ms", "latency_p99_ms", "queue_delay_ms")
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="farside bench --soak", description=__doc__.splitlines()[0])
    parser.add_argument("--soak", type=float, required=True, metavar="SECONDS", help="how long to run")
    parser.add_argument("--interval", type=float, default=600.0, help="seconds per reported interval")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", help="write the JSON here")
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args(argv)
    setup_logging("info")
    result = soak(
        duration_s=args.soak, interval_s=min(args.interval, args.soak), seed=args.seed, log_level=args.log_level
    )
    text = json.dumps(result, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
