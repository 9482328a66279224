"""RGB-D rendering of one MuJoCo camera, colour and metric depth from a single render pass.

Threading: an OpenGL context is current in one thread only. The renderer creates its GL
context in the thread that constructs it, and ``render`` must be called from that same
thread (it raises RuntimeError otherwise). Build the renderer inside the render thread.

Select the GL backend with the ``MUJOCO_GL`` environment variable (``egl`` headless) before
``mujoco`` is first imported; that is the entry point's job, not this module's.
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from common.camera_model import PinholeIntrinsics, intrinsics_from_fovy, world_from_camera_cv

# Off for speed (about 8x faster on software GL) and because none of them is part of what a
# depth camera sees; anti-aliasing (offsamples) is also forced off because it blends depth
# across object edges.
_FLAGS_OFF = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


class RgbdRenderer:
    """Renders uint8 RGB (H, W, 3) and float32 depth in metres along the optical axis (H, W).

    Depth 0 marks pixels that hit nothing. Use as a context manager or call ``close()`` from
    the rendering thread (there is no ``__del__``: GC may run in another thread).
    """

    def __init__(
        self, model: mujoco.MjModel, *, camera_name: str, width: int, height: int, max_geom: int = 10_000
    ) -> None:
        self._gl: mujoco.GLContext | None = None
        self._con: mujoco.MjrContext | None = None
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        off_w, off_h = model.vis.global_.offwidth, model.vis.global_.offheight
        if width > off_w or height > off_h:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen framebuffer {off_w}x{off_h};"
                f' add <visual><global offwidth="{width}" offheight="{height}"/></visual> to the MJCF'
            )
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name)
        if cam_id < 0:
            raise ValueError(f"no camera named {camera_name!r} in the model")
        if model.cam_projection[cam_id] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
            raise ValueError(f"camera {camera_name!r} is not a perspective camera")
        if np.any(model.cam_sensorsize[cam_id] != 0):
            # sensorsize/focal cameras have a different frustum than fovy; not modelled here.
            raise ValueError(f"camera {camera_name!r} uses sensorsize/focal; only fovy is supported")

        self._model = model
        self._cam_id = cam_id
        self._width, self._height = width, height
        self._intrinsics = intrinsics_from_fovy(width, height, float(model.cam_fovy[cam_id]))
        extent = model.stat.extent  # znear/zfar are fractions of the model extent
        self._znear_m = float(model.vis.map.znear * extent)
        self._zfar_m = float(model.vis.map.zfar * extent)

        self._thread = threading.get_ident()
        try:
            self._gl = mujoco.GLContext(width, height)
            self._gl.make_current()
            saved_samples = model.vis.quality.offsamples
            model.vis.quality.offsamples = 0  # read at context creation only; restored below
            try:
                self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            finally:
                model.vis.quality.offsamples = saved_samples
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
            # Reversed depth (1 at znear, 0 at zfar) keeps float precision far away; 0 = nothing hit.
            self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR

            self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
            for flag in _FLAGS_OFF:
                self._scene.flags[flag] = 0
            self._option = mujoco.MjvOption()
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = cam_id
            self._rect = mujoco.MjrRect(0, 0, width, height)
            self._rgb = np.empty((height, width, 3), dtype=np.uint8)
            self._depth = np.empty((height, width), dtype=np.float32)
        except BaseException:
            self.close()  # do not leak a GL context from a half-built renderer
            raise

    @property
    def intrinsics(self) -> PinholeIntrinsics:
        return self._intrinsics

    def world_from_camera(self, data: mujoco.MjData) -> np.ndarray:
        """4x4 world_from_camera (OpenCV axes) for ``data`` (after mj_forward/mj_kinematics)."""
        return world_from_camera_cv(data.cam_xpos[self._cam_id], data.cam_xmat[self._cam_id])

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Render ``data`` -> (rgb uint8 (H, W, 3), depth_m float32 (H, W)), new arrays."""
        if self._con is None or self._gl is None:
            raise RuntimeError("render() called after close()")
        if threading.get_ident() != self._thread:
            raise RuntimeError("render() must run in the thread that created the renderer")
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._con)

        rgb = np.flipud(self._rgb).copy()  # OpenGL rows are bottom-up
        d = np.flipud(self._depth)
        # Undo the reversed-Z perspective mapping: z = n f / (d (f - n) + n), on one new
        # array (the same float32 operations as written out, without their temporaries).
        n, f = self._znear_m, self._zfar_m
        depth_m = np.multiply(d, np.float32(f - n))
        depth_m += np.float32(n)
        np.divide(np.float32(n * f), depth_m, out=depth_m)
        depth_m[d <= 0] = 0.0  # cleared to zfar: nothing was hit
        return rgb, depth_m

    def close(self) -> None:
        """Free the MuJoCo render context and the GL context. Safe to call twice."""
        if self._con is not None:
            if self._gl is not None:
                self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> RgbdRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
