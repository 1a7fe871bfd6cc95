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

from labelgen.core.geometry import inv_T, pixel_grid
from labelgen.core.imu import integrate
from labelgen.errors import ConfigError
from labelgen.readers.base import ImuSamples


class PnpInputs(NamedTuple):
    """What the 'pnp' guess needs: left_prev, left_cur (H, W) or (H, W, 3) uint8 images,
    depth_prev (H, W) float z-depth of the previous left image (m, non-finite = none), K (3, 3);
    near_depth: m, the inliers nearer than this are the ones that fix the scale
    (PnpSolution.near_inliers); guided_below: track a second time, through the first solution's
    warp, when the first pass has fewer near inliers than this (pnp_solve; 0 = never)."""

    left_prev: np.ndarray
    left_cur: np.ndarray
    depth_prev: np.ndarray
    K: np.ndarray
    near_depth: float = 30.0
    guided_below: int = 100


class PnpSolution(NamedTuple):
    """T_prev_cur (4, 4) from PnP; inliers: RANSAC inliers; near_inliers: those with depth below
    PnpInputs.near_depth. Stereo depth error grows with z^2, so the scale of the translation rests on
    the near inliers: far points fix the rotation but hardly the length of the step."""

    T: np.ndarray
    inliers: int
    near_inliers: int


class Guess(NamedTuple):
    """An initial T_prev_cur (4, 4) and, when it came from PnP, the solution behind it (else None)."""

    T: np.ndarray
    pnp: PnpSolution | None = None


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
# A smaller window (11 px: tracking 57 % cheaper) lowered the per-pair errors on 40 pairs each of a street,
# the highway and real KITTI 06, but raised the chained drift of the 300-frame benchmark streets (t_rel
# 0.259 -> 0.316 %, highway 1.10 -> 1.30 %) and the EuRoC-like error by 8 %; 13 px raised the street's to
# 0.321 %, and 15 px with 20 iterations to 0.03 px (tracking 17 % cheaper) the highway's to 1.17 %. So the
# tracking stays as it was (bench/label_accuracy.py; the rule: no figure more than 5 % worse).
TRACK_CORNERS, TRACK_WINDOW, TRACK_LEVELS = 1500, 15, 3


def track_features(
    grey_prev: np.ndarray,
    grey_cur: np.ndarray,
    max_features: int = TRACK_CORNERS,
    corners: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Shi-Tomasi corners of the previous image tracked into the current one by pyramidal Lucas-Kanade.

    grey_*: (H, W) uint8; corners: (n, 2) float32 corners to track (default: detect up to
    max_features). Returns matched (m, 2) float64 pixel positions in the previous and current
    image; a track is kept when the backward track returns within 0.5 px and it stays inside the image.
    """
    if corners is None:
        corners = detect_corners(grey_prev, max_features)
    if len(corners) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    start = corners.reshape(-1, 1, 2).astype(np.float32)
    lk = {"winSize": (TRACK_WINDOW, TRACK_WINDOW), "maxLevel": TRACK_LEVELS}
    forward, ok_f = _lucas_kanade(grey_prev, grey_cur, start, lk)
    h, w = grey_prev.shape
    uv_cur = forward[:, 0]  # (n, 1, 2) -> (n, 2)
    inside = (uv_cur >= 0).all(axis=1) & (uv_cur[:, 0] <= w - 1) & (uv_cur[:, 1] <= h - 1)
    # Lucas-Kanade tracks each point on its own: the backward pass of the forward failures could only
    # drop them again
    tracked = np.flatnonzero((ok_f[:, 0] == 1) & inside)
    if len(tracked) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    backward, ok_b = _lucas_kanade(grey_cur, grey_prev, forward[tracked], lk)
    back = (ok_b[:, 0] == 1) & (np.linalg.norm(backward[:, 0] - start[tracked, 0], axis=1) < 0.5)
    keep = tracked[back]
    return start[keep, 0].astype(np.float64), uv_cur[keep].astype(np.float64)


def _lucas_kanade(
    grey_a: np.ndarray, grey_b: np.ndarray, points: np.ndarray, lk: dict
) -> tuple[np.ndarray, np.ndarray]:
    """cv2.calcOpticalFlowPyrLK of points (n, 1, 2) float32 from grey_a into grey_b: their tracked positions
    (n, 1, 2) and status (n, 1), in the order given, to the bit those of the plain call, in 0.93 of its
    time over 98 KITTI-size pairs (tracks and shards the same):

    * each point is tracked on its own, so OpenCV gets them in image-row order: its window reads then stay
      within a few rows of the pyramid and its gradients (the finest level's 1.8 MB do not fit a 1 MB
      cache; goodFeaturesToTrack returns the corners by strength, scattered over the image): 5 %;
    * OPTFLOW_LK_GET_MIN_EIGENVALS: OpenCV then skips the pass that computes each track's error, which
      nothing here reads (8 %). That pass also fails a track whose window ends wholly outside the
      image; the same test is made here in numpy, so the status is what the plain call returns.
    """
    order = np.argsort(points[:, 0, 1], kind="stable")
    start = np.ascontiguousarray(points[order])
    moved, ok, _ = cv2.calcOpticalFlowPyrLK(grey_a, grey_b, start, None, flags=cv2.OPTFLOW_LK_GET_MIN_EIGENVALS, **lk)
    win_w, win_h = lk["winSize"]
    h, w = grey_b.shape[:2]
    corner = np.floor(moved[:, 0] - np.float32([(win_w - 1) * 0.5, (win_h - 1) * 0.5]))  # window's top left
    with np.errstate(invalid="ignore"):  # NaN: OpenCV's cvFloor makes it INT_MIN, outside
        inside = (corner[:, 0] >= -win_w) & (corner[:, 0] < w) & (corner[:, 1] >= -win_h) & (corner[:, 1] < h)
    ok[~inside] = 0
    tracked, status = np.empty_like(moved), np.empty_like(ok)
    tracked[order], status[order] = moved, ok
    return tracked, status


def detect_corners(grey: np.ndarray, max_features: int = TRACK_CORNERS) -> np.ndarray:
    """(n, 2) float32 Shi-Tomasi corners of a (H, W) uint8 image."""
    corners = cv2.goodFeaturesToTrack(grey, maxCorners=max_features, qualityLevel=0.01, minDistance=7, blockSize=7)
    return np.zeros((0, 2), np.float32) if corners is None else corners[:, 0]


FAR_DEPTH = 1000.0  # m, depth given to pixels without stereo depth when warping (about a pure rotation)


def warp_maps(depth_prev: np.ndarray, K: np.ndarray, T_prev_cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where every pixel of the previous image lands in the current one under T_prev_cur, from its
    depth (H, W) m (non-finite: FAR_DEPTH): (H, W) float32 x and y maps for cv2.remap, -1 behind the camera."""
    h, w = depth_prev.shape
    z = np.where(np.isfinite(depth_prev) & (depth_prev > 0), depth_prev, FAR_DEPTH).astype(np.float32)
    T = inv_T(T_prev_cur).astype(np.float32)
    M = K.astype(np.float32) @ T[:3, :3] @ np.linalg.inv(K).astype(np.float32)  # rotation part, pixel frame
    m = K.astype(np.float32) @ T[:3, 3]
    grid = pixel_grid(h, w)
    u, v = grid[..., 0], grid[..., 1]
    x = M[0, 0] * u + M[0, 1] * v + M[0, 2] + m[0] / z
    y = M[1, 0] * u + M[1, 1] * v + M[1, 2] + m[1] / z
    s = M[2, 0] * u + M[2, 1] * v + M[2, 2] + m[2] / z
    ahead = s > 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ahead, x / s, -1.0).astype(np.float32), np.where(ahead, y / s, -1.0).astype(np.float32)


def track_warped(
    grey_prev: np.ndarray, grey_cur: np.ndarray, corners: np.ndarray, maps: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Track corners (n, 2) of the previous image into the current one through a predicted warp.

    The current image is resampled into the previous view with maps (warp_maps), so Lucas-Kanade
    only has to find the prediction's residual, free of the scale change and the 100+ px motion of
    near features at speed; each tracked position is then mapped into the current image. Returns
    matched (m, 2) float64 pixels in the previous and current image.
    """
    warped = cv2.remap(grey_cur, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    uv_prev, uv_warped = track_features(grey_prev, warped, corners=corners)
    if len(uv_prev) == 0:
        return uv_prev, uv_warped
    at = uv_warped.astype(np.float32).reshape(-1, 1, 2)
    x = cv2.remap(maps[0], at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderValue=-1.0)[:, 0]
    y = cv2.remap(maps[1], at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderValue=-1.0)[:, 0]
    uv_cur = np.column_stack([x, y]).astype(np.float64)
    h, w = grey_cur.shape
    inside = (uv_cur >= 0).all(axis=1) & (uv_cur[:, 0] <= w - 1) & (uv_cur[:, 1] <= h - 1)
    return uv_prev[inside], uv_cur[inside]


def pnp_guess(
    left_prev: np.ndarray, left_cur: np.ndarray, depth_prev: np.ndarray, K: np.ndarray, min_inliers: int = 30
) -> np.ndarray | None:
    """T_prev_cur (4, 4) of pnp_solve, or None (see there)."""
    solution = pnp_solve(PnpInputs(left_prev, left_cur, depth_prev, K), min_inliers)
    return None if solution is None else solution.T


def pnp_solve(inputs: PnpInputs, min_inliers: int = 30) -> PnpSolution | None:
    """T_prev_cur from tracked features: 3D points from depth_prev, PnP-RANSAC in the current image.

    The first pass tracks without a prediction and solves PnP. When it has fewer than
    inputs.guided_below near inliers, a second pass tracks again through the first solution's warp
    (track_warped) and replaces it if it has more near inliers. At highway speeds near features
    move 100 px and more per frame and change scale, beyond the tracker's pyramid, so the first
    pass keeps mostly far features, whose stereo depth (and with it the length of the step) is the
    least certain; the second pass recovers the near ones. On a street the first pass already has
    hundreds of near inliers and the second is skipped. Each pass: RANSAC at 2 px, then
    Levenberg-Marquardt on the inliers. None with fewer than min_inliers inliers.
    """
    grey_prev, grey_cur = _grey(inputs.left_prev), _grey(inputs.left_cur)
    depth, K = inputs.depth_prev, inputs.K
    corners = detect_corners(grey_prev)
    z = _depth_of(corners, depth)
    corners = corners[np.isfinite(z) & (z > 0)]  # PnP drops the others: tracking them (7 % on KITTI) is waste
    first = _solve_pnp(*track_features(grey_prev, grey_cur, corners=corners), depth, K, min_inliers, inputs.near_depth)
    if first is None or first.near_inliers >= inputs.guided_below:
        return first
    tracks = track_warped(grey_prev, grey_cur, corners, warp_maps(depth, K, first.T))
    second = _solve_pnp(*tracks, depth, K, min_inliers, inputs.near_depth)
    return second if second is not None and second.near_inliers > first.near_inliers else first


def _depth_of(uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(n,) float64 depth (H, W) at the pixels uv (n, 2), each rounded to the nearest."""
    cols, rows = np.round(uv.astype(np.float64)).astype(int).T
    return depth[rows, cols].astype(np.float64)


def _solve_pnp(uv_prev, uv_cur, depth_prev, K, min_inliers, near_depth) -> PnpSolution | None:
    z = _depth_of(uv_prev, depth_prev)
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
    return PnpSolution(inv_T(T_cur_prev), len(idx), int(np.sum(points_prev[idx, 2] < near_depth)))


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _identity(previous_T, imu, T_cam_imu, pnp) -> Guess:
    return Guess(np.eye(4))


def _constant_velocity(previous_T, imu, T_cam_imu, pnp) -> Guess:
    return Guess(np.eye(4) if previous_T is None else np.array(previous_T, dtype=np.float64))


def _gyro(previous_T, imu, T_cam_imu, pnp) -> Guess:
    T = _constant_velocity(previous_T, imu, T_cam_imu, pnp).T
    R = gyro_rotation(imu, T_cam_imu)
    if R is not None:
        T[:3, :3] = R
    return Guess(T)


def _pnp(previous_T, imu, T_cam_imu, pnp) -> Guess:
    solution = pnp_solve(pnp) if pnp is not None else None
    return Guess(solution.T, solution) if solution is not None else _gyro(previous_T, imu, T_cam_imu, pnp)


# Each strategy falls back to the next simpler one when its inputs are missing or fail:
# pnp -> gyro -> constant-velocity (identity for the first pair).
GUESSES: dict[str, Callable[..., Guess]] = {
    "identity": _identity,
    "constant-velocity": _constant_velocity,
    "gyro": _gyro,
    "pnp": _pnp,
}

# The strategies that are no more than a guess without a gyro: a run refuses them on a sequence without
# IMU or camera-IMU calibration (labelgen.run.driver) rather than label it from constant velocity alone.
NEEDS_IMU = ("gyro",)


def initial_guess(
    strategy: str,
    previous_T: np.ndarray | None = None,
    imu: ImuSamples | None = None,
    T_cam_imu: np.ndarray | None = None,
    pnp: PnpInputs | None = None,
) -> np.ndarray:
    """Initial T_prev_cur (4, 4) float64 for ICP: make_guess(...).T."""
    return make_guess(strategy, previous_T, imu, T_cam_imu, pnp).T


def make_guess(
    strategy: str,
    previous_T: np.ndarray | None = None,
    imu: ImuSamples | None = None,
    T_cam_imu: np.ndarray | None = None,
    pnp: PnpInputs | None = None,
) -> Guess:
    """Initial T_prev_cur for ICP, with the PnP solution behind it when there is one.

    strategy: a GUESSES key. previous_T: the previous pair's T_prev_cur (None
    for the first pair). imu: samples of this interval in the IMU frame;
    T_cam_imu (4, 4) maps IMU to camera. pnp: images and depth for pnp_solve.
    'gyro' takes the rotation from the gyro and the translation from constant
    velocity; 'pnp' falls back to 'gyro' when PnP finds too few inliers.
    """
    return guess_strategy(strategy)(previous_T, imu, T_cam_imu, pnp)


def guess_strategy(name: str) -> Callable[..., Guess]:
    """The GUESSES entry called name; an unknown name lists the valid ones."""
    try:
        return GUESSES[name]
    except KeyError:
        raise ConfigError(f"unknown initial-guess strategy '{name}'; expected one of: {', '.join(GUESSES)}") from None
