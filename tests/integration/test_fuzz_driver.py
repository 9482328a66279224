"""Garbage at the real remote site over Zenoh: every command key, every request handler.

A real ``farside remote`` (driver, base, camera) receives malformed, truncated, oversized,
wrong-typed and NaN-laden payloads (``tests.unit.common.test_fuzz_decoders.malformed``) on each key
it takes commands on, as fast as the test can send them. Every request is answered with
a refusal and its reason, every message is counted by each service that receives it (by
cause, in its health), nothing crashes, and the arm and the base do not move. CI sends a
bounded number per key; the long run is a benchmark:

    python -m tests.integration.test_fuzz_driver --per-key 10000 [--seed N] [--report PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from common.keys import Keys
from common.messages import (
    BaseRoute,
    GripperCommand,
    JointTarget,
    JointTrajectory,
    Message,
    OperatorHeartbeat,
    Reply,
    StopRequest,
    StreamFeedback,
    Twist,
    decode,
)
from common.node import wait_for
from local_site.robot_client import RobotClient
from tests.sites import Sites, running_sites
from tests.unit.common.test_fuzz_decoders import malformed


@dataclass(frozen=True)
class Target:
    """One key the remote site takes input on, its message type, and who receives it."""

    key: str
    msg_type: type[Message]
    query: bool
    receivers: tuple[str, ...]  # services that count what arrives there ("remote/driver", ...)


def targets(keys: Keys) -> list[Target]:
    return [
        Target(keys.arm_target, JointTarget, False, ("remote/driver",)),
        Target(keys.base_cmd_vel, Twist, False, ("remote/base",)),
        Target(keys.operator_heartbeat, OperatorHeartbeat, False, ("remote/driver", "remote/base")),
        Target(keys.arm_program, JointTrajectory, True, ("remote/driver",)),
        Target(keys.arm_gripper, GripperCommand, True, ("remote/driver",)),
        Target(keys.stop, StopRequest, True, ("remote/driver", "remote/base")),
        Target(keys.base_route, BaseRoute, True, ("remote/base",)),
        Target(keys.camera_feedback("main"), StreamFeedback, False, ("remote/camera_main",)),
    ]


def counted(sites: Sites, service: str, key: str) -> Counter[str]:
    """The service's rejections on ``key`` by cause, from its latest health message."""
    prefix = f"{key}: "
    return Counter({tag[len(prefix) :]: n for tag, n in sites.rejected(service).items() if tag.startswith(prefix)})


def fuzz_key(sites: Sites, target: Target, n: int, rng: random.Random, *, strict: bool = True) -> dict[str, Any]:
    """Send ``n`` malformed payloads to one key; the per-key report.

    ``strict``: every payload must be counted by every receiver and every request answered
    (the CI test). The long run reports instead: on an overloaded machine a client's link
    can outlive its 1 s lease and drop, and what was in flight then never arrives."""
    session = sites.node.session
    # Health is published each second: wait for a fresh one before taking the baseline.
    assert wait_for(lambda: all(s in sites.health for s in target.receivers), 10.0)
    time.sleep(1.2)
    before = {s: counted(sites, s, target.key) for s in target.receivers}
    kinds: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    unanswered = 0
    for _ in range(n):
        kind, payload = malformed(target.msg_type, rng)
        kinds[kind] += 1
        if not target.query:  # BLOCK: none is dropped on the way, so each must be counted
            session.put(target.key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            continue
        replies = list(
            session.get(
                target.key,
                payload=payload,
                timeout=10.0,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        )
        answered = [r for r in replies if r.ok is not None]
        unanswered += len(target.receivers) - len(answered)
        for r in answered:
            reply = decode(r.ok.payload.to_bytes(), Reply)
            assert not reply.ok and reply.reason, f"{target.key}: garbage was accepted: {reply}"
            reasons["rate limit" if reply.reason.startswith("rate limit") else "malformed"] += 1

    def delta(service: str) -> Counter[str]:
        return counted(sites, service, target.key) - before[service]

    arrived = wait_for(lambda: all(sum(delta(s).values()) >= n for s in target.receivers), 30.0 + n / 500, period_s=0.2)
    by_service = {s: dict(delta(s)) for s in target.receivers}
    if strict:
        assert arrived, f"{target.key}: {n} sent, counted {by_service}"
        assert unanswered == 0, f"{target.key}: {unanswered} requests got no answer"
    return {
        "sent": n,
        "kinds": dict(kinds),
        "counted": by_service,
        "replies": dict(reasons),
        "unanswered": unanswered,
        "never_arrived": {s: n - sum(c.values()) for s, c in by_service.items()},
    }


def run_fuzz(sites: Sites, per_key: int, seed: int, *, strict: bool = True) -> dict[str, Any]:
    robot = RobotClient(sites.node)
    assert robot.wait_arm_state(10.0) is not None and wait_for(lambda: robot.odom is not None, 10.0)
    assert robot.wait_settled(robot.arm_state.position_rad, tolerance_rad=0.01, timeout_s=10.0)
    arm_before, base_before = robot.arm_state.position_rad.copy(), (robot.odom.x_m, robot.odom.y_m)
    rng = random.Random(seed)
    report: dict[str, Any] = {"per_key": per_key, "seed": seed, "keys": {}}
    start = time.monotonic()
    for target in targets(sites.node.keys):
        report["keys"][target.key] = fuzz_key(sites, target, per_key, rng, strict=strict)
    report["duration_s"] = round(time.monotonic() - start, 1)
    time.sleep(1.0)
    report["arm_moved_rad"] = float(np.max(np.abs(robot.arm_state.position_rad - arm_before)))
    report["base_moved_m"] = math.hypot(robot.odom.x_m - base_before[0], robot.odom.y_m - base_before[1])
    report["alive"] = sorted(sites.alive)
    report["total_sent"] = sum(k["sent"] for k in report["keys"].values())
    return report


def test_garbage_on_every_command_key_is_refused_counted_and_moves_nothing() -> None:
    with running_sites(local=False, test_name="fuzzer") as sites:
        report = run_fuzz(sites, per_key=150, seed=1)
        assert report["arm_moved_rad"] < 1e-3 and report["base_moved_m"] < 0.005, report
        assert {"remote/driver", "remote/base", "remote/camera_main"} <= set(report["alive"])
        for key, r in report["keys"].items():  # the decoders were reached, not only the rate limits
            causes = Counter()
            for c in r["counted"].values():
                causes.update(c)
            assert set(causes) - {"rate"}, f"{key}: only rate-limited: {causes}"
        # The robot still obeys a good command afterwards.
        robot = RobotClient(sites.node)
        here = robot.wait_arm_state(10.0).position_rad
        _, reply = robot.run_program(np.array([0.5]), here[None, :] + 0.05)
        assert reply.ok, reply.reason


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="long fuzz run against a real remote site over Zenoh")
    parser.add_argument("--per-key", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", help="write the JSON report here")
    args = parser.parse_args(argv)
    with running_sites(local=False, test_name="fuzzer") as sites:
        report = run_fuzz(sites, args.per_key, args.seed, strict=False)
    text = json.dumps(report, indent=2)
    if args.report:
        with open(args.report, "w") as f:
            f.write(text + "\n")
    print(text)
    ok = report["arm_moved_rad"] < 1e-3 and report["base_moved_m"] < 0.005
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
