"""Issue 15: the pick-place disturbances the demo sets on the remote site, seeded."""

from __future__ import annotations

from common.demo import pick_place_overrides


def _values(overrides: tuple[str, ...]) -> dict[str, float]:
    return {k: float(v) for k, v in (o.split("=", 1) for o in overrides if o.startswith("base."))}


def test_slip_drifts_the_odometry_by_a_seeded_few_percent_and_a_yaw_bias() -> None:
    assert _values(pick_place_overrides(clutter="easy", objects=3, seed=1)) == {}  # off unless asked
    seen = set()
    for seed in range(20):
        a = _values(pick_place_overrides(clutter="hard", objects=3, seed=seed, disturb=("slip",)))
        assert a == _values(pick_place_overrides(clutter="hard", objects=3, seed=seed, disturb=("slip",)))
        assert 0.02 <= abs(a["base.odometry_scale_error"]) <= 0.04
        assert 0.005 <= abs(a["base.odometry_yaw_bias_rad_s"]) <= 0.015
        seen.add((a["base.odometry_scale_error"] > 0, a["base.odometry_yaw_bias_rad_s"] > 0))
    assert len(seen) == 4  # both signs of both
