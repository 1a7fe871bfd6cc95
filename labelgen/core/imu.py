"""IMU kinematics shared by the label stages and the tests: strapdown integration."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

GRAVITY_Z_UP = np.array([0.0, 0.0, -9.81])


def integrate(
    t_s: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    R0: np.ndarray,
    v0: np.ndarray,
    p0: np.ndarray,
    gravity: np.ndarray = GRAVITY_Z_UP,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate IMU samples from the first to the last timestamp (trapezoidal rule).

    t_s: (N,) seconds; gyro (N, 3) rad/s and accel (N, 3) m/s^2 in the IMU
    frame; R0 (3, 3) R_world_imu, v0, p0 (3,) world velocity and position at
    t_s[0]. Returns R_world_imu, velocity and position at t_s[-1].
    """
    R, v, p = np.asarray(R0, float), np.asarray(v0, float), np.asarray(p0, float)
    for k in range(len(t_s) - 1):
        dt = t_s[k + 1] - t_s[k]
        R_next = R @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * dt).as_matrix()
        a0, a1 = R @ accel[k] + gravity, R_next @ accel[k + 1] + gravity
        p = p + v * dt + (2 * a0 + a1) / 6 * dt**2
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
    return R, v, p
