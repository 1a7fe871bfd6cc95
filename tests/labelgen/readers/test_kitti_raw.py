"""KITTI raw IMU and calibration: real files where they exist, synthetic folders otherwise."""

from __future__ import annotations

import calendar
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import write_stamps
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import is_rigid, make_T, rotation_angle_deg
from labelgen.errors import CalibrationError, DatasetError, ImuError, NoImuError
from labelgen.readers.kitti_mat import VsvioImu
from labelgen.readers.kitti_raw import (
    ODOMETRY_TO_RAW,
    KittiRawImu,
    load_mapping,
    parse_kitti_timestamps,
    raw_T_cam_imu,
    read_calib_file,
    read_oxts,
    read_oxts_records,
)

# IMU (x fwd, y left, z up) -> camera (x right, y down, z fwd)
R_CAM_IMU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
BASE_NS = calendar.timegm((2000, 1, 1, 0, 0, 0)) * 10**9
DRIVE, DATE = "2000_01_01_drive_0001", "2000_01_01"
GAP = (BASE_NS + 1_603_000_000, BASE_NS + 1_903_000_000)  # 300 ms without oxts


# --- writers for synthetic raw folders ---------------------------------------------------


def signal(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gyro (N, 3) rad/s and accel (N, 3) m/s^2, linear in time so interpolation is exact."""
    s = (np.asarray(t_ns) - BASE_NS)[:, None] / 1e9
    return s * [0.1, -0.2, 0.5], [0.0, 0.0, 9.81] + s * [0.3, 0.0, -0.1]


def oxts_line(gyro: np.ndarray, accel: np.ndarray) -> str:
    fields = np.zeros(30)
    fields[11:14], fields[17:20] = accel, gyro
    return " ".join(f"{v:.17g}" for v in fields)


def write_oxts(folder: Path, t_ns: np.ndarray, lines: list[str]) -> None:
    write_stamps(folder / "timestamps.txt", t_ns)
    (folder / "data").mkdir(parents=True, exist_ok=True)
    for k, line in enumerate(lines):
        (folder / "data" / f"{k:010d}.txt").write_text(line + "\n")


def write_calib(folder: Path, R_rect: np.ndarray, R_velo: np.ndarray = R_CAM_IMU) -> None:
    folder.mkdir(parents=True, exist_ok=True)

    def fmt(a) -> str:
        return " ".join(f"{v:.17g}" for v in np.ravel(a))

    P0 = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    P2 = P0.copy()
    P2[0, 3] = 700.0 * 0.06  # t_2 = +6 cm: camera 2 sits 6 cm left of cam0, as in KITTI
    (folder / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 01-Jan-2000 00:00:00\nR: {fmt(np.eye(3))}\nT: -0.81 0.32 -0.80\n"
    )
    (folder / "calib_velo_to_cam.txt").write_text(f"R: {fmt(R_velo)}\nT: 0.0 -0.08 -0.27\n")
    (folder / "calib_cam_to_cam.txt").write_text(
        f"calib_time: x\nR_rect_00: {fmt(R_rect)}\nP_rect_00: {fmt(P0)}\nP_rect_02: {fmt(P2)}\n"
    )


def expected_T_cam0_imu(R_rect: np.ndarray) -> np.ndarray:
    T_velo_imu = make_T(np.eye(3), [-0.81, 0.32, -0.80])
    T_cam_velo = make_T(R_CAM_IMU, [0.0, -0.08, -0.27])
    return make_T(R_rect, np.zeros(3)) @ T_cam_velo @ T_velo_imu


R_RECT = Rotation.from_euler("zyx", [1.0, -0.5, 0.3], degrees=True).as_matrix()


@pytest.fixture
def raw_root(tmp_path: Path) -> Path:
    """Raw layout of DRIVE mapped to odometry 00 = sync frames 2..13 (12 frames, 10 Hz).

    oxts: 100 Hz from 0.903 s to 2.693 s with a 300 ms gap (GAP), two swapped pairs of
    stamps and three duplicated stamps whose second copy carries wrong values.
    """
    (tmp_path / "odometry_mapping.txt").write_text(f"# synthetic\n00 {DRIVE} 2 13\n")
    write_calib(tmp_path / DATE, R_RECT)
    sync_ns = BASE_NS + 1_000_000_000 + np.arange(20) * 100_000_000 + np.arange(20) * 37
    write_stamps(tmp_path / DATE / f"{DRIVE}_sync" / "image_02" / "timestamps.txt", sync_ns)
    t = BASE_NS + 903_000_000 + np.arange(180) * 10_000_000
    t = t[(t <= GAP[0]) | (t >= GAP[1])]
    gyro, accel = signal(t)
    lines = [oxts_line(g, a) for g, a in zip(gyro, accel, strict=True)]
    wrong = oxts_line(gyro[0] + 100.0, accel[0])
    order = list(range(len(t)))
    order[10], order[11], order[50], order[51] = 11, 10, 51, 50
    for k in (30, 31, 90):  # duplicates right after the original
        order.insert(order.index(k) + 1, -k)
    stamps = np.array([t[abs(k)] for k in order])
    records = [lines[k] if k >= 0 else wrong for k in order]
    write_oxts(tmp_path / DATE / f"{DRIVE}_extract" / "oxts", stamps, records)
    return tmp_path


# --- synthetic: oxts repair and interval cutting -----------------------------------------


def test_read_oxts_repairs_and_counts(raw_root: Path):
    raw = read_oxts(raw_root / DATE / f"{DRIVE}_extract" / "oxts")
    assert (raw.n_unsorted, raw.n_duplicates) == (2, 3)
    assert np.all(np.diff(raw.t_ns) > 0)
    assert raw.gaps == [GAP]
    gyro, accel = signal(raw.t_ns)
    np.testing.assert_allclose(raw.gyro, gyro, atol=1e-12)  # first of each duplicate kept
    np.testing.assert_allclose(raw.accel, accel, atol=1e-12)


def test_kitti_raw_imu_intervals(raw_root: Path):
    imu = KittiRawImu(raw_root, "00", 12)
    assert imu.frame_times_ns.dtype == np.int64 and len(imu.frame_times_ns) == 12
    assert imu.frame_times_ns[0] == BASE_NS + 1_200_000_000 + 2 * 37
    assert "100 Hz raw oxts" in imu.status and "3 duplicates" in imu.status
    np.testing.assert_allclose(imu.T_cam_imu, expected_T_cam0_imu(R_RECT), atol=1e-12)
    assert imu.interval(0) is None
    n_invalid = 0
    for i in range(1, 12):
        t0, t1 = imu.frame_times_ns[i - 1], imu.frame_times_ns[i]
        s = imu.interval(i)
        if t0 < GAP[1] and t1 > GAP[0]:  # the interval touches the gap
            n_invalid += 1
            assert not s.valid and "gap" in s.reason
            assert np.isin(s.t_ns, imu.report.t_ns).all() and np.all((s.t_ns > t0) & (s.t_ns < t1))
        else:
            assert s.valid and s.reason is None
            assert (s.t_ns[0], s.t_ns[-1]) == (t0, t1) and len(s) == 12  # 10 inside + 2 ends
            gyro, accel = signal(s.t_ns)
            np.testing.assert_allclose(s.gyro, gyro, atol=1e-5)  # float64 ns time: ~1e-7
            np.testing.assert_allclose(s.accel, accel, atol=1e-5)
    assert n_invalid == 4


def test_oxts_nan_names_the_file(raw_root: Path):
    folder = raw_root / DATE / f"{DRIVE}_extract" / "oxts"
    bad = folder / "data" / "0000000007.txt"
    fields = bad.read_text().split()
    fields[12] = "nan"
    bad.write_text(" ".join(fields))
    with pytest.raises(ImuError, match="0000000007.txt.*NaN"):
        read_oxts(folder)


def test_oxts_count_mismatch(raw_root: Path):
    folder = raw_root / DATE / f"{DRIVE}_extract" / "oxts"
    (folder / "data" / "0000000003.txt").unlink()
    with pytest.raises(ImuError, match=r"timestamps.txt \(\d+\), found \d+"):
        read_oxts(folder)


def test_oxts_bad_field_and_field_count(raw_root: Path):
    folder = raw_root / DATE / f"{DRIVE}_extract" / "oxts"
    (folder / "data" / "0000000004.txt").write_text("1 2 3")
    with pytest.raises(ImuError, match="0000000004.txt.*expected 30 oxts fields, found 3"):
        read_oxts(folder)
    (folder / "data" / "0000000004.txt").write_text(" ".join(["1"] * 29 + ["x1"]))
    with pytest.raises(ImuError, match="0000000004.txt.*'x1'"):
        read_oxts(folder)


def test_frame_count_mismatch_names_both(raw_root: Path):
    with pytest.raises(DatasetError, match=r"2\.\.13 \(12 frames.*the 11 odometry frames"):
        KittiRawImu(raw_root, "00", 11)


def test_sequence_03_has_no_imu(tmp_path: Path):
    with pytest.raises(NoImuError, match="not in the KITTI raw release: no IMU"):
        KittiRawImu(tmp_path, "03", 801)


def test_missing_drive_folder_says_no_imu(tmp_path: Path):
    with pytest.raises(NoImuError, match="raw drive folder for sequence 04 is missing"):
        KittiRawImu(tmp_path, "04", 271)


def test_mapping_override(tmp_path: Path):
    assert load_mapping(tmp_path) == ODOMETRY_TO_RAW
    (tmp_path / "odometry_mapping.txt").write_text(f"# seq drive first last\n00 {DRIVE} 5 9  # x\n")
    mapping = load_mapping(tmp_path)
    assert mapping["00"] == (DRIVE, 5, 9)
    assert mapping["04"] == ODOMETRY_TO_RAW["04"] and mapping["03"] is None


@pytest.mark.parametrize("line", [f"00 {DRIVE} 5", f"00 {DRIVE} 9 5", "00 not_a_drive 0 5"])
def test_mapping_malformed_line(tmp_path: Path, line: str):
    (tmp_path / "odometry_mapping.txt").write_text(f"# header\n01 {DRIVE} 0 3\n{line}\n")
    with pytest.raises(DatasetError, match="odometry_mapping.txt: line 3: expected"):
        load_mapping(tmp_path)


# --- synthetic: timestamps and calibration -----------------------------------------------


def test_timestamps_keep_nanoseconds(tmp_path: Path):
    t = BASE_NS + np.array([1, 123_456_789_001, 999_999_999_999])
    write_stamps(tmp_path / "t.txt", t)
    np.testing.assert_array_equal(parse_kitti_timestamps(tmp_path / "t.txt"), t)
    (tmp_path / "t.txt").write_text("2000-01-01 00:00:00.5\n2000-01-01 00:00\n")
    with pytest.raises(DatasetError, match="t.txt: line 2"):
        parse_kitti_timestamps(tmp_path / "t.txt")
    (tmp_path / "t.txt").write_text("2000-01-01 00:00:00.5\n2000-13-01 00:00:00.1\n")
    with pytest.raises(DatasetError, match="t.txt: line 2: invalid date"):
        parse_kitti_timestamps(tmp_path / "t.txt")


def test_calibration_chain_and_camera_offset(tmp_path: Path):
    write_calib(tmp_path / DATE, R_RECT)
    T0 = raw_T_cam_imu(tmp_path, DATE)
    T2 = raw_T_cam_imu(tmp_path, DATE, camera=2)
    np.testing.assert_allclose(T0, expected_T_cam0_imu(R_RECT), atol=1e-12)
    np.testing.assert_allclose(T2 @ np.linalg.inv(T0), make_T(np.eye(3), [0.06, 0, 0]), atol=1e-12)


def test_calibration_missing_key_names_file_and_key(tmp_path: Path):
    write_calib(tmp_path / DATE, R_RECT)
    path = tmp_path / DATE / "calib_cam_to_cam.txt"
    path.write_text(path.read_text().replace("R_rect_00", "R_rect_99"))
    with pytest.raises(CalibrationError, match="calib_cam_to_cam.txt: key 'R_rect_00' is missing"):
        raw_T_cam_imu(tmp_path, DATE)
    with pytest.raises(CalibrationError, match="calib_imu_to_velo.txt: calibration file is miss"):
        raw_T_cam_imu(tmp_path, "1999_12_31")


def test_calibration_rotation_repair_and_reject(tmp_path: Path, caplog):
    write_calib(tmp_path / DATE, R_RECT + 2e-4)  # off by a rounding-like 2e-4
    with caplog.at_level(logging.WARNING):
        assert is_rigid(raw_T_cam_imu(tmp_path, DATE))
    assert "re-orthonormalised" in caplog.text and "R_rect_00" in caplog.text
    write_calib(tmp_path / DATE, R_RECT, R_velo=R_CAM_IMU * 1.1)
    with pytest.raises(CalibrationError, match="calib_velo_to_cam.txt: key 'R' is not a rotation"):
        raw_T_cam_imu(tmp_path, DATE)


def test_read_calib_file_skips_text_values(tmp_path: Path):
    write_calib(tmp_path, R_RECT)
    calib = read_calib_file(tmp_path / "calib_imu_to_velo.txt")
    assert set(calib) == {"R", "T"} and calib["R"].shape == (9,)


# --- synthetic: pre-resampled .mat -------------------------------------------------------


def test_vsvio_grid_and_rows(tmp_path: Path):
    rng = np.random.default_rng(0)
    frames = BASE_NS + np.cumsum(rng.integers(95_000_000, 105_000_000, size=6))
    data = rng.normal(size=(51, 6))
    savemat(tmp_path / "05.mat", {"imu_data_interp": data})
    imu = VsvioImu(tmp_path / "05.mat", frames)
    assert imu.T_cam_imu is None and "100 Hz pre-resampled (.mat" in imu.status
    s = imu.interval(3)
    assert len(s) == 11 and (s.t_ns[0], s.t_ns[-1]) == (frames[2], frames[3])
    np.testing.assert_allclose(np.diff(s.t_ns), (frames[3] - frames[2]) / 10, atol=1)
    np.testing.assert_array_equal(s.accel, data[20:31, :3])
    np.testing.assert_array_equal(s.gyro, data[20:31, 3:])
    assert imu.interval(0) is None


def test_vsvio_file_of_the_whole_sequence_serves_an_excerpt_from_frame_0(tmp_path: Path):
    data = np.random.default_rng(1).normal(size=(101, 6))  # 11 frames; the excerpt on disk has 6
    savemat(tmp_path / "06.mat", {"imu_data_interp": data})
    imu = VsvioImu(tmp_path / "06.mat", BASE_NS + np.arange(6) * 100_000_000)
    np.testing.assert_array_equal(imu.interval(5).accel, data[40:51, :3])
    assert "its first 51 of 101 rows" in imu.status and "gaps not visible" in imu.status
    savemat(tmp_path / "07.mat", {"imu_data_interp": np.zeros((55, 6))})  # off the grid: still refused
    with pytest.raises(ImuError, match="expected 51 rows x 6 for 6 frames, found 55 rows"):
        VsvioImu(tmp_path / "07.mat", BASE_NS + np.arange(6) * 100_000_000)


def test_vsvio_wrong_row_count(tmp_path: Path):
    savemat(tmp_path / "05.mat", {"imu_data_interp": np.zeros((50, 6))})
    with pytest.raises(ImuError, match="05.mat: expected 51 rows x 6 for 6 frames, found 50 rows"):
        VsvioImu(tmp_path / "05.mat", BASE_NS + np.arange(6) * 100_000_000)
    (tmp_path / "06.mat").write_bytes(b"not a mat file")
    with pytest.raises(ImuError, match="06.mat: cannot read .mat file"):
        VsvioImu(tmp_path / "06.mat", BASE_NS + np.arange(6) * 100_000_000)


# --- real data ---------------------------------------------------------------------------


def test_real_calibration_chain(realdata: Path):
    T = raw_T_cam_imu(realdata / "kitti-raw-2011_09_26", "2011_09_26")
    assert is_rigid(T)
    assert 0.5 < np.linalg.norm(T[:3, 3]) < 2.0
    assert rotation_angle_deg(T[:3, :3] @ R_CAM_IMU.T) < 5.0


def test_real_timestamps(realdata: Path):
    drive = realdata / "kitti-raw-2011_09_26" / "2011_09_26" / "2011_09_26_drive_0001_sync"
    day = calendar.timegm((2011, 9, 26, 13, 2, 25)) * 10**9
    image = parse_kitti_timestamps(drive / "image_02" / "timestamps.txt")
    oxts = parse_kitti_timestamps(drive / "oxts" / "timestamps.txt")
    assert len(image) == len(oxts) == 108
    assert (image[0], oxts[0]) == (day + 961_661_696, day + 964_389_445)
    assert np.all(np.diff(image) > 0) and abs(np.median(np.diff(image)) - 1.03e8) < 2e6  # 9.7 Hz


def test_real_oxts_record(realdata: Path, tmp_path: Path):
    oxts = realdata / "kitti-raw-2011_09_26" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "oxts"
    record = read_oxts_records([oxts / "data" / "0000000000.txt"])
    assert record.shape == (1, 30)
    assert abs(np.linalg.norm(record[0, 11:14]) - 9.8) < 1.5
    with pytest.raises(ImuError, match=r"\(108\), found 1"):  # the excerpt keeps one record
        read_oxts(oxts)
    (tmp_path / "data").mkdir()
    shutil.copy(oxts / "data" / "0000000000.txt", tmp_path / "data")
    (tmp_path / "timestamps.txt").write_text((oxts / "timestamps.txt").read_text().splitlines()[0])
    raw = read_oxts(tmp_path)
    assert len(raw.t_ns) == 1 and np.all(np.abs(raw.gyro) < 1.0)
    np.testing.assert_allclose(raw.accel[0], record[0, 11:14])


def _vsvio(realdata: Path, seq: str) -> tuple[VsvioImu, np.ndarray]:
    poses = np.loadtxt(realdata / "kitti-odom-eval" / "poses" / f"{seq}.txt").reshape(-1, 3, 4)
    frames = np.arange(len(poses), dtype=np.int64) * 100_000_000  # 10 Hz
    return VsvioImu(realdata / "kitti-odom-imu-100hz-vsvio" / f"{seq}.mat", frames), poses


@pytest.mark.parametrize("seq", ["04", "00"])
def test_real_vsvio_intervals(realdata: Path, seq: str):
    imu, poses = _vsvio(realdata, seq)
    for i in range(1, len(poses)):
        s = imu.interval(i)
        assert len(s) == 11 and (s.t_ns[0], s.t_ns[-1]) == tuple(imu.frame_times_ns[i - 1 : i + 1])
    assert abs(np.median(imu.accel[:, 2]) - 9.8) < 0.5  # z up: gravity on +z


@pytest.mark.parametrize("seq", ["00", "09"])
def test_real_vsvio_yaw_rate_matches_ground_truth(realdata: Path, seq: str):
    imu, poses = _vsvio(realdata, seq)
    R = poses[:, :, :3]  # (N, 3, 3) R_world_cam
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_{i-1,i}, camera frame
    gt_rate = -Rotation.from_matrix(rel).as_rotvec()[:, 1] / 0.1  # about -y_cam = up, rad/s
    wz = np.array([imu.interval(i).gyro[:, 2] for i in range(1, len(poses))])  # (N-1, 11)
    mean_wz = (wz[:, 1:-1].sum(axis=1) + 0.5 * (wz[:, 0] + wz[:, -1])) / 10  # trapezoid
    assert np.corrcoef(mean_wz, gt_rate)[0, 1] > 0.98
