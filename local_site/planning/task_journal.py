"""What the planning service journals (common/journal.py): the task, as a record and back.

``task`` (v1): the plan the operator was last told about (selection, box, stand points,
routes, via points, what perception saw when it was planned) and its progress: ``planned``
(not confirmed yet), ``running`` (confirmed: the leg it is on, whether the base reached that
leg's stand point, the objects placed or failed, the one being picked), or ``ended`` (its
final state and reason). It is written before the operator's request is answered (plan,
edit, confirm) and at each step of the task, so a restarted planner knows what was
acknowledged and how far the robot got.

A restored ``running`` task is never resumed on its own: the service offers it and waits
for the operator's confirm (``TaskStatus.state`` ``awaiting_confirm``, its reason in the
status, the replies and the health). Reading a record back checks shapes and finite
numbers; a record that fails is kept aside by the journal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from local_site.planning.route import Route
from local_site.planning.stand_point import StandPoint
from local_site.planning.task_plan import Item, Leg

TASK_RECORD, TASK_VERSION = "task", 1
AWAITING_CONFIRM = "awaiting_confirm"  # TaskStatus.state of a restored task the robot does not run until confirmed
TASK_STATES = ("planned", "running", "ended")


@dataclass
class TaskProgress:
    """How far a confirmed task got: what a resume starts from."""

    state: str = "planned"  # planned | running | ended
    leg: int = 0  # the leg being driven or picked
    at_stand: bool = False  # the base reached that leg's stand point
    placed: list[int] = field(default_factory=list)  # indices into the selection
    failed: list[int] = field(default_factory=list)  # indices into the selection
    failures: list[str] = field(default_factory=list)  # why each failed (the task's reason)
    picking: int = -1  # the object being picked when last written (-1: none)
    grasp_retries: int = 0
    replans: int = 0
    pose_corrections: int = 0
    resumes: int = 0  # times the operator confirmed a restored task
    final_state: str = ""  # ended: done | failed | cancelled
    final_reason: str = ""

    def finished(self, index: int) -> bool:
        return index in self.placed or index in self.failed


def _route(route: Route) -> dict[str, Any]:
    headings = np.zeros(0) if route.headings_rad is None else np.asarray(route.headings_rad, float)
    return {
        "waypoints": np.asarray(route.waypoints_xy, float).reshape(-1, 2),
        "headings": headings,
        "length_m": float(route.length_m),
        "cost": float(route.cost),
        "via_indices": list(route.via_indices),
    }


def _route_from(body: dict[str, Any]) -> Route:
    waypoints = _finite(body["waypoints"], "route waypoints").reshape(-1, 2)
    headings = _finite(body["headings"], "route headings").reshape(-1)
    if len(waypoints) < 1 or (len(headings) and len(headings) != len(waypoints) - 1):
        raise ValueError(f"a route of {len(waypoints)} waypoints with {len(headings)} headings")
    return Route(
        waypoints_xy=waypoints,
        length_m=float(body["length_m"]),
        cost=float(body["cost"]),
        expanded=0,
        headings_rad=headings if len(headings) else None,
        via_indices=tuple(int(i) for i in body["via_indices"]),
    )


def _stand(stand: StandPoint) -> dict[str, Any]:
    return {
        "xy": np.asarray(stand.xy_m, float),
        "heading": float(stand.heading_rad),
        "distances": np.asarray(stand.distances_m, float),
    }


def _stand_from(body: dict[str, Any]) -> StandPoint:
    heading = float(body["heading"])
    if not math.isfinite(heading):
        raise ValueError("the stand heading is not finite")
    return StandPoint(
        xy_m=_finite(body["xy"], "stand point").reshape(2),
        heading_rad=heading,
        distances_m=_finite(body["distances"], "stand distances").reshape(-1),
        candidates=0,
    )


def _finite(value: Any, what: str) -> np.ndarray:
    out = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{what}: not all finite")
    return out


def task_record(plan: Any, progress: TaskProgress) -> dict[str, Any]:
    """The ``task`` record of a planning ``Plan`` (service.py) and its progress."""
    return {
        "plan_id": plan.plan_id,
        "object_ids": [int(i) for i in plan.object_ids],
        "box_id": int(plan.box_id),
        "algorithm": plan.algorithm,
        "labels": list(plan.labels),
        "tops_world": np.asarray(plan.tops_world, float).reshape(-1, 3),
        "box_world": np.asarray(plan.box_world, float).reshape(3),
        "box_yaw": float(plan.box_yaw),
        "via": np.array(plan.via, float).reshape(-1, 2),
        "revision": int(plan.revision),
        "stand": _stand(plan.stand),
        "route": _route(plan.route),
        "items": [
            {"xy": np.asarray(xy, float).reshape(2), "half": float(h), "yaw": float(y)} for xy, h, y in plan.items
        ],
        "legs": [
            {"objects": [int(i) for i in leg.objects], "stand": _stand(leg.stand), "route": _route(leg.route)}
            for leg in plan.legs
        ],
        "progress": {
            "state": progress.state,
            "leg": progress.leg,
            "at_stand": progress.at_stand,
            "placed": list(progress.placed),
            "failed": list(progress.failed),
            "failures": list(progress.failures),
            "picking": progress.picking,
            "grasp_retries": progress.grasp_retries,
            "replans": progress.replans,
            "pose_corrections": progress.pose_corrections,
            "resumes": progress.resumes,
            "final_state": progress.final_state,
            "final_reason": progress.final_reason,
        },
    }


def task_from_record(body: Any) -> tuple[dict[str, Any], TaskProgress]:
    """(the keyword arguments of a ``Plan``, its progress) from a ``task`` record;
    ValueError/KeyError/TypeError if it is not one."""
    ids = [int(i) for i in body["object_ids"]]
    tops = _finite(body["tops_world"], "object tops").reshape(-1, 3)
    labels = body["labels"]
    if not ids or len(tops) != len(ids) or len(labels) != len(ids) or not all(isinstance(s, str) for s in labels):
        raise ValueError(f"{len(ids)} objects with {len(tops)} positions and {len(labels)} labels")
    items: list[Item] = [
        (_finite(i["xy"], "item").reshape(2), float(i["half"]), float(i["yaw"])) for i in body["items"]
    ]
    legs = [
        Leg(tuple(int(k) for k in leg["objects"]), _stand_from(leg["stand"]), _route_from(leg["route"]))
        for leg in body["legs"]
    ]
    if any(not 0 <= k < len(ids) for leg in legs for k in leg.objects):
        raise ValueError("a leg names an object outside the selection")
    p = body["progress"]
    progress = TaskProgress(
        state=str(p["state"]),
        leg=int(p["leg"]),
        at_stand=bool(p["at_stand"]),
        placed=[int(i) for i in p["placed"]],
        failed=[int(i) for i in p["failed"]],
        failures=[str(f) for f in p["failures"]],
        picking=int(p["picking"]),
        grasp_retries=int(p["grasp_retries"]),
        replans=int(p["replans"]),
        pose_corrections=int(p["pose_corrections"]),
        resumes=int(p["resumes"]),
        final_state=str(p["final_state"]),
        final_reason=str(p["final_reason"]),
    )
    if progress.state not in TASK_STATES or not 0 <= progress.leg < max(1, len(legs)):
        raise ValueError(f"progress {progress.state!r} at leg {progress.leg} of {len(legs)}")
    if any(not 0 <= i < len(ids) for i in [*progress.placed, *progress.failed]):
        raise ValueError("a placed or failed object outside the selection")
    plan = {
        "plan_id": str(body["plan_id"]),
        "object_ids": ids,
        "box_id": int(body["box_id"]),
        "algorithm": str(body["algorithm"]),
        "stand": _stand_from(body["stand"]),
        "route": _route_from(body["route"]),
        "items": items,
        "tops_world": tops,
        "box_world": _finite(body["box_world"], "box").reshape(3),
        "via": [(float(x), float(y)) for x, y in _finite(body["via"], "via points").reshape(-1, 2)],
        "revision": int(body["revision"]),
        "legs": legs,
        "labels": list(labels),
        "box_yaw": float(body["box_yaw"]),
    }
    return plan, progress


def awaiting_reason(plan_id: str, progress: TaskProgress, objects_total: int, legs: int, age_s: float) -> str:
    """What the operator is told about a restored running task (status, replies, health)."""
    where = "at the stand point" if progress.at_stand else "driving to the stand point"
    busy = f"; object #{progress.picking} was being picked" if progress.picking >= 0 else ""
    return (
        f"restored after a restart (journaled {age_s:.0f} s ago): task {plan_id} was {where} of leg "
        f"{progress.leg + 1} of {legs}, {len(progress.placed)} of {objects_total} objects placed{busy}; "
        f"the robot stays still until the operator confirms: confirm plan {plan_id} to resume, or cancel"
    )
