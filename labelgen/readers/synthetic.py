"""Synthetic sequences from ``labelgen synth``: read through the real KITTI, KITTI raw or EuRoC
reader, plus a companion reader of the exact ground truth in ``truth/``."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from labelgen.errors import DatasetError
from labelgen.readers.base import StereoFrame, check_index
from labelgen.readers.euroc import EurocReader
from labelgen.readers.kitti import KittiReader
from labelgen.readers.kitti_drive import KittiDriveReader

TRUTH_KEYS = ("depth", "disparity", "flow", "dynamic", "object_id")


@dataclass(frozen=True)
class SyntheticTruth:
    """Exact ground truth of one left frame (H x W arrays).

    depth: float32 z-depth, m, inf for sky. disparity: float32 f*b/depth, px,
    0 for sky. flow: (H, W, 2) float32 to the next frame's left image, px,
    NaN where the point is behind the next camera. dynamic: bool, on an
    independently moving object. object_id: uint16, 0 for sky (kinds in meta.json).
    """

    depth: np.ndarray
    disparity: np.ndarray
    flow: np.ndarray
    dynamic: np.ndarray
    object_id: np.ndarray


def read_meta(folder: Path) -> dict:
    path = folder / "meta.json"
    if not path.is_file():
        raise DatasetError("not a synthetic sequence: meta.json is missing (make one with 'labelgen synth')", folder)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"meta.json is not valid JSON: {exc}", path) from None


def read_truth(path: Path) -> SyntheticTruth:
    """Read one truth/NNNNNN.npz file, checking that every array is there."""
    if not path.is_file():
        raise DatasetError("ground-truth file is missing", path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in TRUTH_KEYS if k not in data.files]
            if missing:
                raise DatasetError(f"ground truth lacks {', '.join(missing)}", path)
            return SyntheticTruth(**{k: data[k] for k in TRUTH_KEYS})
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise DatasetError(f"ground-truth file is corrupt: {exc}", path) from None


class SyntheticReader:
    """A sequence written by ``labelgen synth`` (KITTI or EuRoC layout) with its ground truth.

    root: a folder of synthetic sequences (or one sequence folder, sequence '.').
    Frames come from the layout's own reader; ``truth(i)`` adds the exact
    depth, disparity, flow, dynamic mask and object ids.
    """

    dataset = "synthetic"

    def __init__(self, root: Path, sequence: str, colour: bool = False):
        self.folder = Path(root) / sequence
        self.sequence = self.folder.resolve().name if sequence == "." else sequence
        self.meta = read_meta(self.folder)
        if self.meta.get("layout") == "kitti":
            self.inner = KittiReader(self.folder, "00", raw_root=self.folder / "raw", colour=colour)
        elif self.meta.get("layout") == "kitti-raw":
            (drive,) = KittiDriveReader.sequences(self.folder)  # synth writes one drive
            self.inner = KittiDriveReader(self.folder, drive, colour=colour)
        elif self.meta.get("layout") == "euroc":
            self.inner = EurocReader(self.folder, ".", colour=colour)
        else:
            raise DatasetError(
                f"meta.json layout must be 'kitti', 'kitti-raw' or 'euroc', found {self.meta.get('layout')!r}",
                self.folder / "meta.json",
            )
        self.K, self.baseline = self.inner.K, self.inner.baseline
        self.image_size, self.T_cam_imu = self.inner.image_size, self.inner.T_cam_imu
        self.imu_status, self.times_ns = self.inner.imu_status, self.inner.times_ns
        self.T_gt_world = np.array(self.meta["T_gt_world"])  # z-up synthetic world -> GT pose frame

    @classmethod
    def sequences(cls, root: Path) -> list[str]:
        root = Path(root)
        if (root / "meta.json").is_file():
            return ["."]
        if not root.is_dir():
            raise DatasetError("expected a folder of synthetic sequences (each with meta.json)", root)
        names = sorted(p.name for p in root.iterdir() if (p / "meta.json").is_file())
        if not names:
            raise DatasetError("no synthetic sequences: expected meta.json here or in its sub-folders", root)
        return names

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, index: int) -> StereoFrame:
        return replace(self.inner[index], dataset=self.dataset, sequence=self.sequence)

    def truth(self, index: int) -> SyntheticTruth:
        i = check_index(index, len(self), f"synthetic {self.sequence}")
        return read_truth(self.folder / "truth" / f"{i:06d}.npz")

    def imu_state(self) -> np.ndarray:
        """(M, 17) true IMU states: t_ns, p (3), q xyzw (4), v (3), gyro bias (3), accel bias (3), z-up world."""
        return np.loadtxt(self.folder / "truth" / "imu_state.csv", delimiter=",", ndmin=2)
