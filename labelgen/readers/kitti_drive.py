"""KITTI raw drives (the ``_sync`` release) as a dataset: rectified stereo, oxts IMU and oxts ground truth.

Layout under root (one folder per date, a drive is named ``DATE_drive_NNNN``)::

    DATE/calib_cam_to_cam.txt  calib_imu_to_velo.txt  calib_velo_to_cam.txt
    DATE/DATE_drive_NNNN_sync/image_00..03/{data/0000000000.png, timestamps.txt}
    DATE/DATE_drive_NNNN_sync/oxts/{data/0000000000.txt, timestamps.txt}
    DATE/DATE_drive_NNNN_extract/oxts/...       optional: ~100 Hz oxts with its own stamps

Cameras: the rectified pair 00/01 (grey) or 02/03 (colour); K and the baseline come from P_rect_0i.
IMU: the extract oxts when that folder exists (as for the odometry sequences), otherwise the 10 Hz sync
oxts, which the status calls too coarse for the LSTM-IMU input. Ground truth: the sync oxts GPS/INS
through the devkit's convertOxtsToPose (:func:`oxts_to_poses`), mapped to the rectified left camera,
interpolated from the oxts stamps to the image stamps (they differ by up to 5 ms, and the oxts steps are
0.100 or 0.110 s against ~0.103 s for the images) and rebased to the first frame.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import interpolate_poses, inv_T, make_T
from labelgen.errors import CalibrationError, DatasetError
from labelgen.readers.base import StereoFrame, check_index, load_image
from labelgen.readers.kitti import CAMERAS, camera_offset, check_image_dirs, stereo_frame
from labelgen.readers.kitti_calib import raw_T_cam_imu, rectified_projection, rectified_size
from labelgen.readers.kitti_raw import OxtsImu, parse_kitti_timestamps, read_oxts, read_oxts_table, repair_oxts

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0  # the devkit's er
MAX_EXTRAPOLATION_NS = 60_000_000  # an image stamp may lie this far outside the oxts stamps (half a 0.110 s step)
COARSE_IMU_HZ = 50.0  # below this the status says the IMU is too coarse for the LSTM-IMU input

_DRIVE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_\d{4}$")
_WARNED: set[Path] = set()  # oxts folders whose coarse IMU has been warned about


def oxts_to_poses(records: np.ndarray) -> np.ndarray:
    """The KITTI raw devkit's convertOxtsToPose: (N, 30) oxts records -> (N, 4, 4) float64 T_world_imu.

    Position: Mercator projection of lat, lon (deg) with scale cos(lat of the first record), Earth
    radius 6378137 m, altitude as z. Rotation R = Rz(yaw) Ry(pitch) Rx(roll). World: the first
    record's IMU frame (x forward, y left, z up), so poses[0] is the identity.
    """
    lat, lon, alt = records[:, 0], records[:, 1], records[:, 2]
    scale = np.cos(np.radians(lat[0]))
    x = scale * np.radians(lon) * EARTH_RADIUS_M
    y = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    R = Rotation.from_euler("xyz", records[:, 3:6]).as_matrix()  # extrinsic x, y, z: Rz @ Ry @ Rx
    T = np.tile(np.eye(4), (len(records), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, np.column_stack([x, y, alt])
    return inv_T(T[0]) @ T


def _along(Ta: np.ndarray, Tb: np.ndarray, s: float) -> np.ndarray:
    """The pose at fraction s (any real) of the way from Ta to Tb: linear in position, geodesic in rotation."""
    turn = Rotation.from_matrix(Ta[:3, :3].T @ Tb[:3, :3]).as_rotvec()
    R = Ta[:3, :3] @ Rotation.from_rotvec(s * turn).as_matrix()
    return make_T(R, Ta[:3, 3] + s * (Tb[:3, 3] - Ta[:3, 3]))


def poses_at_stamps(
    t_query: np.ndarray, t_keys: np.ndarray, T_keys: np.ndarray, max_extrapolation_ns: int = MAX_EXTRAPOLATION_NS
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4, 4) at (M,) int64 ns query stamps from poses at (N,) strictly increasing int64 ns keys.

    Linear in position and slerp in rotation between keys; a query up to max_extrapolation_ns before
    the first or after the last key continues the end segment. Returns (M, 4, 4) poses and an (M,)
    bool mask, False (pose NaN) for queries further out.
    """
    ref = int(t_keys[0])  # relative ns in float64 stay exact
    tk, tq = (t_keys - ref).astype(np.float64), (t_query - ref).astype(np.float64)
    if len(tk) >= 2:
        pad = float(max_extrapolation_ns)
        head = _along(T_keys[0], T_keys[1], -pad / (tk[1] - tk[0]))
        tail = _along(T_keys[-2], T_keys[-1], 1.0 + pad / (tk[-1] - tk[-2]))
        tk = np.concatenate([[tk[0] - pad], tk, [tk[-1] + pad]])
        T_keys = np.concatenate([head[None], T_keys, tail[None]])
    return interpolate_poses(tq, tk, T_keys)


def drive_date(drive: str, where: Path) -> str:
    """'2011_09_26' of '2011_09_26_drive_0001'; DatasetError for a name of another form."""
    m = _DRIVE.match(drive)
    if m is None:
        raise DatasetError(f"expected a drive name such as 2011_09_26_drive_0001, found '{drive}'", where)
    return m.group(1)


def read_frame_stamps(camera_dir: Path) -> np.ndarray:
    """(N,) int64 ns stamps of ``camera_dir/timestamps.txt``, checked to increase strictly and to give one
    stamp per ``data/*.png``."""
    path = camera_dir / "timestamps.txt"
    t_ns = parse_kitti_timestamps(path)
    if len(t_ns) == 0:
        raise DatasetError("no stamps: the drive has no frames", path)
    if np.any(np.diff(t_ns) <= 0):
        row = int(np.argmax(np.diff(t_ns) <= 0)) + 2
        raise DatasetError(f"image timestamps must increase strictly; line {row} does not", path)
    images = sum(1 for _ in (camera_dir / "data").glob("[0-9]*.png")) if (camera_dir / "data").is_dir() else 0
    if images != len(t_ns):
        raise DatasetError(
            f"timestamps.txt has {len(t_ns)} stamps, data/ has {images} images: expected one stamp per image", path
        )
    return t_ns


class KittiDriveReader:
    """One KITTI raw drive (``DATE/DATE_drive_NNNN_sync``) as rectified stereo frames with IMU and ground truth.

    K: (3, 3) rectified left intrinsics; baseline: m; T_cam_imu: (4, 4) maps IMU to the rectified left
    camera; times_ns: (N,) int64 left image stamps; T_world_cam: (N, 4, 4) oxts ground truth of the
    left camera in the first frame's camera, NaN where an image stamp lies outside the oxts stamps;
    imu_source: the oxts folder the IMU comes from.
    """

    dataset = "kitti-raw"
    truth = None  # no exact ground truth of the scene (SequenceReader.truth)

    def __init__(self, root: Path, sequence: str, colour: bool = False):
        self.root, self.sequence, self.colour = Path(root), sequence, colour
        self.date = drive_date(sequence, self.root)
        self.folder = self.root / self.date / f"{sequence}_sync"
        if not self.folder.is_dir():
            raise DatasetError("drive folder is missing (expected DATE/DATE_drive_NNNN_sync)", self.folder)
        self._init_cameras()
        self._init_frames()
        self.T_cam_imu = raw_T_cam_imu(self.root, self.date, camera=self.cameras[0])
        t_oxts, records, files = self._read_sync_oxts()
        self._init_groundtruth(t_oxts, records)
        self._init_imu(t_oxts, records, files)

    @classmethod
    def sequences(cls, root: Path) -> list[str]:
        """Drive names (``DATE_drive_NNNN``) of the ``DATE/DATE_drive_NNNN_sync`` folders under root."""
        root = Path(root)
        if not root.is_dir():
            raise DatasetError("no such folder: expected a KITTI raw folder with DATE/DATE_drive_NNNN_sync", root)
        names = sorted(p.name[: -len("_sync")] for p in root.glob("*/*_sync") if p.is_dir())
        names = [n for n in names if _DRIVE.match(n)]
        if not names:
            raise DatasetError("no KITTI raw drives: expected DATE/DATE_drive_NNNN_sync folders", root)
        return names

    def _init_cameras(self) -> None:
        path = self.root / self.date / "calib_cam_to_cam.txt"
        self.cameras = CAMERAS[self.colour]
        P_left, P_right = (rectified_projection(path, i) for i in self.cameras)
        self.K = P_left[:, :3].copy()
        self.baseline = float(camera_offset(P_left)[0, 3] - camera_offset(P_right)[0, 3])
        if not 0.0 < self.baseline < 10.0:
            left, right = self.cameras
            raise CalibrationError(f"implausible baseline {self.baseline:.4f} m from P_rect_0{left}/0{right}", path)
        self._expected_size = rectified_size(path, self.cameras[0])
        self.calib_path = path

    def _init_frames(self) -> None:
        dirs = [self.folder / f"image_0{i}" for i in self.cameras]
        check_image_dirs(dirs, self.colour)
        self.times_ns = read_frame_stamps(dirs[0])
        n_right = len(read_frame_stamps(dirs[1]))
        if n_right != len(self.times_ns):
            raise DatasetError(
                f"{dirs[0].name} has {len(self.times_ns)} frames, {dirs[1].name} has {n_right}: expected equal counts",
                dirs[1] / "timestamps.txt",
            )
        self.image_dirs = (dirs[0] / "data", dirs[1] / "data")
        first = load_image(self.image_dirs[0] / "0000000000.png", self.colour)
        self.image_size = (first.shape[1], first.shape[0])
        if self._expected_size is not None and self._expected_size != self.image_size:
            w, h = self._expected_size
            raise DatasetError(
                f"images are {self.image_size[0]}x{self.image_size[1]}, S_rect_0{self.cameras[0]} in "
                f"{self.calib_path.name} says {w}x{h}: expected the rectified images of the _sync release",
                self.image_dirs[0] / "0000000000.png",
            )

    def _read_sync_oxts(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(N,) ns stamps, (N, 30) records and paths of the sync oxts, one per image, strictly increasing."""
        oxts = self.folder / "oxts"
        t_ns, records, files = read_oxts_table(oxts)
        if len(t_ns) != len(self.times_ns):
            raise DatasetError(
                f"oxts has {len(t_ns)} records, image_0{self.cameras[0]} has {len(self.times_ns)} frames: "
                "the _sync release has one oxts record per frame",
                oxts / "timestamps.txt",
            )
        if np.any(np.diff(t_ns) <= 0):
            row = int(np.argmax(np.diff(t_ns) <= 0)) + 2
            raise DatasetError(f"oxts timestamps must increase strictly; line {row} does not", oxts / "timestamps.txt")
        bad = ~np.isfinite(records[:, :6]).all(axis=1)
        if bad.any():
            raise DatasetError("NaN or infinite lat, lon, alt, roll, pitch or yaw", files[int(np.argmax(bad))])
        return t_ns, records, files

    def _init_groundtruth(self, t_oxts: np.ndarray, records: np.ndarray) -> None:
        """T_world_cam at the image stamps, rebased to the first frame that has ground truth."""
        T_world_cam = oxts_to_poses(records) @ inv_T(self.T_cam_imu)
        T, self._gt_valid = poses_at_stamps(self.times_ns, t_oxts, T_world_cam)
        if not self._gt_valid.any():
            raise DatasetError("no image stamp lies within the oxts stamps", self.folder / "oxts" / "timestamps.txt")
        self.T_world_cam = inv_T(T[int(np.argmax(self._gt_valid))]) @ T
        if not self._gt_valid.all():
            log.warning(
                "%s: %d image stamps lie more than %d ms outside the oxts stamps: those frames have no ground truth",
                self.folder,
                int((~self._gt_valid).sum()),
                MAX_EXTRAPOLATION_NS // 1_000_000,
            )

    def _init_imu(self, t_oxts: np.ndarray, records: np.ndarray, files: list[str]) -> None:
        """IMU from DRIVE_extract/oxts when it exists, else from the sync oxts (said in imu_status)."""
        extract = self.root / self.date / f"{self.sequence}_extract" / "oxts"
        if extract.is_dir():
            report, self.imu_source = read_oxts(extract), extract
        else:
            self.imu_source = self.folder / "oxts"
            report = repair_oxts(t_oxts, records, files, self.imu_source)
        self._imu = OxtsImu(report, self.times_ns, self.T_cam_imu, self.imu_source.parent.name)
        self.imu_status = self._imu.status
        if not extract.is_dir():
            self.imu_status += f" (no {extract.parent.name}/oxts)"
        if self._imu.rate_hz < COARSE_IMU_HZ:
            self.imu_status += (
                f"; {self._imu.rate_hz:.0f} Hz is too coarse for the LSTM-IMU input (the paper feeds ~100 Hz, "
                "about 10 samples per frame interval; here about 1, interpolated to the fixed count): "
                "add the drive's _extract oxts for 100 Hz IMU"
            )
            if self.imu_source not in _WARNED:  # once per process, not once per shard
                _WARNED.add(self.imu_source)
                log.warning("%s: %s", self.sequence, self.imu_status)

    def __len__(self) -> int:
        return len(self.times_ns)

    def __getitem__(self, index: int) -> StereoFrame:
        i = check_index(index, len(self), f"KITTI raw {self.sequence}")
        pose = self.T_world_cam[i].copy() if self._gt_valid[i] else None
        return stereo_frame(self, i, f"{i:010d}.png", self._imu.interval(i), pose)
