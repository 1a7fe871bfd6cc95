"""3D flow, the dynamic mask and the projected 2D flow (paper Sec. III-A, eqs. 6-7).

All functions are pure numpy. Frames: ``prev`` is frame t-1, ``cur`` frame t;
``T_prev_cur`` (4, 4) maps current-camera coordinates into the previous
camera (the Stereo-se3 of the pair). Pixel centres are integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.depth import pixel_rays
from labelgen.geometry import inv_T, linear, transform_points


@dataclass(frozen=True)
class FlowConfig:
    """Training resolution, the depth range that yields flow labels, and the dynamic-mask rule.

    A pixel is dynamic when its point, moved by the rigid motion, is further
    than ``dynamic_sigmas`` standard deviations from every measured point of
    frame t near its projection. The stereo uncertainty is anisotropic: along
    the viewing ray sigma = z^2 sigma_d / (f b) (disparity error
    ``disparity_sigma_px``), across it sigma = z sigma_px / f
    (``pixel_sigma_px``), each with a floor of ``sigma_floor_m``.
    """

    width: int = 640
    height: int = 192
    max_depth: float = 80.0  # m, pixels further away give no flow label
    dynamic_sigmas: float = 4.0
    disparity_sigma_px: float = 0.5
    pixel_sigma_px: float = 1.0
    sigma_floor_m: float = 0.03
    window: int = 1  # half size of the search window around the projection, grid px
    stride: int = 2  # the flow stage works on every stride-th pixel (labels are at ~half resolution)
    open_px: int = 2  # morphological opening radius that removes thin occlusion strips, px


def camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 points d K^-1 [u, v, 1] (eq. 2) of every pixel; NaN where depth is not finite."""
    rays = pixel_rays(K, depth.shape[1], depth.shape[0])
    z = np.where(np.isfinite(depth), depth, np.nan).astype(np.float64)
    return rays * z[..., None]


def rigid_flow_3d(points_prev: np.ndarray, T_prev_cur: np.ndarray) -> np.ndarray:
    """3D flow (eq. 6) of static points: X_cur - X_prev, (..., 3) in metres.

    points_prev: (..., 3) in the previous camera; X_cur = inv(T_prev_cur) X_prev
    is the same point in the current camera under the rigid motion.
    """
    T = inv_T(T_prev_cur)
    return transform_points(T, points_prev) - points_prev


def project_flow(points_prev: np.ndarray, flow_3d: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2D flow (eq. 7) of (H, W, 3) points moved by their 3D flow: ((H, W, 2) px, (H, W) bool in front of camera)."""
    h, w = points_prev.shape[:2]
    moved = points_prev + flow_3d
    z = moved[..., 2]
    front = np.isfinite(z) & (z > 1e-3)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = linear(K, moved)[..., :2] / z[..., None]
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
    return np.where(front[..., None], uv - grid, np.nan), front


def rigid_residual(
    points_prev: np.ndarray,
    T_prev_cur: np.ndarray,
    points_cur: np.ndarray,
    K: np.ndarray,
    baseline: float,
    cfg: FlowConfig,
) -> np.ndarray:
    """(H, W) normalised distance from each previous point, rigidly moved into frame t, to the
    nearest measured point of frame t within +-cfg.window px of its projection.

    The distance is split along and across the viewing ray and divided by the
    stereo standard deviations there (see FlowConfig). Only a measured point
    *behind* the prediction counts along the ray: one in front of it occludes
    the point, which says nothing about its motion. inf where nothing is
    measured near the projection or the point leaves the image.
    """
    h, w = points_prev.shape[:2]
    f = float(K[0, 0])
    best = np.full(h * w, np.inf, np.float32)
    flat_prev = points_prev.reshape(-1, 3)
    index = np.flatnonzero(np.isfinite(flat_prev[:, 2]))  # (N,) pixels with a point
    T = inv_T(T_prev_cur)
    moved = transform_points(T, flat_prev[index]).astype(np.float32)  # (N, 3) in camera t
    z = moved[:, 2]
    front = z > 1e-3
    index, moved, z = index[front], moved[front], z[front]
    uv = linear(K.astype(np.float32), moved)[:, :2] / z[:, None]
    ray = moved / np.linalg.norm(moved, axis=1, keepdims=True)
    sigma_par = cfg.sigma_floor_m + z**2 * np.float32(cfg.disparity_sigma_px / (f * baseline))
    sigma_perp = cfg.sigma_floor_m + z * np.float32(cfg.pixel_sigma_px / f)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    # frame t's points with a NaN row appended: out-of-image lookups read that row
    flat_cur = np.vstack([points_cur.reshape(-1, 3).astype(np.float32), np.full((1, 3), np.nan, np.float32)])
    inv_par2, inv_perp2 = 1.0 / sigma_par**2, 1.0 / sigma_perp**2
    best_sq = np.full(len(index), np.inf, np.float32)
    for du in range(-cfg.window, cfg.window + 1):
        for dv in range(-cfg.window, cfg.window + 1):
            uu, vv = u + du, v + dv
            lookup = np.where((uu >= 0) & (uu < w) & (vv >= 0) & (vv < h), vv * w + uu, h * w)
            diff = flat_cur[lookup] - moved  # (N, 3), NaN where nothing is measured
            along = np.einsum("nk,nk->n", diff, ray)
            across_sq = np.maximum(np.einsum("nk,nk->n", diff, diff) - along**2, 0.0)
            # a nearer measured point along the same ray is an occluder, not evidence of motion
            score_sq = np.maximum(along, 0.0) ** 2 * inv_par2 + across_sq * inv_perp2
            best_sq = np.fmin(best_sq, score_sq)  # fmin ignores the NaN of a missing point
    out = np.sqrt(best_sq)
    best[index] = out
    return best.reshape(h, w)


def dynamic_mask(residual: np.ndarray, cfg: FlowConfig) -> np.ndarray:
    """(H, W) bool: normalised residual above cfg.dynamic_sigmas, thin strips removed by opening.

    Pixels whose projection leaves frame t or lands where nothing is measured
    (residual inf) are not called dynamic.
    """
    mask = (np.isfinite(residual) & (residual > cfg.dynamic_sigmas)).astype(np.uint8)
    if cfg.open_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.open_px + 1, 2 * cfg.open_px + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    return mask.astype(bool)


def resize_labels(
    flow: np.ndarray,
    valid: np.ndarray,
    dynamic: np.ndarray,
    width: int,
    height: int,
    scale: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize full-resolution labels to (height, width).

    Flow vectors are averaged over the valid pixels under each target pixel
    (area resampling) and multiplied by scale (default: the size ratio; pass
    target size / input image size when flow is in input pixels on a
    sub-sampled grid); a target pixel is valid
    when at least half of its area is valid and it is not dynamic, dynamic when
    at least a quarter of its area is dynamic. Returns flow (height, width, 2) float32, valid and dynamic bool.
    """
    h, w = valid.shape
    sx, sy = (width / w, height / h) if scale is None else scale
    weight = valid.astype(np.float32)
    safe = np.where(valid[..., None], flow, 0.0).astype(np.float32)
    area = cv2.INTER_AREA
    num = cv2.resize(safe * weight[..., None], (width, height), interpolation=area)
    den = cv2.resize(weight, (width, height), interpolation=area)
    with np.errstate(divide="ignore", invalid="ignore"):
        small = num / den[..., None]
    small *= np.array([sx, sy], np.float32)
    valid_small = den >= 0.5
    dynamic_small = cv2.resize(dynamic.astype(np.float32), (width, height), interpolation=area) >= 0.25
    valid_small &= ~dynamic_small  # a label pixel touching a mover carries no flow
    small[~valid_small] = 0.0
    return small.astype(np.float32), valid_small, dynamic_small
