"""Depth band and back-projection (paper Sec. III-A, eqs. 1-2).

d = f b / q (eq. 1); only d1 < d < d2 is kept; c = d K^-1 [x, y, 1]^T (eq. 2).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from labelgen.core import configtree
from labelgen.core.geometry import linear

# Per-dataset depth bands in metres (d1, d2), chosen by bench/label_accuracy.py.
DEPTH_BANDS: dict[str, tuple[float, float]] = {
    "kitti": (2.0, 30.0),
    "euroc": (0.3, 8.0),
}


@dataclass(frozen=True)
class DepthBand:
    """Keep d1 < d < d2 (m)."""

    d_min: float
    d_max: float

    def __post_init__(self) -> None:
        configtree.validate(self)  # also on its own: band_mask takes a band directly

    def problems(self) -> list[str]:
        """What is wrong with this band (empty list: nothing)."""
        return band_problems(self.d_min, self.d_max)


def band_problems(d_min: float, d_max: float) -> list[str]:
    """The band rule, 0 <= d_min < d_max (m), for a band not yet built (LabelConfig.band)."""
    if 0.0 <= d_min < d_max:
        return []
    return [f"depth band needs 0 <= d_min < d_max, found {d_min}, {d_max}"]


def disparity_to_depth(disparity: np.ndarray, f: float, baseline: float) -> np.ndarray:
    """Eq. 1: (H, W) disparity (px, <= 0 or non-finite = invalid) -> (H, W) float32 depth (m), inf where invalid."""
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) & (disparity > 0)
    depth = np.full(disparity.shape, np.inf, np.float32)
    return np.divide(np.float32(f * baseline), disparity, out=depth, where=valid)


def band_mask(depth: np.ndarray, band: DepthBand) -> np.ndarray:
    """(H, W) bool: finite depth strictly inside (d_min, d_max)."""
    return np.isfinite(depth) & (depth > band.d_min) & (depth < band.d_max)


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) float64 rays K^-1 [u, v, 1] with pixel centres at integer coordinates (z = 1); read-only,
    shared by the calls with the same K and size (every frame of a sequence)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) intrinsics matrix, found shape {K.shape}")
    return _rays(K.tobytes(), width, height)


@functools.lru_cache(maxsize=8)
def _rays(K_bytes: bytes, width: int, height: int) -> np.ndarray:
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = linear(np.linalg.inv(K), np.stack([u, v, np.ones_like(u)], axis=-1))
    rays.flags.writeable = False
    return rays


def back_project(depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2: points (N, 3) float64 in the camera frame (m) of the masked pixels, and their (N,) flat indices."""
    index = np.flatnonzero(mask)
    h, w = depth.shape
    v, u = np.divmod(index, w)
    z = depth.reshape(-1)[index].astype(np.float64)
    Kinv = np.linalg.inv(K)
    rays = linear(Kinv, np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64))
    return rays * z[:, None], index


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in a camera frame -> pixels (N, 2) float64 and depths (N,)."""
    z = points[:, 2]
    uv = linear(K, points)[:, :2] / z[:, None]
    return uv, z
