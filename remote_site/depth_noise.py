"""Kinect-like noise for simulated depth images (metres along the optical axis, 0 = invalid).

Model: axial gaussian noise growing with the square of depth, fixed quantisation, a valid
range, and random dropout at depth discontinuities (where structured-light sensors lose
the pattern). Vectorised numpy and OpenCV morphology, no per-pixel Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_POOL_SIZE = 1 << 21  # gaussian samples drawn once per DepthNoise (8 MB); > 1280x720 pixels


class GaussianPool:
    """Standard-normal float32 values, fast: fresh draws cost ~3 ms per 640x480 frame, most
    of a noise model's budget; instead take a window at a random offset, with a random
    sign, from a pool drawn once. Each value is still exactly N(0, 1) and the field changes
    every call; only the pool is reused."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._pool: np.ndarray | None = None

    def __call__(self, n: int) -> np.ndarray:
        """n values (a new array)."""
        if n > _POOL_SIZE:
            return self._rng.standard_normal(n, dtype=np.float32)
        if self._pool is None:
            self._pool = self._rng.standard_normal(_POOL_SIZE, dtype=np.float32)
        start = int(self._rng.integers(0, _POOL_SIZE - n + 1))
        sign = np.float32(1.0 if self._rng.random() < 0.5 else -1.0)
        return self._pool[start : start + n] * sign


@dataclass(frozen=True)
class DepthNoiseConfig:
    enabled: bool = True
    sigma_at_1m_m: float = 0.0015  # std of the noise at 1 m; scales with depth^2
    quantisation_m: float = 0.001  # 0 disables quantisation
    min_range_m: float = 0.3
    max_range_m: float = 6.0
    edge_dropout_threshold_m: float = 0.05  # a depth jump to a 4-neighbour above this is an edge
    edge_dropout_probability: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "enabled" and not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"{f.name} must be finite, got {getattr(self, f.name)!r}")
        if self.sigma_at_1m_m < 0 or self.quantisation_m < 0:
            raise ValueError("sigma_at_1m_m and quantisation_m must be >= 0")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"need 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        if self.edge_dropout_threshold_m <= 0:
            raise ValueError("edge_dropout_threshold_m must be > 0")
        if not 0 <= self.edge_dropout_probability <= 1:
            raise ValueError("edge_dropout_probability must be in [0, 1]")


class DepthNoise:
    """Applies ``DepthNoiseConfig`` to depth images; seeded so a run repeats exactly."""

    def __init__(self, config: DepthNoiseConfig, seed: int) -> None:
        self._config = config
        self._rng = np.random.default_rng(seed)
        self._gaussian = GaussianPool(self._rng)

    @property
    def config(self) -> DepthNoiseConfig:
        return self._config

    def apply(self, depth_m: np.ndarray) -> np.ndarray:
        """Return a new float32 noisy copy of an (H, W) depth image; 0 marks invalid pixels."""
        depth = np.asarray(depth_m)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"expected an (H, W) float depth image, got {depth.shape} {depth.dtype}")
        z = depth.astype(np.float32)  # always a copy
        z[~np.isfinite(z)] = 0.0
        c = self._config
        if not c.enabled or z.size == 0:
            return z

        # Edges on the clean image: the largest jump to a 4-neighbour exceeds the threshold.
        # Grey dilation/erosion with a cross gives that max/min in one fast pass; invalid
        # pixels count as 0, so silhouettes against nothing are edges too.
        up = cv2.dilate(z, _CROSS)
        up -= z
        down = cv2.erode(z, _CROSS)
        np.subtract(z, down, out=down)
        edge = (up > c.edge_dropout_threshold_m) | (down > c.edge_dropout_threshold_m)

        # Range is judged on the true depth; it also rejects invalid 0.
        keep = (z >= c.min_range_m) & (z <= c.max_range_m)
        edge_idx = np.flatnonzero(edge & keep)
        keep.reshape(-1)[edge_idx[self._rng.random(edge_idx.size) < c.edge_dropout_probability]] = False

        zk = z[keep]
        noise = self._gaussian(zk.size)
        noise *= np.float32(c.sigma_at_1m_m)
        noise *= zk
        noise *= zk
        zk += noise
        if c.quantisation_m > 0:
            q = np.float32(c.quantisation_m)
            zk /= q
            np.round(zk, out=zk)
            zk *= q
        np.maximum(zk, 0.0, out=zk)  # huge noise must not produce negative depth
        out = np.zeros_like(z)
        out[keep] = zk
        return out
