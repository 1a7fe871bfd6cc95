"""IMU synthesized from a camera trajectory: ideal readings plus the usual noise model.

Noise model (Kalibr / EuRoC ``sensor.yaml`` convention): white noise of
density sigma (per sqrt(Hz)) gives a discrete std of sigma / sqrt(dt); the
bias performs a random walk of density sigma_b, so each step adds
sigma_b * sqrt(dt) * N(0, 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelgen.synth.trajectory import GRAVITY, Trajectory

# EuRoC imu0 (ADIS16448) sensor.yaml values.
EUROC_GYRO_NOISE = 1.6968e-04  # rad / s / sqrt(Hz)
EUROC_GYRO_WALK = 1.9393e-05  # rad / s^2 / sqrt(Hz)
EUROC_ACCEL_NOISE = 2.0000e-3  # m / s^2 / sqrt(Hz)
EUROC_ACCEL_WALK = 3.0000e-3  # m / s^3 / sqrt(Hz)


@dataclass(frozen=True)
class ImuNoise:
    """Noise densities and initial biases; ``ImuNoise.off()`` gives a perfect IMU."""

    gyro_noise: float = EUROC_GYRO_NOISE
    gyro_walk: float = EUROC_GYRO_WALK
    accel_noise: float = EUROC_ACCEL_NOISE
    accel_walk: float = EUROC_ACCEL_WALK
    gyro_bias0: tuple[float, float, float] = (0.002, -0.001, 0.0015)  # rad/s
    accel_bias0: tuple[float, float, float] = (0.05, -0.03, 0.04)  # m/s^2

    @classmethod
    def off(cls) -> ImuNoise:
        return cls(0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class ImuStream:
    """t_s (M,) seconds; gyro, accel (M, 3) in the IMU frame; true biases (M, 3)."""

    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray


def ideal_imu(traj: Trajectory, T_cam_imu: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free gyro (rad/s) and specific force (m/s^2), both (M, 3) in the IMU frame.

    T_cam_imu: (4, 4) maps IMU coordinates to the camera. The IMU sits at
    r = T_cam_imu[:3, 3] in the camera frame, so its world acceleration is
    a_cam + R_world_cam (alpha x r + omega x (omega x r)).
    """
    R_ci, r = T_cam_imu[:3, :3], T_cam_imu[:3, 3]
    w = traj.angular_rate(t)  # (M, 3) camera frame
    alpha = traj.angular_acceleration(t)
    R_wc = traj.rotation(t).as_matrix()  # (M, 3, 3)
    lever = np.cross(alpha, r) + np.cross(w, np.cross(w, r))
    a_world = traj.acceleration(t) + np.einsum("mij,mj->mi", R_wc, lever)
    f_cam = np.einsum("mji,mj->mi", R_wc, a_world - GRAVITY)  # R_wc^T (a - g)
    return w @ R_ci, f_cam @ R_ci  # R_ci^T applied row-wise


def imu_velocity(traj: Trajectory, T_cam_imu: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, 3) world velocity of the IMU origin: v_cam + R_world_cam (omega x r)."""
    r = T_cam_imu[:3, 3]
    lever = np.cross(traj.angular_rate(t), r)
    return traj.velocity(t) + np.einsum("mij,mj->mi", traj.rotation(t).as_matrix(), lever)


def synthesize(
    traj: Trajectory,
    T_cam_imu: np.ndarray,
    rate_hz: float,
    duration: float,
    noise: ImuNoise,
    seed: int,
    t_start: float = 0.0,
) -> ImuStream:
    """IMU stream at rate_hz over [t_start, duration] s with white noise and bias random walk."""
    rng = np.random.default_rng(seed)
    t = np.arange(t_start, duration + 0.5 / rate_hz, 1.0 / rate_hz)
    dt = 1.0 / rate_hz
    gyro, accel = ideal_imu(traj, T_cam_imu, t)
    walk = rng.standard_normal((2, len(t), 3)) * np.sqrt(dt)
    bg = np.asarray(noise.gyro_bias0) + np.cumsum(noise.gyro_walk * walk[0], axis=0)
    ba = np.asarray(noise.accel_bias0) + np.cumsum(noise.accel_walk * walk[1], axis=0)
    white = rng.standard_normal((2, len(t), 3)) / np.sqrt(dt)
    return ImuStream(
        t_s=t,
        gyro=gyro + bg + noise.gyro_noise * white[0],
        accel=accel + ba + noise.accel_noise * white[1],
        gyro_bias=bg,
        accel_bias=ba,
    )
