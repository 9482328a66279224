"""The rigid transform between two sets of paired 3D points, by least squares, with outliers out.

Paper §3.1 eq. (1): argmin_{R,T} sum ||R p_i + T - q_i||^2. The closed form is Kabsch /
Umeyama without scale: SVD of the cross-covariance of the centred sets, with the sign of
the last singular direction fixed so R is a proper rotation (det +1, never a mirror).

Outliers (a wrong blob, a stop seen mid-motion) come out by consensus: every minimal set of
three non-collinear pairs proposes a transform, the one that most pairs agree with (within
``inlier_threshold_m``) wins, and the final transform is the least-squares fit on its
inliers, re-checked until the inlier set stops changing. With ~10 stops that is a few
hundred exact proposals, no randomness needed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

# Sets whose second principal spread is below this fraction of the first are treated as
# collinear: rotation about that line is then undetermined.
_COLLINEAR_RATIO = 1e-3
_MAX_PROPOSALS = 2000


class SolveError(ValueError):
    """The points cannot give a trustworthy transform; ``cause`` is a short stable tag."""

    cause = "solve"


class TooFewPointsError(SolveError):
    cause = "too_few_points"


class DegeneratePointsError(SolveError):
    cause = "degenerate"


class PoorFitError(SolveError):
    """A transform was found but it does not fit well enough; ``fit`` says how well."""

    cause = "poor_fit"

    def __init__(self, message: str, fit: RigidFit) -> None:
        super().__init__(message)
        self.fit = fit


@dataclass(frozen=True)
class RigidFit:
    a_from_b: np.ndarray  # (4, 4)
    residuals_m: np.ndarray  # (N,) |a_from_b p_b - p_a| for every pair, inlier or not
    inliers: np.ndarray  # (N,) bool
    rms_m: float  # over the inliers


def _check_pairs(points_in_b: np.ndarray, points_in_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    b, a = np.asarray(points_in_b, dtype=float), np.asarray(points_in_a, dtype=float)
    if b.ndim != 2 or b.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"need two (N, 3) arrays of paired points, got {b.shape} and {a.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("points must be finite")
    return b, a


def is_collinear(points: np.ndarray) -> bool:
    """Whether the points lie (nearly) on one line, or on one point."""
    if len(points) < 3:
        return True
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(s[0] < 1e-9 or s[1] < _COLLINEAR_RATIO * s[0])


def kabsch(points_in_b: np.ndarray, points_in_a: np.ndarray) -> np.ndarray:
    """4x4 ``a_from_b`` minimising sum |R b_i + t - a_i|^2 (no scale); needs >= 3 pairs."""
    b, a = _check_pairs(points_in_b, points_in_a)
    if len(b) < 3:
        raise TooFewPointsError(f"a rigid transform needs at least 3 point pairs, got {len(b)}")
    if is_collinear(b) or is_collinear(a):
        raise DegeneratePointsError("the points are collinear: the rotation about their line is undetermined")
    b_mean, a_mean = b.mean(axis=0), a.mean(axis=0)
    cross = (b - b_mean).T @ (a - a_mean)
    u, _, vt = np.linalg.svd(cross)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = a_mean - rotation @ b_mean
    return out


def residuals_m(a_from_b: np.ndarray, points_in_b: np.ndarray, points_in_a: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points_in_b @ a_from_b[:3, :3].T + a_from_b[:3, 3] - points_in_a, axis=1)


def _consensus(b: np.ndarray, a: np.ndarray, threshold_m: float, rng: np.random.Generator) -> np.ndarray:
    """Inlier mask of the minimal-set proposal most pairs agree with (ties: lower residual sum)."""
    triples = list(itertools.combinations(range(len(b)), 3))
    if len(triples) > _MAX_PROPOSALS:
        picks = rng.choice(len(triples), size=_MAX_PROPOSALS, replace=False)
        triples = [triples[i] for i in picks]
    best, best_key = None, (-1, 0.0)
    for triple in triples:
        idx = list(triple)
        if is_collinear(b[idx]) or is_collinear(a[idx]):
            continue
        r = residuals_m(kabsch(b[idx], a[idx]), b, a)
        inliers = r <= threshold_m
        key = (int(inliers.sum()), -float(np.minimum(r, threshold_m).sum()))
        if key > best_key:
            best, best_key = inliers, key
    if best is None:
        raise DegeneratePointsError("every triple of points is collinear")
    return best


def fit_rigid(
    points_in_b: np.ndarray,
    points_in_a: np.ndarray,
    *,
    inlier_threshold_m: float = 0.005,
    min_inliers: int = 4,
    max_rms_m: float = 0.003,
    seed: int = 0,
) -> RigidFit:
    """``a_from_b`` from paired points with outliers rejected.

    Raises TooFewPointsError (fewer than ``min_inliers`` pairs, or inliers), DegeneratePointsError
    (collinear), PoorFitError (inlier rms above ``max_rms_m``; carries the fit).
    """
    b, a = _check_pairs(points_in_b, points_in_a)
    if min_inliers < 3:
        raise ValueError("min_inliers must be at least 3")
    if len(b) < min_inliers:
        raise TooFewPointsError(f"{len(b)} point pairs, need at least {min_inliers}")
    inliers = _consensus(b, a, inlier_threshold_m, np.random.default_rng(seed))
    for _ in range(10):  # refit on the inliers until the set is stable
        if inliers.sum() < min_inliers:
            raise TooFewPointsError(
                f"only {int(inliers.sum())} of {len(b)} pairs agree within "
                f"{1000 * inlier_threshold_m:.1f} mm, need {min_inliers}"
            )
        a_from_b = kabsch(b[inliers], a[inliers])
        r = residuals_m(a_from_b, b, a)
        updated = r <= inlier_threshold_m
        if np.array_equal(updated, inliers):
            break
        inliers = updated
    else:  # still changing after 10 refits (it does not in practice): keep the last set
        if inliers.sum() < min_inliers:
            raise TooFewPointsError(f"only {int(inliers.sum())} of {len(b)} pairs are inliers, need {min_inliers}")
        a_from_b = kabsch(b[inliers], a[inliers])
        r = residuals_m(a_from_b, b, a)
    rms = float(np.sqrt(np.mean(r[inliers] ** 2)))
    fit = RigidFit(a_from_b=a_from_b, residuals_m=r, inliers=inliers, rms_m=rms)
    if rms > max_rms_m:
        raise PoorFitError(
            f"rms residual {1000 * rms:.2f} mm over {int(inliers.sum())} inliers exceeds {1000 * max_rms_m:.2f} mm", fit
        )
    return fit
