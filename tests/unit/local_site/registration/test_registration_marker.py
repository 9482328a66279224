"""Finding the marker sphere: synthetic RGB-D images with an exact sphere, then a real render."""

from __future__ import annotations

import math

import cv2
import mujoco
import numpy as np
import pytest

from common.camera_model import PinholeIntrinsics, intrinsics_from_fovy, project
from common.image_codec import decode_color_jpeg, encode_color_jpeg
from common.robot_model import ARM_JOINTS
from common.transforms import invert, transform_points
from local_site.registration.marker import MarkerConfig, MarkerError, find_marker
from remote_site.depth_noise import DepthNoise, DepthNoiseConfig
from remote_site.rendering import RgbdRenderer
from remote_site.world import load_scene

INTR = intrinsics_from_fovy(640, 480, 58.0)
RADIUS_M = 0.02
BLUE = np.array([25.0, 51.0, 230.0])


def render_sphere(
    centre_m: np.ndarray, intr: PinholeIntrinsics = INTR, *, background_depth_m: float = 2.0, highlight: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Exact perspective ray casting of a shaded blue sphere in front of a grey wall."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    rays = np.stack(((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)), axis=-1)  # z = 1
    c = np.asarray(centre_m, dtype=float)
    b = rays @ c
    a = np.einsum("...i,...i", rays, rays)
    disc = b**2 - a * (c @ c - RADIUS_M**2)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0.0))) / a, background_depth_m)  # rays have z = 1: t is depth
    depth = t.astype(np.float32)
    normal = (rays * t[..., None] - c) / RADIUS_M
    light = np.array([0.3, -0.6, -0.75]) / np.linalg.norm([0.3, -0.6, -0.75])  # from above, towards the camera
    shade = 0.35 + 0.65 * np.clip(normal @ light, 0.0, 1.0)  # ambient + diffuse
    rgb = np.where(hit[..., None], BLUE * shade[..., None], np.array([150.0, 150.0, 145.0]))
    rgb = rgb.astype(np.uint8)
    if highlight:  # a saturated specular spot: white, not marker-coloured
        uv = project(intr, c[None])[0]
        cv2.circle(rgb, (int(uv[0]) - 2, int(uv[1]) - 2), 2, (255, 255, 255), -1)
    return rgb, depth


def _noisy(depth: np.ndarray, seed: int) -> np.ndarray:
    return DepthNoise(DepthNoiseConfig(), seed=seed).apply(depth)


@pytest.mark.parametrize("centre", [(0.0, 0.0, 1.2), (0.25, -0.18, 1.1), (-0.4, 0.3, 1.5), (0.05, 0.1, 0.6)])
def test_exact_sphere_centre_is_recovered(centre: tuple[float, float, float]) -> None:
    c = np.array(centre)
    rgb, depth = render_sphere(c)
    found = find_marker(rgb, depth, INTR)
    assert np.linalg.norm(found.centre_in_camera_m - c) < 1e-4  # 0.1 mm: sampling only
    # The blob centroid is near the centre's projection (perspective moves it a little outwards).
    assert np.linalg.norm(np.array(found.centroid_uv) - project(INTR, c[None])[0]) < 0.3
    assert found.rms_m < 1e-4


def test_median_depth_plus_radius_would_be_millimetres_off() -> None:
    """Why the sphere fit: the median of the visible cap is ~r/sqrt(2) in front of the centre."""
    c = np.array([0.1, -0.05, 1.2])
    rgb, depth = render_sphere(c)
    mask = depth < 1.9
    naive_z = float(np.median(depth[mask])) + RADIUS_M
    assert naive_z - c[2] > 0.004
    assert abs(find_marker(rgb, depth, INTR).centre_in_camera_m[2] - c[2]) < 1e-4


@pytest.mark.parametrize("seed", range(3))
def test_noisy_depth_and_jpeg_stay_within_a_millimetre(seed: int) -> None:
    c = np.array([0.1, -0.12, 1.2])
    rgb, depth = render_sphere(c, highlight=True)
    rgb = decode_color_jpeg(encode_color_jpeg(rgb, 85), rgb.shape[:2])
    errors = [
        np.linalg.norm(find_marker(rgb, _noisy(depth, 10 * seed + i), INTR).centre_in_camera_m - c) for i in range(4)
    ]
    assert np.mean(errors) < 0.0006
    assert max(errors) < 0.0015


def test_depth_noise_does_not_bias_the_centre() -> None:
    """Averaging frames must converge on the centre: residuals are taken along the rays."""
    c = np.array([0.1, -0.1, 1.15])
    rgb, depth = render_sphere(c)
    noise = DepthNoise(DepthNoiseConfig(), seed=4)
    errors_m = [find_marker(rgb, noise.apply(depth), INTR).centre_in_camera_m - c for _ in range(40)]
    mean_error_m = np.mean(errors_m, axis=0)
    assert np.all(np.abs(mean_error_m) < 1e-4), 1000 * mean_error_m


def test_a_highlight_inside_the_ball_does_not_move_the_centroid() -> None:
    c = np.array([0.0, 0.05, 1.0])
    plain = find_marker(*render_sphere(c), INTR)
    spotted = find_marker(*render_sphere(c, highlight=True), INTR)
    assert spotted.area_px == plain.area_px  # the hole is filled
    assert np.allclose(spotted.centroid_uv, plain.centroid_uv)


def test_reasons_for_not_finding_the_marker() -> None:
    grey = np.full((480, 640, 3), 150, np.uint8)
    depth = np.full((480, 640), 2.0, np.float32)
    with pytest.raises(MarkerError) as info:
        find_marker(grey, depth, INTR)
    assert info.value.cause == "not_found"

    far = np.array([0.0, 0.0, 6.0])  # ~1.4 px radius
    with pytest.raises(MarkerError) as info:
        find_marker(*render_sphere(far, background_depth_m=8.0), INTR)
    assert info.value.cause == "too_small"

    u_edge = (0 - INTR.cx) / INTR.fx * 1.0  # centre on the left image edge at 1 m
    with pytest.raises(MarkerError) as info:
        find_marker(*render_sphere(np.array([u_edge, 0.0, 1.0])), INTR)
    assert info.value.cause == "border"

    rgb, _ = render_sphere(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(MarkerError) as info:
        find_marker(rgb, np.zeros((480, 640), np.float32), INTR)
    assert info.value.cause == "no_depth"


def test_depth_of_something_else_is_not_taken_for_the_ball() -> None:
    # Colour says "ball" but the depth there is a flat wall: no 2 cm sphere fits it.
    rgb, _ = render_sphere(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(MarkerError) as info:
        find_marker(rgb, np.full((480, 640), 1.0, np.float32), INTR)
    assert info.value.cause == "bad_fit"


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        MarkerConfig(hsv_lower=(130, 0, 0), hsv_upper=(100, 255, 255))
    with pytest.raises(ValueError):
        MarkerConfig(radius_m=0.0)


# --- a real render of the scene -------------------------------------------------------

STOP_POSES_RAD = [
    np.array([0.016, -0.301, 2.487, -1.436, 0.0]),  # lower square, near corner
    np.array([-0.469, 0.556, 0.301, -0.107, 0.0]),  # upper square, far corner
]


@pytest.fixture(scope="module")
def scene_renders() -> list[tuple[np.ndarray, np.ndarray, np.ndarray, PinholeIntrinsics]]:
    """(rgb, depth, true marker centre in the camera frame, intrinsics) per stop pose."""
    model = load_scene()
    data = mujoco.MjData(model)
    adr = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ARM_JOINTS]
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "marker")
    out = []
    with RgbdRenderer(model, camera_name="main", width=640, height=480) as renderer:
        for q in STOP_POSES_RAD:
            data.qpos[adr] = q
            mujoco.mj_forward(model, data)
            rgb, depth = renderer.render(data)
            truth = transform_points(invert(renderer.world_from_camera(data)), data.site_xpos[site])
            out.append((rgb, depth, truth, renderer.intrinsics))
    return out


def test_marker_in_a_scene_render_matches_the_true_site(scene_renders) -> None:
    for rgb, depth, truth, intr in scene_renders:
        found = find_marker(rgb, depth, intr)
        # MuJoCo draws the sphere as a polygon mesh, slightly inside the true sphere.
        assert np.linalg.norm(found.centre_in_camera_m - truth) < 0.0005


def test_marker_in_a_scene_render_through_the_wire_formats(scene_renders) -> None:
    for i, (rgb, depth, truth, intr) in enumerate(scene_renders):
        jpeg_rgb = decode_color_jpeg(encode_color_jpeg(rgb, 85), rgb.shape[:2])
        errors = [
            np.linalg.norm(find_marker(jpeg_rgb, _noisy(depth, 100 * i + k), intr).centre_in_camera_m - truth)
            for k in range(4)
        ]
        assert np.mean(errors) < 0.0015, [round(1000 * e, 2) for e in errors]
        assert max(errors) < 0.003
    assert math.isfinite(errors[0])
