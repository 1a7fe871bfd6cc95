"""Baselines that need no learning, integrated on the same pairs as the model (numpy only).

  gyro-const-speed  rotation from strapdown integration of the pair's raw gyro through T_cam_imu,
                    translation the mean training speed along the camera's forward (z) axis (the mean
                    training step, times the pair's duration over the training pairs' duration)
  strapdown         full gyro + accelerometer integration from the true initial pose and velocity,
                    with gravity estimated from the ground truth (the best a bias-blind integrator does)

Both return relative camera poses T_prev_cur, (M, 4, 4), for trajectories() to chain. A pair whose
IMU interval is unusable (a gap) keeps the previous pair's motion (gyro) or velocity (strapdown).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from labelgen.core.geometry import chain, inv_T, make_T
from labelgen.core.imu import integrate
from labelgen.shards import PairLabel


def usable(r: PairLabel) -> bool:
    """Whether the pair's IMU interval can be integrated (present, valid, finite)."""
    return bool(r.has_imu and r.imu_valid and np.isfinite(r.imu_gyro).all() and np.isfinite(r.imu_accel).all())


def teacher(records: Sequence[PairLabel]) -> np.ndarray:
    """Relative poses (M, 4, 4): the Stereo-se3 labels the student trains on. A pair the quality gate
    rejected (its label can be anything, e.g. a failed registration 11 km long) keeps the motion of
    the last accepted pair, as training never sees it; identity before the first accepted pair."""
    out, T = [], np.eye(4)
    for r in records:
        T = r.T_prev_cur if r.valid_pair else T
        out.append(T)
    return np.stack(out)


def gyro_integral(r: PairLabel) -> np.ndarray:
    """(3,) rad: the pair's gyro samples integrated over its interval (trapezoid rule, IMU frame)."""
    dt = np.diff(r.imu_t_ns) * 1e-9  # [N - 1] s
    return ((r.imu_gyro[1:] + r.imu_gyro[:-1]) / 2 * dt[:, None]).sum(0)


def gyro_rotation(r: PairLabel) -> np.ndarray:
    """(3, 3) camera rotation R_prev_cur from the pair's gyro samples (IMU frame), R_ci R_imu R_ci^T."""
    t_s = (r.imu_t_ns - r.imu_t_ns[0]) * 1e-9
    zeros = np.zeros_like(r.imu_gyro)
    R_imu, _, _ = integrate(t_s, r.imu_gyro, zeros, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3))
    R_ci = r.T_cam_imu[:3, :3]
    return R_ci @ R_imu @ R_ci.T


def durations(records: Sequence[PairLabel], pair_seconds: float = 0.0) -> np.ndarray:
    """(M,) each pair's duration in units of pair_seconds (the training pairs' median, s); ones when
    pair_seconds is 0 (unknown), so that every pair counts as one nominal interval."""
    if pair_seconds <= 0:
        return np.ones(len(records))
    return np.array([r.seconds / pair_seconds for r in records])


def gyro_constant_speed(records: Sequence[PairLabel], mean_step: float, pair_seconds: float = 0.0) -> np.ndarray:
    """Relative poses (M, 4, 4): gyro rotation; mean_step metres per training pair along the camera's z
    axis, scaled by the pair's duration (see durations)."""
    out, R = [], np.eye(3)
    for r, k in zip(records, durations(records, pair_seconds), strict=True):
        R = gyro_rotation(r) if usable(r) else R
        out.append(make_T(R, np.array([0.0, 0.0, mean_step * k])))
    return np.stack(out)


def estimate_gravity(records: Sequence[PairLabel], T_cam_imu: np.ndarray) -> np.ndarray:
    """(3,) gravity in the world (first camera) frame, m/s^2: the mean over frames of the ground-truth
    IMU acceleration (second differences of positions) minus the rotated specific force."""
    T_wc = chain(np.stack([r.gt_T_prev_cur for r in records]))  # (M + 1, 4, 4)
    T_wi = T_wc @ T_cam_imu
    p = T_wi[:, :3, 3]
    t = np.array([records[0].t_prev_ns] + [r.t_cur_ns for r in records]) * 1e-9
    estimates = []
    for k in range(1, len(records)):
        r = records[k - 1]  # the pair ending at frame k
        if not usable(r):
            continue
        h0, h1 = t[k] - t[k - 1], t[k + 1] - t[k]
        accel = 2 * ((p[k + 1] - p[k]) / h1 - (p[k] - p[k - 1]) / h0) / (h0 + h1)
        estimates.append(accel - T_wi[k, :3, :3] @ r.imu_accel[-1])
    if not estimates:
        return np.zeros(3)
    return np.mean(estimates, axis=0)


def strapdown(records: Sequence[PairLabel]) -> np.ndarray:
    """Relative camera poses (M, 4, 4) from integrating every pair's gyro and accelerometer samples,
    started from the true pose and velocity of the first pair (ground truth), gravity from the ground truth."""
    T_ci = records[0].T_cam_imu
    T_ic = inv_T(T_ci)
    gravity = estimate_gravity(records, T_ci)
    first = records[0]
    T_wi0, T_wi1 = T_ci, first.gt_T_prev_cur @ T_ci
    dt0 = (first.t_cur_ns - first.t_prev_ns) * 1e-9
    R, v, p = T_wi0[:3, :3], (T_wi1[:3, 3] - T_wi0[:3, 3]) / dt0, T_wi0[:3, 3]
    poses = [T_wi0 @ T_ic]
    for r in records:
        if usable(r):
            t_s = (r.imu_t_ns - r.imu_t_ns[0]) * 1e-9
            R, v, p = integrate(t_s, r.imu_gyro, r.imu_accel, R, v, p, gravity)
        else:
            p = p + v * r.seconds
        poses.append(make_T(R, p) @ T_ic)
    poses = np.stack(poses)
    return inv_T(poses[:-1]) @ poses[1:]
