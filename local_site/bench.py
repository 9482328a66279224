"""``farside bench``: both sites, one run per link profile, the numbers that matter.

Per profile and link (``--link tcp --link udp``: side by side): the remote site, the
impairment proxy of that link on the router-to-router link, the local site, and two
measuring clients, one on each router. It measures frame latency (capture →
decoded at the local site, from the monitor), delivered fps and frames skipped, the camera
bandwidth on the link, per stream (colour; depth with its colour) fps, Mbit/s and latency,
every service's CPU %, program round trip, exactly-once programs, the time to a safe hold
after the cable is pulled, the time to reconnect after it is back, and the realised
impairment. Prints a table and writes JSON.

``--scenario pick-place`` runs that demo scenario over many seeds per clutter level
instead (``local_site/scenarios/sweep.py``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter
from contextlib import ExitStack
from typing import Any

import numpy as np

from common.health_watch import HealthWatch, stream_figures
from common.impairment.profile import parse_profile
from common.impairment.for_link import LinkProxy
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import ProgramStatus, ServiceHealth
from common.node import Node, wait_for
from common.rerun import RerunSpec, add_rerun_flags, parse_rerun
from common.rerun.launcher import RerunLauncher
from common.service_main import setup_logging
from common.stats import Window
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from local_site.scenarios.sweep import SweepConfig, sweep
from local_site.performance_page import bench_markdown, load_average, prepend_block
from local_site.scenarios.sweep import table as sweep_table

log = logging.getLogger("farside.bench")


def bench_profile(
    spec: str, *, duration_s: float, seed: int, link: str = "tcp", rerun: RerunLauncher | None = None
) -> dict[str, Any]:
    rerun = rerun or RerunLauncher(RerunSpec(), cameras=(), name="bench")
    tag = (
        spec.replace(";", "_").replace(",", "_").replace("=", "_").replace(":", "_").replace("%", "pct")
    )  # an entity path part
    tag = f"{tag}_{link}"
    profile = parse_profile(spec)
    with ExitStack() as stack:
        sites = stack.enter_context(
            linked_sites(
                impairment=type(profile)(profile.name, profile.to_remote, profile.to_local, seed),
                seed=seed,
                link=link,
                remote_args=tuple(rerun.site_args()),
                local_args=tuple(rerun.site_args()),
            )
        )
        proxy = sites.proxy
        ls = stack.enter_context(open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))))
        rs = stack.enter_context(open_session(ZenohConfig(mode="client", connect=(sites.remote_endpoint,))))
        operator = stack.enter_context(Node(ls, keys=Keys(), site="local", name="bench_operator"))
        observer = stack.enter_context(Node(rs, keys=Keys(), site="remote", name="bench_observer"))
        here, there = RobotClient(operator), RobotClient(observer)
        health: dict[str, ServiceHealth] = {}
        watch = HealthWatch(ls, operator.keys)  # both sites' health reaches the local router
        stack.callback(watch.close)
        operator.subscribe(
            f"{operator.keys.root}/health/local/monitor", ServiceHealth, lambda m: health.__setitem__("monitor", m)
        )
        # The driver repeats a program's last end each second (its original stamp kept):
        # completions are distinct (id, stamp) pairs, so a second run would still show.
        ends: set[tuple[str, int]] = set()
        aborted: dict[str, str] = {}  # program -> why (an end too: never left without one)
        done = lambda: Counter(pid for pid, _ in ends)  # noqa: E731

        def on_status(s: ProgramStatus) -> None:
            if s.state == "done":
                ends.add((s.program_id, s.stamp_ns))
            elif s.state == "aborted":
                aborted[s.program_id] = s.reason

        observer.subscribe(observer.keys.arm_program_status, ProgramStatus, on_status)
        if not wait_for(
            lambda: here.arm_state is not None and there.arm_state is not None and "monitor" in health, 90.0
        ):
            return {"profile": spec, "link": link, "error": "the sites did not come up"}
        time.sleep(2.0)
        proxy.reset_stats()
        t0 = time.monotonic()
        rtt, ids = Window(), []
        while time.monotonic() - t0 < duration_s:  # programs while the streams run: round trips, exactly once
            q = here.arm_state.position_rad
            start = time.perf_counter()
            pid, reply = here.run_program(np.array([0.2]), q[None, :], timeout_s=2.0)
            rtt.add((time.perf_counter() - start) * 1000)
            rerun.log.scalars(f"command/{tag}", {"rtt_ms": (time.perf_counter() - start) * 1000})
            rerun.link_stats(proxy.stats(), group=f"link/impairment/{tag}")
            if reply.ok:
                ids.append(pid)
                # Its end before the next: a program submitted while one runs replaces it (aborted,
                # "replaced by"), which would count the bench's own pace against the link.
                wait_for(lambda: done()[pid] >= 1 or pid in aborted, 5.0)
            time.sleep(0.25)
        link_stats = proxy.stats()
        stats = health["monitor"].stats
        wait_for(lambda: all(done()[i] >= 1 for i in ids), 10.0)
        completions = done()
        result: dict[str, Any] = {
            "profile": spec,
            "link": link,
            "frames_latency_ms": {
                k: round(stats.get(f"camera/main/latency_{k}_ms", float("nan")), 1) for k in ("p50", "p95", "p99")
            },
            "fps": round(stats.get("camera/main/fps", 0.0), 1),
            "frames_skipped": int(stats.get("camera/main/frames_skipped", 0)),
            "camera_mbit_s": round(link_stats["to_local"]["throughput_mbit"], 2),
            "command_rtt_ms": {k: v for k, v in rtt.summary().items() if k != "n"},
            "programs": {
                "submitted": len(ids),
                "executed": sum(1 for i in ids if completions[i] >= 1),
                "executed_twice": sum(1 for i in ids if completions[i] > 1),
                "aborted": {i: aborted[i] for i in ids if i in aborted and completions[i] == 0},
            },
        }
        result["streams"] = stream_figures(stats, "main")
        result["cpu_percent"] = watch.cpu_percent()  # before the cut: the streams' steady cost
        result.update(_cut_and_restore(proxy, here, there))
        result["realised"] = {
            d: {
                "delay_ms": link_stats[d]["delay_ms"],
                "loss_rate": round(link_stats[d]["loss"]["rate"], 4),
                "throughput_mbit": link_stats[d]["throughput_mbit"],
            }
            for d in ("to_remote", "to_local")
        }
        return result


# The safe-stop program gets this long to start; a program lost to the link (or replaced) is
# submitted again, up to this many times, so the figure is measured or the report says why.
START_WINDOW_S = 10.0
START_ATTEMPTS = 5


def _cut_and_restore(proxy: LinkProxy, here: RobotClient, there: RobotClient) -> dict[str, Any]:
    """Pull the cable during a program: time to the robot holding; then time for state to flow
    again. ``safe_stop_attempts``: programs submitted until one ran; ``safe_stop_error``: why
    there is no figure, if there is none."""
    reasons = []
    for attempt in range(1, START_ATTEMPTS + 1):
        goal = there.arm_state.position_rad + np.array([0.3 if attempt % 2 else -0.3, 0, 0, 0, 0])
        _pid, reply = here.run_program(np.array([3.0]), goal[None, :])
        if wait_for(lambda: there.arm_state.mode == "program", START_WINDOW_S if reply.ok else 0.5):
            break  # this program, or an earlier one that started late: either is running now
        reasons.append(
            f"attempt {attempt}: "
            + (
                f"refused: {reply.reason}"
                if not reply.ok
                else f"accepted, not started within {START_WINDOW_S:.0f} s (mode {there.arm_state.mode})"
            )
        )
        log.warning("safe-stop program did not start (%s); retrying", reasons[-1])
    else:
        return {
            "safe_stop_ms": float("nan"),
            "reconnect_s": float("nan"),
            "safe_stop_attempts": START_ATTEMPTS,
            "safe_stop_error": "; ".join(reasons),
        }
    figures: dict[str, Any] = {"safe_stop_attempts": attempt}
    proxy.cut(blackhole=True)
    cut = time.monotonic()
    held = wait_for(lambda: there.arm_state.mode != "program", 5.0, period_s=0.002)
    figures["safe_stop_ms"] = round((time.monotonic() - cut) * 1000, 1) if held else float("nan")
    if not held:
        figures["safe_stop_error"] = f"the arm did not hold within 5 s of the cut (mode {there.arm_state.mode})"
        log.warning(figures["safe_stop_error"])
    proxy.restore()
    back, seen = time.monotonic(), here.arm_state_count
    flowing = wait_for(lambda: here.arm_state_count > seen + 5, 15.0)
    figures["reconnect_s"] = round(time.monotonic() - back, 2) if flowing else float("nan")
    if not flowing:
        figures["reconnect_error"] = "arm state did not flow again within 15 s of the restore"
    return figures


def table(results: list[dict[str, Any]]) -> str:
    head = (
        f"{'profile':<34} {'link':<4} {'frames p50/p95/p99 ms':>22} {'fps':>5} {'skip':>5} {'Mbit/s':>7} {'rtt p50/p99':>12} {'once':>7} "
        f"{'stop ms':>8} {'reconn s':>8} {'colour fps/Mbit/p50':>20} {'depth fps/Mbit/p50':>19}"
    )
    rows = [head, "-" * len(head)]
    for r in results:
        link = r.get("link", "tcp")
        if "error" in r:
            rows.append(f"{r['profile']:<34} {link:<4} {r['error']}")
            continue
        f, c, p = r["frames_latency_ms"], r["command_rtt_ms"], r["programs"]
        rows.append(
            f"{r['profile'][:34]:<34} {link:<4} {f['p50']:>6}/{f['p95']}/{f['p99']:<7} {r['fps']:>5} {r['frames_skipped']:>5} "
            f"{r['camera_mbit_s']:>7} {c['p50']:>5}/{c['p99']:<6} {p['executed']}/{p['submitted']:<4} "
            f"{_stop_cell(r):>8} {r['reconnect_s']:>8} {_stream_cell(r['streams']['color']):>20} "
            f"{_stream_cell(r['streams']['depth']):>19}"
        )
    notes = [
        f"{r['profile']} over {r.get('link', 'tcp')}: no safe-stop figure: {r['safe_stop_error']}"
        for r in results
        if "safe_stop_error" in r
    ]
    notes += [note for r in results if "error" not in r for note in _no_frame_notes(r)]
    return "\n".join(rows + notes)


def _no_frame_notes(r: dict[str, Any]) -> list[str]:
    """Why a stream's latency has no figure: nothing of it was decoded in the run (over UDP a
    ~1 Mbit depth frame needs every datagram), with what did arrive."""
    notes = []
    for name, s in r["streams"].items():
        if not s["fps"] > 0:
            notes.append(
                f"{r['profile']} over {r.get('link', 'tcp')}: no {'colour frame' if name == 'color' else 'RGB-D pair'} "
                f"decoded, so no latency figure ({'colour' if name == 'color' else 'depth'} arriving at "
                f"{s['arrived_fps']} frames/s, {s['mbit_s']} Mbit/s, queueing {s['queue_delay_ms']} ms)"
            )
    return notes


def _stop_cell(r: dict[str, Any]) -> str:
    """The safe stop, with the attempts its program needed when more than one (e.g. 180.2/3)."""
    tries = r.get("safe_stop_attempts", 1)
    return f"{r['safe_stop_ms']}" + (f"/{tries}" if tries > 1 else "")


def _stream_cell(s: dict[str, float]) -> str:
    return f"{s['fps']:.1f}/{s['mbit_s']:.1f}/{s['latency_p50_ms']:.0f}"


def bench_scenario(args: argparse.Namespace) -> int:
    """The pick-place sweep: a table per clutter level; exit 0 only if every run succeeded."""
    config = SweepConfig(
        clutter=tuple(args.clutter),
        seeds=tuple(range(args.seed, args.seed + args.seeds)),
        objects=args.objects,
        disturb=tuple(args.disturb),
        load=args.load,
    )
    result = sweep(config, report_path=args.report or "")
    print(sweep_table(result["summary"]))
    if args.performance:
        prepend_block(args.performance, args.argv, sweep_table(result["summary"]), args.load_before)
    return 0 if all(s["success"] == s["runs"] for s in result["summary"].values()) else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="farside bench", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--impair", action="append", help="a profile to run (repeatable; default: lan, wifi, lte, lossy)"
    )
    parser.add_argument(
        "--link",
        action="append",
        choices=("tcp", "udp"),
        help="the link between the sites (repeatable: each profile runs on each, side by side; default tcp)",
    )
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of measurement per profile")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", help="write the JSON here")
    add_rerun_flags(parser)
    parser.add_argument(
        "--performance", metavar="PAGE", help="also put the figures at the top of this page (PERFORMANCE.md)"
    )
    scenario = parser.add_argument_group("scenario sweep (instead of the link profiles)")
    scenario.add_argument("--scenario", choices=("pick-place",), help="run this demo scenario over many seeds")
    scenario.add_argument(
        "--clutter", nargs="+", choices=("easy", "medium", "hard"), default=["easy", "medium", "hard"]
    )
    scenario.add_argument("--seeds", type=int, default=20, help="seeds per clutter level, from --seed on")
    scenario.add_argument("--objects", type=int, choices=(1, 2, 3, 4), default=3)
    scenario.add_argument(
        "--disturb", action="append", default=[], choices=("slip", "nudge", "obstacle"), help="as farside demo's"
    )
    scenario.add_argument("--load", type=int, default=0, help="busy processes beside every run (a starved host)")
    args = parser.parse_args(argv)
    setup_logging("warning")
    load_before, args.argv = load_average(), list(sys.argv[1:] if argv is None else argv)
    if args.scenario:
        args.load_before = load_before
        return bench_scenario(args)
    profiles = args.impair or ["lan", "wifi", "lte", "lossy"]
    for spec in profiles:
        parse_profile(spec)  # refuse a bad profile before starting anything
    try:
        rerun_spec = parse_rerun(args.rerun, args.rerun_id)  # refuse bad flags before starting anything
    except ValueError as exc:
        parser.error(str(exc))
    with RerunLauncher(rerun_spec, cameras=("main",), name="bench") as rerun:
        results = [
            bench_profile(spec, duration_s=args.duration, seed=args.seed, link=link, rerun=rerun)
            for spec in profiles
            for link in (args.link or ["tcp"])
        ]
    print(table(results))
    if args.performance:
        prepend_block(args.performance, args.argv, bench_markdown(results), load_before)
    if args.report:
        with open(args.report, "w") as f:
            json.dump(results, f, indent=2)
    ok = all(
        "error" not in r
        and r["programs"]["executed"] == r["programs"]["submitted"]
        and r["programs"]["executed_twice"] == 0
        and "safe_stop_error" not in r
        for r in results
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
