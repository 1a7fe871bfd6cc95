"""SE(3) exponential and logarithm in the project's one convention (numpy).

Convention: ``se3 = [omega, rho]`` (6,), rotation first as in the paper's
Stereo-se3 ``[omega, upsilon]``: ``omega`` is the rotation vector (axis *
angle, rad) and ``rho`` the se(3) translation part, so that
``T = expm([[hat(omega), rho], [0, 0]])`` and ``t = V(omega) @ rho`` (not
``rho = t``). This equals scipy's ``RigidTransform`` exponential
coordinates ``[rx, ry, rz, vx, vy, vz]`` (tested). The trainer's torch
version follows the same order.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrices, hat(w) @ x == cross(w, x)."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros((*w.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A = sin/theta, B = (1-cos)/theta^2, C = (1-A)/theta^2, with Taylor series near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta**2
    A = np.where(small, 1 - t2 / 6 + t2**2 / 120, np.sin(t) / t)
    B = np.where(small, 0.5 - t2 / 24 + t2**2 / 720, (1 - np.cos(t)) / t**2)
    C = np.where(small, 1 / 6 - t2 / 120 + t2**2 / 5040, (1 - np.sin(t) / t) / t**2)
    return A, B, C


def exp(xi: np.ndarray) -> np.ndarray:
    """se3 (..., 6) [omega, rho] -> T (..., 4, 4) float64."""
    xi = np.asarray(xi, dtype=np.float64)
    w, rho = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    A, B, C = (c[..., None, None] for c in _coefficients(theta))
    W = hat(w)
    W2 = W @ W
    eye = np.eye(3)
    T = np.zeros((*xi.shape[:-1], 4, 4))
    T[..., :3, :3] = eye + A * W + B * W2
    T[..., :3, 3] = np.einsum("...ij,...j->...i", eye + B * W + C * W2, rho)
    T[..., 3, 3] = 1.0
    return T


def log(T: np.ndarray) -> np.ndarray:
    """T (..., 4, 4) -> se3 (..., 6) [omega, rho]; rotation angles in [0, pi]."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    A, B, _ = _coefficients(theta)
    near_pi = theta > np.pi - 1e-3
    w = skew / (2 * np.where(near_pi, 1.0, A))[..., None]
    if np.any(near_pi):
        w = np.where(near_pi[..., None], _log_near_pi(R, theta), w)
    W = hat(w)
    th = theta[..., None, None]
    half = np.where(th < _EPS, 1.0, th)
    D = np.where(th < 1e-4, 1 / 12 + th**2 / 720, (1 - A[..., None, None] / (2 * B[..., None, None])) / half**2)
    V_inv = np.eye(3) - 0.5 * W + D * (W @ W)
    rho = np.einsum("...ij,...j->...i", V_inv, t)
    return np.concatenate([w, rho], axis=-1)


def _log_near_pi(R: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotation vector for angles near pi, from the symmetric part of R (sign from the skew part)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()
