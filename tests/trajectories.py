"""Seeded trajectories and the real KITTI 00 poses shared by the metric and pose-file tests."""

from __future__ import annotations

import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import chain
from labelgen.readers.kitti import read_kitti_poses


def kitti_00(realdata, system: str) -> tuple[np.ndarray, np.ndarray]:
    folder = realdata / "evo"
    return read_kitti_poses(folder / "KITTI_00_gt.txt"), read_kitti_poses(folder / f"KITTI_00_{system}.txt")


def curve(n: int = 200, seed: int = 0) -> np.ndarray:
    """A seeded wiggly 3D trajectory (n, 4, 4): about 1 m forward per pose, turning a few degrees."""
    rng = np.random.default_rng(seed)
    omega = 0.05 * rng.normal(size=(n - 1, 3))  # rad
    rho = [0.0, 0.0, 1.0] + 0.1 * rng.normal(size=(n - 1, 3))  # m
    return chain(se3.exp(np.concatenate([omega, rho], axis=1)))
