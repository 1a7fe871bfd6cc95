"""EuRoC reader: rectification, IMU association and ground truth on real V1_01 data,
a synthetic layout with a known answer, and malformed files."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, is_rigid, make_T, relative_pose, transform_points
from labelgen.errors import CalibrationError, DatasetError, ImageError, ImuError
from labelgen.readers.euroc import (
    EurocReader,
    read_asl_groundtruth,
    read_tum_trajectory,
)
from labelgen.readers.euroc_calib import read_camera_yaml, read_imu_yaml

MICRO = "euroc-V1_01-micro"


# ---------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def micro(realdata: Path) -> EurocReader:
    return EurocReader(realdata / MICRO, ".")


def test_micro_layout(micro: EurocReader, realdata: Path):
    assert EurocReader.sequences(realdata / MICRO) == ["."]
    assert MICRO in EurocReader.sequences(realdata)
    assert len(micro) == 20 and micro.image_size == (752, 480)
    frame = micro[3]
    assert frame.left.shape == frame.right.shape == (480, 752)
    assert frame.left.dtype == np.uint8
    assert frame.dataset == "euroc" and frame.index == 3 and frame.t_ns == micro.times_ns[3]


def test_micro_focal_times_baseline(micro: EurocReader):
    f, b = micro.K[0, 0], micro.baseline
    assert f == pytest.approx(436.2, rel=5e-3)
    assert b == pytest.approx(0.110, rel=1e-2)
    assert f * b == pytest.approx(436.2 * 0.110, rel=1e-2)


def test_micro_projected_points_share_rows(micro: EurocReader, realdata: Path):
    """A 3D point seen through the raw distorted cameras lands on one row after rectification."""
    mav0 = realdata / MICRO / "mav0"
    cam0 = read_camera_yaml(mav0 / "cam0" / "sensor.yaml")
    cam1 = read_camera_yaml(mav0 / "cam1" / "sensor.yaml")
    rng = np.random.default_rng(0)
    z = rng.uniform(1.0, 8.0, 200)
    X_c0 = np.stack([rng.uniform(-0.5, 0.5, 200) * z, rng.uniform(-0.35, 0.35, 200) * z, z], 1)
    X_c1 = transform_points(inv_T(cam1.T_B_S) @ cam0.T_B_S, X_c0)
    rect, zero = micro.rectification, np.zeros(3)
    px0, _ = cv2.projectPoints(X_c0, zero, zero, cam0.K, cam0.D)
    px1, _ = cv2.projectPoints(X_c1, zero, zero, cam1.K, cam1.D)
    r0 = cv2.undistortPoints(px0, cam0.K, cam0.D, R=rect.R1, P=rect.P1).reshape(-1, 2)
    r1 = cv2.undistortPoints(px1, cam1.K, cam1.D, R=rect.R2, P=rect.P2).reshape(-1, 2)
    assert np.abs(r0[:, 1] - r1[:, 1]).max() < 0.01
    X_rect = X_c0 @ micro.R_rect.T  # (200, 3) in the rectified left frame
    disparity = micro.K[0, 0] * micro.baseline / X_rect[:, 2]
    np.testing.assert_allclose(r0[:, 0] - r1[:, 0], disparity, atol=0.01)
    uv = X_rect @ micro.K.T
    np.testing.assert_allclose(r0, uv[:, :2] / uv[:, 2:], atol=0.01)


def test_micro_rectified_images_match_along_rows(micro: EurocReader):
    """ORB matches between the rectified real images lie on the same row.

    On the raw V1_01 pair the same matches are about 12 px apart in rows.
    """
    frame = micro[0]
    orb = cv2.ORB_create(2000)
    k0, d0 = orb.detectAndCompute(frame.left, None)
    k1, d1 = orb.detectAndCompute(frame.right, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d1)
    d = np.array([np.subtract(k0[m.queryIdx].pt, k1[m.trainIdx].pt) for m in matches])  # (M, 2)
    dy = np.abs(d[(d[:, 0] > 0) & (d[:, 0] < 100) & (np.abs(d[:, 1]) < 20), 1])  # plausible ones
    assert len(dy) > 300
    assert np.median(dy) < 0.5
    assert np.mean(dy < 1.5) > 0.8


def test_micro_imu_intervals(micro: EurocReader):
    assert micro[0].imu is None
    inside = []
    for i in range(1, len(micro)):
        imu = micro[i].imu
        assert imu.valid, imu.reason
        assert imu.t_ns[0] == micro.times_ns[i - 1] and imu.t_ns[-1] == micro.times_ns[i]
        assert np.all(np.diff(imu.t_ns) > 0)
        inside.append(len(imu) - 2)
    assert min(inside) >= 9 and max(inside) <= 11
    # V1_01 starts at rest: the accelerometer measures gravity
    assert np.linalg.norm(micro[1].imu.accel, axis=1).mean() == pytest.approx(9.81, abs=0.3)


def test_micro_camera_imu_extrinsics(micro: EurocReader):
    assert is_rigid(micro.T_cam_imu) and is_rigid(micro.T_body_cam)
    # EuRoC's imu0 T_BS is the identity: the IMU frame is the body frame
    np.testing.assert_allclose(micro.T_cam_imu @ micro.T_body_cam, np.eye(4), atol=1e-12)
    assert np.linalg.norm(micro.T_cam_imu[:3, 3]) < 0.2
    R_B_c0 = read_camera_yaml(micro.mav0 / "cam0" / "sensor.yaml").T_B_S[:3, :3]
    np.testing.assert_allclose(micro.T_body_cam[:3, :3] @ micro.R_rect, R_B_c0, atol=1e-12)


def test_micro_groundtruth(micro: EurocReader):
    poses = [micro[i].T_world_cam for i in range(len(micro))]
    assert all(T is not None and is_rigid(T) for T in poses)
    motion = relative_pose(poses[0], poses[-1])
    assert np.linalg.norm(motion[:3, 3]) < 1.0
    t_gt, T_gt = read_tum_trajectory(micro.groundtruth_path)
    k = int(np.argmin(np.abs(t_gt - micro.times_ns[0])))
    body = poses[0] @ inv_T(micro.T_body_cam)
    np.testing.assert_allclose(body[:3, 3], T_gt[k, :3, 3], atol=2e-3)


def test_asl_groundtruth_parser(realdata: Path):
    path = realdata / "evo" / "V102_groundtruth.csv"
    t, T = read_asl_groundtruth(path)
    n_rows = sum(1 for line in path.read_text().splitlines() if line and line[0] != "#")
    assert t.dtype == np.int64 and T.shape == (n_rows, 4, 4)
    assert t[0] == 1403715524907143168 and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(T[0, :3, 3], [0.515356, 1.996773, 0.971104])
    R = Rotation.from_quat([0.789985, -0.205376, 0.554528, 0.161996]).as_matrix()
    np.testing.assert_allclose(T[0, :3, :3], R, atol=1e-12)
    assert all(is_rigid(T_i, tol=1e-5) for T_i in T[::500])


def test_tum_round_trip(tmp_path: Path):
    rng = np.random.default_rng(1)
    q = Rotation.random(4, random_state=2).as_quat()  # (4, 4) xyzw
    p = rng.normal(size=(4, 3))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(4):
        lines.append(f"1403715274.3021{i} " + " ".join(f"{v:.17g}" for v in (*p[i], *q[i])))
    (tmp_path / "traj.txt").write_text("\n".join(lines) + "\n")
    t, T = read_tum_trajectory(tmp_path / "traj.txt")
    assert t.tolist() == [1403715274302100000 + i * 10_000 for i in range(4)]
    np.testing.assert_allclose(T[:, :3, 3], p)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)


# ---------------------------------------------------------------- synthetic layout

K_SYN = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]])
R_B_C0 = Rotation.from_euler("xyz", [5, -90, 3], degrees=True).as_matrix()
T_B_C0 = make_T(R_B_C0, [0.02, -0.06, 0.01])  # camera -> body
T_B_C1 = T_B_C0 @ make_T(np.eye(3), [0.1, 0.0, 0.0])  # 0.1 m along cam0's x
T0_NS = 1_000_000_000_000
FRAME_NS = [T0_NS + k * 50_000_000 for k in range(3)]


def _sensor_yaml(T_BS: np.ndarray, extra: str) -> str:
    data = ", ".join(f"{v:.17g}" for v in T_BS.reshape(-1))
    return f"%YAML:1.0\nsensor_type: x\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n{extra}"


def _camera_extra() -> str:
    fu, fv, cu, cv = K_SYN[0, 0], K_SYN[1, 1], K_SYN[0, 2], K_SYN[1, 2]
    return (
        f"rate_hz: 20\nresolution: [64, 48]\ncamera_model: pinhole\n"
        f"intrinsics: [{fu}, {fv}, {cu}, {cv}]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n"
    )


def _write_camera(mav0: Path, name: str, T_BS: np.ndarray, rng: np.random.Generator) -> None:
    (mav0 / name / "data").mkdir(parents=True)
    (mav0 / name / "sensor.yaml").write_text(_sensor_yaml(T_BS, _camera_extra()))
    rows = ["#timestamp [ns],filename"] + [f"{t},{t}.png" for t in FRAME_NS]
    (mav0 / name / "data.csv").write_text("\n".join(rows) + "\n")
    for t in FRAME_NS:
        image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
        assert cv2.imwrite(str(mav0 / name / "data" / f"{t}.png"), image)


def _write_imu(mav0: Path) -> None:
    (mav0 / "imu0").mkdir()
    (mav0 / "imu0" / "sensor.yaml").write_text(_sensor_yaml(np.eye(4), "rate_hz: 200\n"))
    t = np.arange(T0_NS - 100_000_000, FRAME_NS[-1] + 100_000_000, 5_000_000) + 2_500_000
    rows = ["#timestamp [ns],wx,wy,wz,ax,ay,az"]
    rows += [f"{ti},0.01,-0.02,0.03,0.1,9.8,-0.2" for ti in t]
    (mav0 / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")


def _write_tum(seq_dir: Path) -> None:
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(-2, 6):
        rows.append(f"{(T0_NS + k * 40_000_000) / 1e9:.9f} {0.1 * k} 0 1 0 0 0 1")
    (seq_dir / "V1_01_easy_groundtruth.txt").write_text("\n".join(rows) + "\n")


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    """A 3-frame EuRoC sequence 'SYN' under tmp_path: 64x48 noise images, 200 Hz IMU, TUM gt."""
    mav0 = tmp_path / "SYN" / "mav0"
    rng = np.random.default_rng(7)
    _write_camera(mav0, "cam0", T_B_C0, rng)
    _write_camera(mav0, "cam1", T_B_C1, rng)
    _write_imu(mav0)
    _write_tum(tmp_path / "SYN")
    return mav0


def test_synthetic_known_calibration(synthetic: Path):
    reader = EurocReader(synthetic.parents[1], "SYN")
    assert EurocReader.sequences(synthetic.parents[1]) == ["SYN"]
    assert reader.baseline == pytest.approx(0.1, abs=1e-9)
    np.testing.assert_allclose(reader.K, K_SYN, atol=1e-6)
    np.testing.assert_allclose(reader.R_rect, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(reader.T_body_cam, T_B_C0, atol=1e-9)
    np.testing.assert_allclose(reader.T_cam_imu, inv_T(T_B_C0), atol=1e-9)
    raw = cv2.imread(str(synthetic / "cam0" / "data" / f"{FRAME_NS[1]}.png"), cv2.IMREAD_GRAYSCALE)
    assert np.abs(reader[1].left.astype(int) - raw).max() <= 1


def test_synthetic_imu_and_groundtruth(synthetic: Path):
    reader = EurocReader(synthetic.parents[1], "SYN")
    assert len(reader) == 3 and reader[0].imu is None
    imu = reader[2].imu
    assert imu.valid and len(imu) == 12 and imu.t_ns[[0, -1]].tolist() == FRAME_NS[1:]
    assert reader.imu_status.endswith("nominal 200 Hz, 0 gaps")  # the labelling summary's IMU line
    np.testing.assert_allclose(imu.gyro, np.tile([0.01, -0.02, 0.03], (12, 1)))
    T_world_B = make_T(np.eye(3), [0.125, 0.0, 1.0])  # TUM x = 0.1 m per 40 ms, frame 1 at 50 ms
    np.testing.assert_allclose(reader[1].T_world_cam, T_world_B @ T_B_C0, atol=1e-9)


def test_groundtruth_outside_range_is_none(synthetic: Path):
    tum = synthetic.parent / "V1_01_easy_groundtruth.txt"
    tum.write_text("\n".join(tum.read_text().splitlines()[:6]) + "\n")  # ends at t0 + 80 ms
    reader = EurocReader(synthetic.parents[1], "SYN")
    assert reader[1].T_world_cam is not None and reader[2].T_world_cam is None


def test_groundtruth_sources(synthetic: Path):
    """mav0's ASL csv wins over the TUM file beside mav0; an explicit file wins over both."""
    gt_csv = synthetic / "state_groundtruth_estimate0" / "data.csv"
    gt_csv.parent.mkdir()
    rows = [f"{T0_NS + k * 40_000_000},5,6,7,1,0,0,0" + ",0" * 9 for k in range(-2, 6)]
    gt_csv.write_text("#timestamp,p,q,v,bw,ba\n" + "\n".join(rows) + "\n")
    reader = EurocReader(synthetic.parents[1], "SYN")
    assert reader.groundtruth_path == gt_csv
    T_world_B = make_T(np.eye(3), [5.0, 6.0, 7.0])
    np.testing.assert_allclose(reader[1].T_world_cam, T_world_B @ T_B_C0, atol=1e-9)
    tum = synthetic.parent / "V1_01_easy_groundtruth.txt"
    explicit = EurocReader(synthetic.parents[1], "SYN", groundtruth=tum, colour=True)
    assert explicit.groundtruth_path == tum and explicit[1].left.shape == (48, 64, 3)
    T_world_B = make_T(np.eye(3), [0.125, 0.0, 1.0])  # the TUM pose at t0 + 50 ms
    np.testing.assert_allclose(explicit[1].T_world_cam, T_world_B @ T_B_C0, atol=1e-9)


# ---------------------------------------------------------------- malformed input


def test_missing_camera_yaml(synthetic: Path):
    path = synthetic / "cam0" / "sensor.yaml"
    path.unlink()
    with pytest.raises(CalibrationError, match="sensor.yaml") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == path and str(path) in str(info.value)


def test_missing_yaml_key_names_key_and_file(synthetic: Path):
    path = synthetic / "cam1" / "sensor.yaml"
    path.write_text(path.read_text().replace("intrinsics", "intrinsix"))
    with pytest.raises(CalibrationError, match="'intrinsics'") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == path


@pytest.mark.parametrize(("old", "new"), [("intrinsics: [100.0", "intrinsics: [-100.0"), ("[64, 48]", "[0, 48]")])
def test_a_negative_focal_length_or_an_empty_resolution_is_refused(synthetic: Path, old: str, new: str):
    path = synthetic / "cam1" / "sensor.yaml"
    assert old in path.read_text()
    path.write_text(path.read_text().replace(old, new))
    with pytest.raises(CalibrationError, match="fx, fy > 0|expected \\[width, height\\] in whole pixels") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == path


@pytest.mark.parametrize("row", [3, 5])
def test_imu_nan_row(synthetic: Path, row: int):
    path = synthetic / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    t = lines[row].split(",")[0]
    lines[row] = f"{t},nan,0,0,0,9.8,0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImuError, match="NaN") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == path


def test_imu_unsorted(synthetic: Path):
    path = synthetic / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    lines[4], lines[5] = lines[5], lines[4]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImuError, match="increase") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == path


def test_missing_right_image_file(synthetic: Path):
    path = synthetic / "cam1" / "data" / f"{FRAME_NS[1]}.png"
    path.unlink()
    reader = EurocReader(synthetic.parents[1], "SYN")
    assert reader[0].right.shape == (48, 64)
    with pytest.raises(ImageError, match="missing") as info:
        reader[1]
    assert info.value.path == path and str(path) in str(info.value)


def test_right_frame_missing_from_csv(synthetic: Path, caplog: pytest.LogCaptureFixture):
    csv = synthetic / "cam1" / "data.csv"
    csv.write_text("\n".join(csv.read_text().splitlines()[:-1]) + "\n")
    with caplog.at_level(logging.WARNING):
        reader = EurocReader(synthetic.parents[1], "SYN")
    assert "cam0 has 3 frames, cam1 has 2" in caplog.text
    with pytest.raises(ImageError, match="no right frame") as info:
        reader[2]
    assert info.value.path == synthetic / "cam1" / "data" / f"{FRAME_NS[2]}.png"


def test_corrupt_png(synthetic: Path):
    path = synthetic / "cam0" / "data" / f"{FRAME_NS[0]}.png"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, 500, dtype=np.uint8).tobytes())
    reader = EurocReader(synthetic.parents[1], "SYN")
    with pytest.raises(ImageError, match="decode") as info:
        reader[0]
    assert info.value.path == path


@pytest.mark.parametrize(
    ("row", "message"),
    [("0.1 0 1 0 0 0 0", "zero quaternion"), ("nan 0 1 0 0 0 1", "NaN or infinite"), ("0.1 0 inf 0 0 0 1", "NaN")],
)
def test_bad_tum_groundtruth_names_file_and_line(synthetic: Path, row: str, message: str):
    tum = synthetic.parent / "V1_01_easy_groundtruth.txt"
    lines = tum.read_text().splitlines()
    lines[3] = f"{lines[3].split()[0]} {row}"
    tum.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=f"line 4: .*{message}") as info:
        EurocReader(synthetic.parents[1], "SYN")
    assert info.value.path == tum


def test_bad_asl_groundtruth_names_file_and_line(synthetic: Path):
    gt_csv = synthetic / "state_groundtruth_estimate0" / "data.csv"
    gt_csv.parent.mkdir()
    rows = [f"{T0_NS + k * 40_000_000},5,6,7,1,0,0,0" + ",0" * 9 for k in range(-2, 6)]
    rows[2] = rows[2].replace(",5,6,7,1,0,0,0", ",5,6,7,0,0,0,0")
    gt_csv.write_text("#timestamp,p,q,v,bw,ba\n" + "\n".join(rows) + "\n")
    with pytest.raises(DatasetError, match="line 4: zero quaternion"):
        EurocReader(synthetic.parents[1], "SYN")
    rows[2] = rows[2].replace(",5,6,7,0,0,0,0", ",nan,6,7,1,0,0,0")
    gt_csv.write_text("#timestamp,p,q,v,bw,ba\n" + "\n".join(rows) + "\n")
    with pytest.raises(DatasetError, match="line 4: the pose holds NaN"):
        EurocReader(synthetic.parents[1], "SYN")


def test_imu_errors_give_file_line_numbers(synthetic: Path):
    path = synthetic / "imu0" / "data.csv"
    lines = path.read_text().splitlines()  # line 1 is the header comment
    lines[6] = f"{lines[6].split(',')[0]},nan,0,0,0,9.8,0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImuError, match=r"first at line 7\)"):
        EurocReader(synthetic.parents[1], "SYN")


@pytest.mark.parametrize("make", ["missing", "empty"])
def test_euroc_root_without_sequences_fails(tmp_path: Path, make: str):
    root = tmp_path / "euroc"
    if make == "empty":
        root.mkdir()
    with pytest.raises(DatasetError, match="no such folder" if make == "missing" else "no EuRoC sequences"):
        EurocReader.sequences(root)


@pytest.mark.parametrize("rate", ["1e-320", "0", "1e9"])
def test_an_imu_rate_outside_any_sensor_names_the_yaml(tmp_path, rate):
    """Found by the long fuzz profile: rate_hz 1e-320 made the gap threshold infinite (OverflowError)."""
    (tmp_path / "sensor.yaml").write_text(_sensor_yaml(np.eye(4), f"rate_hz: {rate}\n"))
    with pytest.raises(CalibrationError, match=r"sensor.yaml: key 'rate_hz': expected a rate of 0.1-100000 Hz"):
        read_imu_yaml(tmp_path / "sensor.yaml")
