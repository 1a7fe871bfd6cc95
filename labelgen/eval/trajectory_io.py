"""Pose files: KITTI (12 numbers per line) and TUM (t x y z qx qy qz qw), and matching two trajectories.

Files are read by the dataset readers after a line-by-line check here that
names the file and line of a malformed row; TUM pairs are associated by
timestamp as evo does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.errors import DatasetError, MetricsError


@dataclass(frozen=True)
class Trajectory:
    """Poses read from a file: poses (N, 4, 4) T_world_cam, t_ns (N,) int64 (None for KITTI files), path."""

    poses: np.ndarray
    t_ns: np.ndarray | None
    path: Path


def _data_lines(path: Path, columns: str) -> list[int]:
    """Line numbers (1-based) of the data rows, after checking each holds the named columns as finite numbers.

    Blank lines and lines starting with '#' are skipped.
    """
    if not path.is_file():
        raise DatasetError("trajectory file is missing", path)
    names, lines = columns.split(), []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != len(names):
            raise DatasetError(f"line {n}: expected {len(names)} numbers '{columns}', found {len(fields)}", path)
        for name, text in zip(names, fields, strict=True):
            if not _is_finite_number(text):
                raise DatasetError(f"line {n}: expected a number for {name}, found '{text}'", path)
        lines.append(n)
    if not lines:
        raise DatasetError(f"no poses: expected rows of '{columns}'", path)
    return lines


def _is_finite_number(text: str) -> bool:
    try:
        return bool(np.isfinite(float(text)))
    except ValueError:
        return False


def read_kitti_trajectory(path: Path) -> Trajectory:
    """KITTI pose file (row-major 3x4 T_world_cam, 12 numbers per line); malformed lines raise naming the line."""
    from labelgen.readers.kitti import read_kitti_poses

    path = Path(path)
    lines = _data_lines(path, "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz")
    poses = read_kitti_poses(path)
    check_rotations(poses[:, :3, :3], lines, path)
    return Trajectory(poses, None, path)


ROTATION_TOL = 1e-3  # real KITTI pose files are orthonormal to ~3e-7; printed estimates to ~1e-6


def check_rotations(R: np.ndarray, lines: list[int], path: Path, tol: float = ROTATION_TOL) -> None:
    """DatasetError naming the first line whose (3, 3) block is not a rotation: |R^T R - I| or |det R - 1| > tol."""
    gram = np.einsum("nji,njk->nik", R, R)  # (N, 3, 3) R^T R
    error = np.maximum(np.abs(gram - np.eye(3)).max(axis=(1, 2)), np.abs(np.linalg.det(R) - 1))
    bad = np.flatnonzero(error > tol)
    if len(bad):
        raise DatasetError(
            f"line {lines[bad[0]]}: the 3x3 block is not a rotation (|R^T R - I| or |det R - 1| is "
            f"{error[bad[0]]:.2g}, tolerance {tol:g}; {len(bad)} such lines)",
            path,
        )


def read_tum_trajectory(path: Path) -> Trajectory:
    """TUM trajectory 't_s tx ty tz qx qy qz qw' with strictly increasing times; errors name the line."""
    from labelgen.readers.euroc import read_tum_trajectory as read_tum_rows

    path = Path(path)
    lines = _data_lines(path, "t_s tx ty tz qx qy qz qw")
    t_ns, poses = read_tum_rows(path)
    late = np.flatnonzero(np.diff(t_ns) <= 0)
    if len(late):
        raise DatasetError(f"line {lines[late[0] + 1]}: times must increase strictly", path)
    return Trajectory(poses, t_ns, path)


TRAJECTORY_READERS = {"kitti": read_kitti_trajectory, "tum": read_tum_trajectory}


def read_trajectory(path: Path, fmt: str) -> Trajectory:
    """A pose file in the named format ('kitti' or 'tum')."""
    if fmt not in TRAJECTORY_READERS:
        raise DatasetError(f"unknown trajectory format '{fmt}'; expected one of {', '.join(TRAJECTORY_READERS)}")
    return TRAJECTORY_READERS[fmt](Path(path))


def write_kitti(path: Path, poses: np.ndarray) -> None:
    """(N, 4, 4) T_world_cam as a KITTI pose file: the top 3x4 of each pose, row-major, on one line."""
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9e")


def write_tum(path: Path, t_ns: np.ndarray, poses: np.ndarray) -> None:
    """(N,) int64 ns times and (N, 4, 4) T_world_cam as TUM 't_s tx ty tz qx qy qz qw', times exact to the ns."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # (N, 4) x y z w
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, qi in zip(t_ns, poses, q, strict=True):
        stamp = f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}"  # exact ns, no float rounding
        lines.append(stamp + " " + " ".join(f"{x:.9f}" for x in (*T[:3, 3], *qi)))
    Path(path).write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- association


def _nearest(query: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query (Q,) the index of the nearest of the increasing keys (K,), and |difference|; ties go left."""
    right = np.clip(np.searchsorted(keys, query), 0, len(keys) - 1)
    left = np.maximum(right - 1, 0)
    use_left = np.abs(query - keys[left]) <= np.abs(keys[right] - query)
    index = np.where(use_left, left, right)
    return index, np.abs(keys[index] - query)


def associate(t_ref_ns: np.ndarray, t_est_ns: np.ndarray, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_ref, i_est) of matched poses, as evo's sync.associate_trajectories (no time offset).

    Each time of the shorter list takes the nearest time of the longer one when they are
    at most max_diff_s apart; each kept time of the longer list then takes its nearest
    time of the shorter one. Both time arrays: (N,) int64 ns, strictly increasing.
    """
    max_diff_ns = round(max_diff_s * 1e9)
    est_longer = len(t_est_ns) > len(t_ref_ns)
    short, long = (t_ref_ns, t_est_ns) if est_longer else (t_est_ns, t_ref_ns)
    in_long, diff = _nearest(short, long)
    in_long = in_long[diff <= max_diff_ns]
    in_short, _ = _nearest(long[in_long], short)
    return (in_short, in_long) if est_longer else (in_long, in_short)


def matched_poses(gt: Trajectory, est: Trajectory, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) gt and est poses of the same frames: associated by time, else one pose per line of each file."""
    if gt.t_ns is not None and est.t_ns is not None:
        i_gt, i_est = associate(gt.t_ns, est.t_ns, max_diff_s)
        if not len(i_gt):
            raise MetricsError(f"no time in {est.path} is within {max_diff_s} s of a time in {gt.path}")
        return gt.poses[i_gt], est.poses[i_est]
    if len(gt.poses) != len(est.poses):
        raise MetricsError(
            f"{gt.path} has {len(gt.poses)} poses and {est.path} {len(est.poses)}: without timestamps "
            "the files must hold one pose per frame each (use TUM files to associate by time)"
        )
    return gt.poses, est.poses
