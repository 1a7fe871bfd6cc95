"""Writers of the real on-disk layouts (KITTI odometry + raw, EuRoC ASL) and of the
synthetic ground truth, so the dataset readers read synthetic data unchanged."""

from __future__ import annotations

import datetime as dt
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

SYNTH_DATE = "2000_01_01"
SYNTH_DRIVE = f"{SYNTH_DATE}_drive_0001"
_EPOCH = dt.datetime(2000, 1, 1, 12, 0, 0, tzinfo=dt.timezone.utc)
KITTI_EPOCH_NS = int(_EPOCH.timestamp()) * 1_000_000_000  # raw timestamps count from here
EUROC_EPOCH_NS = 1_600_000_000_000_000_000  # synthetic EuRoC clock origin


def write_png(path: Path, image: np.ndarray) -> None:
    """Write uint8 grey (H, W) or RGB (H, W, 3) as PNG, creating folders."""
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), bgr):
        raise OSError(f"{path}: cannot write image")


def kitti_timestamp(t_ns: int) -> str:
    """ns since the synthetic epoch -> KITTI 'YYYY-MM-DD HH:MM:SS.nnnnnnnnn'."""
    seconds, ns = divmod(int(t_ns), 1_000_000_000)
    return f"{(_EPOCH + dt.timedelta(seconds=seconds)).strftime('%Y-%m-%d %H:%M:%S')}.{ns:09d}"


def _matrix_line(key: str, M: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{x:.12e}" for x in np.asarray(M).reshape(-1))


def write_kitti_odometry(
    root: Path, K: np.ndarray, baseline: float, times_s: np.ndarray, poses: np.ndarray, T_cam_velo: np.ndarray
) -> None:
    """calib.txt (P0..P3, Tr), times.txt and poses/00.txt of sequence 00 (images are written per frame)."""
    seq = root / "sequences" / "00"
    seq.mkdir(parents=True, exist_ok=True)
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = np.hstack([K, K @ np.array([[-baseline], [0.0], [0.0]])])
    lines = [_matrix_line(k, P) for k, P in (("P0", P0), ("P1", P1), ("P2", P0), ("P3", P1))]
    (seq / "calib.txt").write_text("\n".join([*lines, _matrix_line("Tr", T_cam_velo[:3])]) + "\n")
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times_s))
    (root / "poses").mkdir(exist_ok=True)
    rows = poses[:, :3, :].reshape(len(poses), 12)
    np.savetxt(root / "poses" / "00.txt", rows, fmt="%.12e")


def write_kitti_raw(
    raw: Path,
    K: np.ndarray,
    baseline: float,
    frame_ns: np.ndarray,
    imu_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    oxts_pose: np.ndarray,
    oxts_vel: np.ndarray,
    T_velo_imu: np.ndarray,
    T_cam_velo: np.ndarray,
) -> None:
    """KITTI raw: calibration files, sync image_02 timestamps, extract oxts (30 fields) at the IMU rate.

    oxts_pose: (M, 6) lat, lon, alt, roll, pitch, yaw; oxts_vel: (M, 3) velocity in the IMU frame.
    """
    day = raw / SYNTH_DATE
    write_raw_calib(day, K, baseline, T_velo_imu, T_cam_velo)
    sync = day / f"{SYNTH_DRIVE}_sync" / "image_02"
    sync.mkdir(parents=True, exist_ok=True)
    (sync / "timestamps.txt").write_text("".join(kitti_timestamp(t) + "\n" for t in frame_ns))
    write_oxts(day / f"{SYNTH_DRIVE}_extract" / "oxts", imu_ns, gyro, accel, oxts_pose, oxts_vel)
    (raw / "odometry_mapping.txt").write_text(
        f"# synthetic sequence -> synthetic raw drive\n00 {SYNTH_DRIVE} 0 {len(frame_ns) - 1}\n"
    )


def write_raw_calib(
    day: Path,
    K: np.ndarray,
    baseline: float,
    T_velo_imu: np.ndarray,
    T_cam_velo: np.ndarray,
    size: tuple[int, int] | None = None,
) -> None:
    """calib_cam_to_cam.txt (R_rect_00 = I, P_rect_00..03, S_rect_0i when size is given), calib_imu_to_velo.txt
    and calib_velo_to_cam.txt of one date folder."""
    day.mkdir(parents=True, exist_ok=True)
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = np.hstack([K, K @ np.array([[-baseline], [0.0], [0.0]])])
    cam = ["calib_time: 01-Jan-2000 12:00:00", _matrix_line("R_rect_00", np.eye(3))]
    for i, P in enumerate((P0, P1, P0, P1)):
        cam += [] if size is None else [_matrix_line(f"S_rect_0{i}", np.array(size, dtype=np.float64))]
        cam += [_matrix_line(f"P_rect_0{i}", P)]
    (day / "calib_cam_to_cam.txt").write_text("\n".join(cam) + "\n")
    for name, T in (("calib_imu_to_velo.txt", T_velo_imu), ("calib_velo_to_cam.txt", T_cam_velo)):
        (day / name).write_text(
            "\n".join(["calib_time: 01-Jan-2000 12:00:00", _matrix_line("R", T[:3, :3]), _matrix_line("T", T[:3, 3])])
            + "\n"
        )


def write_oxts(
    folder: Path, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, pose: np.ndarray, vel: np.ndarray
) -> None:
    """An oxts folder: timestamps.txt and data/NNNNNNNNNN.txt with 30 fields (pose (M, 6), IMU-frame
    velocity (M, 3), accel and gyro (M, 3) repeated for the f/l/u fields). Lat/lon keep 15 digits
    (1e-8 m, as in the real files), so the devkit's poses come back exact."""
    (folder / "data").mkdir(parents=True, exist_ok=True)
    (folder / "timestamps.txt").write_text("".join(kitti_timestamp(t) + "\n" for t in t_ns))
    for k in range(len(t_ns)):
        v = vel[k]
        fields = [*pose[k], v[0], v[1], v[0], v[1], v[2], *accel[k], *accel[k], *gyro[k], *gyro[k], 0.05, 0.02]
        text = " ".join(f"{x:.15g}" for x in fields) + " 4 10 5 5 5"
        (folder / "data" / f"{k:010d}.txt").write_text(text + "\n")


def write_kitti_raw_drive(
    root: Path,
    K: np.ndarray,
    baseline: float,
    size: tuple[int, int],
    frame_ns: np.ndarray,
    cameras: tuple[int, ...],
    imu_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    oxts_pose: np.ndarray,
    oxts_vel: np.ndarray,
    sync_rows: np.ndarray,
    T_velo_imu: np.ndarray,
    T_cam_velo: np.ndarray,
) -> None:
    """A KITTI raw drive: root/DATE calibration, DRIVE_sync/image_0i/timestamps.txt for each of cameras,
    DRIVE_sync/oxts (records sync_rows of the IMU stream, one per frame) and DRIVE_extract/oxts (all of it).
    The images are written per frame (labelgen.synth.frame)."""
    day = root / SYNTH_DATE
    write_raw_calib(day, K, baseline, T_velo_imu, T_cam_velo, size)
    sync = day / f"{SYNTH_DRIVE}_sync"
    for i in cameras:
        (sync / f"image_0{i}" / "data").mkdir(parents=True, exist_ok=True)
        (sync / f"image_0{i}" / "timestamps.txt").write_text("".join(kitti_timestamp(t) + "\n" for t in frame_ns))
    r = sync_rows
    write_oxts(sync / "oxts", imu_ns[r], gyro[r], accel[r], oxts_pose[r], oxts_vel[r])
    write_oxts(day / f"{SYNTH_DRIVE}_extract" / "oxts", imu_ns, gyro, accel, oxts_pose, oxts_vel)


def _yaml_matrix(T: np.ndarray) -> str:
    rows = ",\n         ".join(", ".join(f"{x:.12g}" for x in row) for row in T)
    return f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{rows}]\n"


def write_euroc(
    mav0: Path,
    K: np.ndarray,
    size: tuple[int, int],
    baseline: float,
    rate_hz: float,
    T_body_cam0: np.ndarray,
    imu_rate: float,
    noise: dict,
) -> None:
    """EuRoC sensor.yaml files of cam0, cam1 (ideal pinhole, zero distortion) and imu0."""
    T_body_cam1 = T_body_cam0.copy()
    T_body_cam1[:3, 3] += T_body_cam0[:3, 0] * baseline
    for name, T in (("cam0", T_body_cam0), ("cam1", T_body_cam1)):
        (mav0 / name / "data").mkdir(parents=True, exist_ok=True)
        (mav0 / name / "sensor.yaml").write_text(
            f"%YAML:1.0\nsensor_type: camera\ncomment: synthetic {name}\n{_yaml_matrix(T)}"
            f"rate_hz: {rate_hz:g}\nresolution: [{size[0]}, {size[1]}]\ncamera_model: pinhole\n"
            f"intrinsics: [{K[0, 0]:.9g}, {K[1, 1]:.9g}, {K[0, 2]:.9g}, {K[1, 2]:.9g}]\n"
            "distortion_model: radial-tangential\ndistortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n"
        )
    (mav0 / "imu0").mkdir(parents=True, exist_ok=True)
    (mav0 / "imu0" / "sensor.yaml").write_text(
        f"%YAML:1.0\nsensor_type: imu\ncomment: synthetic IMU\n{_yaml_matrix(np.eye(4))}rate_hz: {imu_rate:g}\n"
        + "".join(f"{k}: {v:.6e}\n" for k, v in noise.items())
    )
    (mav0 / "body.yaml").write_text("%YAML:1.0\ncomment: synthetic body = imu0\n")


def write_euroc_csvs(
    mav0: Path,
    frame_ns: np.ndarray,
    imu_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    T_world_body: np.ndarray,
    v_world: np.ndarray,
    gyro_bias: np.ndarray,
    accel_bias: np.ndarray,
) -> None:
    """cam*/data.csv, imu0/data.csv and state_groundtruth_estimate0/data.csv (17 ASL columns)."""
    for cam in ("cam0", "cam1"):
        (mav0 / cam / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{t},{t}.png\n" for t in frame_ns))
    imu = np.column_stack([gyro, accel])
    (mav0 / "imu0" / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
        + "".join(f"{t}," + ",".join(f"{x:.12g}" for x in row) + "\n" for t, row in zip(imu_ns, imu, strict=True))
    )
    q = Rotation.from_matrix(T_world_body[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    state = np.column_stack([T_world_body[:, :3, 3], q, v_world, gyro_bias, accel_bias])
    gt = mav0 / "state_groundtruth_estimate0"
    gt.mkdir(parents=True, exist_ok=True)
    (gt / "data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
        "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        + "".join(f"{t}," + ",".join(f"{x:.12g}" for x in row) + "\n" for t, row in zip(imu_ns, state, strict=True))
    )


def write_truth(
    folder: Path,
    index: int,
    depth: np.ndarray,
    disparity: np.ndarray,
    flow: np.ndarray,
    dynamic: np.ndarray,
    object_id: np.ndarray,
) -> None:
    """truth/NNNNNN.npz: depth, disparity (float32), flow (H, W, 2 float32), dynamic (bool), object_id (uint16)."""
    arrays = {
        "depth": depth,
        "disparity": disparity,
        "flow": flow,
        "dynamic": dynamic,
        "object_id": object_id.astype(np.uint16),
    }
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{index:06d}.npz"
    tmp = path.with_suffix(".npz.tmp")
    # zlib level 1: float32 ground truth barely compresses further, and level 6 is 3x slower.
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, array in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)
    tmp.replace(path)


def write_json(path: Path, value: dict) -> None:
    path.write_text(json.dumps(value, indent=2, sort_keys=True) + "\n")


def oxts_fields(
    T_world_imu: np.ndarray, v_world: np.ndarray, origin: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 6) lat, lon, alt, roll, pitch, yaw and (M, 3) IMU-frame velocity for oxts records.

    World x = east, y = north, z = up (alt). Positions go through the inverse of the KITTI devkit's
    Mercator projection with scale cos(49 deg), the world point `origin` (default: the first position)
    at 49.0 N, 8.4 E (Karlsruhe): the devkit's convertOxtsToPose of records starting at `origin` gives
    the positions back exactly. roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    """
    lat0, lon0, radius = np.radians(49.0), np.radians(8.4), 6378137.0
    p = T_world_imu[:, :3, 3]
    o = p[0] if origin is None else np.asarray(origin)
    sr = np.cos(lat0) * radius
    mx = sr * lon0 + (p[:, 0] - o[0])
    my = sr * np.log(np.tan(np.pi / 4 + lat0 / 2)) + (p[:, 1] - o[1])
    lat = np.degrees(2.0 * np.arctan(np.exp(my / sr)) - np.pi / 2)
    lon = np.degrees(mx / sr)
    rpy = Rotation.from_matrix(T_world_imu[:, :3, :3]).as_euler("xyz")
    v_imu = np.einsum("mji,mj->mi", T_world_imu[:, :3, :3], v_world)
    return np.column_stack([lat, lon, p[:, 2], rpy]), v_imu
