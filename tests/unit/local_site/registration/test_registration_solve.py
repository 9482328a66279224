"""The least-squares rigid fit and its outlier rejection, on synthetic point pairs."""

from __future__ import annotations

import numpy as np
import pytest

from common.transforms import pose, rotation_angle_rad
from local_site.registration.solve import (
    DegeneratePointsError,
    PoorFitError,
    TooFewPointsError,
    fit_rigid,
    is_collinear,
    kabsch,
)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))  # a proper rotation
    return pose(q, rng.uniform(-1.5, 1.5, size=3))


def _registration_like_points(rng: np.random.Generator, n: int = 10) -> np.ndarray:
    """Points spread like the stops: ~12 cm squares at two heights, about 1.2 m away."""
    return rng.uniform([-0.06, -0.06, 1.1], [0.06, 0.06, 1.3], size=(n, 3))


def _apply(a_from_b: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ a_from_b[:3, :3].T + a_from_b[:3, 3]


@pytest.mark.parametrize("seed", range(5))
def test_exact_pairs_give_the_exact_transform(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = _random_pose(rng)
    b = _registration_like_points(rng)
    fit = fit_rigid(b, _apply(truth, b))
    np.testing.assert_allclose(fit.a_from_b, truth, atol=1e-9)
    assert fit.inliers.all() and fit.rms_m < 1e-9
    assert np.linalg.det(fit.a_from_b[:3, :3]) == pytest.approx(1.0)


def test_kabsch_never_returns_a_mirror() -> None:
    rng = np.random.default_rng(7)
    b = _registration_like_points(rng, 6)
    mirrored = b * np.array([-1.0, 1.0, 1.0])  # only a reflection maps b onto this exactly
    a_from_b = kabsch(b, mirrored)
    assert np.linalg.det(a_from_b[:3, :3]) == pytest.approx(1.0)


def _predicted_rotation_rms_rad(points: np.ndarray, sigma_m: float) -> float:
    """First-order rms rotation error of a least-squares fit, isotropic noise sigma per axis:
    covariance sigma^2 (sum_i [c_i]x^T [c_i]x)^-1 over the centred points c_i (noise on one
    side only; both sides' noise adds)."""
    c = points - points.mean(axis=0)
    info = sum(np.dot(ci, ci) * np.eye(3) - np.outer(ci, ci) for ci in c)
    return float(np.sqrt(np.trace(sigma_m**2 * np.linalg.inv(info))))


def test_gaussian_noise_gives_the_expected_error() -> None:
    rng = np.random.default_rng(3)
    sigma_m, n = 0.0003, 8
    rot_sq, predicted_sq, centroid_sq = [], [], []
    for _ in range(200):
        truth = _random_pose(rng)
        b = _registration_like_points(rng, n)
        a = _apply(truth, b) + rng.normal(scale=sigma_m, size=b.shape)
        fit = fit_rigid(b, a)
        assert fit.inliers.all()
        rot_sq.append(rotation_angle_rad(fit.a_from_b, truth) ** 2)
        predicted_sq.append(_predicted_rotation_rms_rad(b, sigma_m) ** 2)
        centroid = b.mean(axis=0)
        centroid_sq.append(np.sum((_apply(fit.a_from_b, centroid) - _apply(truth, centroid)) ** 2))
    assert 0.8 < np.sqrt(np.mean(rot_sq) / np.mean(predicted_sq)) < 1.2
    assert 0.8 < np.sqrt(np.mean(centroid_sq)) / (sigma_m * np.sqrt(3 / n)) < 1.2
    assert np.sqrt(np.mean(np.square(fit.residuals_m))) == pytest.approx(fit.rms_m)


@pytest.mark.parametrize("n_outliers", [1, 2, 3])
def test_gross_outliers_are_rejected(n_outliers: int) -> None:
    rng = np.random.default_rng(11 + n_outliers)
    truth = _random_pose(rng)
    b = _registration_like_points(rng, 10)
    a = _apply(truth, b) + rng.normal(scale=0.0002, size=b.shape)
    bad = rng.choice(10, size=n_outliers, replace=False)
    a[bad] += rng.normal(size=(n_outliers, 3)) * 0.03 + 0.02  # centimetres off: a wrong blob
    fit = fit_rigid(b, a)
    expected = np.ones(10, dtype=bool)
    expected[bad] = False
    np.testing.assert_array_equal(fit.inliers, expected)
    # The result is the least-squares fit of the good pairs alone.
    np.testing.assert_allclose(fit.a_from_b, kabsch(b[expected], a[expected]), atol=1e-12)
    assert np.all(fit.residuals_m[bad] > 0.005) and fit.rms_m < 0.001


def test_fewer_than_four_points_are_refused() -> None:
    rng = np.random.default_rng(0)
    b = _registration_like_points(rng, 3)
    with pytest.raises(TooFewPointsError):
        fit_rigid(b, b)


def test_too_few_inliers_are_refused() -> None:
    rng = np.random.default_rng(1)
    b = _registration_like_points(rng, 6)
    a = _apply(_random_pose(rng), b)
    a[:3] += 0.05 * rng.normal(size=(3, 3))  # half the pairs are wrong
    with pytest.raises(TooFewPointsError, match="agree"):
        fit_rigid(b, a, min_inliers=4)


def test_collinear_points_are_refused() -> None:
    line = np.outer(np.linspace(0.0, 0.3, 8), [1.0, 2.0, 0.5]) + np.array([0.1, 0.0, 1.2])
    assert is_collinear(line)
    with pytest.raises(DegeneratePointsError):
        fit_rigid(line, line + 0.01)
    nearly = line + np.random.default_rng(2).normal(scale=1e-6, size=line.shape)
    with pytest.raises(DegeneratePointsError):
        fit_rigid(nearly, nearly)


def test_coplanar_points_are_fine() -> None:
    rng = np.random.default_rng(5)
    b = _registration_like_points(rng, 8)
    b[:, 2] = 1.2  # one square only: a plane still fixes all three rotations
    truth = _random_pose(rng)
    np.testing.assert_allclose(fit_rigid(b, _apply(truth, b)).a_from_b, truth, atol=1e-9)


def test_a_poor_fit_is_refused_with_the_fit_attached() -> None:
    rng = np.random.default_rng(9)
    b = _registration_like_points(rng, 8)
    a = _apply(_random_pose(rng), b) + rng.normal(scale=0.002, size=b.shape)  # 2 mm noise per axis
    with pytest.raises(PoorFitError) as info:
        fit_rigid(b, a, max_rms_m=0.001, inlier_threshold_m=0.02)
    assert info.value.fit.rms_m > 0.001 and info.value.fit.inliers.all()


def test_mismatched_inputs_are_a_value_error() -> None:
    with pytest.raises(ValueError):
        fit_rigid(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        fit_rigid(np.full((5, 3), np.nan), np.zeros((5, 3)))
