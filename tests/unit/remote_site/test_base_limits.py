"""The base's safety envelope: speed limits as a check, speed + acceleration limits as a step."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remote_site.base_limits import BaseLimits, step_towards

FUZZ = settings(max_examples=200, deadline=None, database=None)
L = BaseLimits()
EPS = 1e-9


def test_default_limits_are_the_youbot_ones() -> None:
    assert (L.max_linear_m_s, L.max_linear_accel_m_s2, L.max_angular_rad_s, L.max_angular_accel_rad_s2) == (
        0.8,
        0.5,
        1.0,
        1.0,
    )


# --- violation --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "twist",
    [
        (0.0, 0.0, 0.0),
        (0.8, 0.0, 0.0),
        (-0.8, 0.0, 0.0),
        (0.0, 0.8, 0.0),
        (0.5, -0.6, 0.0),
        (0.0, 0.0, 1.0),
        (0.0, 0.0, -1.0),
        (0.56, 0.56, 0.99),
        (0.8005, 0.0, 1.0005),
    ],
    ids=repr,
)
def test_twists_inside_the_limits_have_no_violation(twist: tuple[float, float, float]) -> None:
    assert L.violation(np.array(twist)) is None


@pytest.mark.parametrize(
    "twist", [(0.81, 0.0, 0.0), (-0.9, 0.0, 0.0), (0.0, -0.85, 0.0), (0.6, 0.6, 0.0), (2.0, 2.0, 0.5)], ids=repr
)
def test_over_speed_linear_is_a_violation(twist: tuple[float, float, float]) -> None:
    reason = L.violation(np.array(twist))
    assert reason is not None
    assert "linear" in reason
    assert f"{math.hypot(twist[0], twist[1]):.3f}" in reason


@pytest.mark.parametrize("wz", [1.01, -1.01, 3.0, -100.0])
def test_over_speed_angular_is_a_violation(wz: float) -> None:
    reason = L.violation(np.array([0.1, 0.0, wz]))
    assert reason is not None
    assert "angular" in reason
    assert f"{abs(wz):.3f}" in reason


def test_violation_uses_the_configured_limits() -> None:
    tight = BaseLimits(max_linear_m_s=0.2, max_angular_rad_s=0.3)
    assert tight.violation(np.array([0.25, 0.0, 0.0])) is not None
    assert tight.violation(np.array([0.0, 0.0, 0.35])) is not None
    assert tight.violation(np.array([0.15, 0.1, 0.25])) is None


@pytest.mark.parametrize("twist", [(math.nan, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, math.nan)], ids=repr)
def test_nan_twist_is_a_violation(twist: tuple[float, float, float]) -> None:
    assert L.violation(np.array(twist)) is not None


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_linear_m_s": 0.0},
        {"max_linear_accel_m_s2": -0.5},
        {"max_angular_rad_s": 0.0},
        {"max_angular_accel_rad_s2": -1.0},
    ],
    ids=repr,
)
def test_non_positive_limits_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="positive"):
        BaseLimits(**kwargs)


@pytest.mark.parametrize(
    "name", ["max_linear_m_s", "max_linear_accel_m_s2", "max_angular_rad_s", "max_angular_accel_rad_s2"]
)
def test_nan_limits_raise(name: str) -> None:
    with pytest.raises(ValueError):
        BaseLimits(**{name: math.nan})


# --- step_towards ---------------------------------------------------------------------

linear = st.floats(-0.8, 0.8)
angular = st.floats(-1.0, 1.0)
wild = st.floats(-5.0, 5.0)
dts = st.floats(1e-4, 0.2)


def _inside(v: np.ndarray, limits: BaseLimits = L) -> bool:
    return math.hypot(v[0], v[1]) <= limits.max_linear_m_s + EPS and abs(v[2]) <= limits.max_angular_rad_s + EPS


@given(
    current=st.tuples(linear, linear, angular).filter(lambda c: math.hypot(c[0], c[1]) <= 0.8),
    wanted=st.tuples(wild, wild, wild),
    dt=dts,
)
@FUZZ
def test_step_never_exceeds_speed_or_acceleration_limits(current: tuple, wanted: tuple, dt: float) -> None:
    current_a = np.array(current)
    out = step_towards(current_a, np.array(wanted), dt, L)
    assert out.shape == (3,)
    assert _inside(out)
    assert math.hypot(*(out[:2] - current_a[:2])) <= L.max_linear_accel_m_s2 * dt + EPS
    assert abs(out[2] - current_a[2]) <= L.max_angular_accel_rad_s2 * dt + EPS
    np.testing.assert_array_equal(current_a, np.array(current))  # input not modified


@given(current=st.tuples(wild, wild, wild), wanted=st.tuples(wild, wild, wild), dt=dts)
@FUZZ
def test_step_moves_towards_the_clipped_wanted_twist(current: tuple, wanted: tuple, dt: float) -> None:
    c, w = np.array(current), np.array(wanted)
    out = step_towards(c, w, dt, L)
    clipped = w.copy()
    speed = math.hypot(w[0], w[1])
    if speed > L.max_linear_m_s:
        clipped[:2] *= L.max_linear_m_s / speed
    clipped[2] = np.clip(w[2], -1.0, 1.0)
    # never moves away from where it should go
    assert math.hypot(*(clipped[:2] - out[:2])) <= math.hypot(*(clipped[:2] - c[:2])) + EPS
    assert abs(clipped[2] - out[2]) <= abs(clipped[2] - c[2]) + EPS
    # and the linear change is along the line to the target
    moved, to_go = out[:2] - c[:2], clipped[:2] - c[:2]
    assert abs(moved[0] * to_go[1] - moved[1] * to_go[0]) <= 1e-9 * (1 + np.linalg.norm(to_go))


@given(
    current=st.tuples(linear, linear, angular).filter(lambda c: math.hypot(c[0], c[1]) <= 0.8),
    wanted=st.tuples(wild, wild, wild),
    dt=st.floats(0.02, 0.1),
)
@settings(FUZZ, max_examples=100)
def test_step_reaches_the_wanted_twist_eventually(current: tuple, wanted: tuple, dt: float) -> None:
    w = np.array(wanted)
    speed = math.hypot(w[0], w[1])
    target = w.copy()
    if speed > L.max_linear_m_s:
        target[:2] *= L.max_linear_m_s / speed
    target[2] = np.clip(w[2], -1.0, 1.0)
    state = np.array(current)
    # worst case: 1.6 m/s of linear change at 0.5 m/s^2 or 2 rad/s at 1 rad/s^2 -> <= 3.2 s
    steps = math.ceil(3.3 / dt) + 1
    for _ in range(steps):
        state = step_towards(state, w, dt, L)
    np.testing.assert_allclose(state, target, atol=1e-9)
    # once there, it stays
    np.testing.assert_allclose(step_towards(state, w, dt, L), target, atol=1e-9)


@pytest.mark.parametrize(
    "wanted", [(2.0, 0.0, 0.0), (3.0, 4.0, 0.0), (-1.0, 1.0, 0.0), (0.0, -10.0, 0.0), (0.6, 0.8, 5.0)], ids=repr
)
def test_clipping_keeps_the_direction_of_the_linear_part(wanted: tuple[float, float, float]) -> None:
    w = np.array(wanted)
    state = np.zeros(3)
    for _ in range(1000):
        state = step_towards(state, w, 0.01, L)
        assert math.hypot(state[0], state[1]) <= L.max_linear_m_s + EPS
        direction = w[:2] / np.linalg.norm(w[:2])
        np.testing.assert_allclose(state[:2], np.dot(state[:2], direction) * direction, atol=1e-12)
    np.testing.assert_allclose(state[:2], 0.8 * w[:2] / np.linalg.norm(w[:2]), atol=1e-12)
    assert state[2] == pytest.approx(float(np.clip(w[2], -1.0, 1.0)))


def test_step_does_not_modify_the_wanted_array() -> None:
    wanted = np.array([3.0, 4.0, 5.0])
    step_towards(np.zeros(3), wanted, 0.01, L)
    np.testing.assert_array_equal(wanted, [3.0, 4.0, 5.0])


def test_one_step_from_rest_is_exactly_the_acceleration_limit() -> None:
    out = step_towards(np.zeros(3), np.array([0.8, 0.0, 1.0]), 0.1, L)
    np.testing.assert_allclose(out, [0.05, 0.0, 0.1])
    out = step_towards(np.zeros(3), np.array([0.3, 0.4, -1.0]), 0.1, L)
    np.testing.assert_allclose(out, [0.03, 0.04, -0.1])


def test_zero_dt_does_not_move() -> None:
    current = np.array([0.2, -0.1, 0.3])
    np.testing.assert_array_equal(step_towards(current, np.array([0.0, 0.5, -1.0]), 0.0, L), current)


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.02, 0.05])
def test_decelerating_from_full_speed_takes_at_least_speed_over_deceleration(dt: float) -> None:
    state = np.array([0.8, 0.0, 0.0])
    t, previous = 0.0, 0.8
    while state[0] > 0.0:
        state = step_towards(state, np.zeros(3), dt, L)
        t += dt
        assert 0.0 <= state[0] <= previous  # monotone, never overshoots below zero
        assert previous - state[0] <= 0.5 * dt + EPS
        previous = state[0]
        assert t < 10.0
    assert t >= 0.8 / 0.5 - 1e-9
    assert t <= 0.8 / 0.5 + 2 * dt
    np.testing.assert_array_equal(state, np.zeros(3))


def test_decelerating_diagonally_also_takes_the_full_time() -> None:
    speed = 0.8 / math.sqrt(2)
    state = np.array([speed, speed, 0.0])
    steps = 0
    while np.any(state != 0.0):
        state = step_towards(state, np.zeros(3), 0.01, L)
        steps += 1
        assert steps < 1000
    assert steps * 0.01 >= 0.8 / 0.5 - 1e-9


def test_angular_deceleration_is_limited() -> None:
    state = np.array([0.0, 0.0, 1.0])
    steps = 0
    while state[2] != 0.0:
        state = step_towards(state, np.zeros(3), 0.01, L)
        steps += 1
        assert steps < 1000
    assert steps * 0.01 >= 1.0 / 1.0 - 1e-9


def test_reversing_goes_through_zero_at_the_acceleration_limit() -> None:
    state = np.array([0.8, 0.0, 0.0])
    seen_zero_crossing_at = None
    for i in range(1, 500):
        state = step_towards(state, np.array([-0.8, 0.0, 0.0]), 0.01, L)
        if seen_zero_crossing_at is None and state[0] <= 0.0:
            seen_zero_crossing_at = i * 0.01
    assert seen_zero_crossing_at is not None and seen_zero_crossing_at >= 1.6 - 1e-9
    assert state[0] == pytest.approx(-0.8)
