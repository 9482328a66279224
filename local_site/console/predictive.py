"""The predictive display on the page: what the console draws over the delayed video.

Each tick the console predicts (predict.py) where the base will be once the cmd_vels it
already sent take effect, and the arm at the newest target it streamed, and projects both
through each registered camera (ConsoleView.pixels_from_odom): the base's footprint on the
floor, seen (the newest odometry), predicted, and where it comes to rest if the keys are
let go now, and the arm's chain to the tool point. The
page only draws these pixels; all of the maths is here, in one place.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from common.robot_model import ArmKinematics
from local_site.console.predict import ARM_FRAMES, arm_in_odom, footprint_in_odom
from local_site.console.teleop import Teleop
from local_site.console.view import ConsoleView


class PredictiveDisplay:
    def __init__(self, view: ConsoleView, teleop: Teleop) -> None:
        self.view, self.teleop = view, teleop
        self.kinematics = ArmKinematics()

    def snapshot(self) -> dict[str, Any] | None:
        """The ``predict`` message for the pages, or None before any odometry."""
        now_s = time.time()
        base = self.teleop.base_predictor.predict(now_s)
        if base is None:
            return None
        arm = self.teleop.robot.arm_state
        target = self.teleop.arm_target()
        q_now = None if arm is None else np.asarray(arm.position_rad, float)
        q_then = target if target is not None else q_now
        points = [footprint_in_odom(base.seen), footprint_in_odom(base.predicted), footprint_in_odom(base.rest)]
        if q_then is not None:
            points.append(arm_in_odom(self.kinematics, q_then, base.predicted))
        pixels = self.view.pixels_from_odom(np.vstack(points))
        per_camera = {}
        for cam, px in pixels.items():
            per_camera[cam] = {"footprint_seen": px[0:4], "footprint": px[4:8], "footprint_rest": px[8:12]}
            if q_then is not None:
                per_camera[cam]["arm"] = px[12 : 12 + len(ARM_FRAMES)]
        tool = None if q_then is None else self.kinematics.frame_in_base(q_then, "ee")[:3, 3]
        return {
            "type": "predict",
            "seen": _rounded(base.seen, 4),
            "predicted": _rounded(base.predicted, 4),
            "rest": _rounded(base.rest, 4),
            "seen_age_ms": round(1000 * base.seen_age_s, 1),
            "command_delay_ms": round(1000 * base.command_delay_s, 1),
            "horizon_ms": round(1000 * (base.seen_age_s + base.command_delay_s), 1),
            "pending": base.pending,
            "arm_target": target is not None,
            "tool_in_base_mm": None if tool is None else _rounded(1000 * tool, 1),
            "pixels": per_camera,
        }


def _rounded(values: np.ndarray, digits: int) -> list[float]:
    return [round(float(v), digits) for v in values]
