"""Trajectory metrics, numpy only: the KITTI odometry devkit's t_rel / r_rel.

A faithful port of the devkit's ``evaluate_odometry.cpp``: segment lengths
100..800 m starting every 10 frames, distances along the GROUND TRUTH, the
segment error E = inv(inv(est[f]) est[l]) (inv(gt[f]) gt[l]), and means
pooled over all segments. Poses are (N, 4, 4) T_world_cam.

Like the devkit, poses are inverted with a general matrix inverse, not the
rigid R^T shortcut: pose files are printed to ~9 digits and are not exactly
orthonormal, and the rotation error of near-identity segments (acos of a
trace close to 3) is sensitive to it. On ORB-SLAM2 / KITTI 00 the general
inverse gives the devkit's r_rel 0.253352 deg/100 m to 1e-4; the rigid
shortcut gives 0.25356.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)  # m
STEP = 10  # frames between segment starts


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment: first frame, length (m), rotation error (rad/m),
    translation error (m/m) and speed (m/s at the devkit's 10 Hz)."""

    first: np.ndarray
    length: np.ndarray
    r_err: np.ndarray
    t_err: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return len(self.first)

    @property
    def t_rel(self) -> float:
        """Mean translational error over all segments, percent."""
        return float(100.0 * self.t_err.mean()) if len(self) else float("nan")

    @property
    def r_rel(self) -> float:
        """Mean rotational error over all segments, degrees per 100 m."""
        return float(np.degrees(self.r_err.mean()) * 100.0) if len(self) else float("nan")


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative path length (m) along the camera centres."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray, dtype=np.float64) -> SegmentErrors:
    """Devkit segment errors of est against gt, both (N, 4, 4) with the same N, computed in dtype."""
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) pose arrays of equal N, found {gt.shape} and {est.shape}")
    gt, est = gt.astype(dtype), est.astype(dtype)
    dist = trajectory_distances(gt)
    rows = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            beyond = np.flatnonzero(dist[first:] > dist[first] + length)
            if not len(beyond):
                continue
            last = first + int(beyond[0])
            E = np.linalg.inv(np.linalg.inv(est[first]) @ est[last]) @ (np.linalg.inv(gt[first]) @ gt[last])
            cos = np.clip(dtype(0.5) * (E[0, 0] + E[1, 1] + E[2, 2] - dtype(1.0)), -1.0, 1.0)
            speed = length / (0.1 * (last - first + 1))
            rows.append((first, length, np.arccos(cos) / length, np.linalg.norm(E[:3, 3]) / length, speed))
    data = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return SegmentErrors(data[:, 0].astype(np.int64), data[:, 1], data[:, 2], data[:, 3], data[:, 4])


def chain(relative: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """Integrate relative poses T_{k-1,k} (M, 4, 4) into (M + 1, 4, 4) absolute poses from `first` (identity)."""
    poses = np.empty((len(relative) + 1, 4, 4))
    poses[0] = np.eye(4) if first is None else first
    for k, T in enumerate(relative):
        poses[k + 1] = poses[k] @ T
    return poses
