"""KITTI odometry: ``sequences/XX/{calib.txt, times.txt, image_0..3}`` and ``poses/XX.txt``.

IMU is optional and comes either from the KITTI raw ``_extract`` oxts
(through the odometry-to-raw mapping, see :mod:`labelgen.readers.kitti_raw`)
or from the pre-resampled ``.mat`` layout of other learned-VIO code.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from labelgen.core.geometry import inv_T, make_T
from labelgen.errors import CalibrationError, DatasetError, ImageError, NoImuError
from labelgen.readers.base import (
    StereoFrame,
    check_index,
    check_pinhole,
    data_line_numbers,
    load_image,
    load_stereo_pair,
    read_text,
)
from labelgen.readers.kitti_calib import raw_T_cam_imu
from labelgen.readers.kitti_mat import VsvioImu
from labelgen.readers.kitti_raw import KittiRawImu, load_mapping

log = logging.getLogger(__name__)

CAMERAS = {False: (0, 1), True: (2, 3)}  # colour -> (left, right) camera indices
MAX_TIME_S = 9.2e9  # |t| below this many seconds fits int64 nanoseconds


def read_odometry_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt -> {'P0'..'P3': (3, 4), 'Tr': (4, 4) velodyne -> rectified cam0}."""
    if not path.is_file():
        raise CalibrationError("calibration file is missing (expected P0..P3 and Tr)", path)
    values: dict[str, np.ndarray] = {}
    for n, line in enumerate(read_text(path, CalibrationError).splitlines(), start=1):
        if not line.strip():
            continue
        key, _, rest = line.partition(":")
        try:
            numbers = np.array(rest.split(), dtype=np.float64)
        except ValueError:
            raise CalibrationError(f"line {n}: expected numbers after '{key}:'", path) from None
        if numbers.size != 12:
            raise CalibrationError(f"line {n}: '{key}' has {numbers.size} numbers, expected 12", path)
        if not np.isfinite(numbers).all():
            raise CalibrationError(f"line {n}: '{key}' holds NaN or infinite numbers", path)
        if key.strip() in ("P0", "P1", "P2", "P3") and np.linalg.matrix_rank(numbers.reshape(3, 4)[:, :3]) < 3:
            raise CalibrationError(f"line {n}: '{key}' is not a projection K [I | t]: its left 3x3 is singular", path)
        values[key.strip()] = numbers.reshape(3, 4)
    missing = [k for k in ("P0", "P1", "P2", "P3") if k not in values]
    if missing:
        raise CalibrationError(f"missing {', '.join(missing)}", path)
    if "Tr" in values:
        values["Tr"] = np.vstack([values["Tr"], [0.0, 0.0, 0.0, 1.0]])
    return values


def camera_offset(P: np.ndarray) -> np.ndarray:
    """T_cami_cam0 (4, 4) of a rectified KITTI camera from its (3, 4) projection matrix.

    P_i = K [I | t_i]; so t_i = K^-1 P_i[:, 3] and x_i = x_0 + t_i.
    """
    return make_T(np.eye(3), np.linalg.solve(P[:, :3], P[:, 3]))


def read_times(path: Path) -> np.ndarray:
    """times.txt (seconds, one per frame) -> (N,) int64 nanoseconds."""
    if not path.is_file():
        raise DatasetError("times.txt is missing (expected one time in seconds per frame)", path)
    rows = [(n, line.strip()) for n, line in enumerate(read_text(path).splitlines(), start=1) if line.strip()]
    if not rows:
        raise DatasetError("times.txt is empty: the sequence has no frames", path)
    seconds = np.empty(len(rows))
    for i, (n, text) in enumerate(rows):
        try:
            seconds[i] = float(text)
        except ValueError:
            raise DatasetError(f"line {n}: expected one time in seconds, found '{text[:40]}'", path) from None
        if not (np.isfinite(seconds[i]) and abs(seconds[i]) < MAX_TIME_S):
            raise DatasetError(f"line {n}: expected a finite time in seconds, found '{text[:40]}'", path)
    ns = np.round(seconds * 1e9).astype(np.int64)
    if np.any(np.diff(ns) <= 0):  # on the nanoseconds used downstream: 1e-10 and 0 are one time
        n = rows[int(np.argmax(np.diff(ns) <= 0)) + 1][0]
        raise DatasetError(f"frame times must increase strictly (to the nanosecond); line {n} does not", path)
    return ns


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI pose file (12 finite numbers per line, row-major 3x4 T_world_cam) -> (N, 4, 4)."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"expected 12 numbers per line: {exc}", path) from None
    if rows.shape[1] != 12:
        raise DatasetError(f"expected 12 numbers per line, found {rows.shape[1]}", path)
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        line = data_line_numbers(path)[int(np.argmax(bad))]
        raise DatasetError(f"line {line}: the pose holds NaN or infinite numbers ({int(bad.sum())} such lines)", path)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


class KittiReader:
    """One KITTI odometry sequence as rectified stereo frames (grey or colour).

    root: the odometry folder holding ``sequences/`` and optionally ``poses/``.
    raw_root: KITTI raw folder (``<date>/<drive>_extract/oxts``, calib files)
    for 100 Hz IMU and the camera-IMU extrinsics. imu_mat_dir: folder of
    pre-resampled ``XX.mat`` IMU files, used instead of raw oxts when given.
    """

    dataset = "kitti"
    truth = None  # no exact ground truth of the scene (SequenceReader.truth)

    def __init__(
        self,
        root: Path,
        sequence: str,
        raw_root: Path | None = None,
        imu_mat_dir: Path | None = None,
        colour: bool = False,
    ):
        self.root, self.sequence, self.colour = Path(root), sequence, colour
        self.folder = self.root / "sequences" / sequence
        if not self.folder.is_dir():
            raise DatasetError("sequence folder is missing", self.folder)
        calib = read_odometry_calib(self.folder / "calib.txt")
        left, right = CAMERAS[colour]
        for camera in (left, right):
            check_pinhole(calib[f"P{camera}"][:, :3], f"P{camera}", self.folder / "calib.txt")
        self.image_dirs = (self.folder / f"image_{left}", self.folder / f"image_{right}")
        self.K = calib[f"P{left}"][:, :3].copy()
        self.T_camL_cam0 = camera_offset(calib[f"P{left}"])
        self.baseline = float(self.T_camL_cam0[0, 3] - camera_offset(calib[f"P{right}"])[0, 3])
        if not 0.0 < self.baseline < 10.0:
            raise CalibrationError(f"implausible baseline {self.baseline:.4f} m", self.folder / "calib.txt")
        self.times_ns = read_times(self.folder / "times.txt")
        self._check_image_dirs()
        self._check_frame_count()
        self.image_size = self._first_image_size()
        self.poses = self._read_poses()
        self._imu, self.imu_status = self._open_imu(raw_root, imu_mat_dir)
        self.T_cam_imu = (
            None if self._imu is None or self._imu.T_cam_imu is None else (self.T_camL_cam0 @ self._imu.T_cam_imu)
        )
        if self._imu is not None:
            self.times_ns = self._imu.frame_times_ns  # raw sync stamps (or times.txt for .mat)

    @classmethod
    def sequences(cls, root: Path) -> list[str]:
        """Sequence names found under ``root/sequences``."""
        folder = Path(root) / "sequences"
        if not folder.is_dir():
            raise DatasetError("expected a KITTI odometry folder with sequences/XX", root)
        names = sorted(p.name for p in folder.iterdir() if p.is_dir())
        if not names:
            raise DatasetError("no sequences: expected sequence folders such as sequences/00", folder)
        return names

    def __len__(self) -> int:
        return len(self.times_ns)

    def __getitem__(self, index: int) -> StereoFrame:
        i = check_index(index, len(self), f"KITTI {self.sequence}")
        imu = None if self._imu is None else self._imu.interval(i)
        return stereo_frame(self, i, f"{i:06d}.png", imu, None if self.poses is None else self.poses[i])

    def _check_image_dirs(self) -> None:
        check_image_dirs(self.image_dirs, self.colour)

    def _check_frame_count(self) -> None:
        """times.txt must give one time per left image (a short one would silently drop frames)."""
        images = sum(1 for p in self.image_dirs[0].glob("[0-9]*.png"))
        if images != len(self.times_ns):
            raise DatasetError(
                f"times.txt has {len(self.times_ns)} times, {self.image_dirs[0].name} has {images} images: "
                "expected one time per image",
                self.folder / "times.txt",
            )

    def _first_image_size(self) -> tuple[int, int]:
        image = load_image(self.image_dirs[0] / "000000.png", self.colour)
        return image.shape[1], image.shape[0]

    def _read_poses(self) -> np.ndarray | None:
        """Ground-truth poses of the left camera of the chosen pair, or None."""
        path = self.root / "poses" / f"{self.sequence}.txt"
        if not path.is_file():
            return None
        poses = read_kitti_poses(path)
        if len(poses) != len(self.times_ns):
            raise DatasetError(f"expected {len(self.times_ns)} poses (one per frame), found {len(poses)}", path)
        return poses @ inv_T(self.T_camL_cam0)

    def _open_imu(self, raw_root: Path | None, mat_dir: Path | None):
        """(IMU source or None, status in words)."""
        if mat_dir is not None:
            T = self._raw_extrinsics(raw_root)
            source = VsvioImu(Path(mat_dir) / f"{self.sequence}.mat", self.times_ns, T_cam_imu=T)
            return source, source.status
        if raw_root is None:
            return None, "no IMU: no KITTI raw folder given (raw_root / --raw-root)"
        try:
            source = KittiRawImu(Path(raw_root), self.sequence, len(self.times_ns))
        except NoImuError as exc:  # broken raw data raises; only absent data means "no IMU"
            log.warning("KITTI %s: %s", self.sequence, exc)
            return None, f"no IMU: {exc}"
        return source, source.status

    def _raw_extrinsics(self, raw_root: Path | None) -> np.ndarray | None:
        """T_cam0_imu from the raw calibration chain of this sequence's drive date, if available."""
        if raw_root is None:
            return None
        entry = load_mapping(Path(raw_root)).get(self.sequence)
        return None if entry is None else raw_T_cam_imu(Path(raw_root), entry[0][:10])


def check_image_dirs(dirs, colour: bool) -> None:
    """Each image folder of the pair exists; DatasetError naming the missing one."""
    for d in dirs:
        if not d.is_dir():
            kind = "colour" if colour else "grey"
            raise DatasetError(f"image folder for the {kind} pair is missing", d)


def stereo_frame(reader, i: int, name: str, imu, T_world_cam) -> StereoFrame:
    """Frame i of a KITTI-layout reader (image_dirs, colour, K, baseline, T_cam_imu, times_ns): the pair
    of PNGs called name, with the given IMU interval and ground-truth pose."""
    left, right = load_stereo_pair(reader.image_dirs[0] / name, reader.image_dirs[1] / name, reader.colour)
    if (left.shape[1], left.shape[0]) != tuple(reader.image_size):
        w, h = reader.image_size
        raise ImageError(
            f"frame {i} is {left.shape[1]}x{left.shape[0]} pixels, the sequence's frames {w}x{h} (as frame 0): "
            "expected one image size throughout",
            reader.image_dirs[0] / name,
        )
    return StereoFrame(
        dataset=reader.dataset,
        sequence=reader.sequence,
        index=i,
        t_ns=int(reader.times_ns[i]),
        left=left,
        right=right,
        K=reader.K,
        baseline=reader.baseline,
        T_cam_imu=reader.T_cam_imu,
        imu=imu,
        T_world_cam=T_world_cam,
    )
