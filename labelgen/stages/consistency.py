"""The rigid consistency check between two frames: which points move rigidly (paper Sec. III-A).

Each point of frame a, moved by the registered motion into frame b, is compared with what frame b
measures at its projection, in units of the stereo uncertainty there (FlowConfig's sigmas); where b
measures something nearer, :func:`nearer_split` tells a static occluder from a mover. The masks built
on these checks are in labelgen.stages.movers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from labelgen.core.geometry import linear, pixel_grid

if TYPE_CHECKING:
    from labelgen.stages.flow import FlowConfig


@dataclass(frozen=True)
class Consistency:
    """How well each point of frame a, rigidly moved into frame b, meets frame b's measurement.

    score: (h, w) float32 normalised distance (see FlowConfig), inf where a has no point or
    b measures nothing at the projection; nearer: (h, w) bool, b measures a point clearly in
    front of the prediction (an occluder, or something that came closer); target: (h, w)
    int64 flat index of the b pixel nearest the projection (-1 where none); flow: (h, w, 2)
    float32 rigid flow from a to b in grid px (eq. 7 for the static scene), NaN where a has no
    point, the moved point is behind b's camera or the pixel was not evaluated.
    """

    score: np.ndarray
    nearer: np.ndarray
    target: np.ndarray
    flow: np.ndarray


def rigid_consistency(
    points_a: np.ndarray,
    T_b_a: np.ndarray,
    points_b: np.ndarray,
    K: np.ndarray,
    baseline: float,
    cfg: FlowConfig,
    only: np.ndarray | None = None,
) -> Consistency:
    """Compare frame a's points (h, w, 3), moved by T_b_a (4, 4) into frame b, with b's points (h, w, 3;
    float32 ones, GridFrame.points32, are used as they are).

    b's surface is sampled bilinearly at the sub-pixel projection (nearest pixel where the
    four neighbours are not all measured). The 3D difference is split along and across the
    viewing ray and divided by the stereo standard deviations there. K: (3, 3) of the grid.
    only: flat indices of the a pixels to evaluate (the others get score inf), default all.
    """
    h, w = points_a.shape[:2]
    f = float(K[0, 0])
    flat_a = points_a.reshape(-1, 3)
    chosen = flat_a if only is None else flat_a[only]
    # (N, 3) in camera b, NaN where a has none: one cv2.transform of [R | t] in float64 (transform_points
    # adds t in numpy: 1.6 against 0.3 ms on 10^5 points; it differs in the last bit of float64 only)
    moved = cv2.transform(chosen.reshape(-1, 1, 3), np.ascontiguousarray(T_b_a[:3], np.float64))
    moved = moved.reshape(-1, 3).astype(np.float32)
    # the arithmetic below on contiguous components: numpy is slow on strided columns and on a broadcast
    # last axis (uv = xy / z[:, None] cost 1.2 ms of 10^5 points, u and v apart 0.13 ms), same results
    mx, my, z = np.ascontiguousarray(moved.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = linear(K.astype(np.float32), moved)
        u, v = projected[:, 0] / z, projected[:, 1] / z
        front = z > 1e-3
        seen = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    flow = _rigid_flow(u, v, front, h, w, only)
    unseen = np.flatnonzero(~seen)
    u[unseen], v[unseen] = -1.0, -1.0  # sampled as nothing (the border), marked unseen below
    sample, nearest = _sample_points(points_b.astype(np.float32, copy=False), u, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx, dy, dz = sample[:, 0] - mx, sample[:, 1] - my, sample[:, 2] - z
        along = (dx * mx + dy * my + dz * z) / np.sqrt(mx * mx + my * my + z * z)
        across = np.sqrt(np.maximum(dx * dx + dy * dy + dz * dz - along**2, 0.0))
        sigma_par = cfg.sigma_floor_m + z**2 * np.float32(cfg.disparity_sigma_px / (f * baseline))
        sigma_perp = cfg.sigma_floor_m + z * np.float32(cfg.pixel_sigma_px / f)
        s = np.hypot(along / sigma_par, across / sigma_perp)
        measured = seen & np.isfinite(s)
        nearer_here = measured & (along < -cfg.dynamic_sigmas * sigma_par)
    if only is None:  # every pixel evaluated: no scatter
        score = np.where(measured, s, np.float32(np.inf))
        nearer, target = nearer_here, np.where(seen, nearest, -1)
    else:
        index = np.asarray(only, np.int64)
        score = np.full(h * w, np.inf, np.float32)
        nearer = np.zeros(h * w, bool)
        target = np.full(h * w, -1, np.int64)
        score[index[measured]] = s[measured]
        nearer[index] = nearer_here
        target[index[seen]] = nearest[seen]
    return Consistency(score.reshape(h, w), nearer.reshape(h, w), target.reshape(h, w), flow)


def _rigid_flow(u: np.ndarray, v: np.ndarray, front: np.ndarray, h: int, w: int, only: np.ndarray | None) -> np.ndarray:
    """(h, w, 2) float32 flow (u, v) - pixel of the evaluated pixels (all, or the flat indices only) whose
    moved point is in front of the camera (front), NaN elsewhere. u, v: (N,) float32 projections."""
    grid = pixel_grid(h, w).reshape(-1, 2)
    if only is None:
        flow = np.empty((h * w, 2), np.float32)
        np.subtract(u, grid[:, 0], out=flow[:, 0])
        np.subtract(v, grid[:, 1], out=flow[:, 1])
        flow[np.flatnonzero(~front)] = np.nan  # (indices: a boolean mask over rows of 2 costs twice as much)
        return flow.reshape(h, w, 2)
    flow = np.full((h * w, 2), np.nan, np.float32)
    index = np.asarray(only, np.int64)
    flow[index, 0] = u - grid[index, 0]
    flow[index, 1] = v - grid[index, 1]
    flow[index[~front]] = np.nan
    return flow.reshape(h, w, 2)


_REMAP_COLS = 1024


def _sample_points(points: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (N, 3) of a (h, w, 3) float32 point grid at the (N,) positions u, v (finite), and
    the flat index (N,) of the nearest pixel (-1 outside the grid); where a neighbour is unmeasured the
    nearest pixel's point is used, NaN outside. Bilinear weights are OpenCV's (cv2.remap, steps of 1/32 px)."""
    h, w = points.shape[:2]
    n = len(u)
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    rows = -(-n // _REMAP_COLS)  # cv2.remap wants fewer than 2^15 rows and columns: sample in a block
    maps = np.full((rows * _REMAP_COLS, 2), -1.0, np.float32)
    maps[:n, 0], maps[:n, 1] = u, v
    nan = (float("nan"),) * 3
    block = maps.reshape(rows, _REMAP_COLS, 2)
    bilinear = cv2.remap(points, block, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=nan)
    bilinear = bilinear.reshape(-1, 3)[:n]
    col, row = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    nearest = np.where(inside, row * w + col, -1)
    fix = np.flatnonzero(~np.isfinite(bilinear[:, 0] + bilinear[:, 1] + bilinear[:, 2]) & inside)  # any not finite
    bilinear[fix] = points.reshape(-1, 3)[nearest[fix]]
    return bilinear, nearest


def occluder_pixels(forward: Consistency) -> np.ndarray:
    """Flat indices of the frame-t pixels that measure something nearer than a moved t-1 point:
    the only ones whose own consistency dynamic_mask needs (pass them as ``only``)."""
    return np.unique(forward.target[forward.nearer & (forward.target >= 0)])


def nearer_split(forward: Consistency, backward: Consistency, cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where frame b measures something nearer than frame a's moved point, (occluded, hidden) (h, w) bool
    over frame a: the nearer thing is itself static (its backward score is at most cfg.dynamic_sigmas), so
    the point is merely occluded; or it is not: a mover hides the point in b, or the point came closer.
    forward, backward as for dynamic_mask."""
    static_b = (backward.score <= cfg.dynamic_sigmas).reshape(-1)
    target = forward.target.reshape(-1)
    nearer = forward.nearer.reshape(-1) & (target >= 0)
    static_there = np.take(static_b, np.maximum(target, 0))  # (take: half the time of indexing)
    shape = forward.score.shape
    return (nearer & static_there).reshape(shape), (nearer & ~static_there).reshape(shape)


def hidden_by_mover(forward: Consistency, backward: Consistency, cfg: FlowConfig) -> np.ndarray:
    """(h, w) bool over frame a: frame b measures something nearer than the moved point that is not
    itself static (its backward score exceeds cfg.dynamic_sigmas): a mover hides the point in b, or the
    point came closer; dynamic_mask counts these as dynamic. forward, backward as for dynamic_mask."""
    return nearer_split(forward, backward, cfg)[1]
