"""Named depth-sensor models: what a real RGB-D camera does to the depth it measures.

A render gives the true depth along the optical axis. A real sensor measures something
else, in ways that depend on how it measures (issue #14):

- **Triangulation** (structured light: Kinect v1; active stereo: RealSense D435): depth
  comes from a disparity ``d = f·b / z`` measured to a fraction of a pixel, so the depth
  steps and the random error grow with z². The disparity is found by matching a window of
  pixels, so the error is correlated over that window, not independent per pixel. Where
  the projector (or the second imager) cannot see a surface, there is no depth: a shadow
  on one side of every foreground object. At depth edges the window mixes foreground and
  background: flying pixels between the two. And each device carries a low-frequency
  depth distortion of a few mm, fixed for that device.
- **Time of flight** (Azure Kinect NFOV): a small error growing linearly with range, a
  fixed offset per device, depth pulled long at concave corners (light bouncing twice:
  multipath), and no depth where too little light comes back (dark surfaces).

Each model works on the render's own pixel grid; its error figures are the sensor's, cited
beside the parameters. ``ideal`` returns the depth unchanged. Vectorised numpy and OpenCV,
a few ms per 640×480 frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol

import cv2
import numpy as np

from remote_site.depth_noise import DepthNoise, DepthNoiseConfig, GaussianPool

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _finite(spec: object) -> None:
    for f in fields(spec):
        value = getattr(spec, f.name)
        if not math.isfinite(value):
            raise ValueError(f"{f.name} must be finite, got {value!r}")


def _check_range(lo: float, hi: float) -> None:
    if not 0 <= lo < hi:
        raise ValueError(f"need 0 <= min_range_m < max_range_m, got {lo}, {hi}")


@dataclass(frozen=True)
class TriangulationSpec:
    """A sensor that measures disparity: z = focal_px · baseline_m / disparity_px."""

    focal_px: float  # the sensor's own depth-imager focal length (its native resolution)
    baseline_m: float  # projector (or second imager) to depth imager; > 0: it sits on the +x side
    subpixel: float  # the disparity's resolution, in pixels
    disparity_sigma_px: float  # random disparity error (1 σ)
    window_px: int  # matching window: the random error is correlated over it
    min_range_m: float
    max_range_m: float
    distortion_at_1m_m: float  # the device's fixed low-frequency error at 1 m (grows with z² like the rest)
    flying_pixel_probability: float  # an edge pixel takes a depth between its neighbours

    def __post_init__(self) -> None:
        _finite(self)
        if min(self.focal_px, self.subpixel, self.window_px) <= 0 or self.baseline_m == 0:
            raise ValueError("focal_px, subpixel and window_px must be > 0 and baseline_m non-zero")
        if self.disparity_sigma_px < 0 or self.distortion_at_1m_m < 0:
            raise ValueError("disparity_sigma_px and distortion_at_1m_m must be >= 0")
        _check_range(self.min_range_m, self.max_range_m)
        if not 0 <= self.flying_pixel_probability <= 1:
            raise ValueError("flying_pixel_probability must be in [0, 1]")

    @property
    def fb(self) -> float:
        """focal · baseline (px·m): disparity = fb / z."""
        return self.focal_px * abs(self.baseline_m)

    def step_m(self, z_m: float) -> float:
        """The depth step at z: one quantum of disparity, z² · subpixel / (f·b)."""
        return z_m * z_m * self.subpixel / self.fb

    def sigma_m(self, z_m: float) -> float:
        """The random depth error (1 σ) at z: z² · σ_d / (f·b)."""
        return z_m * z_m * self.disparity_sigma_px / self.fb


@dataclass(frozen=True)
class TimeOfFlightSpec:
    """A sensor that measures the light's round trip."""

    sigma_base_m: float  # random error (1 σ) = sigma_base_m + sigma_fraction · z
    sigma_fraction: float
    offset_bound_m: float  # the device's fixed offset, drawn within ± this
    multipath_m: float  # extra depth at a concave corner (scaled by how concave)
    min_reflectance: float  # grey level (0..1) below which too little light returns: no depth
    min_range_m: float
    max_range_m: float

    def __post_init__(self) -> None:
        _finite(self)
        if min(self.sigma_base_m, self.sigma_fraction, self.offset_bound_m, self.multipath_m) < 0:
            raise ValueError("the error terms must be >= 0")
        if not 0 <= self.min_reflectance < 1:
            raise ValueError("min_reflectance must be in [0, 1)")
        _check_range(self.min_range_m, self.max_range_m)

    def sigma_m(self, z_m: float) -> float:
        return self.sigma_base_m + self.sigma_fraction * z_m


# Kinect v1 (the AR paper's sensor). Khoshelham & Elberink, "Accuracy and Resolution of
# Kinect Depth Data for Indoor Mapping Applications", Sensors 12(2), 2012: baseline 7.5 cm,
# IR focal ~580 px at 640×480, disparity in 1/8 pixel (depth steps 2.9 mm at 1 m, 7 cm at
# 5 m), random error ~1.5 mm at 1 m growing with z² (4 cm at 5 m: σ_d ≈ 0.065 px), range
# 0.5–5 m. The 9×9 correlation window and the projector's shadow are from the same paper
# and from Smisek et al., "3D with Kinect", ICCV workshops 2011 (which also measured the
# fixed low-frequency distortion of a few mm).
KINECT_V1 = TriangulationSpec(
    focal_px=580.0,
    baseline_m=0.075,
    subpixel=1 / 8,
    disparity_sigma_px=0.065,
    window_px=9,
    min_range_m=0.5,
    max_range_m=5.0,
    distortion_at_1m_m=0.002,
    flying_pixel_probability=0.5,
)

# RealSense D435 (active stereo). Intel RealSense D400 series datasheet (rev. 0.7+): baseline
# 50 mm, depth FOV 87°×58° (focal ≈ 424 px at 848×480), subpixel RMS 0.08 px ("≤ 2 % at 2 m"
# RMS error), disparity resolution 1/32 px, min-Z ~0.2–0.3 m; Grunnet-Jepsen et al., "Tuning
# depth cameras for best performance" (Intel whitepaper): the 7×7 census window; the left
# imager's occlusion band on the left of foreground objects (the right imager is on +x).
REALSENSE_D435 = TriangulationSpec(
    focal_px=424.0,
    baseline_m=0.050,
    subpixel=1 / 32,
    disparity_sigma_px=0.08,
    window_px=7,
    min_range_m=0.3,
    max_range_m=6.0,
    distortion_at_1m_m=0.003,
    flying_pixel_probability=0.3,
)

# Azure Kinect DK, NFOV unbinned. Microsoft's hardware specification: systematic error
# < 11 mm + 0.1 % of distance, random error σ ≤ 17 mm, range 0.5–3.86 m; Tölgyessy et al.,
# "Evaluation of the Azure Kinect and Its Comparison to Kinect V1 and Kinect V2", Sensors
# 21(2), 2021, measured σ of ~1 mm plus ~0.1 % of range on a wall, and multipath and low-
# reflectance dropouts. The floor under the overhead camera is at 3.2 m: inside the range.
AZURE_KINECT_NFOV = TimeOfFlightSpec(
    sigma_base_m=0.001,
    sigma_fraction=0.001,
    offset_bound_m=0.004,
    multipath_m=0.01,
    min_reflectance=0.04,
    min_range_m=0.5,
    max_range_m=3.86,
)

SENSORS: dict[str, TriangulationSpec | TimeOfFlightSpec | None] = {
    "kinect_v1": KINECT_V1,
    "realsense_d435": REALSENSE_D435,
    "azure_kinect_nfov": AZURE_KINECT_NFOV,
    "ideal": None,
}
SENSOR_NAMES = (*SENSORS, "simple")  # "simple": remote_site.depth_noise, the first model (per-pixel noise)


class DepthSensor(Protocol):
    def apply(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        """A new float32 (H, W) depth image as the sensor would measure it; 0 = no depth.
        ``rgb`` (H, W, 3 uint8) is the colour of the same frame, for sensors that lose dark surfaces."""
        ...


def make_depth_sensor(name: str, *, focal_px: float, seed: int) -> DepthSensor:
    """The sensor ``name`` (one of ``SENSOR_NAMES``) on a render whose focal length is ``focal_px``."""
    if name not in SENSOR_NAMES:
        raise ValueError(f"sensor must be one of {SENSOR_NAMES}, got {name!r}")
    if name == "simple":
        return SimpleSensor(DepthNoise(DepthNoiseConfig(), seed=seed))
    spec = SENSORS[name]
    if spec is None:
        return IdealSensor()
    if isinstance(spec, TriangulationSpec):
        return TriangulationSensor(spec, focal_px=focal_px, seed=seed)
    return TimeOfFlightSensor(spec, seed=seed)


class SimpleSensor:
    def __init__(self, noise: DepthNoise) -> None:
        self.noise = noise

    def apply(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        return self.noise.apply(depth_m)


class IdealSensor:
    def apply(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        return _clean(depth_m)


class TriangulationSensor:
    """``TriangulationSpec`` on a render with its own focal length.

    The error figures (steps, σ, distortion) are the sensor's, in metres at a depth; the
    geometry (the shadow's width, the window's size) is in the render's pixels, scaled from
    the sensor's by the two focal lengths.
    """

    def __init__(self, spec: TriangulationSpec, *, focal_px: float, seed: int) -> None:
        if not focal_px > 0:
            raise ValueError(f"focal_px must be > 0, got {focal_px}")
        self.spec = spec
        self.render_fb = focal_px * spec.baseline_m  # signed: the shadow's side
        self.window_px = max(1, round(spec.window_px * focal_px / spec.focal_px))
        self._rng = np.random.default_rng(seed)
        self._gaussian = GaussianPool(self._rng)
        self._device_seed = int(self._rng.integers(1 << 31))  # fixed per device: its distortion
        self._distortion: np.ndarray | None = None

    def apply(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        z = _clean(depth_m)
        s = self.spec
        valid = (z >= s.min_range_m) & (z <= s.max_range_m)
        valid &= ~self.shadowed(z)
        near, far = _neighbours(z)
        z = self._flying_pixels(z, _edges(z, near, far, threshold_m=0.05) & valid, near, far)
        disparity = np.zeros_like(z)
        np.divide(s.fb, z, out=disparity, where=valid)
        disparity += self._correlated_noise(z.shape) * np.float32(s.disparity_sigma_px)
        disparity += self._device_distortion(z.shape) * np.float32(s.distortion_at_1m_m * s.fb)
        np.round(disparity / np.float32(s.subpixel), out=disparity)
        disparity *= np.float32(s.subpixel)
        valid &= disparity > 0
        out = np.zeros_like(z)
        np.divide(np.float32(s.fb), disparity, out=out, where=valid)
        out[~valid] = 0.0
        return out

    def shadowed(self, z: np.ndarray) -> np.ndarray:
        """Pixels the projector cannot light: in the projector's image (u − f·b/z along a
        row) something nearer lies over them. With the projector on the +x side, a pixel is
        shadowed when a pixel to its right lands further left in the projector's image."""
        h, w = z.shape
        u = np.arange(w, dtype=np.float32)
        with np.errstate(divide="ignore"):
            u_proj = np.where(
                z > 0, u - self.render_fb / np.where(z > 0, z, 1.0), np.inf if self.render_fb > 0 else -np.inf
            )
        if self.render_fb > 0:  # the nearest thing to the right, in projector columns
            blocker = np.minimum.accumulate(u_proj[:, ::-1], axis=1)[:, ::-1]
            blocker = np.concatenate([blocker[:, 1:], np.full((h, 1), np.inf, np.float32)], axis=1)
            return (z > 0) & (u_proj > blocker + 0.5)
        blocker = np.maximum.accumulate(u_proj, axis=1)
        blocker = np.concatenate([np.full((h, 1), -np.inf, np.float32), blocker[:, :-1]], axis=1)
        return (z > 0) & (u_proj < blocker - 0.5)

    def _flying_pixels(self, z: np.ndarray, edge: np.ndarray, near: np.ndarray, far: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(edge)
        idx = idx[self._rng.random(idx.size) < self.spec.flying_pixel_probability]
        if idx.size:
            near, far = near.reshape(-1)[idx], far.reshape(-1)[idx]
            mix = self._rng.random(idx.size, dtype=np.float32)
            z.reshape(-1)[idx] = np.where(near > 0, near, far) * (1 - mix) + far * mix
        return z

    def _correlated_noise(self, shape: tuple[int, int]) -> np.ndarray:
        """Unit-variance noise correlated over the matching window (a box filter of white
        noise, rescaled: the window's pixels share most of their error)."""
        white = self._gaussian(shape[0] * shape[1]).reshape(shape)
        k = self.window_px
        if k <= 1:
            return white
        smooth = cv2.blur(white, (k, k), borderType=cv2.BORDER_REFLECT)
        return smooth * np.float32(k)  # a k×k mean of unit noise has σ = 1/k

    def _device_distortion(self, shape: tuple[int, int]) -> np.ndarray:
        """The device's fixed low-frequency disparity error, unit amplitude (a coarse seeded
        grid, smoothly upsampled); the same for every frame of this device."""
        if self._distortion is None or self._distortion.shape != shape:
            coarse = np.random.default_rng(self._device_seed).uniform(-1, 1, (4, 5)).astype(np.float32)
            self._distortion = cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
            self._distortion /= max(float(np.abs(self._distortion).max()), 1e-6)
        return self._distortion


class TimeOfFlightSensor:
    def __init__(self, spec: TimeOfFlightSpec, *, seed: int) -> None:
        self.spec = spec
        self._rng = np.random.default_rng(seed)
        self._gaussian = GaussianPool(self._rng)
        self.offset_m = float(self._rng.uniform(-spec.offset_bound_m, spec.offset_bound_m))  # fixed per device

    def apply(self, depth_m: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        z = _clean(depth_m)
        s = self.spec
        valid = (z >= s.min_range_m) & (z <= s.max_range_m)
        if rgb is not None:  # the colour's brightness stands in for the surface's IR reflectance
            valid &= (
                cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY) >= 255 * s.min_reflectance
            )
        valid &= ~_edges(z, *_neighbours(z), threshold_m=0.1)  # mixed pixels: the ToF's own filter drops them
        out = (
            z
            + self.offset_m
            + self._gaussian(z.size).reshape(z.shape) * (np.float32(s.sigma_base_m) + np.float32(s.sigma_fraction) * z)
        )
        out += np.float32(s.multipath_m) * self.concavity(z)
        out[~valid] = 0.0
        return np.maximum(out, 0.0, out=out)

    @staticmethod
    def concavity(z: np.ndarray) -> np.ndarray:
        """0..1: how much a pixel sits in a concave corner (its neighbourhood is nearer than
        it, on average, by a few cm): light bounces off the walls around it and returns late."""
        around = cv2.blur(z, (15, 15), borderType=cv2.BORDER_REFLECT)
        return np.clip((z - around) / np.float32(0.05), 0.0, 1.0) * (z > 0)


def _clean(depth_m: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"expected an (H, W) float depth image, got {depth.shape} {depth.dtype}")
    z = depth.astype(np.float32)  # always a copy
    z[~np.isfinite(z) | (z < 0)] = 0.0
    return z


def _neighbours(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's nearest and farthest depth among itself and its 4-neighbours."""
    return cv2.erode(z, _CROSS), cv2.dilate(z, _CROSS)


def _edges(z: np.ndarray, near: np.ndarray, far: np.ndarray, *, threshold_m: float) -> np.ndarray:
    """Pixels whose depth jumps to a 4-neighbour by more than the threshold."""
    return ((far - z) > threshold_m) | ((z - near) > threshold_m)
