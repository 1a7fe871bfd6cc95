"""Render a synthetic stereo + IMU sequence with exact ground truth, in a real layout.

``render_sequence(SynthConfig(...), out)`` writes either the KITTI layout
(odometry ``sequences/00`` + ``poses/00.txt``, raw ``raw/`` with 100 Hz oxts)
or the EuRoC ASL layout (``mav0/``, 200 Hz IMU), plus ``truth/`` (per-frame
depth, disparity, flow to the next frame, dynamic mask, object ids; IMU
states with the true biases) and ``meta.json``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen import __version__
from labelgen.core.geometry import inv_T, make_T
from labelgen.errors import ConfigError
from labelgen.synth import imu as imu_model
from labelgen.synth import trajectory as traj_mod
from labelgen.synth import writers
from labelgen.synth.frame import FrameRenderer, frame_time, render_frames
from labelgen.synth.room import ROOM, build_room
from labelgen.synth.scene import Scene, camera_path
from labelgen.synth.street import build_street

log = logging.getLogger(__name__)

IMU_OFFSET_S = 0.0037  # s, IMU clock phase against the camera (exercises interpolation)
# IMU (x forward, y left, z up) -> camera, slightly mis-aligned like a real rig.
_R_CAM_IMU = traj_mod.R_BODY_CAM.T @ Rotation.from_euler("xyz", [0.8, -1.2, 0.5], degrees=True).as_matrix()
KITTI_T_CAM_IMU = make_T(_R_CAM_IMU, [0.32, 0.72, -1.08])
KITTI_T_VELO_IMU = make_T(np.eye(3), [0.81, -0.32, 0.80])
EUROC_T_BODY_CAM0 = make_T(  # EuRoC V1 cam0 extrinsics rounded: camera looks along body x
    Rotation.from_matrix([[0.0149, -0.9999, 0.0041], [0.9996, 0.0150, 0.0257], [-0.0258, 0.0038, 0.9997]]).as_matrix(),
    [-0.0216, -0.0647, 0.0098],
)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a synthetic sequence; equal configs give equal output."""

    layout: str = "kitti"  # 'kitti' (street, car) or 'euroc' (room, hand-held)
    frames: int = 200
    width: int = 1241
    height: int = 376
    fx: float = 718.856
    fy: float = 718.856
    cx: float = 607.1928
    cy: float = 185.2157
    baseline: float = 0.5371657  # m
    rate_hz: float = 10.0
    imu_rate_hz: float = 100.0
    trajectory: str = "car"  # 'car', 'handheld', or a KITTI pose file to follow
    speed: float = 10.0  # m/s for 'car'
    moving: int = 3  # independently moving objects
    seed: int = 0
    imu_noise: bool = True
    image_noise: float = 1.0  # grey levels, std
    colour: bool = False  # also write the colour pair (KITTI image_2/3)

    @classmethod
    def preset(cls, layout: str, **overrides) -> SynthConfig:
        """KITTI-like (1241x376, 10 Hz, car) or EuRoC-like (752x480, 20 Hz, hand-held) defaults."""
        if layout == "kitti":
            base = cls()
        elif layout == "euroc":
            base = cls(
                layout="euroc",
                width=752,
                height=480,
                fx=435.2,
                fy=435.2,
                cx=367.5,
                cy=252.2,
                baseline=0.110,
                rate_hz=20.0,
                imu_rate_hz=200.0,
                trajectory="handheld",
                moving=2,
            )
        else:
            raise ConfigError(f"unknown layout '{layout}'; expected one of: euroc, kitti")
        return replace(base, **{k: v for k, v in overrides.items() if v is not None})

    def validate(self) -> None:
        checks = [
            (self.frames >= 2, "frames must be at least 2"),
            (self.width >= 16 and self.height >= 16, "image size must be at least 16x16"),
            (self.fx > 0 and self.fy > 0, "focal lengths must be positive"),
            (self.baseline > 0, "baseline must be positive"),
            (self.rate_hz > 0 and self.imu_rate_hz >= self.rate_hz, "IMU rate must be >= frame rate > 0"),
            (self.moving >= 0, "moving must be >= 0"),
            (self.image_noise >= 0, "image_noise must be >= 0"),
            (self.layout in ("kitti", "euroc"), f"unknown layout '{self.layout}'"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def make_trajectory(cfg: SynthConfig) -> traj_mod.Trajectory:
    duration = frame_time(cfg.rate_hz, cfg.frames) + 1.0
    if cfg.trajectory == "car":
        return traj_mod.car_like(duration, cfg.speed, cfg.seed)
    if cfg.trajectory == "handheld":
        return traj_mod.handheld(duration, cfg.seed, ROOM)
    path = Path(cfg.trajectory)
    if not path.is_file():
        raise ConfigError(f"trajectory must be 'car', 'handheld' or a KITTI pose file; no file '{path}'")
    from labelgen.readers.kitti import read_kitti_poses

    poses = read_kitti_poses(path)
    need = int(np.ceil(duration * 10.0)) + 2
    if len(poses) < need:
        raise ConfigError(f"{path}: {len(poses)} poses cover less than the {duration:.1f} s needed at 10 Hz")
    return traj_mod.from_kitti_poses(poses[:need], 10.0)


def make_scene(cfg: SynthConfig, traj: traj_mod.Trajectory) -> Scene:
    if cfg.layout == "euroc":
        return build_room(cfg.moving, cfg.seed)
    return build_street(camera_path(traj, 1.65), cfg.moving, cfg.speed, cfg.seed)


def render_sequence(
    cfg: SynthConfig, out: Path, workers: int = 1, progress: Callable[[int], None] | None = None
) -> dict:
    """Render cfg into folder out with `workers` processes; returns a summary (also in meta.json)."""
    cfg.validate()
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, found {workers}")
    out = Path(out)
    started = time.perf_counter()
    frames = FrameRenderer.from_config(cfg)
    traj, scene = frames.traj, frames.renderer.scene
    frame_t = frame_time(cfg.rate_hz, np.arange(cfg.frames))
    T_world_cam = traj.pose(frame_t)
    T_cam_imu = KITTI_T_CAM_IMU if cfg.layout == "kitti" else inv_T(EUROC_T_BODY_CAM0)
    noise = imu_model.ImuNoise() if cfg.imu_noise else imu_model.ImuNoise.off()
    stream = imu_model.synthesize(
        traj, T_cam_imu, cfg.imu_rate_hz, frame_t[-1] + 0.2, noise, cfg.seed + 1, t_start=IMU_OFFSET_S
    )
    stats = render_frames(cfg, frames, out, workers, progress)
    layout_info = _write_layout(cfg, out, traj, frame_t, T_world_cam, T_cam_imu, stream)
    summary = {
        "code_version": __version__,
        "config": asdict(cfg),
        "layout": cfg.layout,
        "frames": cfg.frames,
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1))),
        "mean_speed_m_per_frame": float(np.mean(np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1))),
        "max_rotation_rate_deg_s": float(np.degrees(np.linalg.norm(traj.angular_rate(frame_t), axis=1).max())),
        "moving_objects": len(scene.movers),
        "triangles": int(len(scene.static[1]) + sum(len(m.triangles) for m in scene.movers)),
        "dynamic_pixel_fraction": stats["dynamic_pixels"] / stats["pixels"],
        "sky_pixel_fraction": stats["sky_pixels"] / stats["pixels"],
        "imu_samples": len(stream.t_s),
        "objects": {str(k): v for k, v in sorted(scene.kinds.items())},
        "K": cfg.K.tolist(),
        "baseline": cfg.baseline,
        "T_cam_imu": T_cam_imu.tolist(),
        "seconds": time.perf_counter() - started,
        **layout_info,
    }
    writers.write_json(out / "meta.json", summary)
    return summary


def _write_layout(
    cfg: SynthConfig,
    out: Path,
    traj,
    frame_t: np.ndarray,
    T_world_cam: np.ndarray,
    T_cam_imu: np.ndarray,
    stream: imu_model.ImuStream,
) -> dict:
    """Calibration, times, poses and IMU files of the chosen layout, and truth/imu_state.csv."""
    T_world_imu = traj.pose(stream.t_s) @ T_cam_imu
    v_imu = imu_model.imu_velocity(traj, T_cam_imu, stream.t_s)
    if cfg.layout == "kitti":
        clock = writers.KITTI_EPOCH_NS
        T_gt_world = inv_T(T_world_cam[0])
        T_cam_velo = T_cam_imu @ inv_T(KITTI_T_VELO_IMU)
        writers.write_kitti_odometry(
            out, cfg.K, cfg.baseline, frame_t - frame_t[0], T_gt_world @ T_world_cam, T_cam_velo
        )
        pose6, vel = writers.oxts_fields(T_world_imu, v_imu)
        writers.write_kitti_raw(
            out / "raw",
            cfg.K,
            cfg.baseline,
            np.round(frame_t * 1e9).astype(np.int64),
            np.round(stream.t_s * 1e9).astype(np.int64),
            stream.gyro,
            stream.accel,
            pose6,
            vel,
            KITTI_T_VELO_IMU,
            T_cam_velo,
        )
    else:
        clock = writers.EUROC_EPOCH_NS
        T_gt_world = np.eye(4)
        mav0 = out / "mav0"
        noise = imu_model.ImuNoise() if cfg.imu_noise else imu_model.ImuNoise.off()
        writers.write_euroc(
            mav0,
            cfg.K,
            (cfg.width, cfg.height),
            cfg.baseline,
            cfg.rate_hz,
            EUROC_T_BODY_CAM0,
            cfg.imu_rate_hz,
            {
                "gyroscope_noise_density": noise.gyro_noise,
                "gyroscope_random_walk": noise.gyro_walk,
                "accelerometer_noise_density": noise.accel_noise,
                "accelerometer_random_walk": noise.accel_walk,
            },
        )
        imu_ns = clock + np.round(stream.t_s * 1e9).astype(np.int64)
        writers.write_euroc_csvs(
            mav0,
            clock + np.round(frame_t * 1e9).astype(np.int64),
            imu_ns,
            stream.gyro,
            stream.accel,
            T_world_imu,
            v_imu,
            stream.gyro_bias,
            stream.accel_bias,
        )
    state = np.column_stack(
        [
            clock + np.round(stream.t_s * 1e9).astype(np.int64),
            T_world_imu[:, :3, 3],
            Rotation.from_matrix(T_world_imu[:, :3, :3]).as_quat(),
            v_imu,
            stream.gyro_bias,
            stream.accel_bias,
        ]
    )
    np.savetxt(
        out / "truth" / "imu_state.csv",
        state,
        delimiter=",",
        fmt=["%d"] + ["%.12g"] * 16,
        header="t_ns,p_x,p_y,p_z,q_x,q_y,q_z,q_w,v_x,v_y,v_z,bg_x,bg_y,bg_z,ba_x,ba_y,ba_z (world z up)",
    )
    return {
        "T_gt_world": T_gt_world.tolist(),
        "clock_ns": clock,
        "frame_t_ns": (clock + np.round(frame_t * 1e9).astype(np.int64)).tolist(),
    }
