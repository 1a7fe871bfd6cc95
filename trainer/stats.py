"""Training-data statistics: those that scale the networks' inputs and outputs (ModelConfig.normalise),
and the mean label motion of evaluation's constant-velocity baseline.

Computed once from the training shards before training, stored in the model's
state dict or the checkpoint and reused unchanged at evaluation. A horizontal
flip with probability p changes the signs of some IMU and se3 components, so
the scaling statistics are those of the augmented stream: a mixture of the raw
and the flipped values with weights 1 - p and p.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.core import se3 as np_se3
from labelgen.shards import iter_records
from trainer.data import FLIP_SE3, flip_imu, manifest_entry
from trainer.errors import DataError

IMU_STD_FLOOR = 1e-3  # m/s^2 or rad/s: a channel that never moves is not blown up
SE3_STD_FLOOR = 1e-4  # rad or m


@dataclass(frozen=True)
class Statistics:
    """Per-channel means and standard deviations: imu over [accel (3) m/s^2, gyro (3) rad/s] readings,
    se3 over valid Stereo-se3 labels [omega (3) rad, rho (3) m]; mean_step: mean |t| of a pair (m);
    preintegration: (6, 7) least-squares map [W | b] from a pair's standardised mean reading to its
    standardised se3 label (None without IMU): the first-order preintegration, e.g. omega ~ R_cam_imu
    * mean gyro * dt, which starts LSTM-IMU's skip path (ModelConfig.imu_skip). pair_seconds: median
    duration of a pair (s); pair_intervals: median IMU sampling intervals per pair (samples - 1; 0
    without IMU). With them a pair that spans more time than the training pairs (a dropped camera
    frame) is scaled, by LSTM-IMU and the motion baselines, instead of read as one nominal interval."""

    imu_mean: np.ndarray
    imu_std: np.ndarray
    se3_mean: np.ndarray
    se3_std: np.ndarray
    mean_step: float
    preintegration: np.ndarray | None = None
    pair_seconds: float = 0.0
    pair_intervals: float = 0.0

    def to_dict(self) -> dict:
        """Plain lists and floats, for checkpoints."""
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}


def _mixture(raw: np.ndarray, flipped: np.ndarray, p: float, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std per column of the mixture (1 - p) raw + p flipped; raw, flipped: [M x 6]."""
    mean = (1 - p) * raw.mean(0) + p * flipped.mean(0)
    second = (1 - p) * (raw**2).mean(0) + p * (flipped**2).mean(0)
    return mean, np.maximum(np.sqrt(np.maximum(second - mean**2, 0.0)), floor)


def training_statistics(shards: Sequence[Path], flip: float = 0.0) -> Statistics:
    """Statistics of the training shards' IMU readings and valid labels (see the module docstring)."""
    imu, imu_flipped, se3, pairs, seconds = [], [], [], [], []
    for path in shards:
        for r in iter_records(path):
            seconds.append(r.seconds)
            good = r.valid_pair and np.isfinite(r.se3).all()
            if good:
                se3.append(r.se3)
            if r.has_imu and r.imu_valid:
                readings = np.concatenate([r.imu_accel, r.imu_gyro], axis=1)  # [N x 6]
                if np.isfinite(readings).all():
                    imu.append(readings)
                    imu_flipped.append(flip_imu(readings, r.T_cam_imu))
                    if good:
                        pairs.append((readings.mean(0), imu_flipped[-1].mean(0), r.se3))
    if not se3:
        raise DataError(f"no valid pairs in the {len(shards)} training shard(s) to take statistics from")
    se3 = np.asarray(se3, dtype=np.float64)  # [M x 6]
    se3_mean, se3_std = _mixture(se3, se3 * FLIP_SE3, flip, SE3_STD_FLOOR)
    if imu:
        raw, flipped = np.concatenate(imu), np.concatenate(imu_flipped)
        imu_mean, imu_std = _mixture(raw, flipped, flip, IMU_STD_FLOOR)
    else:  # vision only (VO-F) on shards without IMU
        imu_mean, imu_std = np.zeros(6), np.ones(6)
    steps = np.linalg.norm(np_se3.exp(se3)[:, :3, 3], axis=1)  # [M] m per pair
    intervals = float(np.median([len(x) - 1 for x in imu])) if imu else 0.0
    stats = Statistics(
        imu_mean,
        imu_std,
        se3_mean,
        se3_std,
        mean_step=float(steps.mean()),
        pair_seconds=float(np.median(seconds)),
        pair_intervals=intervals,
    )
    return dataclasses.replace(stats, preintegration=_preintegration(pairs, stats, flip)) if pairs else stats


def _preintegration(pairs, stats: Statistics, flip: float) -> np.ndarray:
    """(6, 7) [W | b]: least squares of standardised se3 on standardised mean readings, raw and flipped
    pairs weighted 1 - p and p (see Statistics)."""
    raw, flipped, se3 = (np.asarray(x, dtype=np.float64) for x in zip(*pairs, strict=True))
    X = np.concatenate([raw, flipped])  # [2M x 6]
    Y = np.concatenate([se3, se3 * FLIP_SE3])  # [2M x 6]
    w = np.sqrt(np.concatenate([np.full(len(raw), 1 - flip), np.full(len(raw), flip)]))[:, None]
    X = np.concatenate([(X - stats.imu_mean) / stats.imu_std, np.ones((len(X), 1))], 1) * w  # [2M x 7]
    Y = (Y - stats.se3_mean) / stats.se3_std * w
    solution, *_ = np.linalg.lstsq(X, Y, rcond=None)  # [7 x 6]
    return solution.T


def mean_label_motion(shards: Sequence[Path]) -> np.ndarray:
    """(6,) mean Stereo-se3 of the training shards, from their folders' manifests (labelgen's per-pair
    stats) where present, else read from the shards."""
    motions = []
    for path in shards:
        entry = manifest_entry(path)
        if entry is not None and entry.get("stats", {}).get("se3"):
            motions += entry["stats"]["se3"]
        else:
            motions += [r.se3.tolist() for r in iter_records(path) if r.valid_pair]
    if not motions:
        raise DataError("no training labels to take the constant-velocity motion from")
    return np.asarray(motions, dtype=np.float64).mean(axis=0)
