"""Mecanum kinematics of the youBot base: signs, magnitudes, and the inverse pair."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remote_site.mecanum import MecanumGeometry

FUZZ = settings(max_examples=200, deadline=None, database=None)
G = MecanumGeometry()
FL, FR, RL, RR = range(4)
speeds = st.floats(-2.0, 2.0, allow_nan=False)


def test_default_geometry_is_the_youbot() -> None:
    assert (G.wheel_radius_m, G.half_wheelbase_m, G.half_track_m) == (0.0475, 0.228, 0.158)


@given(speeds, speeds, speeds)
@FUZZ
def test_wheel_speeds_and_twist_are_inverse(vx: float, vy: float, wz: float) -> None:
    wheels = G.wheel_speeds(vx, vy, wz)
    assert wheels.shape == (4,)
    np.testing.assert_allclose(G.twist(wheels), [vx, vy, wz], atol=1e-9)


@given(st.floats(0.01, 0.2), st.floats(0.05, 0.5), st.floats(0.05, 0.5), speeds, speeds, speeds)
@settings(FUZZ, max_examples=100)
def test_round_trip_holds_for_any_positive_geometry(
    r: float, lx: float, ly: float, vx: float, vy: float, wz: float
) -> None:
    g = MecanumGeometry(r, lx, ly)
    np.testing.assert_allclose(g.twist(g.wheel_speeds(vx, vy, wz)), [vx, vy, wz], atol=1e-9)


@given(speeds, speeds, speeds)
@FUZZ
def test_wheel_speeds_match_the_documented_formulas(vx: float, vy: float, wz: float) -> None:
    r, k = G.wheel_radius_m, G.half_wheelbase_m + G.half_track_m
    expected = [(vx - vy - k * wz) / r, (vx + vy + k * wz) / r, (vx + vy - k * wz) / r, (vx - vy + k * wz) / r]
    np.testing.assert_allclose(G.wheel_speeds(vx, vy, wz), expected, rtol=1e-12, atol=1e-12)


def test_pure_forward_drives_all_wheels_equally() -> None:
    w = G.wheel_speeds(0.5, 0.0, 0.0)
    np.testing.assert_allclose(w, np.full(4, 0.5 / 0.0475), rtol=1e-12)
    assert np.all(w > 0)
    assert np.all(G.wheel_speeds(-0.3, 0.0, 0.0) < 0)


def test_numeric_forward_speed() -> None:
    for value in G.wheel_speeds(0.5, 0.0, 0.0):
        assert value == pytest.approx(10.526315789473685, rel=1e-12)


def test_pure_sideways_left() -> None:
    w = G.wheel_speeds(0.0, 0.4, 0.0)
    assert w[FL] < 0 and w[RR] < 0
    assert w[FR] > 0 and w[RL] > 0
    np.testing.assert_allclose(np.abs(w), np.full(4, 0.4 / 0.0475), rtol=1e-12)
    assert w[FL] == pytest.approx(-w[FR]) and w[RR] == pytest.approx(-w[RL])


def test_pure_rotation_counter_clockwise() -> None:
    w = G.wheel_speeds(0.0, 0.0, 1.0)
    assert w[FL] < 0 and w[RL] < 0  # left wheels backwards
    assert w[FR] > 0 and w[RR] > 0  # right wheels forwards
    np.testing.assert_allclose(np.abs(w), np.full(4, (0.228 + 0.158) / 0.0475), rtol=1e-12)


def test_zero_twist_is_zero_wheels_and_back() -> None:
    np.testing.assert_array_equal(G.wheel_speeds(0.0, 0.0, 0.0), np.zeros(4))
    np.testing.assert_allclose(G.twist(np.zeros(4)), np.zeros(3), atol=1e-15)


def test_forward_kinematics_of_known_wheel_speeds() -> None:
    r, k = G.wheel_radius_m, G.half_wheelbase_m + G.half_track_m
    np.testing.assert_allclose(G.twist(np.full(4, 10.0)), [10.0 * r, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(G.twist(np.array([-1.0, 1.0, -1.0, 1.0])), [0.0, 0.0, r / k], atol=1e-12)
    np.testing.assert_allclose(G.twist([-2.0, 2.0, 2.0, -2.0]), [0.0, 2.0 * r, 0.0], atol=1e-12)


def test_inconsistent_wheel_speeds_give_the_least_squares_twist() -> None:
    # One wheel slipping: the twist is the least-squares fit, so the residual is orthogonal to the model.
    wheels = np.array([10.0, 10.0, 10.0, 12.0])
    twist = G.twist(wheels)
    residual = wheels - G.wheel_speeds(*twist)
    matrix = np.column_stack([G.wheel_speeds(1, 0, 0), G.wheel_speeds(0, 1, 0), G.wheel_speeds(0, 0, 1)])
    np.testing.assert_allclose(matrix.T @ residual, np.zeros(3), atol=1e-9)
    assert twist[0] == pytest.approx(10.5 * G.wheel_radius_m)


def test_wheel_speeds_scale_inversely_with_radius() -> None:
    small, big = MecanumGeometry(wheel_radius_m=0.05), MecanumGeometry(wheel_radius_m=0.1)
    np.testing.assert_allclose(small.wheel_speeds(0.3, 0.2, 0.1), 2.0 * big.wheel_speeds(0.3, 0.2, 0.1))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"wheel_radius_m": 0.0},
        {"wheel_radius_m": -0.05},
        {"half_wheelbase_m": 0.0},
        {"half_wheelbase_m": -0.2},
        {"half_track_m": 0.0},
        {"half_track_m": -1e-9},
        {"wheel_radius_m": -math.inf},
    ],
    ids=repr,
)
def test_invalid_geometry_raises(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="positive"):
        MecanumGeometry(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"wheel_radius_m": math.nan},
        {"half_wheelbase_m": math.nan},
        {"half_track_m": math.nan},
        {"wheel_radius_m": math.inf},
    ],
    ids=repr,
)
def test_non_finite_geometry_raises(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        MecanumGeometry(**kwargs)


def test_geometry_is_frozen() -> None:
    with pytest.raises(AttributeError):
        G.wheel_radius_m = 1.0  # type: ignore[misc]
