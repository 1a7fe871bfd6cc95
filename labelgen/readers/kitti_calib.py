"""KITTI raw calibration: the devkit's 'key: numbers' files and the IMU -> rectified camera chain.

Frames: IMU x forward, y left, z up; cameras x right, y down, z forward. The
rotations in the files keep 7 digits, so each is checked and projected back onto
SO(3) (:data:`ORTHO_WARN`, :data:`ORTHO_FAIL`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from labelgen.core.geometry import is_rigid, make_T
from labelgen.errors import CalibrationError
from labelgen.readers.base import read_text

log = logging.getLogger(__name__)

ORTHO_WARN, ORTHO_FAIL = 1e-5, 1e-2  # max |R R^T - I|: warn and re-orthonormalise / reject


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """KITTI raw 'key: numbers' file -> {key: (n,) float64}; non-numeric values are skipped."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError("calibration file is missing", path)
    out: dict[str, np.ndarray] = {}
    for line in read_text(path, CalibrationError).splitlines():
        key, sep, value = line.partition(":")
        try:
            if sep:
                out[key.strip()] = np.array(value.split(), dtype=np.float64)
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    return out


def _value(calib: dict, key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise CalibrationError(f"key '{key}' is missing", path)
    if calib[key].size != size:
        found = calib[key].size
        raise CalibrationError(f"key '{key}': expected {size} numbers, found {found}", path)
    if not np.isfinite(calib[key]).all():
        raise CalibrationError(f"key '{key}': expected finite numbers, found {calib[key].tolist()}", path)
    return calib[key]


def _rotation(calib: dict, key: str, path: Path) -> np.ndarray:
    """(3, 3) rotation under `key`, projected onto SO(3) by SVD (the files keep 7 digits)."""
    R = _value(calib, key, 9, path).reshape(3, 3)
    dev, det = float(np.abs(R @ R.T - np.eye(3)).max()), float(np.linalg.det(R))
    if dev > ORTHO_FAIL or det <= 0:
        raise CalibrationError(f"key '{key}' is not a rotation: max |R R^T - I| = {dev:.2e}, det = {det:.4f}", path)
    if dev > ORTHO_WARN:
        log.warning("%s: '%s' re-orthonormalised (max |R R^T - I| = %.2e)", path, key, dev)
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _rigid(path: Path) -> np.ndarray:
    calib = read_calib_file(path)
    return make_T(_rotation(calib, "R", path), _value(calib, "T", 3, path))


def raw_T_cam_imu(raw_root: Path, date: str, camera: int = 0) -> np.ndarray:
    """(4, 4) float64 T_cami_imu: maps IMU coordinates to rectified camera `camera`, metres.

    Chain (KITTI raw devkit): imu -> velodyne (calib_imu_to_velo R, T) -> unrectified cam0
    (calib_velo_to_cam R, T) -> rectified cam0 (R_rect_00) -> rectified cam i ([I | t_i],
    t_i = inv(K_rect) @ P_rect_0i[:, 3]).
    """
    folder = Path(raw_root) / date
    T_velo_imu = _rigid(folder / "calib_imu_to_velo.txt")
    T_cam0_velo = _rigid(folder / "calib_velo_to_cam.txt")
    path = folder / "calib_cam_to_cam.txt"
    calib = read_calib_file(path)
    T_rect0_cam0 = make_T(_rotation(calib, "R_rect_00", path), np.zeros(3))
    P = _value(calib, f"P_rect_0{camera}", 12, path).reshape(3, 4)
    T_cami_rect0 = make_T(np.eye(3), _solve(P, f"P_rect_0{camera}", path))
    T = T_cami_rect0 @ T_rect0_cam0 @ T_cam0_velo @ T_velo_imu
    if not is_rigid(T):
        raise CalibrationError(f"IMU -> camera {camera} chain is not a rigid transform", folder)
    return T


def _solve(P: np.ndarray, key: str, path: Path) -> np.ndarray:
    """t = K^-1 P[:, 3] of a (3, 4) projection P = K [I | t]; CalibrationError when K is singular."""
    try:
        return np.linalg.solve(P[:, :3], P[:, 3])
    except np.linalg.LinAlgError:
        raise CalibrationError(f"key '{key}': its left 3x3 (K) is singular, expected K [I | t]", path) from None


def rectified_projection(path: Path, camera: int) -> np.ndarray:
    """(3, 4) float64 P_rect_0<camera> of calib_cam_to_cam.txt: K_rect [I | t_i], t_i relative to rectified cam0."""
    P = _value(read_calib_file(path), f"P_rect_0{camera}", 12, Path(path)).reshape(3, 4)
    if not (P[0, 0] > 0 and P[1, 1] > 0 and P[2, 2] == 1.0):
        raise CalibrationError(f"key 'P_rect_0{camera}' is not a rectified projection K [I | t]: {P.tolist()}", path)
    return P


def rectified_size(path: Path, camera: int) -> tuple[int, int] | None:
    """(width, height) in pixels from S_rect_0<camera>, or None when the file does not give it."""
    calib = read_calib_file(path)
    key = f"S_rect_0{camera}"
    return None if key not in calib else tuple(int(round(x)) for x in _value(calib, key, 2, Path(path)))
