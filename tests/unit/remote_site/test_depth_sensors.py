"""The named depth-sensor models against the figures their sources give (remote_site/depth_sensors.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common import cli
from common.messages import CameraInfo
from remote_site.depth_sensors import (
    AZURE_KINECT_NFOV,
    KINECT_V1,
    REALSENSE_D435,
    SENSOR_NAMES,
    TimeOfFlightSensor,
    TriangulationSensor,
    TriangulationSpec,
    make_depth_sensor,
)
from remote_site.factory_calibration import FOCAL_ERROR_FRACTION, PRINCIPAL_POINT_ERROR_PX, factory_intrinsics

FOCAL_PX = 580.0  # a render with the Kinect's own focal length: sensor and render pixels agree
H, W = 240, 320


def wall(z_m: float) -> np.ndarray:
    return np.full((H, W), z_m, np.float32)


def kinect(seed: int = 0, **changes: float) -> TriangulationSensor:
    spec = TriangulationSpec(**{**KINECT_V1.__dict__, **changes})
    return TriangulationSensor(spec, focal_px=FOCAL_PX, seed=seed)


@pytest.mark.parametrize(("z_m", "step_mm"), [(1.0, 2.9), (5.0, 72.0)])
def test_kinect_depth_steps_are_an_eighth_of_a_disparity_pixel(z_m: float, step_mm: float) -> None:
    assert KINECT_V1.step_m(z_m) * 1000 == pytest.approx(step_mm, rel=0.03)  # Khoshelham & Elberink: 2.9 mm, 7 cm
    measured = kinect(disparity_sigma_px=0.3, distortion_at_1m_m=0.0, flying_pixel_probability=0.0).apply(wall(z_m))
    levels = np.unique(measured[measured > 0])
    assert len(levels) > 3
    gaps = np.diff(levels)
    assert np.median(gaps) == pytest.approx(KINECT_V1.step_m(z_m), rel=0.1)  # the output only takes those values


@pytest.mark.parametrize(("z_m", "sigma_mm"), [(1.0, 1.5), (3.0, 13.5)])
def test_kinect_random_error_grows_with_the_square_of_depth(z_m: float, sigma_mm: float) -> None:
    assert KINECT_V1.sigma_m(z_m) * 1000 == pytest.approx(sigma_mm, rel=0.05)  # 1.5 mm at 1 m, ~4 cm at 5 m
    sensor = kinect(distortion_at_1m_m=0.0)
    per_pixel = np.stack([sensor.apply(wall(z_m)) for _ in range(40)])  # one pixel over frames
    std = per_pixel[:, H // 2, :].std(axis=0).mean()
    quantum = KINECT_V1.step_m(z_m)
    expected = np.hypot(KINECT_V1.sigma_m(z_m), quantum / np.sqrt(12))  # noise plus rounding
    assert std == pytest.approx(expected, rel=0.2)


def test_kinect_error_is_correlated_over_its_matching_window_not_per_pixel() -> None:
    sensor = kinect(disparity_sigma_px=0.5, distortion_at_1m_m=0.0, flying_pixel_probability=0.0, subpixel=1 / 64)
    error = sensor.apply(wall(2.0)) - 2.0
    row = error[H // 2] - error[H // 2].mean()

    def autocorrelation(lag: int) -> float:
        return float(np.corrcoef(row[:-lag], row[lag:])[0, 1])

    assert autocorrelation(1) > 0.7  # neighbours share most of their error
    assert abs(autocorrelation(2 * KINECT_V1.window_px)) < 0.2  # beyond the window they do not
    white = kinect(disparity_sigma_px=0.5, window_px=1, distortion_at_1m_m=0.0, subpixel=1 / 64).apply(wall(2.0))[
        H // 2
    ]
    assert abs(np.corrcoef(white[:-1] - 2.0, white[1:] - 2.0)[0, 1]) < 0.2  # the old per-pixel kind, for contrast


def test_the_projector_shadow_falls_on_the_side_away_from_the_projector_and_is_as_wide_as_geometry_says() -> None:
    z1, z2 = 1.0, 2.0
    scene = wall(z2)
    scene[:, 150:200] = z1  # a box in front of the wall
    sensor = kinect(disparity_sigma_px=0.0, distortion_at_1m_m=0.0, flying_pixel_probability=0.0)
    measured = sensor.apply(scene)
    row = measured[H // 2]
    width = FOCAL_PX * KINECT_V1.baseline_m * (1 / z1 - 1 / z2)  # 21.75 px
    left_band = np.flatnonzero(row[100:150] == 0)
    assert len(left_band) == pytest.approx(width, abs=2)  # projector on +x: the shadow is left of the box
    assert np.all(row[200:] > 0) and np.all(row[150:200] > 0)  # nothing lost on the right, nor on the box


def test_flying_pixels_lie_between_foreground_and_background_at_edges() -> None:
    scene = wall(2.0)
    scene[:, 160:] = 1.2
    measured = kinect(disparity_sigma_px=0.0, distortion_at_1m_m=0.0, flying_pixel_probability=1.0).apply(scene)
    between = (measured > 1.25) & (measured < 1.95)
    assert between.any()
    cols = np.flatnonzero(between.any(axis=0))
    assert cols.min() >= 158 and cols.max() <= 161  # only at the edge


def test_each_device_has_its_own_fixed_low_frequency_distortion_of_a_few_mm() -> None:
    a, b = kinect(seed=1, disparity_sigma_px=0.0, subpixel=1e-4), kinect(seed=2, disparity_sigma_px=0.0, subpixel=1e-4)
    ea, eb = a.apply(wall(1.0)) - 1.0, b.apply(wall(1.0)) - 1.0
    assert 0.5e-3 < np.abs(ea).max() < 3e-3  # a few mm at 1 m
    assert np.allclose(ea, a.apply(wall(1.0)) - 1.0)  # the same every frame
    assert not np.allclose(ea, eb, atol=1e-4)  # another device, another distortion
    assert np.abs(np.diff(ea, axis=1)).max() < 1e-4  # low frequency: smooth from pixel to pixel


def test_out_of_range_and_invalid_depth_are_no_depth() -> None:
    scene = wall(1.0)
    scene[0, :10] = 0.3  # nearer than the Kinect's 0.5 m
    scene[1, :10] = 7.0  # beyond its 5 m
    scene[2, :10] = np.nan
    measured = kinect().apply(scene)
    assert not measured[:3, :10].any() and np.isfinite(measured).all()


def test_realsense_error_is_within_its_datasheet_two_percent_at_two_metres() -> None:
    assert REALSENSE_D435.sigma_m(2.0) / 2.0 < 0.02
    sensor = TriangulationSensor(REALSENSE_D435, focal_px=REALSENSE_D435.focal_px, seed=0)
    measured = np.stack([sensor.apply(wall(2.0)) for _ in range(20)])[:, H // 2]
    assert 0.002 < measured.std(axis=0).mean() < 0.04


def test_time_of_flight_error_is_a_millimetre_plus_a_tenth_of_a_percent_and_dark_surfaces_give_nothing() -> None:
    sensor = TimeOfFlightSensor(AZURE_KINECT_NFOV, seed=0)
    rgb = np.full((H, W, 3), 128, np.uint8)
    rgb[:, :20] = 2  # a black surface
    frames = np.stack([sensor.apply(wall(3.2), rgb) for _ in range(30)])
    assert not frames[:, :, :20].any()
    std = frames[:, H // 2, 40:].std(axis=0).mean()
    assert std == pytest.approx(0.001 + 0.001 * 3.2, rel=0.15)  # 4.2 mm at the overhead camera's 3.2 m
    bias = frames[:, :, 40:].mean() - 3.2
    assert bias == pytest.approx(sensor.offset_m, abs=5e-4) and abs(bias) <= AZURE_KINECT_NFOV.offset_bound_m


def test_time_of_flight_reads_long_in_concave_corners() -> None:
    x = np.abs(np.arange(W, dtype=np.float32) - W / 2)  # a V-shaped corner, deepest in the middle
    corner = np.tile(2.0 - 0.004 * x, (H, 1))
    sensor = TimeOfFlightSensor(AZURE_KINECT_NFOV, seed=0)
    error = np.mean([sensor.apply(corner) - corner for _ in range(20)], axis=0) - sensor.offset_m
    assert error[:, W // 2 - 2 : W // 2 + 2].mean() > 0.0015  # multipath: the corner reads long (~2.3 mm here)
    assert abs(error[:, 40:80].mean()) < 0.001  # a flat part does not


def test_every_named_sensor_is_made_and_ideal_changes_nothing() -> None:
    scene = wall(1.5)
    for name in SENSOR_NAMES:
        out = make_depth_sensor(name, focal_px=FOCAL_PX, seed=0).apply(scene)
        assert out.shape == scene.shape and out.dtype == np.float32 and np.isfinite(out).all()
    assert np.array_equal(make_depth_sensor("ideal", focal_px=FOCAL_PX, seed=0).apply(scene), scene)
    with pytest.raises(ValueError, match="sensor must be one of"):
        make_depth_sensor("kinect_v9", focal_px=FOCAL_PX, seed=0)
    with pytest.raises(ValueError, match="finite"):
        TriangulationSpec(**{**KINECT_V1.__dict__, "baseline_m": float("nan")})


def test_a_factory_calibration_reports_intrinsics_off_by_its_error_the_same_for_a_seed() -> None:
    truth = CameraInfo(
        camera="main", width=640, height=480, fx=554.0, fy=554.0, cx=319.5, cy=239.5, depth_scale_m=0.001
    )
    reported = [factory_intrinsics(truth, seed=s) for s in range(50)]
    assert all(
        abs(r.fx / truth.fx - 1) <= FOCAL_ERROR_FRACTION and abs(r.cy - truth.cy) <= PRINCIPAL_POINT_ERROR_PX
        for r in reported
    )
    assert max(abs(r.fx / truth.fx - 1) for r in reported) > FOCAL_ERROR_FRACTION / 2  # it is off, not nearly exact
    assert factory_intrinsics(truth, seed=7) == factory_intrinsics(truth, seed=7)
    assert factory_intrinsics(truth, seed=7) != factory_intrinsics(truth, seed=8)


@pytest.mark.parametrize("bad", ["main=kinect_v9", "main", "=kinect_v1"])
def test_the_demo_refuses_a_bad_sensor_flag_before_starting_anything(bad: str, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["demo", "--sensor", bad, "--duration", "1"]) == 2
    assert "--sensor" in capsys.readouterr().err
