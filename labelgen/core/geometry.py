"""Rigid-body helpers shared by readers, the synthetic world and the label stages.

Conventions: ``T_a_b`` is a (4, 4) float64 homogeneous transform that maps
coordinates in frame b to frame a (``x_a = T_a_b @ x_b``); so ``T_world_cam``
is the pose of the camera in the world. Quaternions are scalar-last
``[x, y, z, w]`` unless a name says otherwise (EuRoC stores ``w`` first).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) float64 transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (..., 4, 4) without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """Pose of b in a: ``T_a_b = inv(T_world_a) @ T_world_b``."""
    return inv_T(T_world_a) @ T_world_b


def chain(steps: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """Poses from relative ones: steps T_{k-1,k} (M, 4, 4) -> (M + 1, 4, 4) T_{0,k} = T_{0,k-1} @ T_{k-1,k},
    chained left to right from T_{0,0} = first (default the identity)."""
    poses = np.empty((len(steps) + 1, 4, 4))
    poses[0] = np.eye(4) if first is None else first
    for k, T in enumerate(steps):
        poses[k + 1] = poses[k] @ T
    return poses


def linear(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """M @ x for every (..., 3) vector x, i.e. ``x @ M.T`` (M: (3, 3)), in the dtype numpy would give.

    Written with cv2.transform: on (N, 3) point arrays it is about 5x faster than matmul and 20x
    faster than einsum (bench/profile_labelling.py; the label stages transform ~10 grids of 10^5
    points per pair).
    """
    dtype = np.result_type(M, x)
    x = np.asarray(x)
    if x.shape[-1:] != (3,) or np.shape(M) != (3, 3) or dtype not in (np.float32, np.float64) or x.size == 0:
        return np.asarray(x, dtype) @ np.asarray(M, dtype).T
    import cv2  # here, not at the top: the shards import this module and read without OpenCV

    flat = np.ascontiguousarray(x, dtype).reshape(-1, 1, 3)
    return cv2.transform(flat, np.asarray(M, np.float64)).reshape(x.shape)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) T to points (..., 3)."""
    return linear(T[:3, :3], points) + T[:3, 3]


@functools.lru_cache(maxsize=4)
def pixel_grid(h: int, w: int) -> np.ndarray:
    """(h, w, 2) float32 [u, v] of every pixel of an h x w image, read-only (made once per size)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    grid = np.stack([u, v], axis=-1)
    grid.flags.writeable = False
    return grid


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when T is a proper rigid transform: orthonormal R with det +1, last row 0 0 0 1."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
    )


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a (3, 3) rotation in degrees, robust near 0 and 180."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def interpolate_poses(t_query: np.ndarray, t_keys: np.ndarray, T_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate poses: linear in translation, slerp in rotation.

    t_query: (M,) times; t_keys: (N,) strictly increasing times (same unit);
    T_keys: (N, 4, 4). Returns (M, 4, 4) poses and an (M,) bool mask that is
    False where a query lies outside [t_keys[0], t_keys[-1]] (those poses are NaN).
    """
    t_query = np.asarray(t_query, dtype=np.float64)
    inside = (t_query >= t_keys[0]) & (t_query <= t_keys[-1])
    out = np.full((len(t_query), 4, 4), np.nan)
    if inside.any():
        slerp = Slerp(t_keys, Rotation.from_matrix(T_keys[:, :3, :3]))
        tq = t_query[inside]
        out[inside] = np.eye(4)
        out[inside, :3, :3] = slerp(tq).as_matrix()
        for k in range(3):
            out[inside, k, 3] = np.interp(tq, t_keys, T_keys[:, k, 3])
    return out, inside


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative path length (m) along the camera centres."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])
