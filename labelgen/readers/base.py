"""What every dataset reader returns, and the checks they share.

A reader opens one sequence; ``reader[i]`` is a frozen :class:`StereoFrame`.
Optional data is an explicit ``None`` (``reader.truth`` too, outside synthetic
data); ``reader.imu_status`` says in words why a sequence has no IMU.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import cv2
import numpy as np

from labelgen.errors import CalibrationError, DatasetError, ImageError, ImuError, LabelgenError

if TYPE_CHECKING:
    from labelgen.readers.synthetic import SyntheticTruth


@dataclass(frozen=True)
class ImuSamples:
    """IMU samples of one frame interval, in the IMU frame.

    t_ns: (N,) int64, non-decreasing, from the previous frame time to this one.
    gyro: (N, 3) float64 angular rate, rad/s. accel: (N, 3) float64 specific
    force, m/s^2, gravity included. ``valid`` is False when the interval has a
    gap (then only the measured samples are given, nothing is interpolated
    across it) and ``reason`` says why.
    """

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    valid: bool = True
    reason: str | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class StereoFrame:
    """One rectified stereo frame with everything the labeller needs.

    left, right: (H, W) uint8 grey or (H, W, 3) uint8 RGB, rectified.
    K: (3, 3) float64 intrinsics of the rectified left camera, pixels.
    baseline: metres, right camera at +baseline along the left camera's x.
    T_cam_imu: (4, 4) float64, maps IMU coordinates to the left camera; None
    when the dataset has no IMU calibration.
    imu: samples of the interval ending at this frame; None for the first
    frame and for sequences without IMU.
    T_world_cam: (4, 4) float64 ground-truth pose of the left rectified camera;
    None when the dataset has none.
    """

    dataset: str
    sequence: str
    index: int
    t_ns: int
    left: np.ndarray
    right: np.ndarray
    K: np.ndarray
    baseline: float
    T_cam_imu: np.ndarray | None
    imu: ImuSamples | None
    T_world_cam: np.ndarray | None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.left.shape[1], self.left.shape[0]


@runtime_checkable
class SequenceReader(Protocol):
    """One sequence of a stereo (+ IMU) dataset."""

    dataset: str
    sequence: str
    K: np.ndarray
    baseline: float
    image_size: tuple[int, int]
    T_cam_imu: np.ndarray | None
    imu_status: str
    times_ns: np.ndarray  # (N,) int64 frame times
    # truth(i): the exact depth, flow and movers of frame i (labelgen.readers.synthetic.SyntheticTruth)
    # where the data is rendered; None for recorded data
    truth: Callable[[int], SyntheticTruth] | None

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> StereoFrame: ...


def check_index(index: int, length: int, what: str) -> int:
    """Normalise a frame index (negative counts from the end) or raise IndexError."""
    if not -length <= index < length:
        raise IndexError(f"{what}: frame {index} out of range 0..{length - 1}")
    return index % length


def load_image(path: Path, colour: bool) -> np.ndarray:
    """Read an image: (H, W) uint8 grey, or (H, W, 3) uint8 RGB when colour is True."""
    if not path.is_file():
        raise ImageError("image file is missing", path)
    data = np.fromfile(path, dtype=np.uint8)
    flags = cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise ImageError("cannot decode image (corrupt or not an image)", path)
    if image.dtype != np.uint8:
        raise ImageError(f"expected an 8-bit image, found dtype {image.dtype}", path)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if colour else image


def load_stereo_pair(left: Path, right: Path, colour: bool) -> tuple[np.ndarray, np.ndarray]:
    """Read a stereo pair and check that both images have the same size."""
    a, b = load_image(left, colour), load_image(right, colour)
    if a.shape != b.shape:
        raise ImageError(
            f"left/right size mismatch: left {left.name} is {a.shape[1]}x{a.shape[0]}, "
            f"right is {b.shape[1]}x{b.shape[0]}",
            right,
        )
    return a, b


def read_text(path: Path, error: type[LabelgenError] = DatasetError) -> str:
    """The text of a dataset file; error naming the file when its bytes are not UTF-8 (a binary or
    corrupt file where text belongs)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"not a text file: byte {exc.start} is not UTF-8 ({exc.reason})", path) from None


def check_pinhole(K: np.ndarray, what: str, path: Path) -> None:
    """K (3, 3) must be a pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with finite entries and
    positive focal lengths fx, fy (pixels); CalibrationError naming what (e.g. "P0") and the file."""
    K = np.asarray(K, dtype=np.float64)
    shape = K[1, 0] == 0.0 and K[2].tolist() == [0.0, 0.0, 1.0]
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and shape):
        raise CalibrationError(
            f"{what}: expected a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 pixels, "
            f"found fx = {K[0, 0]:g}, fy = {K[1, 1]:g}, rows {K[1].tolist()} and {K[2].tolist()}",
            path,
        )


def data_line_numbers(path: Path, comment: str = "#") -> list[int]:
    """1-based line numbers of a text file's data rows (not blank, not starting with comment), in order."""
    lines = read_text(path).splitlines()
    return [n for n, line in enumerate(lines, start=1) if line.strip() and not line.lstrip().startswith(comment)]


def check_imu_arrays(
    t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, path: Path, lines: list[int] | None = None
) -> None:
    """Validate raw IMU arrays before any math sees them: shapes, finiteness, time order.

    lines: the file line number of each sample (text files), so that messages name the line;
    without it they name the 0-based sample.
    """
    if t_ns.ndim != 1 or gyro.shape != (len(t_ns), 3) or accel.shape != (len(t_ns), 3):
        raise ImuError(
            f"expected N timestamps with (N, 3) gyro and accel, found {t_ns.shape}, {gyro.shape}, {accel.shape}",
            path,
        )

    def where(i: int) -> str:
        return f"line {lines[i]}" if lines is not None else f"sample {i}"

    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1))
    if bad.any():
        raise ImuError(
            f"{int(bad.sum())} IMU samples are NaN or infinite (first at {where(int(np.argmax(bad)))})", path
        )
    if len(t_ns) > 1 and np.any(np.diff(t_ns) <= 0):
        row = int(np.argmax(np.diff(t_ns) <= 0)) + 1
        raise ImuError(f"IMU timestamps must increase strictly; {where(row)} does not", path)


def interval_samples(
    t_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    t0_ns: int,
    t1_ns: int,
    max_gap_ns: int,
) -> ImuSamples:
    """IMU samples of the interval [t0, t1] from a strictly increasing stream.

    The result holds the measured samples strictly inside (t0, t1) plus
    samples linearly interpolated at t0 and t1, so both interval ends are
    present. Where two neighbouring samples (ends included) are further apart
    than max_gap_ns, or the stream does not cover [t0, t1], nothing is
    interpolated: the measured samples inside are returned with valid=False.
    """
    inside = (t_ns > t0_ns) & (t_ns < t1_ns)
    ti, gi, ai = t_ns[inside], gyro[inside], accel[inside]
    if len(t_ns) == 0 or t0_ns < t_ns[0] or t1_ns > t_ns[-1]:
        return ImuSamples(ti, gi, ai, False, "IMU stream does not cover the interval")
    lo = int(np.searchsorted(t_ns, t0_ns, side="right")) - 1
    hi = int(np.searchsorted(t_ns, t1_ns, side="left"))
    span = t_ns[lo : hi + 1]
    gaps = np.diff(span)
    if len(gaps) and gaps.max() > max_gap_ns:
        return ImuSamples(ti, gi, ai, False, f"IMU gap of {gaps.max() / 1e6:.1f} ms")
    ends = np.array([0.0, float(t1_ns - t0_ns)])  # relative to t0: float64 keeps ns exact
    tf = (t_ns - t0_ns).astype(np.float64)
    g_end = np.stack([np.interp(ends, tf, gyro[:, k]) for k in range(3)], axis=1)
    a_end = np.stack([np.interp(ends, tf, accel[:, k]) for k in range(3)], axis=1)
    return ImuSamples(
        t_ns=np.concatenate([[t0_ns], ti, [t1_ns]]).astype(np.int64),
        gyro=np.concatenate([g_end[:1], gi, g_end[1:]]),
        accel=np.concatenate([a_end[:1], ai, a_end[1:]]),
    )
