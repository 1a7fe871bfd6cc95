"""EuRoC calibration: the sensor.yaml files (T_BS, pinhole intrinsics, radial-tangential distortion) and
the stereo rectification of cam0/cam1 (frames as in :mod:`labelgen.readers.euroc`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from labelgen.core.geometry import inv_T, is_rigid
from labelgen.errors import CalibrationError
from labelgen.readers.base import check_pinhole, read_text

MAX_SIDE = 16384  # px: the largest image side a sensor.yaml may give (the rectification maps grow with it)


@dataclass(frozen=True)
class CameraCalib:
    """One raw camera: T_B_S (4, 4) sensor -> body, K (3, 3) px, D (4,) rad-tan, size (w, h)."""

    T_B_S: np.ndarray
    K: np.ndarray
    D: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class StereoRectification:
    """cv2.stereoRectify output: R1, R2 (3, 3) raw -> rectified; P1, P2 (3, 4) px; b in m."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    baseline: float


def read_sensor_yaml(path: Path) -> dict:
    """Parse an ASL sensor.yaml, dropping the '%YAML:1.0' directive that pyyaml rejects."""
    if not path.is_file():
        raise CalibrationError("sensor.yaml is missing", path)
    lines = read_text(path, CalibrationError).splitlines()
    text = "\n".join(line for line in lines if not line.startswith("%YAML"))
    try:
        data = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: a bad date or number behind a YAML tag
        raise CalibrationError(f"malformed YAML: {' '.join(str(exc).split())}", path) from None
    except RecursionError:
        raise CalibrationError("malformed YAML: nested too deeply", path) from None
    if not isinstance(data, dict):
        raise CalibrationError(f"expected a YAML mapping, found {type(data).__name__}", path)
    return data


def _field(data: dict, key: str, count: int, path: Path) -> np.ndarray:
    """Numeric list `key` (for T_BS its 'data' list) as a (count,) float64 array."""
    value = data.get(key)
    if key == "T_BS" and isinstance(value, dict):
        value = value.get("data")
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        out = np.empty(0)
    if value is None or out.size != count or not np.all(np.isfinite(out)):
        found = "nothing" if value is None else repr(value)
        raise CalibrationError(f"key '{key}': expected {count} finite numbers, found {found}", path)
    return out


def _body_from_sensor(data: dict, path: Path) -> np.ndarray:
    """T_BS (4, 4) sensor -> body, checked to be a rigid transform."""
    T = _field(data, "T_BS", 16, path).reshape(4, 4)
    if not is_rigid(T, tol=1e-5):
        raise CalibrationError(f"key 'T_BS': expected a rigid transform, found {T.tolist()}", path)
    return T


def read_camera_yaml(path: Path) -> CameraCalib:
    """A camera sensor.yaml (pinhole, radial-tangential) -> CameraCalib."""
    data = read_sensor_yaml(path)
    for key, expected in (("camera_model", "pinhole"), ("distortion_model", "radial-tangential")):
        if data.get(key, expected) != expected:
            raise CalibrationError(f"key '{key}': expected '{expected}', found {data[key]!r}", path)
    fu, fv, cu, cv = _field(data, "intrinsics", 4, path)
    size = _field(data, "resolution", 2, path)
    if not np.all((size >= 1) & (size <= MAX_SIDE) & (size == np.round(size))):
        raise CalibrationError(
            f"key 'resolution': expected [width, height] in whole pixels 1..{MAX_SIDE}, found {size.tolist()}", path
        )
    w, h = size.astype(int)
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    check_pinhole(K, "intrinsics [fu, fv, cu, cv]", path)
    D = _field(data, "distortion_coefficients", 4, path)
    return CameraCalib(_body_from_sensor(data, path), K, D, (int(w), int(h)))


def read_imu_yaml(path: Path) -> tuple[np.ndarray, float]:
    """The imu0 sensor.yaml -> (T_B_imu (4, 4), nominal rate in Hz)."""
    data = read_sensor_yaml(path)
    (rate,) = _field(data, "rate_hz", 1, path)
    if not 0.1 <= rate <= 1e5:  # a sub-normal rate would make the gap threshold infinite
        raise CalibrationError(f"key 'rate_hz': expected a rate of 0.1-100000 Hz, found {rate}", path)
    return _body_from_sensor(data, path), float(rate)


def rectify_stereo(cam0: CameraCalib, cam1: CameraCalib, path: Path) -> StereoRectification:
    """Rectify the pair with zero disparity at infinity and alpha=0 (valid pixels only).

    T_c1_c0 = inv(T_B_c1) @ T_B_c0; baseline b = -P2[0, 3] / P2[0, 0] in metres.
    """
    if cam0.size != cam1.size:
        raise CalibrationError(f"key 'resolution': cam0 is {cam0.size}, cam1 is {cam1.size}", path)
    T_c1_c0 = inv_T(cam1.T_B_S) @ cam0.T_B_S
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        cam0.K,
        cam0.D,
        cam1.K,
        cam1.D,
        cam0.size,
        T_c1_c0[:3, :3],
        T_c1_c0[:3, 3].reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    baseline = float(-P2[0, 3] / P2[0, 0])
    if not (np.isfinite(baseline) and baseline > 0):
        raise CalibrationError(f"expected cam1 right of cam0, found baseline {baseline} m", path)
    return StereoRectification(R1, R2, P1, P2, baseline)


def rectify_maps(cam: CameraCalib, R: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistort-rectify maps: two (h, w) float32 arrays of raw pixel x and y."""
    return cv2.initUndistortRectifyMap(cam.K, cam.D, R, P[:3, :3], cam.size, cv2.CV_32FC1)
