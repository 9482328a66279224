"""The planning task's journal record (issue 17): a plan and its progress come back whole,
and a record that is not one is refused (the journal then keeps it aside)."""

from __future__ import annotations

import numpy as np
import pytest

from common import journal
from local_site.planning.route import Route
from local_site.planning.service import Plan
from local_site.planning.stand_point import StandPoint
from local_site.planning.task_journal import TASK_RECORD, TASK_VERSION, TaskProgress, task_from_record, task_record
from local_site.planning.task_plan import Leg


def a_plan() -> Plan:
    first = Route(np.array([[0.0, 0.0], [0.6, 0.1], [1.0, 0.5]]), 1.2, 1.4, 10, np.array([0.1, 0.7]), via_indices=(1,))
    second = Route(np.array([[1.0, 0.5], [1.4, 0.9]]), 0.6, 0.6, 4, np.array([0.8]))
    stands = [
        StandPoint(np.array([1.0, 0.5]), 0.2, np.array([0.3, 0.35]), 5),
        StandPoint(np.array([1.4, 0.9]), 1.1, np.array([0.3]), 3),
    ]
    return Plan(
        "abc123",
        [3, 4, 7],
        9,
        "astar",
        stands[0],
        first,
        items=[(np.array([1.3, 0.5]), 0.015, 0.0), (np.array([1.2, 0.7]), 0.065, 0.1)],
        tops_world=np.array([[1.3, 0.5, 0.06], [1.3, 0.6, 0.06], [1.7, 1.0, 0.06]]),
        box_world=np.array([1.2, 0.7, 0.0]),
        via=[(0.6, 0.1)],
        revision=2,
        legs=[Leg((0, 1), stands[0], first), Leg((2,), stands[1], second)],
        labels=["red", "green", "red"],
        box_yaw=0.1,
    )


def test_a_plan_and_its_progress_come_back_whole_through_the_journal(tmp_path) -> None:
    plan = a_plan()
    progress = TaskProgress(state="running", leg=1, at_stand=False, placed=[0], failed=[1], failures=["x"], picking=2)
    progress.grasp_retries, progress.resumes = 1, 1
    j = journal.Journal(tmp_path)
    assert j.write(TASK_RECORD, task_record(plan, progress), version=TASK_VERSION)
    restored = journal.Journal(tmp_path).restore(TASK_RECORD, version=TASK_VERSION, parse=task_from_record)
    fields, back = restored.body
    again = Plan(**fields)
    assert back == progress
    assert again.plan_id == plan.plan_id and again.object_ids == plan.object_ids and again.box_id == 9
    assert again.labels == plan.labels and again.via == plan.via and again.revision == 2
    assert np.allclose(again.tops_world, plan.tops_world) and np.allclose(again.box_world, plan.box_world)
    assert np.allclose(again.route.waypoints_xy, plan.route.waypoints_xy) and again.route.via_indices == (1,)
    assert np.allclose(again.route.headings_rad, plan.route.headings_rad)
    assert [leg.objects for leg in again.legs] == [(0, 1), (2,)]
    assert np.allclose(again.legs[1].stand.xy_m, [1.4, 0.9]) and again.legs[1].stand.heading_rad == 1.1
    assert all(np.allclose(a[0], b[0]) and a[1:] == b[1:] for a, b in zip(again.items, plan.items))


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b["progress"].update(state="flying"),
        lambda b: b["progress"].update(placed=[5]),
        lambda b: b["legs"][1].update(objects=[3]),
        lambda b: b.update(tops_world=np.full((3, 3), np.nan)),
        lambda b: b.update(labels=["red"]),
        lambda b: b["route"].update(headings=np.zeros(5)),
        lambda b: b.pop("box_id"),
    ],
)
def test_a_record_that_is_not_a_task_is_kept_aside_not_restored(tmp_path, damage) -> None:
    body = task_record(a_plan(), TaskProgress(state="running"))
    damage(body)
    journal.Journal(tmp_path).write(TASK_RECORD, body, version=TASK_VERSION)
    j = journal.Journal(tmp_path)
    assert j.restore(TASK_RECORD, version=TASK_VERSION, parse=task_from_record) is None
    assert TASK_RECORD in j.restore_faults and any(".corrupt-" in p.name for p in tmp_path.iterdir())
