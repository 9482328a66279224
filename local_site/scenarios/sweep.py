"""``farside bench --scenario pick-place``: the pick-place scenario over many seeds per clutter level.

Each run is a whole ``farside demo --scenario pick-place`` (both sites, fresh processes,
its own seed), so one run's failure cannot leak into the next. With a report path, each run's log is kept
beside it (``<report>.logs/<clutter>-<seed>.log``) to read why a run failed. The table per level is
what issue 4 asks to report: success rate, collisions, least clearance, task time (of
simulated time), path length, re-plans and grasp retries; the JSON keeps every run's
report, failures with their stage and reason.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.processes import farside_command, run_child, start_child, stop_processes

log = logging.getLogger("farside.bench.sweep")


@dataclass(frozen=True)
class SweepConfig:
    clutter: tuple[str, ...] = ("easy", "medium", "hard")
    seeds: tuple[int, ...] = tuple(range(20))
    objects: int = 3
    timeout_s: float = 900.0  # one run, startup included
    disturb: tuple[str, ...] = ()  # farside demo --disturb, each run
    load: int = 0  # busy processes beside each run (a starved host: issue 15's --load)


def run_one(
    clutter: str,
    seed: int,
    *,
    objects: int,
    timeout_s: float,
    log_path: Path | None = None,
    disturb: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One pick-place demo run's report (or why there is none); its log to ``log_path``."""
    with tempfile.TemporaryDirectory(prefix="farside-sweep-") as tmp:
        report_path = Path(tmp) / "report.json"
        cmd = farside_command(
            "demo",
            "--scenario",
            "pick-place",
            "--clutter",
            clutter,
            "--objects",
            str(objects),
            "--seed",
            str(seed),
            "--duration",
            "1",
            "--rerun",
            "off",
            "--report",
            str(report_path),
            *(a for d in disturb for a in ("--disturb", d)),
            log_level="info" if log_path else "warning",
        )
        started = time.monotonic()
        try:
            out = run_child(cmd, capture_output=True, text=True, timeout_s=timeout_s)
        except subprocess.TimeoutExpired:
            return {"success": False, "clutter": clutter, "seed": seed, "error": f"no report after {timeout_s:.0f} s"}
        wall_s = round(time.monotonic() - started, 1)
        if log_path:
            log_path.write_text(out.stderr)
        if not report_path.exists():
            return {
                "success": False,
                "clutter": clutter,
                "seed": seed,
                "wall_s": wall_s,
                "error": f"exit {out.returncode}, no report: {out.stderr[-1500:]}",
            }
        report = json.loads(report_path.read_text())
    return {**report, "seed": seed, "wall_s": wall_s}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One clutter level's figures over its runs."""

    def values(name: str) -> np.ndarray:
        return np.array([r[name] for r in runs if isinstance(r.get(name), (int, float))], dtype=float)

    ok = [r for r in runs if r.get("success")]
    times = np.array([r["task_time_s"] for r in ok if "task_time_s" in r], dtype=float)
    clearance, collisions, paths = values("min_clearance_m"), values("collisions"), values("path_length_m")
    return {
        "runs": len(runs),
        "success": len(ok),
        "success_rate": round(len(ok) / len(runs), 3) if runs else 0.0,
        "objects_placed": int(values("objects_placed").sum()),
        "objects_total": int(sum(r.get("objects_total", 0) for r in runs)),
        "collisions": int(collisions.sum()),
        "runs_with_collisions": int((collisions > 0).sum()),
        "min_clearance_m": round(float(clearance.min()), 3) if clearance.size else None,
        "task_time_s_mean": round(float(times.mean()), 1) if times.size else None,
        "task_time_s_max": round(float(times.max()), 1) if times.size else None,
        "path_length_m_mean": round(float(paths.mean()), 2) if paths.size else None,
        "replans": int(values("replans").sum()),
        "grasp_retries": int(values("grasp_retries").sum()),
        # what the system believes beside the truth: runs where the camera's count differs
        "verified_differs": sum(
            1 for r in runs if "verified_placed" in r and r.get("verified_placed") != r.get("objects_placed")
        ),
        "plan_refusals": int(values("plan_refusals").sum()),
        # issue 19: a refusal of a selection the generator's stand pose serves is a planner failure
        "refusals_of_feasible": sum(
            1 for r in runs if r.get("plan_refusals", 0) and r.get("stand_point_feasible_truth") is True
        ),
        "failed": {
            str(r["seed"]): r.get("steps", {}).get("failed_stage") or r.get("task_state") or r.get("error", "?")
            for r in runs
            if not r.get("success")
        },
    }


def table(summary: dict[str, dict[str, Any]]) -> str:
    """The per-level figures as a Markdown table."""
    rows = [
        "| clutter | success | objects placed | collisions | min clearance m | task time s mean / max "
        "| path m mean | replans | grasp retries | refusals (of feasible) | camera count differs | failed seeds |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for level, s in summary.items():
        failed = ", ".join(f"{seed} ({why})" for seed, why in s["failed"].items()) or "-"
        rows.append(
            f"| {level} | {s['success']}/{s['runs']} | {s['objects_placed']}/{s['objects_total']} "
            f"| {s['collisions']} | {s['min_clearance_m']} | {s['task_time_s_mean']} / {s['task_time_s_max']} "
            f"| {s['path_length_m_mean']} | {s['replans']} | {s['grasp_retries']} "
            f"| {s.get('plan_refusals', 0)} ({s.get('refusals_of_feasible', 0)}) | {s.get('verified_differs', 0)} | {failed} |"
        )
    return "\n".join(rows)


def sweep(config: SweepConfig, *, report_path: str = "") -> dict[str, Any]:
    """Every (level, seed) run, summarised per level; the JSON is rewritten after each run,
    so an interrupted sweep keeps what it measured."""
    runs: dict[str, list[dict[str, Any]]] = {level: [] for level in config.clutter}
    result: dict[str, Any] = {}
    logs = Path(f"{report_path}.logs") if report_path else None  # each run's log, beside the report
    if logs:
        logs.mkdir(exist_ok=True)
    hogs = [start_child([sys.executable, "-c", "while True: pass"]) for _ in range(config.load)]
    try:
        return _sweep(config, runs, result, logs, report_path)
    finally:
        stop_processes({f"load {i}": hog for i, hog in enumerate(hogs)}, timeout_s=2.0)


def _sweep(
    config: SweepConfig,
    runs: dict[str, list[dict[str, Any]]],
    result: dict[str, Any],
    logs: Path | None,
    report_path: str,
) -> dict[str, Any]:
    for level in config.clutter:
        for seed in config.seeds:
            run = run_one(
                level,
                seed,
                objects=config.objects,
                timeout_s=config.timeout_s,
                log_path=logs / f"{level}-{seed}.log" if logs else None,
                disturb=config.disturb,
            )
            runs[level].append(run)
            log.warning(
                "pick-place %s seed %d: %s in %.0f s wall (%s)",
                level,
                seed,
                "success" if run.get("success") else "FAILED",
                run.get("wall_s", 0.0),
                run.get("task_time_s", run.get("error", "")),
            )
            result = {
                "config": {
                    "clutter": list(config.clutter),
                    "seeds": list(config.seeds),
                    "objects": config.objects,
                    "disturb": list(config.disturb),
                    "load": config.load,
                },
                "summary": {lv: summarise(rs) for lv, rs in runs.items() if rs},
                "runs": runs,
            }
            if report_path:
                Path(report_path).write_text(json.dumps(result, indent=2) + "\n")
    return result
