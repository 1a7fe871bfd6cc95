"""Training-time augmentation of a window: a horizontal flip (with the matching sign changes of flow,
pose and IMU) and intensity jitter. Drawn once per window by :class:`trainer.data.ShardWindows`."""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from trainer.data import DataConfig


@dataclass(frozen=True)
class Augmentation:
    """One window's augmentation: a horizontal flip, and intensity gain and offset (on [0, 1] images)."""

    flip: bool = False
    gain: float = 1.0
    offset: float = 0.0


def draw_augmentation(config: DataConfig, rng: random.Random) -> Augmentation:
    """Always two draws, so that the stream of draws does not depend on the settings' values."""
    flip, jitter = rng.random() < config.flip, rng.uniform(-1.0, 1.0)
    return Augmentation(flip, 1.0 + config.jitter * jitter, config.jitter * jitter / 2)


# A horizontal flip mirrors the camera frame with M = diag(-1, 1, 1): T -> M T M. For se3 = [omega, rho]
# the rotation vector is a pseudo-vector (omega -> det(M) M omega) and rho a vector (rho -> M rho).
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
FLIP_SE3 = np.array([1, -1, -1, -1, 1, 1], dtype=np.float32)


def flip_imu(imu: np.ndarray, T_cam_imu: np.ndarray | None) -> np.ndarray:
    """[N x 6] [accel, gyro] in the IMU frame under the camera mirror M: the mirror in IMU coordinates is
    M_i = R^T M R (R = rotation of T_cam_imu); accel -> M_i accel, gyro (pseudo-vector) -> -M_i gyro.
    The lever arm between camera and IMU is ignored (exact for accelerations of a rigid body only
    without rotation)."""
    if T_cam_imu is None:
        return imu
    R = T_cam_imu[:3, :3]
    M_i = R.T @ MIRROR[:3, :3] @ R
    return np.concatenate([imu[:, :3] @ M_i.T, -(imu[:, 3:] @ M_i.T)], axis=1)
