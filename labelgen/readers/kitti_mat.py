"""The pre-resampled KITTI IMU of Visual-Selective-VIO (``<seq>.mat``), the KITTI reader's second IMU source."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labelgen.errors import ImuError
from labelgen.readers.base import ImuSamples, check_imu_arrays, check_index


class VsvioImu:
    """Visual-Selective-VIO layout: ``<seq>.mat``, key ``imu_data_interp``.

    10*(N-1)+1 rows x 6 (ax, ay, az m/s^2; wx, wy, wz rad/s; IMU frame); row 10*(i-1)+j
    lies at t_{i-1} + j (t_i - t_{i-1}) / 10, so each frame interval holds 11 rows. A file of more
    rows on that grid (the whole sequence) gives its first rows to an excerpt that starts at frame 0.
    frame_times_ns: (N,) int64. T_cam_imu: (4, 4) or None (the .mat does not store it).
    """

    RATE = 10  # rows per frame interval

    def __init__(self, mat_path: Path, frame_times_ns: np.ndarray, T_cam_imu: np.ndarray | None = None):
        path = Path(mat_path)
        data = _load_mat(path).get("imu_data_interp")
        if data is None:
            raise ImuError("expected key 'imu_data_interp'", path)
        if not isinstance(data, np.ndarray) or data.dtype.kind not in "fiu":
            found = type(data).__name__ if not isinstance(data, np.ndarray) else f"an array of {data.dtype}"
            raise ImuError(f"'imu_data_interp' must be a numeric matrix, found {found}", path)
        self.frame_times_ns = np.asarray(frame_times_ns, dtype=np.int64)
        rows = self.RATE * (len(self.frame_times_ns) - 1) + 1
        whole = data.shape[0]
        prefix = data.ndim == 2 and whole > rows and (whole - 1) % self.RATE == 0
        if prefix:  # the whole sequence's file for the first frames on disk (an excerpt from frame 0)
            data = data[:rows]
        if data.shape != (rows, 6):
            raise ImuError(
                f"expected {rows} rows x 6 for {len(self.frame_times_ns)} frames, "
                f"found {data.shape[0]} rows x {data.shape[1]}",
                path,
            )
        self.t_ns = self._grid_times()
        self.accel, self.gyro = data[:, :3].astype(np.float64), data[:, 3:].astype(np.float64)
        check_imu_arrays(self.t_ns, self.gyro, self.accel, path)
        self.T_cam_imu = T_cam_imu
        part = f", its first {rows} of {whole} rows: the frames on disk start the sequence" if prefix else ""
        self.status = (
            f"100 Hz pre-resampled (.mat, {path.name}{part}, 11 samples per frame interval), "
            "gaps not visible (a resampled grid without stamps)"
        )

    def _grid_times(self) -> np.ndarray:
        """(10*(N-1)+1,) int64 ns: each frame interval split into 10 equal steps."""
        t = self.frame_times_ns
        j = np.arange(self.RATE)
        rows = t[:-1, None] + (j[None, :] * np.diff(t)[:, None]) // self.RATE  # (N-1, 10)
        return np.concatenate([rows.reshape(-1), t[-1:]])

    def __len__(self) -> int:
        return len(self.frame_times_ns)

    def interval(self, i: int) -> ImuSamples | None:
        """The 11 rows from frame i-1 to frame i, both ends included; None for frame 0."""
        i = check_index(i, len(self), "pre-resampled IMU")
        if i == 0:
            return None
        rows = slice(self.RATE * (i - 1), self.RATE * i + 1)
        return ImuSamples(self.t_ns[rows], self.gyro[rows], self.accel[rows])


def _load_mat(path: Path) -> dict:
    """scipy.io.loadmat with its failures (missing, corrupt, MATLAB v7.3) as ImuError."""
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    if not path.is_file():
        raise ImuError("pre-resampled IMU file is missing", path)
    try:
        return loadmat(path)
    except (MatReadError, ValueError, OSError, NotImplementedError) as exc:
        raise ImuError(f"cannot read .mat file: {_first_line(exc)}", path) from None
    except Exception as exc:  # scipy raises many more types (TypeError, IndexError, zlib.error) on a corrupt file
        raise ImuError(f"cannot read .mat file, corrupt ({type(exc).__name__}: {_first_line(exc)})", path) from None


def _first_line(exc: BaseException) -> str:
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
