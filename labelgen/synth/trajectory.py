"""Smooth camera trajectories with exact derivatives for IMU synthesis.

World frame: z up, gravity (0, 0, -9.81) m/s^2. Camera frame: x right,
y down, z forward. A :class:`Trajectory` is C2 in position (cubic spline)
and in rotation (scipy ``RotationSpline``), so accelerations and angular
rates are continuous and the synthesized IMU integrates back to the poses.
A drive with a speed profile (:func:`car_profiled`) is a path of arc length
driven at a C3 distance s(t), so where the car stands it stands exactly still.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BPoly, CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from labelgen.core.geometry import make_T

GRAVITY = np.array([0.0, 0.0, -9.81])
# Camera axes in a body frame with x forward, y left, z up (columns: cam x, y, z).
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_H = 1e-4  # s, step of the central differences for angular rate


@dataclass(frozen=True)
class Trajectory:
    """Camera pose T_world_cam(t) for t in [0, duration] seconds."""

    position: CubicSpline | PathPosition  # (t, nu) -> (3,) camera centre in the world (nu-th derivative), m
    rotation: RotationSpline | PathRotation  # t -> R_world_cam
    duration: float

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        """T_world_cam at time(s) t: (4, 4) or (M, 4, 4)."""
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        T = np.tile(np.eye(4), (len(t_arr), 1, 1))
        T[:, :3, :3] = self.rotation(t_arr).as_matrix()
        T[:, :3, 3] = self.position(t_arr)
        return T[0] if np.ndim(t) == 0 else T

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) camera-centre velocity in the world, m/s."""
        return self.position(t, 1)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) camera-centre acceleration in the world, m/s^2."""
        return self.position(t, 2)

    def angular_rate(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) angular rate of the camera in the camera frame, rad/s."""
        t = np.asarray(t, dtype=np.float64)
        a, b = self.rotation(t - _H), self.rotation(t + _H)
        return (a.inv() * b).as_rotvec() / (2 * _H)

    def angular_acceleration(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) derivative of angular_rate (camera frame), rad/s^2."""
        return (self.angular_rate(t + _H) - self.angular_rate(t - _H)) / (2 * _H)


@dataclass(frozen=True)
class PathPosition:
    """Camera centre p(s(t)) of a path p(s) (cubic spline over arc length s, m) driven at s(t) (m, C3):
    called as position(t, nu) with nu = 0, 1, 2 like a CubicSpline (chain rule for the derivatives)."""

    path: CubicSpline  # s -> (3,) m
    distance: BPoly  # t -> s, m

    def __call__(self, t, nu: int = 0) -> np.ndarray:
        s = self.distance(t)
        if nu == 0:
            return self.path(s)
        ds = np.asarray(self.distance(t, 1))[..., None]
        if nu == 1:
            return self.path(s, 1) * ds
        dds = np.asarray(self.distance(t, 2))[..., None]
        return self.path(s, 2) * ds**2 + self.path(s, 1) * dds


@dataclass(frozen=True)
class PathRotation:
    """R_world_cam(t) of a path whose body yaw, pitch and roll (ZYX, rad) are cubic splines over arc length."""

    angles: CubicSpline  # s -> (3,) yaw, pitch, roll
    distance: BPoly  # t -> s, m

    def __call__(self, t) -> Rotation:
        return Rotation.from_euler("ZYX", self.angles(self.distance(t))) * Rotation.from_matrix(R_BODY_CAM)


def from_keys(times: np.ndarray, positions: np.ndarray, rotations: Rotation) -> Trajectory:
    """Spline through key poses (times (K,) s, positions (K, 3), R_world_cam (K))."""
    return Trajectory(
        position=CubicSpline(times, positions, bc_type="natural"),
        rotation=RotationSpline(times, rotations),
        duration=float(times[-1]),
    )


def _smooth_noise(rng: np.random.Generator, n: int, knots: int) -> np.ndarray:
    """(n,) smooth random signal in about [-1, 1] with `knots` degrees of freedom."""
    x = np.linspace(0.0, 1.0, knots)
    return CubicSpline(x, rng.uniform(-1.0, 1.0, knots))(np.linspace(0.0, 1.0, n))


def car_like(
    duration: float, speed: float, seed: int, camera_height: float = 1.65, turn_deg: float = 90.0, turn_s: float = 1.2
) -> Trajectory:
    """KITTI-like drive: about `speed` m/s, gentle curves and a few turns, small pitch and roll.

    Each turn changes the heading by turn_deg over a Gaussian of turn_s seconds (a street corner by
    default; a highway takes a few degrees over several seconds).

    The camera starts at (0, 0, camera_height) looking along world +x.
    """
    rng = np.random.default_rng(seed)
    dt = 0.05
    t = np.arange(0.0, duration + 2.0, dt)
    v = speed * (1.0 + 0.2 * _smooth_noise(rng, len(t), max(4, int(duration / 8))))
    turn = np.zeros(len(t))
    for centre in rng.uniform(0.15, 0.85, size=max(1, int(duration / 25))) * duration:
        turn += (
            rng.choice([-1, 1])
            * np.exp(-0.5 * ((t - centre) / turn_s) ** 2)
            * np.radians(turn_deg)
            / (turn_s * np.sqrt(2 * np.pi))
        )
    yaw_rate = 0.03 * _smooth_noise(rng, len(t), max(4, int(duration / 4))) + turn
    yaw = np.cumsum(yaw_rate) * dt
    xy = np.cumsum(np.stack([v * np.cos(yaw), v * np.sin(yaw)], axis=1), axis=0) * dt
    xy -= xy[0]
    z = camera_height + 0.3 * _smooth_noise(rng, len(t), max(4, int(duration / 10)))
    pitch = np.radians(0.8) * _smooth_noise(rng, len(t), max(4, int(duration)))
    roll = np.radians(0.5) * _smooth_noise(rng, len(t), max(4, int(duration)))
    R_world_body = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))
    keys = slice(None, None, 2)
    return from_keys(
        t[keys],
        np.column_stack([xy, z])[keys],
        R_world_body[keys] * Rotation.from_matrix(R_BODY_CAM),
    )


def speed_curve(profile: str, duration: float, speed: float, rng: np.random.Generator, ahead: float = 80.0) -> BPoly:
    """Distance driven s(t) (m) for a speed profile over [0, duration] s, then on at the last speed for
    `ahead` m more (the road the camera sees beyond its last frame; the curve ends there, at .x[-1]).
    s(t, 1) is the speed, s(t, 2) the acceleration. The speed moves between levels as quintic steps with
    zero acceleration and jerk at both ends (so s is C3) and holds each level exactly.

    'stop-and-go': cruises at 70-100 % of `speed` (a new level after each stop), brakes at 2.5-4.5 m/s^2
    (peak) to a stop held 1-3 s, pulls away at 2-3.5 m/s^2; the first stop comes after 1-3 s, later ones
    after 2-6 s of cruising. 'ramp': stands for 1 s, then speeds up steadily to `speed` at `duration`.
    'varied': holds a level 1-4 s, then moves to a new one at 1.5-3.5 m/s^2 (mean rate, over at least
    1.5 s): each new level uniform in 10-100 % of `speed`, or a stop (one level in four), so that one
    drive covers the whole range of speeds; it never ends standing.
    """
    if profile == "ramp":
        knots = [(0.0, 0.0), (1.0, 0.0), (max(duration, 2.0), speed)]
    elif profile == "stop-and-go":
        level = speed * rng.uniform(0.7, 1.0)
        t, knots = rng.uniform(1.0, 3.0), [(0.0, level)]
        while t < duration:
            knots.append((t, level))
            t += 1.875 * level / rng.uniform(2.5, 4.5)  # a quintic step's peak rate is 1.875x its mean
            knots.append((t, 0.0))
            t += rng.uniform(1.0, 3.0)
            knots.append((t, 0.0))
            level = speed * rng.uniform(0.7, 1.0)
            t += 1.875 * level / rng.uniform(2.0, 3.5)
            knots.append((t, level))
            t += rng.uniform(2.0, 6.0)
        knots.append((max(t, duration), level))
    elif profile == "varied":
        level = speed * rng.uniform(0.1, 1.0)
        t, knots = 0.0, [(0.0, level)]
        while t < duration or level == 0.0:
            t += rng.uniform(1.0, 4.0)
            knots.append((t, level))
            new = 0.0 if rng.random() < 0.25 and level > 0.0 else speed * rng.uniform(0.1, 1.0)
            t += max(1.5, abs(new - level) / rng.uniform(1.5, 3.5))  # jerk at most ~13 m/s^3
            level = new
            knots.append((t, level))
    else:
        raise ValueError(f"no speed curve for profile '{profile}'")
    end, last = knots[-1]  # both profiles end on a level above 0
    knots.append((end + ahead / last, last))
    times, levels = np.array(knots).T
    return BPoly.from_derivatives(times, [[v, 0.0, 0.0] for v in levels]).antiderivative()


def car_profiled(
    duration: float,
    speed: float,
    profile: str,
    seed: int,
    camera_height: float = 1.65,
    turn_deg: float = 90.0,
    turn_s: float = 1.2,
) -> Trajectory:
    """A car_like drive whose speed follows a profile (:func:`speed_curve`; `speed` > 0 m/s sets its scale)
    over the `duration` s that the frames need, and on for 80 m past it.

    The road is laid out over arc length with car_like's curves, turns (each turn_s seconds long at
    `speed`), height and pitch/roll changes, so the camera stands exactly still (pose, velocity and
    angular rate) where the speed is 0. The camera starts at (0, 0, camera_height) looking along world +x.
    """
    rng = np.random.default_rng(seed)
    distance = speed_curve(profile, duration, speed, rng)
    end = float(distance.x[-1])
    length = float(distance(end)) + 5.0
    span = length / speed  # s, the time the road takes at `speed`: it sets the density of the features
    ds = 0.5
    s = np.arange(0.0, length + ds, ds)
    turn = np.zeros(len(s))
    sigma = turn_s * speed
    for centre in rng.uniform(0.15, 0.85, size=max(1, int(span / 25))) * length:
        turn += rng.choice([-1, 1]) * np.exp(-0.5 * ((s - centre) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
    curvature = 0.03 / speed * _smooth_noise(rng, len(s), max(4, int(span / 4))) + np.radians(turn_deg) * turn
    yaw = np.cumsum(curvature) * ds
    yaw -= yaw[0]
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], axis=1), axis=0) * ds
    xy -= xy[0]
    z = camera_height + 0.3 * _smooth_noise(rng, len(s), max(4, int(span / 10)))
    pitch = np.radians(0.8) * _smooth_noise(rng, len(s), max(4, int(span)))
    roll = np.radians(0.5) * _smooth_noise(rng, len(s), max(4, int(span)))
    path = CubicSpline(s, np.column_stack([xy, z]), bc_type="natural")
    angles = CubicSpline(s, np.column_stack([yaw, pitch, roll]), bc_type="natural")
    return Trajectory(PathPosition(path, distance), PathRotation(angles, distance), end)


def handheld(duration: float, seed: int, room: tuple[float, float, float]) -> Trajectory:
    """EuRoC-like MAV / hand-held motion in a room: ~0.6 m/s, fast yaw, pitch and roll up to ~25 deg.

    room: (length x, width y, height z) in metres of the box centred at the origin
    (floor at z = 0); the camera stays at least 1.5 m from the walls.
    """
    rng = np.random.default_rng(seed)
    n = max(6, int(duration / 1.0) + 4)
    t = np.linspace(0.0, duration + 2.0, n)
    half = np.array([room[0] / 2 - 1.5, room[1] / 2 - 1.5])
    knots = max(4, int(duration / 5))
    xy = np.stack([_smooth_noise(rng, n, knots) for _ in range(2)], axis=1) * half * 0.8
    z_mid, z_amp = (0.9 + min(2.2, room[2] - 0.8)) / 2, (min(2.2, room[2] - 0.8) - 0.9) / 2
    z = z_mid + z_amp * _smooth_noise(rng, n, knots)
    yaw = np.cumsum(rng.uniform(-1.2, 1.2, size=n))
    pitch = np.radians(rng.uniform(-25, 25, size=n))
    roll = np.radians(rng.uniform(-20, 20, size=n))
    R_world_body = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))
    return from_keys(t, np.column_stack([xy, z]), R_world_body * Rotation.from_matrix(R_BODY_CAM))


def from_kitti_poses(poses: np.ndarray, rate_hz: float, camera_height: float = 1.65) -> Trajectory:
    """Follow a real trajectory: KITTI poses (N, 4, 4) T_kworld_cam0 at rate_hz.

    The KITTI world is the first camera frame; it is placed in the z-up world
    with the first camera at (0, 0, camera_height) looking along +x.
    """
    T_world_kworld = make_T(R_BODY_CAM, [0.0, 0.0, camera_height])
    T = T_world_kworld @ poses
    t = np.arange(len(T)) / rate_hz
    return from_keys(t, T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]))
