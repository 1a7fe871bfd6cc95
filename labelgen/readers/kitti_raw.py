"""KITTI raw IMU (100 Hz oxts), for the KITTI odometry reader; the calibration chain is in
:mod:`labelgen.readers.kitti_calib`.

An odometry sequence is a frame range of one raw drive (``ODOMETRY_TO_RAW``).
Two IMU sources share ``frame_times_ns``, ``T_cam_imu``, ``status``, ``interval(i)``:
:class:`KittiRawImu` reads ``<date>/<drive>_extract/oxts`` (~100 Hz with its own
stamps, gaps, duplicates, unsorted stamps) and aligns it to the frame times of
``<date>/<drive>_sync/image_02/timestamps.txt``; ``VsvioImu`` (labelgen.readers.kitti_mat)
reads the pre-resampled ``<seq>.mat`` of Visual-Selective-VIO. :class:`OxtsImu`, the base of
KittiRawImu, cuts any repaired oxts stream into frame intervals; the raw drive reader
(labelgen.readers.kitti_drive) uses it for the extract or the sync oxts.
Frames: IMU x forward, y left, z up; cameras x right, y down, z forward.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.errors import DatasetError, ImuError, NoImuError
from labelgen.readers.base import ImuSamples, check_imu_arrays, check_index, interval_samples, read_text
from labelgen.readers.kitti_calib import raw_T_cam_imu, read_calib_file

# raw_T_cam_imu and read_calib_file live in kitti_calib and are re-exported here.
__all__ = [
    "ODOMETRY_TO_RAW",
    "KittiRawImu",
    "OxtsImu",
    "RawImu",
    "find_gaps",
    "load_mapping",
    "parse_kitti_timestamps",
    "raw_T_cam_imu",
    "read_calib_file",
    "read_oxts",
    "read_oxts_records",
    "read_oxts_table",
    "repair_oxts",
]

# Odometry sequence -> (raw drive, first, last): inclusive frame indices into the _sync folders.
ODOMETRY_TO_RAW: dict[str, tuple[str, int, int] | None] = {
    "00": ("2011_10_03_drive_0027", 0, 4540),
    "01": ("2011_10_03_drive_0042", 0, 1100),
    "02": ("2011_10_03_drive_0034", 0, 4660),
    "03": None,
    "04": ("2011_09_30_drive_0016", 0, 270),
    "05": ("2011_09_30_drive_0018", 0, 2760),
    "06": ("2011_09_30_drive_0020", 0, 1100),
    "07": ("2011_09_30_drive_0027", 0, 1100),
    "08": ("2011_09_30_drive_0028", 1100, 5170),
    "09": ("2011_09_30_drive_0033", 0, 1590),
    "10": ("2011_09_30_drive_0034", 0, 1200),
}
NO_RAW_REASON = {
    "03": "sequence 03 (2011_09_26_drive_0067) is not in the KITTI raw release: no IMU",
}
MAPPING_FILE = "odometry_mapping.txt"
OXTS_FIELDS = 30
OXTS_ACCEL = slice(11, 14)  # ax, ay, az: m/s^2, gravity included, IMU frame
OXTS_GYRO = slice(17, 20)  # wx, wy, wz: rad/s, IMU frame
GAP_FACTOR = 2.5  # a step longer than GAP_FACTOR x the median period is a gap

_DRIVE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_\d{4}$")
_STAMP = re.compile(r"^\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}(\.\d{1,9})?$")


def load_mapping(raw_root: Path) -> dict[str, tuple[str, int, int] | None]:
    """The official table, overridden by ``raw_root/odometry_mapping.txt`` when present.

    File lines: ``SEQ DRIVE FIRST LAST`` (inclusive sync indices); ``#`` starts a comment.
    """
    mapping = dict(ODOMETRY_TO_RAW)
    path = Path(raw_root) / MAPPING_FILE
    if path.is_file():
        for n, line in enumerate(read_text(path).splitlines(), start=1):
            fields = line.split("#", 1)[0].split()
            if fields:
                mapping[fields[0]] = _mapping_entry(fields, path, n)
    return mapping


def _mapping_entry(fields: list[str], path: Path, n: int) -> tuple[str, int, int]:
    ok = len(fields) == 4 and _DRIVE.match(fields[1]) and all(f.isdecimal() for f in fields[2:])
    if not ok or int(fields[2]) > int(fields[3]):
        raise DatasetError(
            f"line {n}: expected 'SEQ YYYY_MM_DD_drive_NNNN FIRST LAST' with FIRST <= LAST, found {' '.join(fields)!r}",
            path,
        )
    return fields[1], int(fields[2]), int(fields[3])


def parse_kitti_timestamps(path: Path) -> np.ndarray:
    """KITTI stamps ('2011-09-26 13:02:25.964389445' per line, UTC) -> (N,) int64 ns.

    Parsed as datetime64[ns], never through float seconds, so nanoseconds stay exact.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError("timestamp file is missing", path)
    lines = [s.strip() for s in read_text(path).rstrip().splitlines()]
    for n, line in enumerate(lines, start=1):
        if not _STAMP.match(line):
            raise DatasetError(f"line {n}: expected 'YYYY-MM-DD hh:mm:ss.f', found {line!r}", path)
    iso = [s.replace(" ", "T") for s in lines]
    try:
        return np.array(iso, dtype="datetime64[ns]").astype(np.int64)
    except ValueError:
        n = next(n for n, s in enumerate(iso, start=1) if not _parses(np.datetime64, s))
        raise DatasetError(f"line {n}: invalid date or time {lines[n - 1]!r}", path) from None


def _parses(convert, text: str) -> bool:
    """True when convert(text) does not raise ValueError (slow path for error messages)."""
    try:
        convert(text)
    except ValueError:
        return False
    return True


# --- oxts ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RawImu:
    """A repaired oxts stream in the IMU frame.

    t_ns: (N,) int64, strictly increasing. gyro: (N, 3) rad/s. accel: (N, 3) m/s^2, gravity
    included. n_unsorted: backward steps in the file; n_duplicates: repeated stamps dropped
    (first kept); gaps: (t_start_ns, t_end_ns) of steps longer than 2.5 x the median step.
    """

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    n_unsorted: int
    n_duplicates: int
    gaps: list[tuple[int, int]]


def read_oxts_records(paths: list[str | Path]) -> np.ndarray:
    """Oxts text files (one 30-field record each) -> (N, 30) float64, in the given order."""
    tokens: list[bytes] = []
    for path in paths:  # bytes read + split + one conversion: ~5x faster than np.loadtxt
        try:
            with open(path, "rb") as f:
                fields = f.read().split()
        except OSError as exc:
            raise ImuError(f"cannot read oxts record: {exc.strerror}", path) from None
        if len(fields) != OXTS_FIELDS:
            raise ImuError(f"expected {OXTS_FIELDS} oxts fields, found {len(fields)}", path)
        tokens.extend(fields)
    try:
        return np.array(tokens, dtype=np.float64).reshape(len(paths), OXTS_FIELDS)
    except ValueError:
        k = next(k for k, w in enumerate(tokens) if not _parses(float, w))
        word = tokens[k].decode(errors="replace")
        raise ImuError(f"expected numbers, found {word!r}", paths[k // OXTS_FIELDS]) from None


def read_oxts_table(folder: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``folder/timestamps.txt`` and ``folder/data/*.txt`` as they are on disk: (N,) int64 ns stamps,
    (N, 30) float64 records and the record paths, one record per stamp, in file order."""
    folder = Path(folder)
    t_ns = parse_kitti_timestamps(folder / "timestamps.txt")
    files = _data_files(folder / "data")
    if len(files) != len(t_ns):
        raise ImuError(
            f"expected one data/*.txt per line of timestamps.txt ({len(t_ns)}), found {len(files)}",
            folder,
        )
    return t_ns, read_oxts_records(files), files


def read_oxts(folder: Path) -> RawImu:
    """Read ``folder/timestamps.txt`` and ``folder/data/*.txt``; sort, de-duplicate, find gaps."""
    t_ns, records, files = read_oxts_table(folder)
    return repair_oxts(t_ns, records, files, Path(folder))


def repair_oxts(t_ns: np.ndarray, records: np.ndarray, files: list[str], folder: Path) -> RawImu:
    """The IMU fields of (N, 30) oxts records at (N,) stamps, sorted by time, de-duplicated, gaps found."""
    imu = records[:, np.r_[OXTS_GYRO, OXTS_ACCEL]]  # (N, 6): gyro | accel
    bad = ~np.isfinite(imu).all(axis=1)
    if bad.any():
        first = files[int(np.argmax(bad))]
        raise ImuError(f"NaN or infinite IMU field ({int(bad.sum())} records in all)", first)
    order = np.argsort(t_ns, kind="stable")
    keep = np.concatenate([[True], np.diff(t_ns[order]) > 0])
    t, imu = t_ns[order][keep], imu[order][keep]
    check_imu_arrays(t, imu[:, :3], imu[:, 3:], folder)
    n_unsorted = int((np.diff(t_ns) < 0).sum())
    return RawImu(t, imu[:, :3], imu[:, 3:], n_unsorted, int((~keep).sum()), find_gaps(t))


def _data_files(folder: Path) -> list[str]:
    """Sorted ``*.txt`` paths of `folder` (os.listdir: Path.glob costs ~7 us a file)."""
    if not folder.is_dir():
        raise ImuError("oxts data folder is missing", folder)
    return [os.path.join(folder, n) for n in sorted(os.listdir(folder)) if n.endswith(".txt")]


def find_gaps(t_ns: np.ndarray, factor: float = GAP_FACTOR) -> list[tuple[int, int]]:
    """(t_start_ns, t_end_ns) of each step of the (N,) stream longer than factor x median."""
    if len(t_ns) < 2:
        return []
    dt = np.diff(t_ns)
    return [(int(t_ns[i]), int(t_ns[i + 1])) for i in np.flatnonzero(dt > factor * np.median(dt))]


class OxtsImu:
    """A repaired oxts stream cut into the intervals between frame times.

    report: the :class:`RawImu`. frame_times_ns: (N,) int64 frame stamps. T_cam_imu: (4, 4) float64,
    maps IMU to the rectified camera of the frames. source: the oxts folder's name, for the status.
    """

    def __init__(self, report: RawImu, frame_times_ns: np.ndarray, T_cam_imu: np.ndarray, source: str):
        self.report, self.frame_times_ns, self.T_cam_imu = report, frame_times_ns, T_cam_imu
        period = float(np.median(np.diff(report.t_ns))) if len(report.t_ns) > 1 else float("nan")
        self.rate_hz = 1e9 / period
        self.max_gap_ns = int(GAP_FACTOR * period) if np.isfinite(period) else 0
        self.status = (
            f"{self.rate_hz:.0f} Hz raw oxts ({source}), {len(report.gaps)} gaps, "
            f"{report.n_duplicates} duplicates and {report.n_unsorted} unsorted stamps repaired"
        )

    def __len__(self) -> int:
        return len(self.frame_times_ns)

    def interval(self, i: int) -> ImuSamples | None:
        """Samples from frame i-1 to i, ends interpolated (valid=False at a gap); None at 0."""
        i = check_index(i, len(self), "KITTI raw IMU")
        if i == 0:
            return None
        t0, t1 = int(self.frame_times_ns[i - 1]), int(self.frame_times_ns[i])
        r = self.report
        return interval_samples(r.t_ns, r.gyro, r.accel, t0, t1, self.max_gap_ns)


class KittiRawImu(OxtsImu):
    """Raw oxts of one odometry sequence, cut into frame intervals.

    frame_times_ns: (N,) int64, image_02 stamps of sync frames first..last.
    T_cam_imu: (4, 4) float64, maps IMU to rectified cam0. report: the :class:`RawImu`.
    """

    def __init__(self, raw_root: Path, sequence: str, n_frames: int):
        raw_root = Path(raw_root)
        drive, first, last = _resolve_drive(raw_root, sequence)
        date_dir = raw_root / drive[:10]
        sync, oxts = date_dir / f"{drive}_sync", date_dir / f"{drive}_extract" / "oxts"
        for folder in (sync, oxts):
            if not folder.is_dir():
                raise NoImuError(f"raw drive folder for sequence {sequence} is missing", folder)
        stamps = sync / "image_02" / "timestamps.txt"
        frame_times = _frame_times(stamps, first, last, n_frames)
        T_cam_imu = raw_T_cam_imu(raw_root, drive[:10], camera=0)
        super().__init__(read_oxts(oxts), frame_times, T_cam_imu, f"{drive}_extract")


def _resolve_drive(raw_root: Path, sequence: str) -> tuple[str, int, int]:
    """(drive, first, last) of `sequence`, or a DatasetError saying why there is no IMU."""
    mapping = load_mapping(raw_root)
    if mapping.get(sequence) is not None:
        return mapping[sequence]
    if sequence in NO_RAW_REASON:
        raise NoImuError(NO_RAW_REASON[sequence])
    known = ", ".join(sorted(k for k, v in mapping.items() if v is not None))
    raise NoImuError(f"no raw drive is mapped to sequence '{sequence}' (mapped: {known})", raw_root)


def _frame_times(path: Path, first: int, last: int, n_frames: int) -> np.ndarray:
    """(n_frames,) int64 ns stamps of sync frames first..last, checked against n_frames."""
    stamps = parse_kitti_timestamps(path)
    if last - first + 1 != n_frames or last >= len(stamps):
        raise DatasetError(
            f"expected sync frames {first}..{last} ({last - first + 1} frames, file has "
            f"{len(stamps)} stamps) to match the {n_frames} odometry frames",
            path,
        )
    times = stamps[first : last + 1]
    if np.any(np.diff(times) <= 0):
        raise DatasetError("frame timestamps must increase strictly", path)
    return times
