"""What a config leaves to chance, drawn from its seed: the speed, the IMU's initial biases and the
camera-IMU extrinsics of one sequence.

Each quantity has its own random stream (the seed and a fixed tag), so one drawn setting does not move
another, and the scene and IMU noise streams (seeded by the seed alone) stay as they were. Settings
given as plain values are returned unchanged, so the default config reproduces the fixed rig exactly.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import make_T
from labelgen.synth import imu as imu_model
from labelgen.synth.config import SynthConfig
from labelgen.synth.layouts import rig_T_cam_imu

_SPEED, _GYRO, _ACCEL, _EXTRINSIC = 101, 102, 103, 104  # stream tags


def _rng(seed: int, tag: int) -> np.random.Generator:
    return np.random.default_rng([seed, tag])


def random_vector(rng: np.random.Generator, largest: float) -> np.ndarray:
    """(3,) vector of a uniformly random direction and a length uniform in [0, largest]."""
    direction = rng.standard_normal(3)
    return direction / np.linalg.norm(direction) * rng.uniform(0.0, largest)


def speed(cfg: SynthConfig) -> float:
    """The speed of the 'car' trajectory, m/s: cfg.speed, or drawn uniformly from cfg.speed_range."""
    if cfg.speed_range is None:
        return cfg.speed
    lo, hi = cfg.speed_range
    return float(_rng(cfg.seed, _SPEED).uniform(lo, hi))


def imu_noise(cfg: SynthConfig) -> imu_model.ImuNoise:
    """The IMU's noise model with this sequence's initial biases (a perfect IMU when cfg.imu_noise is off)."""
    if not cfg.imu_noise:
        return imu_model.ImuNoise.off()
    gyro, accel = tuple(cfg.gyro_bias), tuple(cfg.accel_bias)
    if cfg.gyro_bias_max is not None:
        gyro = tuple(float(x) for x in random_vector(_rng(cfg.seed, _GYRO), cfg.gyro_bias_max))
    if cfg.accel_bias_max is not None:
        accel = tuple(float(x) for x in random_vector(_rng(cfg.seed, _ACCEL), cfg.accel_bias_max))
    return imu_model.ImuNoise(gyro_bias0=gyro, accel_bias0=accel)


def T_cam_imu(cfg: SynthConfig) -> np.ndarray:
    """(4, 4) float64 camera-IMU extrinsics (maps IMU to camera) of this sequence's rig: the layout's,
    with the IMU turned about its own origin by an angle uniform in [0, deg] about a random axis and
    moved by a random vector of length uniform in [0, m] in its own frame (cfg.extrinsic_jitter)."""
    base = rig_T_cam_imu(cfg.layout)
    deg, metres = cfg.extrinsic_jitter
    if deg == 0 and metres == 0:
        return base
    rng = _rng(cfg.seed, _EXTRINSIC)
    turn = Rotation.from_rotvec(random_vector(rng, np.radians(deg))).as_matrix()
    return base @ make_T(turn, random_vector(rng, metres))
