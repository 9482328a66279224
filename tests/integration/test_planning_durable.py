"""The planning task survives its service (issue 17): journaled at each step, restored at
start, and resumed only on the operator's confirm; the robot never moves on its own after a
restart. In process (restore, refusals, health, cancel, a full disk) and with real
processes: the planning service SIGKILLed while the base drives a confirmed task."""

from __future__ import annotations

import errno
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common import journal
from common.demo import pick_place_overrides
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import ObjectList, Odometry, ServiceHealth, TaskRequest, TaskStatus
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.planning.service import PlanningConfig, PlanningService
from local_site.planning.task_journal import AWAITING_CONFIRM, TASK_RECORD, TaskProgress, task_record
from local_site.soak import services_of
from tests.unit.local_site.planning.test_planning_task_journal import a_plan


@pytest.fixture
def node() -> Iterator[Node]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(f"plandur{time.time_ns() % 10**9}"), site="local", name="planning") as n,
    ):
        yield n


def _journal(state: Path, progress: TaskProgress) -> None:
    assert journal.service_journal(str(state), "planning").write(
        TASK_RECORD, task_record(a_plan(), progress), version=1
    )


def test_a_restored_running_task_waits_for_the_operator_and_says_so_everywhere(node: Node, tmp_path: Path) -> None:
    _journal(tmp_path, TaskProgress(state="running", leg=0, at_stand=True, placed=[0], picking=1))
    svc = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))
    try:
        assert svc.status.state == AWAITING_CONFIRM and svc.status.plan_id == "abc123"
        assert svc.status.objects_placed == 1 and svc.status.objects_total == 3
        assert (
            "confirm plan abc123 to resume" in svc.status.reason and "object #1 was being picked" in svc.status.reason
        )
        svc._report_health()
        assert node.notes["task"] == svc.awaiting[:250] and node.stats["task_awaiting_confirm"] == 1.0
        assert node.notes["journal"] == "ok"
        # Every refusal meanwhile repeats the request; nothing starts.
        wrong = svc.on_task(TaskRequest(op="confirm", plan_id="other"))
        assert not wrong.ok and "confirm plan abc123 to resume" in wrong.reason
        edit = svc.on_task(TaskRequest(op="edit", plan_id="abc123", edit_op="delete"))
        assert not edit.ok and "restored task" in edit.reason
        # The right confirm, before the restarted planner has a floor map: refused with the reason.
        early = svc.on_task(TaskRequest(op="confirm", plan_id="abc123"))
        assert not early.ok and "no floor map yet" in early.reason and not svc._busy()
        # Cancel drops it, durably.
        assert svc.on_task(TaskRequest(op="cancel")).reason == "the restored task is dropped"
        assert svc.status.state == "cancelled" and not svc.awaiting
    finally:
        svc.close()
    again = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))
    try:
        assert (
            again.status.state == "cancelled"
            and not again.awaiting
            and "cancelled by the operator" in again.status.reason
        )
    finally:
        again.close()


def test_a_done_task_is_never_run_again_and_a_planned_one_comes_back_planned(node: Node, tmp_path: Path) -> None:
    _journal(tmp_path, TaskProgress(state="ended", placed=[0, 1, 2], final_state="done", final_reason="placed 3"))
    svc = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))
    try:
        assert svc.status.state == "done" and not svc.awaiting
        reply = svc.on_task(TaskRequest(op="confirm", plan_id="abc123"))
        assert not reply.ok and "done already" in reply.reason and not svc._busy()
    finally:
        svc.close()
    _journal(tmp_path, TaskProgress(state="planned"))
    svc = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))
    try:
        assert svc.status.state == "planned" and not svc.awaiting and "confirm plan abc123" in svc.status.reason
    finally:
        svc.close()


def test_a_full_disk_is_said_in_the_reply_and_the_health_and_the_old_record_stays(
    node: Node, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _journal(tmp_path, TaskProgress(state="running", leg=0))
    svc = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))

    def full(fd: int, data: bytes) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    try:
        monkeypatch.setattr(journal, "write_all", full)
        svc.on_task(TaskRequest(op="cancel"))
        svc._report_health()
        assert "No space left on device" in node.notes["journal"] and node.stats["journal/ok"] == 0.0
        assert svc.status.state == "cancelled"  # from memory
    finally:
        svc.close()
    monkeypatch.undo()
    again = PlanningService(node, PlanningConfig(state_dir=str(tmp_path)))
    try:
        assert again.status.state == AWAITING_CONFIRM  # what was on disk before the disk filled
    finally:
        again.close()


# --- real processes: the planner SIGKILLed while the base drives --------------------------


def _speed(odom: Odometry | None) -> float:
    return 0.0 if odom is None else float(np.hypot(odom.vx_m_s, odom.vy_m_s) + 0.3 * abs(odom.wz_rad_s))


@pytest.mark.timeout(600)
def test_sigkill_mid_task_restores_it_holds_the_robot_and_resumes_on_confirm() -> None:
    world = pick_place_overrides(clutter="easy", objects=1, seed=2)
    with (
        linked_sites(
            seed=2,
            remote_args=tuple(a for o in world for a in ("--set", o)),
            local_args=("--set", "console.port=0"),
        ) as sites,
        open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
        Node(session, keys=Keys(), site="local", name="operator") as node,
    ):
        keys, lock = node.keys, threading.Lock()
        seen: dict[str, object] = {}
        statuses: list[TaskStatus] = []
        health: list[ServiceHealth] = []
        top_speed = [0.0]

        def on_odom(m: Odometry) -> None:
            seen["odom"] = m
            top_speed[0] = max(top_speed[0], _speed(m))

        def on_status(m: TaskStatus) -> None:
            with lock:
                statuses.append(m)

        node.subscribe(keys.base_odom, Odometry, on_odom)
        node.subscribe(keys.perception_objects, ObjectList, lambda m: seen.__setitem__("objects", m))
        node.subscribe(keys.planning_status, TaskStatus, on_status)
        node.subscribe(keys.health("local", "planning"), ServiceHealth, health.append)

        def ready() -> bool:
            o = seen.get("objects")
            return o is not None and "box" in o.labels and any(l != "box" and h >= 2 for l, h in zip(o.labels, o.hits))

        assert wait_for(ready, 180.0), "nothing perceived"
        o = seen["objects"]
        picks = [i for i, label in zip(o.ids, o.labels) if label != "box"][:1]
        box = o.ids[o.labels.index("box")]

        def ask(**kw: object):
            return node.request(keys.planning_task, TaskRequest(**kw), timeout_s=30.0)

        deadline = time.monotonic() + 120.0
        while not (reply := ask(op="plan", object_ids=picks, box_id=box)).ok and time.monotonic() < deadline:
            time.sleep(1.0)  # no floor map yet, still planning, or a noisy map: as a person would, again
        assert reply.ok, reply.reason
        plan_id = reply.request_id
        assert ask(op="confirm", plan_id=plan_id).ok
        assert wait_for(lambda: _speed(seen.get("odom")) > 0.05, 90.0), "the base never drove"

        victim = services_of({"local": sites.local.pid})["local/planning"]
        os.kill(victim, signal.SIGKILL)

        def latest() -> TaskStatus | None:
            with lock:
                return statuses[-1] if statuses else None

        assert wait_for(lambda: (s := latest()) is not None and s.state == AWAITING_CONFIRM, 120.0), latest()
        restored = latest()
        assert restored.plan_id == plan_id and f"confirm plan {plan_id} to resume" in restored.reason
        assert wait_for(lambda: health and "confirm plan" in health[-1].notes.get("task", ""), 10.0), health[-1:]
        # Held: the base comes to rest and stays there while nobody confirms.
        assert wait_for(lambda: _speed(seen.get("odom")) < 0.01, 10.0), seen.get("odom")
        top_speed[0] = 0.0
        time.sleep(4.0)
        assert top_speed[0] < 0.02, f"the robot moved on its own after the restart: {top_speed[0]:.3f}"
        assert latest().state == AWAITING_CONFIRM

        deadline = time.monotonic() + 90.0
        while not (reply := ask(op="confirm", plan_id=plan_id)).ok and time.monotonic() < deadline:
            assert "no floor map yet" in reply.reason or "no answer" in reply.reason, reply.reason
            time.sleep(1.0)
        assert reply.ok and reply.reason.startswith(f"resuming task {plan_id}"), reply.reason
        assert wait_for(lambda: latest().state in ("driving", "picking", "done") and latest().plan_id == plan_id, 30.0)
        assert wait_for(lambda: top_speed[0] > 0.05 or latest().state in ("picking", "done"), 60.0), latest()
        assert ask(op="cancel").ok
