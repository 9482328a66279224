import os

os.environ.setdefault("MUJOCO_GL", "egl")

import itertools  # noqa: E402
import threading  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.camera_model import back_project_many, project  # noqa: E402
from common.transforms import invert, transform_points  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402

BOX_CENTRE = np.array([2.0, 0.0, 1.0])
BOX_HALF = np.array([0.2, 0.3, 0.25])
BOX_RGB = np.array([255, 0, 0])
# A saturated emissive primary renders exactly as its colour whatever the lighting.
XML = f"""
<mujoco>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset><material name="flat" emission="1" specular="0" shininess="0"/></asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom type="plane" size="3 3 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="box" type="box" material="flat" rgba="1 0 0 1"
          pos="{" ".join(map(str, BOX_CENTRE))}" size="{" ".join(map(str, BOX_HALF))}"/>
    <camera name="front" pos="0 0 1" xyaxes="0 -1 0 0 0 1" fovy="45"/>
    <!-- Looks from up and to the left at the box centre. -->
    <camera name="oblique" pos="0.3 0.8 1.4" xyaxes="-0.8 -1.7 0 0.68 -0.32 3.53" fovy="60"/>
  </worldbody>
</mujoco>"""


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def front(scene):
    with RgbdRenderer(scene[0], camera_name="front", width=640, height=480) as renderer:
        yield renderer


def _red_mask(rgb: np.ndarray) -> np.ndarray:
    return (rgb[..., 0] > 200) & (rgb[..., 1] < 30) & (rgb[..., 2] < 30)


def test_depth_colour_and_background(scene, front) -> None:
    rgb, depth = front.render(scene[1])
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    front_face_m = BOX_CENTRE[0] - BOX_HALF[0]  # camera at x = 0 looks along +x
    assert abs(depth[240, 320] - front_face_m) < 0.002
    assert np.abs(rgb[240, 320].astype(int) - BOX_RGB).max() <= 2
    assert depth[0, 0] == 0.0 and depth[0, 639] == 0.0  # sky: nothing hit
    floor_row = depth[470, 5]  # the floor is hit below the horizon
    assert 1.0 < floor_row < 3.0


def _check_box_projection(renderer: RgbdRenderer, data: mujoco.MjData) -> None:
    rgb, _ = renderer.render(data)
    corners_world = BOX_CENTRE + BOX_HALF * np.array(list(itertools.product((-1, 1), repeat=3)))
    camera_from_world = invert(renderer.world_from_camera(data))
    uv = project(renderer.intrinsics, transform_points(camera_from_world, corners_world))
    rows, cols = np.nonzero(_red_mask(rgb))
    # The silhouette of a box is the hull of its projected corners: same bounding box.
    assert abs(cols.min() - uv[:, 0].min()) < 1.0 and abs(cols.max() - uv[:, 0].max()) < 1.0
    assert abs(rows.min() - uv[:, 1].min()) < 1.0 and abs(rows.max() - uv[:, 1].max()) < 1.0


def test_projected_corners_land_on_box_edges(scene, front) -> None:
    _check_box_projection(front, scene[1])


def test_oblique_camera_projection_and_back_projection(scene) -> None:
    data = scene[1]
    with RgbdRenderer(scene[0], camera_name="oblique", width=320, height=240) as renderer:
        _check_box_projection(renderer, data)
        rgb, depth = renderer.render(data)
        intr, world_from_camera = renderer.intrinsics, renderer.world_from_camera(data)
    # Box pixels, lifted to 3D with their depth, must lie on the box surface.
    v, u = np.nonzero(_red_mask(rgb))
    points_in_camera = back_project_many(intr, np.column_stack((u, v)), depth[v, u])
    offset = np.abs(transform_points(world_from_camera, points_in_camera) - BOX_CENTRE)
    assert u.size > 1000
    assert np.all(offset <= BOX_HALF + 1e-3)
    assert np.abs(offset - BOX_HALF).min(axis=1).max() < 1e-3  # on some face, within 1 mm


def test_repeated_renders_are_stable(scene, front) -> None:
    rgb0, depth0 = front.render(scene[1])
    for _ in range(10):
        rgb, depth = front.render(scene[1])
        assert np.array_equal(rgb, rgb0) and np.array_equal(depth, depth0)
    assert rgb is not rgb0  # new arrays each call, safe to hand to another thread


def test_bad_arguments_raise(scene) -> None:
    with pytest.raises(ValueError, match="offwidth"):
        RgbdRenderer(scene[0], camera_name="front", width=1280, height=480)
    with pytest.raises(ValueError, match="camera"):
        RgbdRenderer(scene[0], camera_name="nope", width=64, height=48)


def test_lifecycle_and_thread_check(scene) -> None:
    renderer = RgbdRenderer(scene[0], camera_name="front", width=64, height=48)
    errors: list[BaseException] = []

    def other_thread() -> None:
        try:
            renderer.render(scene[1])
        except RuntimeError as exc:
            errors.append(exc)

    thread = threading.Thread(target=other_thread)
    thread.start()
    thread.join()
    assert len(errors) == 1
    renderer.close()
    renderer.close()  # idempotent
    with pytest.raises(RuntimeError):
        renderer.render(scene[1])
