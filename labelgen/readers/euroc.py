"""EuRoC MAV reader (ASL layout): rectified stereo, 200 Hz IMU, ground truth.

Layout: ``<root>/<sequence>/mav0/{cam0,cam1,imu0,state_groundtruth_estimate0}``
(``sequence`` may be ``"."`` when root itself holds ``mav0``). Each sensor's
``sensor.yaml`` gives ``T_BS`` (sensor -> body; the body frame is the IMU's),
and each camera its pinhole ``intrinsics`` [fu, fv, cu, cv], radial-tangential
``distortion_coefficients`` [k1, k2, p1, p2] and ``resolution`` [w, h].

Frames used here: ``c0``/``c1`` the raw cameras, ``rect0`` the rectified left
camera (``x_rect0 = R_rect @ x_c0``), ``B`` the body (IMU) frame, ``world``
the ground-truth frame. Ground truth is the body pose ``T_world_B``; frames
carry ``T_world_rect0 = T_world_B @ T_B_rect0``.
"""

from __future__ import annotations

import logging
from decimal import Decimal, InvalidOperation
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import interpolate_poses, inv_T, make_T
from labelgen.errors import DatasetError, ImageError, ImuError
from labelgen.readers.base import (
    StereoFrame,
    check_imu_arrays,
    check_index,
    interval_samples,
    load_stereo_pair,
    read_text,
)
from labelgen.readers.euroc_calib import read_camera_yaml, read_imu_yaml, rectify_maps, rectify_stereo

log = logging.getLogger(__name__)

_GT_CSV = Path("state_groundtruth_estimate0") / "data.csv"
_GT_PATTERNS = ("*tum*.txt", "*groundtruth*.txt")
_ASL_GT_COLUMNS = "t_ns px py pz qw qx qy qz vx vy vz bwx bwy bwz bax bay baz"


def _data_rows(path: Path, sep: str | None, columns: str, error: type) -> tuple[list[list[str]], list[int]]:
    """Non-comment rows split on sep, each checked to hold the named columns, and their 1-based line numbers."""
    if not path.is_file():
        raise error("file is missing", path)
    rows, numbers = [], []
    for n, line in enumerate(read_text(path, error).splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append(line.split(sep))
            numbers.append(n)
    bad = next((i for i, r in enumerate(rows) if len(r) != len(columns.split())), None)
    if bad is not None or not rows:
        found = f"{len(rows[bad])} columns on line {numbers[bad]}" if bad is not None else "no data"
        raise error(f"expected rows '{columns}', found {found}", path)
    return rows, numbers


def _numeric_csv(path: Path, columns: str, error: type) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Comma-separated rows, '#' comments -> (t_ns (N,) int64, (N, n_columns - 1) float64, line numbers)."""
    rows, lines = _data_rows(path, ",", columns, error)
    try:
        t = np.array([int(r[0]) for r in rows], dtype=np.int64)
        return t, np.array([r[1:] for r in rows], dtype=np.float64), lines
    except (ValueError, OverflowError) as exc:
        raise error(f"expected integer ns then numbers in rows '{columns}': {exc}", path) from None


def read_imu_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """imu0/data.csv -> t_ns (N,) int64, gyro (N, 3) rad/s, accel (N, 3) m/s^2, IMU frame."""
    t, values, lines = _numeric_csv(path, "t_ns wx wy wz ax ay az", ImuError)
    gyro, accel = values[:, :3].copy(), values[:, 3:].copy()
    check_imu_arrays(t, gyro, accel, path, lines)
    return t, gyro, accel


def _poses(p: np.ndarray, q_xyzw: np.ndarray, lines: list[int], path: Path) -> np.ndarray:
    """(N, 3) positions and (N, 4) scalar-last quaternions -> (N, 4, 4) transforms.

    Rows that are not finite, or whose quaternion has (near) zero norm, raise DatasetError naming the line.
    """
    bad = ~(np.isfinite(p).all(axis=1) & np.isfinite(q_xyzw).all(axis=1))
    if bad.any():
        raise DatasetError(f"line {lines[int(np.argmax(bad))]}: the pose holds NaN or infinite numbers", path)
    zero = np.linalg.norm(q_xyzw, axis=1) < 1e-6
    if zero.any():
        raise DatasetError(f"line {lines[int(np.argmax(zero))]}: zero quaternion, expected a rotation", path)
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:, :3, 3] = p
    return T


def read_asl_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """state_groundtruth_estimate0/data.csv (17 columns: t_ns, p xyz, q wxyz, v, bw, ba).

    Returns t_ns (N,) int64 and T_world_B (N, 4, 4), body (IMU) pose in the world.
    """
    t, v, lines = _numeric_csv(path, _ASL_GT_COLUMNS, DatasetError)
    return t, _poses(v[:, 0:3], v[:, [4, 5, 6, 3]], lines, path)


def _seconds_to_ns(text: str, path: Path) -> int:
    """Decimal seconds such as '1403715274.30214' -> integer ns, without float rounding."""
    try:
        return int((Decimal(text) * 1_000_000_000).to_integral_value())
    except InvalidOperation:
        raise DatasetError(f"expected a time in seconds, found '{text}'", path) from None


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory 't_s tx ty tz qx qy qz qw' ('#' comments) -> t_ns (N,) int64, T (N, 4, 4)."""
    rows, lines = _data_rows(path, None, "t_s tx ty tz qx qy qz qw", DatasetError)
    t = np.array([_seconds_to_ns(r[0], path) for r in rows], dtype=np.int64)
    try:
        v = np.array([r[1:] for r in rows], dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"expected numeric pose columns: {exc}", path) from None
    return t, _poses(v[:, :3], v[:, 3:], lines, path)


def _find_groundtruth(seq_dir: Path, explicit: Path | None) -> Path | None:
    """The explicit file, else mav0's ASL csv, else the one *tum*/*groundtruth* .txt beside mav0."""
    if explicit is not None:
        return Path(explicit)
    if (seq_dir / "mav0" / _GT_CSV).is_file():
        return seq_dir / "mav0" / _GT_CSV
    found = sorted({p for pattern in _GT_PATTERNS for p in seq_dir.glob(pattern)})
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise DatasetError(f"expected at most one ground-truth file, found {names}", seq_dir)
    return found[0] if found else None


def read_frame_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    """cam*/data.csv -> frame times (N,) int64 ns, strictly increasing, and file names."""
    rows, _ = _data_rows(path, ",", "timestamp_ns filename", ImageError)
    try:
        t = np.array([int(r[0]) for r in rows], dtype=np.int64)
    except (ValueError, OverflowError) as exc:
        raise ImageError(f"expected integer ns timestamps: {exc}", path) from None
    if np.any(np.diff(t) <= 0):
        raise ImageError("frame timestamps must increase strictly", path)
    return t, [r[1].strip() for r in rows]


class EurocReader:
    """One EuRoC sequence as rectified stereo frames with IMU and ground truth.

    K (3, 3) px and baseline (m) describe the rectified pair; R_rect (3, 3)
    maps raw cam0 to rectified left coordinates; T_body_cam (4, 4) maps
    rectified left to body; T_cam_imu (4, 4) maps IMU to rectified left;
    times_ns (N,) int64 are the cam0 frame times. ``groundtruth`` names a
    trajectory file (``.csv``: ASL 17 columns, else TUM) that overrides the
    one found in the sequence. For sequence ``"."`` the ``sequence``
    attribute is the folder name.
    """

    dataset = "euroc"
    truth = None  # no exact ground truth of the scene (SequenceReader.truth)

    def __init__(self, root: Path, sequence: str, groundtruth: Path | None = None, colour: bool = False):
        seq_dir = Path(root) / sequence
        self.mav0 = seq_dir / "mav0"
        if not self.mav0.is_dir():
            raise DatasetError("expected a 'mav0' folder (EuRoC ASL layout), found none", seq_dir)
        self.sequence = seq_dir.resolve().name if sequence == "." else sequence
        self.colour = colour
        self._init_cameras()
        self._init_frames()
        self._init_imu()
        self._init_groundtruth(_find_groundtruth(seq_dir, groundtruth))

    @classmethod
    def sequences(cls, root: Path) -> list[str]:
        """Sorted sequence names under root: sub-folders holding mav0, and '.' for root itself."""
        root = Path(root)
        if not root.is_dir():
            raise DatasetError("no such folder: expected a folder of EuRoC sequences (each with mav0/)", root)
        names = [p.name for p in root.iterdir() if (p / "mav0").is_dir()]
        names = sorted(names + (["."] if (root / "mav0").is_dir() else []))
        if not names:
            raise DatasetError("no EuRoC sequences: expected mav0/ here or in its sub-folders", root)
        return names

    def _init_cameras(self) -> None:
        cam0 = read_camera_yaml(self.mav0 / "cam0" / "sensor.yaml")
        cam1 = read_camera_yaml(self.mav0 / "cam1" / "sensor.yaml")
        rect = rectify_stereo(cam0, cam1, self.mav0 / "cam1" / "sensor.yaml")
        self.rectification = rect
        self.K = rect.P1[:3, :3].copy()
        self.baseline = rect.baseline
        self.image_size = cam0.size
        self.R_rect = rect.R1
        self.T_body_cam = cam0.T_B_S @ make_T(rect.R1.T, np.zeros(3))
        self._maps = (rectify_maps(cam0, rect.R1, rect.P1), rectify_maps(cam1, rect.R2, rect.P2))

    def _init_frames(self) -> None:
        self.times_ns, self._left_names = read_frame_csv(self.mav0 / "cam0" / "data.csv")
        t1, names1 = read_frame_csv(self.mav0 / "cam1" / "data.csv")
        self._right_names = dict(zip(t1.tolist(), names1, strict=True))
        unpaired = np.setdiff1d(self.times_ns, t1)
        if len(t1) != len(self.times_ns) or len(unpaired):
            log.warning(
                "%s: cam0 has %d frames, cam1 has %d; %d left frames lack a right frame",
                self.mav0,
                len(self.times_ns),
                len(t1),
                len(unpaired),
            )

    def _init_imu(self) -> None:
        T_B_imu, rate_hz = read_imu_yaml(self.mav0 / "imu0" / "sensor.yaml")
        self._imu = read_imu_csv(self.mav0 / "imu0" / "data.csv")
        self._max_gap_ns = int(2.5e9 / rate_hz)
        self.T_cam_imu = inv_T(self.T_body_cam) @ T_B_imu
        gaps = int((np.diff(self._imu[0]) > self._max_gap_ns).sum())  # as interval_samples sees a gap
        self.imu_status = f"imu0: {len(self._imu[0])} samples, nominal {rate_hz:g} Hz, {gaps} gaps"

    def _init_groundtruth(self, path: Path | None) -> None:
        """Interpolate T_world_B at frame times; T_world_cam (N, 4, 4), NaN outside the range."""
        self.groundtruth_path = path
        self._gt_valid = np.zeros(len(self.times_ns), dtype=bool)
        self._T_world_cam = np.full((len(self.times_ns), 4, 4), np.nan)
        if path is None:
            return
        reader = read_asl_groundtruth if path.suffix == ".csv" else read_tum_trajectory
        t_gt, T_world_B = reader(path)
        if np.any(np.diff(t_gt) <= 0):
            raise DatasetError("ground-truth timestamps must increase strictly", path)
        t_ref = self.times_ns[0]  # relative times keep ns precision in float64
        T, self._gt_valid = interpolate_poses(
            (self.times_ns - t_ref).astype(np.float64), (t_gt - t_ref).astype(np.float64), T_world_B
        )
        self._T_world_cam = T @ self.T_body_cam

    def __len__(self) -> int:
        return len(self.times_ns)

    def _right_path(self, i: int) -> Path:
        """cam1 image of frame i; ImageError naming the expected path when cam1 lacks it."""
        t = int(self.times_ns[i])
        name = self._right_names.get(t)
        if name is None:
            expected = self.mav0 / "cam1" / "data" / self._left_names[i]
            raise ImageError(f"no right frame at t={t} ns in cam1/data.csv", expected)
        return self.mav0 / "cam1" / "data" / name

    def _load_rectified(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Read and remap the pair: (h, w) uint8, or (h, w, 3) uint8 RGB when colour."""
        left_path = self.mav0 / "cam0" / "data" / self._left_names[i]
        left, right = load_stereo_pair(left_path, self._right_path(i), self.colour)
        w, h = self.image_size
        if left.shape[:2] != (h, w):
            found = f"{left.shape[1]}x{left.shape[0]}"
            raise ImageError(f"expected {w}x{h} pixels from sensor.yaml, found {found}", left_path)
        (lx, ly), (rx, ry) = self._maps
        return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR), cv2.remap(right, rx, ry, cv2.INTER_LINEAR))

    def __getitem__(self, index: int) -> StereoFrame:
        i = check_index(index, len(self), f"euroc {self.sequence}")
        left, right = self._load_rectified(i)
        t = self.times_ns
        imu = None if i == 0 else interval_samples(*self._imu, t[i - 1], t[i], self._max_gap_ns)
        T_world_cam = self._T_world_cam[i].copy() if self._gt_valid[i] else None
        return StereoFrame(
            dataset=self.dataset,
            sequence=self.sequence,
            index=i,
            t_ns=int(t[i]),
            left=left,
            right=right,
            K=self.K.copy(),
            baseline=self.baseline,
            T_cam_imu=self.T_cam_imu.copy(),
            imu=imu,
            T_world_cam=T_world_cam,
        )
