"""The predictive display's model (local_site/console/predict.py): the commands sent played
forward after their delay, split by what the odometry reports in force, the command delay
measured from the odometry's stamps, and the footprint and arm drawn from a pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import Odometry
from common.robot_model import ArmKinematics
from local_site.console.predict import ARM_FRAMES, BasePredictor, arm_in_odom, footprint_in_odom, predict_pose


def test_prediction_plays_the_sent_commands_forward_after_their_delay() -> None:
    rest = np.zeros(3)
    assert np.allclose(predict_pose(rest, np.zeros(3), [], 0.0, 1.0, 0.3), rest)  # nothing sent: it stays
    cruising = predict_pose(rest, np.array([0.4, 0.0, 0.0]), [(-5.0, np.array([0.4, 0.0, 0.0]))], 0.0, 1.0, 0.3)
    assert cruising[0] == pytest.approx(0.4, abs=0.01) and abs(cruising[1]) < 1e-9
    # A stop sent at 0.5 s takes effect at 0.8 s, then the base decelerates at 0.5 m/s² (0.16 m more).
    stopping = predict_pose(
        rest, np.array([0.4, 0.0, 0.0]), [(-5.0, np.array([0.4, 0, 0])), (0.5, np.zeros(3))], 0.0, 3.0, 0.3
    )
    assert stopping[0] == pytest.approx(0.8 * 0.4 + 0.4**2 / (2 * 0.5), abs=0.01)
    # In the base frame: turned 90 degrees left, "forward" is world +y.
    turned = predict_pose(
        np.array([0.0, 0.0, math.pi / 2]), np.array([0.4, 0, 0]), [(-5.0, np.array([0.4, 0, 0]))], 0.0, 1.0, 0.3
    )
    assert turned[1] == pytest.approx(0.4, abs=0.01) and abs(turned[0]) < 0.01


def _odom(stamp_s: float, x_m: float, commanded: tuple[float, float, float], applied_stamp_s: float) -> Odometry:
    return Odometry(
        stamp_ns=int(stamp_s * 1e9),
        sim_time_s=0.0,
        x_m=x_m,
        y_m=0.0,
        yaw_rad=0.0,
        vx_m_s=commanded[0],
        vy_m_s=0.0,
        wz_rad_s=0.0,
        commanded=np.array(commanded, float),
        cmd_vel_stamp_ns=int(applied_stamp_s * 1e9),
    )


def test_predictor_measures_the_command_delay_and_plays_only_what_is_on_the_way() -> None:
    p = BasePredictor()
    assert p.predict(100.0) is None  # no odometry: nothing to draw
    p.sent(100.0, (0.4, 0.0, 0.0))
    p.on_odom(_odom(100.3, 0.0, (0.4, 0.0, 0.0), 100.0))  # first applied 300 ms after it was sent
    assert p.delay_s() == pytest.approx(0.3)
    cruising = p.predict(100.3)  # letting go now: 0.3 s more at 0.4 m/s, then 0.16 m of braking
    assert cruising.rest[0] == pytest.approx(0.4 * 0.3 + 0.4**2 / (2 * 0.5), abs=0.005)
    p.sent(100.5, (0.0, 0.0, 0.0))  # a stop, not yet applied at the next odometry
    p.on_odom(_odom(100.6, 0.12, (0.4, 0.0, 0.0), 100.0))
    # From the odometry (100.6 s) to 100.6 s + 0.3 s: 0.2 s at 0.4 m/s, the stop takes
    # effect at 100.8 s, then 0.1 s of braking at 0.5 m/s².
    at = p.predict(100.6)
    assert at.pending == 1 and at.command_delay_s == pytest.approx(0.3)
    assert at.seen[0] == pytest.approx(0.12)
    assert at.predicted[0] == pytest.approx(0.12 + 0.2 * 0.4 + 0.4 * 0.1 - 0.25 * 0.1**2, abs=0.005)
    assert at.rest[0] == pytest.approx(0.12 + 0.2 * 0.4 + 0.4**2 / (2 * 0.5), abs=0.005)  # braked to rest
    # The stop applied: nothing on the way, the base already braking goes on braking.
    p.on_odom(_odom(100.85, 0.2, (0.3, 0.0, 0.0), 100.5))
    done = p.predict(100.85)
    assert done.pending == 0 and done.predicted[0] == pytest.approx(0.2 + 0.3 * 0.3 - 0.25 * 0.3**2, abs=0.005)
    # Another client's commands in force (a stamp before any of ours): no delay measured from them.
    q = BasePredictor()
    q.sent(200.0, (0.1, 0, 0))
    q.on_odom(_odom(199.5, 0.0, (0.0, 0.0, 0.0), 199.0))
    assert q.delay_s() is None


def test_footprint_and_arm_follow_the_pose() -> None:
    corners = footprint_in_odom((1.0, 2.0, math.pi / 2))
    assert np.allclose(corners[:, 2], 0.0)  # on the floor
    assert np.allclose(corners.mean(axis=0)[:2], (1.0, 2.0))
    assert np.allclose(corners[0], (1.0 - 0.19, 2.0 + 0.29, 0.0))  # front left corner, turned left
    kinematics = ArmKinematics()
    q = np.array([0.0, 0.6, 1.0, 0.8, 0.0])
    chain = arm_in_odom(kinematics, q, (1.0, 0.0, 0.0))
    assert chain.shape == (len(ARM_FRAMES), 3)
    assert np.allclose(chain[-1], kinematics.frame_in_base(q, "ee")[:3, 3] + (1.0, 0.0, 0.0))
