"""Normals of a stereo cloud's points from the depth image (RegistrationConfig.normals 'image').

Each point's normal is fitted to the in-band points of the flow stage's grid (every FlowConfig.stride-th
pixel of the depth image) in a small window around its pixel: the image already says which points are
neighbours, so no KD-tree search is needed. These normals only score the gate's point-to-plane RMSE;
where ICP runs, it runs on copies of the clouds with open3d's (labelgen.stages.registration).
"""

from __future__ import annotations

import cv2
import numpy as np

from labelgen.stages.registration_config import RegistrationConfig, normals_source


def grid_normals(
    points: np.ndarray, valid: np.ndarray, pixels: np.ndarray, width: int, stride: int, cfg: RegistrationConfig
) -> np.ndarray | None:
    """Unit normals (n, 3) of the cloud's points from the depth image (RegistrationConfig.normals
    'image'), None where open3d is to estimate them ('open3d', or 'voxel' sampling).

    points: (h, w, 3) m, the flow stage's grid (every stride-th pixel, NaN invalid); valid: (h, w) bool,
    the grid pixels inside the depth band (the cloud's own points); pixels: (n,) flat indices of the
    cloud's pixels in the input image of the given width. Each normal is fitted to the valid grid points
    in the (2 normal_window + 1)^2 window around the grid pixel nearest its own.
    """
    if normals_source(cfg) != "image":
        return None
    v, u = np.divmod(np.asarray(pixels, np.int64), width)
    h, w = valid.shape
    rows, cols = np.minimum((v + stride // 2) // stride, h - 1), np.minimum((u + stride // 2) // stride, w - 1)
    return window_normals(points, valid, rows, cols, cfg.normal_window)


def window_normals(points: np.ndarray, valid: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int):
    """(n, 3) unit normals at the pixels (rows, cols) of a (h, w, 3) point image: the direction of least
    variance of its valid points (valid: (h, w) bool) in the (2 radius + 1)^2 window around each pixel,
    from box sums of the points and their products (float64: the covariance is a small difference of
    large sums); (0, 0, 1), the camera's axis, where the window holds fewer than 3 valid points."""
    size = (2 * radius + 1, 2 * radius + 1)
    at = np.asarray(rows, np.int64) * points.shape[1] + cols  # flat: np.take in half the time of [rows, cols]

    def window_sum(image: np.ndarray) -> np.ndarray:
        return np.take(cv2.boxFilter(image, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT), at)

    mask = valid & np.isfinite(points[..., 2])
    x, y, z = (np.where(mask, points[..., k], 0.0).astype(np.float64, copy=False) for k in range(3))
    n = window_sum(mask.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        mx, my, mz = window_sum(x) / n, window_sum(y) / n, window_sum(z) / n
        cov = (
            window_sum(x * x) / n - mx * mx,
            window_sum(x * y) / n - mx * my,
            window_sum(x * z) / n - mx * mz,
            window_sum(y * y) / n - my * my,
            window_sum(y * z) / n - my * mz,
            window_sum(z * z) / n - mz * mz,
        )
    normals = smallest_eigenvectors(*cov)
    normals[~(n >= 3)] = (0.0, 0.0, 1.0)
    return normals


def smallest_eigenvectors(a, b, c, d, e, f) -> np.ndarray:
    """(n, 3) unit eigenvectors of the smallest eigenvalue of the symmetric matrices [[a b c] [b d e]
    [c e f]] ((n,) arrays each), in closed form: the eigenvalue by the trigonometric formula for 3x3
    symmetric matrices, the vector as the largest cross product of two rows of the matrix less that
    eigenvalue (a fraction of numpy's batched eigh's time). (0, 0, 1) where the rows are parallel (a
    degenerate or non-finite matrix)."""
    q = (a + d + f) / 3
    p = np.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2 * (b * b + c * c + e * e)) / 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        A, D, F, B, C, E = (a - q) / p, (d - q) / p, (f - q) / p, b / p, c / p, e / p
        half_det = (A * (D * F - E * E) - B * (B * F - E * C) + C * (B * E - D * C)) / 2
        smallest = q + 2 * p * np.cos(np.arccos(np.clip(half_det, -1, 1)) / 3 + 2 * np.pi / 3)
    smallest = np.where(p > 0, smallest, q)
    a, d, f = a - smallest, d - smallest, f - smallest
    best = nx = ny = nz = None
    for x, y, z in (  # rows (a b c), (b d e), (c e f): the cross product of each two
        (b * e - c * d, c * b - a * e, a * d - b * b),
        (b * f - c * e, c * c - a * f, a * e - b * c),
        (d * f - e * e, e * c - b * f, b * e - d * c),
    ):
        size = x * x + y * y + z * z
        if best is None:
            best, nx, ny, nz = size, x, y, z
            continue
        larger = size > best
        best = np.where(larger, size, best)
        nx, ny, nz = np.where(larger, x, nx), np.where(larger, y, ny), np.where(larger, z, nz)
    norm = np.sqrt(best)
    with np.errstate(divide="ignore", invalid="ignore"):
        normals = np.stack([nx / norm, ny / norm, nz / norm], axis=-1)
    normals[~(norm > 0)] = (0.0, 0.0, 1.0)
    return normals
