"""Initial guesses of T_prev_cur for ICP (see labelgen.stages.registration): identity, constant
velocity, the gyro's rotation, and PnP on tracked features.

Each strategy falls back to the next simpler one when its inputs are missing
or fail: pnp -> gyro -> constant-velocity (identity for the first pair).
Threads: OpenCV (the PnP guess) runs on ``cv2.setNumThreads``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from labelgen.core.geometry import inv_T
from labelgen.core.imu import integrate
from labelgen.errors import ConfigError
from labelgen.readers.base import ImuSamples


class PnpInputs(NamedTuple):
    """What the 'pnp' guess needs: left_prev, left_cur (H, W) or (H, W, 3) uint8 images,
    depth_prev (H, W) float z-depth of the previous left image (m, non-finite = none), K (3, 3)."""

    left_prev: np.ndarray
    left_cur: np.ndarray
    depth_prev: np.ndarray
    K: np.ndarray


def gyro_rotation(imu: ImuSamples | None, T_cam_imu: np.ndarray | None) -> np.ndarray | None:
    """R_prev_cur (3, 3) of the left camera from the gyro of one frame interval: R_ci R_imu R_ci^T.

    None when there is no IMU, no calibration, fewer than two samples, or the
    interval has a gap (imu.valid False).
    """
    if imu is None or T_cam_imu is None or not imu.valid or len(imu) < 2:
        return None
    t_s = (imu.t_ns - imu.t_ns[0]) * 1e-9
    zeros = np.zeros(3)
    R_imu, _, _ = integrate(t_s, imu.gyro, imu.accel, np.eye(3), zeros, zeros)  # R_imu(t-1)_imu(t)
    R_ci = T_cam_imu[:3, :3]
    return R_ci @ R_imu @ R_ci.T


# Tracking settings measured with bench/label_accuracy.py on the KITTI-like sequence (30 pairs, one core):
# 3000 corners, 21 px window, 4 levels: 0.55 cm / 0.0142 deg, 272 ms; 1500 / 15 px / 3: 0.50 cm / 0.0138 deg, 198 ms.
TRACK_CORNERS, TRACK_WINDOW, TRACK_LEVELS = 1500, 15, 3


def track_features(
    grey_prev: np.ndarray, grey_cur: np.ndarray, max_features: int = TRACK_CORNERS
) -> tuple[np.ndarray, np.ndarray]:
    """Shi-Tomasi corners of the previous image tracked into the current one by pyramidal Lucas-Kanade.

    grey_*: (H, W) uint8. Returns matched (n, 2) float64 pixel positions in
    the previous and current image; a track is kept when the backward track
    returns within 0.5 px and it stays inside the image.
    """
    corners = cv2.goodFeaturesToTrack(grey_prev, maxCorners=max_features, qualityLevel=0.01, minDistance=7, blockSize=7)
    if corners is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lk = {"winSize": (TRACK_WINDOW, TRACK_WINDOW), "maxLevel": TRACK_LEVELS}
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(grey_prev, grey_cur, corners, None, **lk)
    backward, ok_b, _ = cv2.calcOpticalFlowPyrLK(grey_cur, grey_prev, forward, None, **lk)
    uv_prev, uv_cur = corners[:, 0].astype(np.float64), forward[:, 0].astype(np.float64)  # (n, 1, 2) -> (n, 2)
    h, w = grey_prev.shape
    inside = (uv_cur >= 0).all(axis=1) & (uv_cur[:, 0] <= w - 1) & (uv_cur[:, 1] <= h - 1)
    keep = (ok_f[:, 0] == 1) & (ok_b[:, 0] == 1) & (np.linalg.norm(backward[:, 0] - corners[:, 0], axis=1) < 0.5)
    return uv_prev[keep & inside], uv_cur[keep & inside]


def pnp_guess(
    left_prev: np.ndarray, left_cur: np.ndarray, depth_prev: np.ndarray, K: np.ndarray, min_inliers: int = 30
) -> np.ndarray | None:
    """T_prev_cur (4, 4) from tracked features: 3D points from depth_prev, PnP-RANSAC in the current image.

    left_*: (H, W) or (H, W, 3) uint8 rectified left images; depth_prev:
    (H, W) z-depth in m (non-finite = no depth; pass it banded); K: (3, 3).
    RANSAC at 2 px, then Levenberg-Marquardt on the inliers. Returns None
    with fewer than min_inliers inliers.
    """
    uv_prev, uv_cur = track_features(_grey(left_prev), _grey(left_cur))
    cols, rows = np.round(uv_prev).astype(int).T
    z = depth_prev[rows, cols].astype(np.float64)
    keep = np.isfinite(z) & (z > 0)
    if keep.sum() < max(min_inliers, 6):
        return None
    rays = np.column_stack([uv_prev[keep], np.ones(keep.sum())]) @ np.linalg.inv(K).T
    points_prev, uv_cur = rays * z[keep, None], uv_cur[keep]  # (n, 3) in the previous camera frame, (n, 2)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points_prev, uv_cur, K, None, iterationsCount=300, reprojectionError=2.0, confidence=0.999
    )
    if not ok or inliers is None or len(inliers) < min_inliers:
        return None
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(points_prev[idx], uv_cur[idx], K, None, rvec, tvec)
    T_cur_prev = np.eye(4)
    T_cur_prev[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cur_prev[:3, 3] = tvec.ravel()
    return inv_T(T_cur_prev)


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _identity(previous_T, imu, T_cam_imu, pnp) -> np.ndarray:
    return np.eye(4)


def _constant_velocity(previous_T, imu, T_cam_imu, pnp) -> np.ndarray:
    return np.eye(4) if previous_T is None else np.array(previous_T, dtype=np.float64)


def _gyro(previous_T, imu, T_cam_imu, pnp) -> np.ndarray:
    T = _constant_velocity(previous_T, imu, T_cam_imu, pnp)
    R = gyro_rotation(imu, T_cam_imu)
    if R is not None:
        T[:3, :3] = R
    return T


def _pnp(previous_T, imu, T_cam_imu, pnp) -> np.ndarray:
    T = pnp_guess(*pnp) if pnp is not None else None
    return T if T is not None else _gyro(previous_T, imu, T_cam_imu, pnp)


# Each strategy falls back to the next simpler one when its inputs are missing or fail:
# pnp -> gyro -> constant-velocity (identity for the first pair).
GUESSES: dict[str, Callable[..., np.ndarray]] = {
    "identity": _identity,
    "constant-velocity": _constant_velocity,
    "gyro": _gyro,
    "pnp": _pnp,
}


def initial_guess(
    strategy: str,
    previous_T: np.ndarray | None = None,
    imu: ImuSamples | None = None,
    T_cam_imu: np.ndarray | None = None,
    pnp: PnpInputs | None = None,
) -> np.ndarray:
    """Initial T_prev_cur (4, 4) float64 for ICP.

    strategy: a GUESSES key. previous_T: the previous pair's T_prev_cur (None
    for the first pair). imu: samples of this interval in the IMU frame;
    T_cam_imu (4, 4) maps IMU to camera. pnp: images and depth for pnp_guess.
    'gyro' takes the rotation from the gyro and the translation from constant
    velocity; 'pnp' falls back to 'gyro' when PnP finds too few inliers.
    """
    return guess_strategy(strategy)(previous_T, imu, T_cam_imu, pnp)


def guess_strategy(name: str) -> Callable[..., np.ndarray]:
    """The GUESSES entry called name; an unknown name lists the valid ones."""
    try:
        return GUESSES[name]
    except KeyError:
        raise ConfigError(f"unknown initial-guess strategy '{name}'; expected one of: {', '.join(GUESSES)}") from None
