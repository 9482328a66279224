import time

import numpy as np
import pytest

from remote_site.depth_noise import DepthNoise, DepthNoiseConfig

NO_QUANT = DepthNoiseConfig(quantisation_m=0.0)


@pytest.mark.parametrize("depth_m, expected_std_m", [(1.0, 0.0015), (2.0, 0.006)])
def test_noise_std_grows_with_depth_squared(depth_m: float, expected_std_m: float) -> None:
    flat = np.full((480, 640), depth_m, dtype=np.float32)
    out = DepthNoise(NO_QUANT, seed=1).apply(flat)
    inner = out[1:-1, 1:-1]  # a flat wall has no edges, so nothing is dropped
    assert (inner > 0).all()
    assert inner.std() == pytest.approx(expected_std_m, rel=0.03)
    assert inner.mean() == pytest.approx(depth_m, abs=1e-4)


def test_quantisation() -> None:
    out = DepthNoise(DepthNoiseConfig(), seed=2).apply(np.full((100, 100), 1.5, np.float32))
    steps = out / 0.001
    assert np.allclose(steps, np.round(steps), atol=1e-3)
    assert len(np.unique(out)) > 5  # noise survives quantisation at 1.5 m


def test_out_of_range_and_invalid_become_zero() -> None:
    depth = np.array([[0.0, 0.2, 1.0, 7.0, np.nan, np.inf]], dtype=np.float32).repeat(3, axis=0)
    cfg = DepthNoiseConfig(edge_dropout_probability=0.0)
    out = DepthNoise(cfg, seed=0).apply(depth)
    assert out.dtype == np.float32
    assert (out[:, [0, 1, 3, 4, 5]] == 0).all() and (out[:, 2] > 0).all()


def test_edges_are_dropped_with_the_configured_probability() -> None:
    depth = np.full((200, 200), 1.0, dtype=np.float32)
    depth[:, 100:] = 2.0  # a 1 m step: columns 99 and 100 are edge pixels
    always = DepthNoise(DepthNoiseConfig(edge_dropout_probability=1.0), seed=0).apply(depth)
    assert (always[:, 99:101] == 0).all()
    assert (always[:, :99] > 0).all() and (always[:, 101:] > 0).all()
    half = DepthNoise(DepthNoiseConfig(), seed=0).apply(depth)
    assert (half[:, 99:101] == 0).mean() == pytest.approx(0.5, abs=0.07)
    never = DepthNoise(DepthNoiseConfig(edge_dropout_probability=0.0), seed=0).apply(depth)
    assert (never > 0).all()


def test_seeded_repeatability_and_fresh_noise_per_frame() -> None:
    depth = np.random.default_rng(0).uniform(0.5, 4.0, (120, 160)).astype(np.float32)
    a, b = DepthNoise(DepthNoiseConfig(), seed=7), DepthNoise(DepthNoiseConfig(), seed=7)
    first = a.apply(depth)
    assert np.array_equal(first, b.apply(depth))
    assert np.array_equal(a.apply(depth), b.apply(depth))
    assert not np.array_equal(first, a.apply(depth))
    assert not np.array_equal(first, DepthNoise(DepthNoiseConfig(), seed=8).apply(depth))


def test_disabled_is_identity_and_input_untouched() -> None:
    depth = np.random.default_rng(0).uniform(0.0, 9.0, (48, 64)).astype(np.float32)
    original = depth.copy()
    out = DepthNoise(DepthNoiseConfig(enabled=False), seed=0).apply(depth)
    assert np.array_equal(out, depth) and out is not depth
    DepthNoise(DepthNoiseConfig(), seed=0).apply(depth)
    assert np.array_equal(depth, original)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(sigma_at_1m_m=-1.0),
        dict(quantisation_m=-0.1),
        dict(min_range_m=5.0, max_range_m=1.0),
        dict(edge_dropout_threshold_m=0.0),
        dict(edge_dropout_probability=1.5),
        dict(max_range_m=float("nan")),
    ],
)
def test_config_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        DepthNoiseConfig(**kwargs)


def test_fast_enough_for_640x480() -> None:
    depth = np.full((480, 640), 2.0, dtype=np.float32)  # every pixel valid: the worst case
    depth[:, 320:] = 3.0
    noise = DepthNoise(DepthNoiseConfig(), seed=0)
    noise.apply(depth)
    times = []
    for _ in range(20):
        start = time.perf_counter()
        noise.apply(depth)
        times.append(time.perf_counter() - start)
    assert np.median(times) < 0.005
