"""The on-disk layouts of a rendered sequence: the real KITTI (odometry + raw oxts), KITTI raw drive
(``_sync`` + ``_extract`` oxts) and EuRoC (ASL mav0/) formats, one function each, plus
truth/imu_state.csv with the true IMU states of any.

Both take a :class:`Motion` (frame times and poses, the IMU stream and its true states) and return the
layout's clock (ns of trajectory time 0) and T_gt_world (the ground-truth frame of its pose files).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, make_T
from labelgen.synth import imu as imu_model
from labelgen.synth import trajectory as traj_mod
from labelgen.synth import writers
from labelgen.synth.config import SynthConfig

# IMU (x forward, y left, z up) -> camera, slightly mis-aligned like a real rig.
_R_CAM_IMU = traj_mod.R_BODY_CAM.T @ Rotation.from_euler("xyz", [0.8, -1.2, 0.5], degrees=True).as_matrix()
KITTI_T_CAM_IMU = make_T(_R_CAM_IMU, [0.32, 0.72, -1.08])
KITTI_T_VELO_IMU = make_T(np.eye(3), [0.81, -0.32, 0.80])
EUROC_T_BODY_CAM0 = make_T(  # EuRoC V1 cam0 extrinsics rounded: camera looks along body x
    Rotation.from_matrix([[0.0149, -0.9999, 0.0041], [0.9996, 0.0150, 0.0257], [-0.0258, 0.0038, 0.9997]]).as_matrix(),
    [-0.0216, -0.0647, 0.0098],
)


def rig_T_cam_imu(layout: str) -> np.ndarray:
    """(4, 4) float64 camera-IMU extrinsics of the layout's rig, maps IMU to camera (a sequence's own, with
    its jitter: labelgen.synth.draws.T_cam_imu)."""
    return KITTI_T_CAM_IMU if layout in ("kitti", "kitti-raw") else inv_T(EUROC_T_BODY_CAM0)


@dataclass(frozen=True)
class Motion:
    """What a layout writes. frame_t: (N,) s trajectory times of the frames; T_world_cam: (N, 4, 4);
    T_cam_imu: (4, 4) maps IMU to camera; stream: the synthesized IMU; T_world_imu: (M, 4, 4) and
    v_imu: (M, 3) m/s in the world, the true IMU states at stream.t_s."""

    frame_t: np.ndarray
    T_world_cam: np.ndarray
    T_cam_imu: np.ndarray
    stream: imu_model.ImuStream
    T_world_imu: np.ndarray
    v_imu: np.ndarray


def write_kitti_layout(cfg: SynthConfig, out: Path, m: Motion) -> tuple[int, np.ndarray]:
    """KITTI odometry (sequences/00, poses/00.txt in the first camera's frame) and raw/ with 100 Hz oxts."""
    T_gt_world = inv_T(m.T_world_cam[0])
    T_cam_velo = m.T_cam_imu @ inv_T(KITTI_T_VELO_IMU)
    writers.write_kitti_odometry(
        out, cfg.K, cfg.baseline, m.frame_t - m.frame_t[0], T_gt_world @ m.T_world_cam, T_cam_velo
    )
    pose6, vel = writers.oxts_fields(m.T_world_imu, m.v_imu)
    writers.write_kitti_raw(
        out / "raw",
        K=cfg.K,
        baseline=cfg.baseline,
        frame_ns=np.round(m.frame_t * 1e9).astype(np.int64),
        imu_ns=np.round(m.stream.t_s * 1e9).astype(np.int64),
        gyro=m.stream.gyro,
        accel=m.stream.accel,
        oxts_pose=pose6,
        oxts_vel=vel,
        T_velo_imu=KITTI_T_VELO_IMU,
        T_cam_velo=T_cam_velo,
    )
    return writers.KITTI_EPOCH_NS, T_gt_world


def sync_oxts_rows(frame_t: np.ndarray, imu_t: np.ndarray) -> np.ndarray:
    """(N,) index of the IMU sample nearest to each frame time: the raw _sync oxts record of that frame
    (on a 100 Hz stream their stamps step 0.100 or 0.110 s while the ~9.7 Hz frames step 0.103 s)."""
    right = np.clip(np.searchsorted(imu_t, frame_t), 1, len(imu_t) - 1)
    return np.where(frame_t - imu_t[right - 1] <= imu_t[right] - frame_t, right - 1, right)


def write_kitti_raw_layout(cfg: SynthConfig, out: Path, m: Motion) -> tuple[int, np.ndarray]:
    """KITTI raw drive (the ``_sync`` release plus ``_extract`` oxts) with out as the raw root: calibration,
    image timestamps, 10 Hz sync oxts (the stream's records nearest to the frames) and 100 Hz extract oxts.
    Its ground truth is the oxts GPS/INS, in the first camera's frame."""
    rows = sync_oxts_rows(m.frame_t, m.stream.t_s)
    pose6, vel = writers.oxts_fields(m.T_world_imu, m.v_imu, origin=m.T_world_imu[rows[0], :3, 3])
    writers.write_kitti_raw_drive(
        out,
        K=cfg.K,
        baseline=cfg.baseline,
        size=(cfg.width, cfg.height),
        frame_ns=np.round(m.frame_t * 1e9).astype(np.int64),
        cameras=(0, 1, 2, 3) if cfg.colour else (0, 1),
        imu_ns=np.round(m.stream.t_s * 1e9).astype(np.int64),
        gyro=m.stream.gyro,
        accel=m.stream.accel,
        oxts_pose=pose6,
        oxts_vel=vel,
        sync_rows=rows,
        T_velo_imu=KITTI_T_VELO_IMU,
        T_cam_velo=m.T_cam_imu @ inv_T(KITTI_T_VELO_IMU),
    )
    return writers.KITTI_EPOCH_NS, inv_T(m.T_world_cam[0])


def write_euroc_layout(cfg: SynthConfig, out: Path, m: Motion) -> tuple[int, np.ndarray]:
    """EuRoC ASL mav0/: sensor yamls (with the IMU noise densities), camera and IMU csvs, ground truth."""
    clock = writers.EUROC_EPOCH_NS
    mav0 = out / "mav0"
    noise = imu_model.ImuNoise() if cfg.imu_noise else imu_model.ImuNoise.off()
    densities = {
        "gyroscope_noise_density": noise.gyro_noise,
        "gyroscope_random_walk": noise.gyro_walk,
        "accelerometer_noise_density": noise.accel_noise,
        "accelerometer_random_walk": noise.accel_walk,
    }
    writers.write_euroc(
        mav0,
        K=cfg.K,
        size=(cfg.width, cfg.height),
        baseline=cfg.baseline,
        rate_hz=cfg.rate_hz,
        T_body_cam0=inv_T(m.T_cam_imu),
        imu_rate=cfg.imu_rate_hz,
        noise=densities,
    )
    writers.write_euroc_csvs(
        mav0,
        frame_ns=clock + np.round(m.frame_t * 1e9).astype(np.int64),
        imu_ns=clock + np.round(m.stream.t_s * 1e9).astype(np.int64),
        gyro=m.stream.gyro,
        accel=m.stream.accel,
        T_world_body=m.T_world_imu,
        v_world=m.v_imu,
        gyro_bias=m.stream.gyro_bias,
        accel_bias=m.stream.accel_bias,
    )
    return clock, np.eye(4)


LAYOUTS = {"kitti": write_kitti_layout, "kitti-raw": write_kitti_raw_layout, "euroc": write_euroc_layout}


def write_layout(
    cfg: SynthConfig, out: Path, traj, frame_t: np.ndarray, T_world_cam: np.ndarray, T_cam_imu: np.ndarray, stream
) -> dict:
    """Calibration, times, poses and IMU files of cfg.layout, and truth/imu_state.csv; returns the
    meta.json entries of the layout (T_gt_world, clock_ns, frame_t_ns)."""
    T_world_imu = traj.pose(stream.t_s) @ T_cam_imu
    v_imu = imu_model.imu_velocity(traj, T_cam_imu, stream.t_s)
    motion = Motion(frame_t, T_world_cam, T_cam_imu, stream, T_world_imu, v_imu)
    clock, T_gt_world = LAYOUTS[cfg.layout](cfg, out, motion)
    write_imu_state(out / "truth" / "imu_state.csv", clock, motion)
    return {
        "T_gt_world": T_gt_world.tolist(),
        "clock_ns": clock,
        "frame_t_ns": (clock + np.round(frame_t * 1e9).astype(np.int64)).tolist(),
    }


def write_imu_state(path: Path, clock: int, m: Motion) -> None:
    """The true IMU states, one row per IMU sample: t_ns, position, quaternion, velocity, biases."""
    s = m.stream
    state = np.column_stack(
        [
            clock + np.round(s.t_s * 1e9).astype(np.int64),
            m.T_world_imu[:, :3, 3],
            Rotation.from_matrix(m.T_world_imu[:, :3, :3]).as_quat(),
            m.v_imu,
            s.gyro_bias,
            s.accel_bias,
        ]
    )
    np.savetxt(
        path,
        state,
        delimiter=",",
        fmt=["%d"] + ["%.12g"] * 16,
        header="t_ns,p_x,p_y,p_z,q_x,q_y,q_z,q_w,v_x,v_y,v_z,bg_x,bg_y,bg_z,ba_x,ba_y,ba_z (world z up)",
    )
