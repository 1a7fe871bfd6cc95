"""KITTI odometry reader: the real sequence 00 excerpt, tiny synthetic layouts with a known
answer (colour pair, raw IMU), and malformed files."""

from __future__ import annotations

import calendar
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import write_stamps
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, is_rigid, make_T
from labelgen.errors import CalibrationError, DatasetError, ImageError, ImuError, SequenceSelectionError
from labelgen.readers import open_sequence
from labelgen.readers.kitti import KittiReader

EXCERPT = "kitti-odom-00-excerpt"

# The calib.txt lines of the real sequence 00 excerpt, verbatim.
CALIB_00 = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""  # noqa: E501

W, H, N = 40, 30, 3
GREY = {0: 50, 1: 90}  # image_k -> grey level of frame 0 (frame i adds i)
BGR = {2: (255, 0, 0), 3: (0, 200, 100)}  # image_k -> BGR colour written by cv2.imwrite


def P_matrices() -> dict[str, np.ndarray]:
    rows = (line.split(":") for line in CALIB_00.splitlines())
    return {k: np.array(v.split(), dtype=np.float64).reshape(3, 4) for k, v in rows}


def gt_poses() -> np.ndarray:
    """(N, 4, 4) seeded rigid T_world_cam0 with real rotations."""
    rng = np.random.default_rng(7)
    R = Rotation.from_rotvec(rng.normal(scale=0.3, size=(N, 3))).as_matrix()
    return np.stack([make_T(R[i], rng.normal(size=3) * 5) for i in range(N)])


def write_odometry(root: Path, seq: str = "00") -> Path:
    """A 3-frame KITTI odometry layout of 40x30 images in image_0..image_3; returns its folder."""
    folder = root / "sequences" / seq
    for k in range(4):
        (folder / f"image_{k}").mkdir(parents=True)
        for i in range(N):
            if k in GREY:
                image = np.full((H, W), GREY[k] + i, np.uint8)
            else:
                image = np.empty((H, W, 3), np.uint8)
                image[:] = BGR[k]
                image[0, 0] = i
            assert cv2.imwrite(str(folder / f"image_{k}" / f"{i:06d}.png"), image)
    (folder / "calib.txt").write_text(CALIB_00)
    (folder / "times.txt").write_text("0.000000e+00\n1.000000e-01\n2.000000e-01\n")
    (root / "poses").mkdir()
    lines = (" ".join(f"{v:.17g}" for v in T[:3].ravel()) for T in gt_poses())
    (root / "poses" / f"{seq}.txt").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture
def odom(tmp_path: Path) -> Path:
    write_odometry(tmp_path / "odom")
    return tmp_path / "odom"


# --- real data ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def excerpt(realdata: Path) -> KittiReader:
    return KittiReader(realdata / EXCERPT, "00")


def test_real_calibration_and_times(excerpt: KittiReader):
    assert excerpt.baseline == pytest.approx(0.5371657, abs=1e-6)
    assert excerpt.K[0, 0] == 718.856 and excerpt.K[1, 2] == 185.2157
    assert len(excerpt) == 6 and excerpt.image_size == (1241, 376)
    expected_ns = [0, 103_735_900, 207_338_100, 311_075_200, 414_691_700, 518_430_200]
    np.testing.assert_array_equal(excerpt.times_ns, expected_ns)
    assert excerpt.times_ns.dtype == np.int64


def test_real_frame_0(excerpt: KittiReader):
    frame = excerpt[0]
    assert frame.left.shape == frame.right.shape == (376, 1241)
    assert frame.left.dtype == frame.right.dtype == np.uint8
    assert not np.array_equal(frame.left, frame.right)  # two cameras, not one image twice
    assert (frame.dataset, frame.sequence, frame.index, frame.t_ns) == ("kitti", "00", 0, 0)
    assert frame.imu is None and frame.T_cam_imu is None


def test_real_poses(excerpt: KittiReader, realdata: Path):
    line_2 = (realdata / EXCERPT / "poses" / "00.txt").read_text().splitlines()[1]
    expected = np.vstack([np.array(line_2.split(), dtype=np.float64).reshape(3, 4), [0, 0, 0, 1]])
    np.testing.assert_array_equal(excerpt.poses[1], expected)
    np.testing.assert_allclose(excerpt.poses[1][:3, 3], [-0.04690294, -0.02839928, 0.8586941])
    np.testing.assert_allclose(excerpt[0].T_world_cam, np.eye(4), atol=1e-6)


@pytest.mark.parametrize("index", [1, 2, 3, 4, 5])
def test_real_missing_right_images(excerpt: KittiReader, index: int):
    with pytest.raises(ImageError, match=rf"image_1/{index:06d}\.png: image file is missing"):
        excerpt[index]


def test_real_no_raw_root_no_imu(excerpt: KittiReader):
    assert excerpt.imu_status.startswith("no IMU")
    assert "raw_root" in excerpt.imu_status
    assert excerpt.T_cam_imu is None and excerpt._imu is None


def test_real_raw_root_without_the_drive(realdata: Path):
    reader = KittiReader(realdata / EXCERPT, "00", raw_root=realdata / "kitti-raw-2011_09_26")
    assert reader.imu_status.startswith("no IMU")
    assert "2011_10_03_drive_0027" in reader.imu_status and "missing" in reader.imu_status
    assert reader.T_cam_imu is None and reader[0].imu is None
    assert len(reader) == 6 and reader.times_ns[1] == 103_735_900  # times.txt, not raw stamps


# --- synthetic layout: grey and colour pairs ---------------------------------------------


def test_grey_pair_of_tiny_layout(odom: Path):
    reader = KittiReader(odom, "00")
    frame = reader[2]
    assert frame.left.shape == (H, W) and reader.image_size == (W, H)
    assert (frame.left[0, 0], frame.right[0, 0]) == (GREY[0] + 2, GREY[1] + 2)
    np.testing.assert_array_equal(reader.K, P_matrices()["P0"][:, :3])
    np.testing.assert_allclose(frame.T_world_cam, gt_poses()[2], atol=1e-12)  # cam0 is the left
    assert frame.t_ns == 200_000_000


def test_colour_pair_calibration_and_pose(odom: Path):
    reader = KittiReader(odom, "00", colour=True)
    frame = reader[1]
    assert frame.left.shape == frame.right.shape == (H, W, 3)
    np.testing.assert_array_equal(frame.left[5, 5], BGR[2][::-1])  # RGB from image_2
    np.testing.assert_array_equal(frame.right[5, 5], BGR[3][::-1])  # RGB from image_3
    assert frame.left[0, 0, 0] == 1  # frame 1's file, not frame 0's
    P = P_matrices()
    K = P["P2"][:, :3]
    np.testing.assert_array_equal(reader.K, K)
    t2, t3 = np.linalg.inv(K) @ P["P2"][:, 3], np.linalg.inv(K) @ P["P3"][:, 3]
    assert reader.baseline == pytest.approx(t2[0] - t3[0], abs=1e-12)
    assert reader.baseline == pytest.approx(0.5333, abs=1e-4)  # differs from the grey 0.5372
    T_cam2_cam0 = make_T(np.eye(3), t2)
    np.testing.assert_allclose(frame.T_world_cam, gt_poses()[1] @ inv_T(T_cam2_cam0), atol=1e-12)


# --- malformed files ---------------------------------------------------------------------


def test_missing_calib(odom: Path):
    path = odom / "sequences" / "00" / "calib.txt"
    path.unlink()
    with pytest.raises(CalibrationError, match="calib.txt: calibration file is missing") as err:
        KittiReader(odom, "00")
    assert err.value.path == path


def test_calib_line_with_11_numbers(odom: Path):
    path = odom / "sequences" / "00" / "calib.txt"
    lines = CALIB_00.splitlines()
    lines[2] = lines[2].rsplit(" ", 1)[0]  # P2 loses its last number
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match="line 3: 'P2' has 11 numbers, expected 12") as err:
        KittiReader(odom, "00")
    assert err.value.path == path


def test_missing_right_image(odom: Path):
    path = odom / "sequences" / "00" / "image_1" / "000002.png"
    path.unlink()
    reader = KittiReader(odom, "00")
    assert reader[1].right.shape == (H, W)
    with pytest.raises(ImageError, match="000002.png: image file is missing") as err:
        reader[2]
    assert err.value.path == path


def test_left_right_size_mismatch(odom: Path):
    path = odom / "sequences" / "00" / "image_1" / "000001.png"
    cv2.imwrite(str(path), np.zeros((H, W + 1), np.uint8))
    with pytest.raises(ImageError, match=r"size mismatch: left 000001.png is 40x30, right is 41x30"):
        KittiReader(odom, "00")[1]


def test_corrupt_png(odom: Path):
    path = odom / "sequences" / "00" / "image_0" / "000002.png"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    reader = KittiReader(odom, "00")
    with pytest.raises(ImageError, match="000002.png: cannot decode image") as err:
        reader[2]
    assert err.value.path == path


def test_empty_times(odom: Path):
    path = odom / "sequences" / "00" / "times.txt"
    path.write_text("")
    with pytest.raises(DatasetError, match="times.txt: times.txt is empty") as err:
        KittiReader(odom, "00")
    assert err.value.path == path


@pytest.mark.parametrize("value", ["nan", "inf", "1e300"])
def test_a_time_that_is_not_finite_names_times_txt_and_its_line(odom: Path, value: str):
    path = odom / "sequences" / "00" / "times.txt"
    path.write_text(f"0.0\n{value}\n0.2\n")
    with pytest.raises(DatasetError, match=f"times.txt: line 2: expected a finite time in seconds, found '{value}'"):
        KittiReader(odom, "00")


def test_times_that_do_not_increase_name_the_line(odom: Path):
    (odom / "sequences" / "00" / "times.txt").write_text("0.0\n\n0.2\n0.1\n")
    with pytest.raises(DatasetError, match=r"frame times must increase strictly \(to the nanosecond\); line 4 does"):
        KittiReader(odom, "00")
    # found by the long fuzz profile: 1.036e-10 s is after 0 in seconds but the same nanosecond
    (odom / "sequences" / "00" / "times.txt").write_text("0.000000e+00\n1.036000e-010\n2.073000e-01\n")
    with pytest.raises(DatasetError, match=r"times.txt: frame times must increase strictly .*; line 2 does not"):
        KittiReader(odom, "00")


@pytest.mark.parametrize(("camera", "number", "value"), [(0, 0, "-7.188560000000e+02"), (1, 5, "0"), (0, 10, "2")])
def test_a_camera_matrix_with_a_focal_length_that_is_not_positive_is_refused(odom: Path, camera, number, value):
    path = odom / "sequences" / "00" / "calib.txt"
    lines = CALIB_00.splitlines()
    key, numbers = lines[camera].split(": ")
    numbers = numbers.split()
    numbers[number] = value  # fx, fy, or K[2, 2]
    lines[camera] = f"{key}: {' '.join(numbers)}"
    path.write_text("\n".join(lines) + "\n")
    pinhole = f"P{camera}: expected a camera matrix .* fx, fy > 0"
    singular = f"line {camera + 1}: 'P{camera}' is not a projection K \\[I \\| t\\]: its left 3x3 is singular"  # fy = 0
    with pytest.raises(CalibrationError, match=f"calib.txt: ({pinhole}|{singular})") as err:
        KittiReader(odom, "00")
    assert err.value.path == path


def test_an_image_of_another_size_in_mid_sequence_names_it(odom: Path):
    path = odom / "sequences" / "00" / "image_0" / "000002.png"
    for k in (0, 1):
        cv2.imwrite(str(path.parents[1] / f"image_{k}" / path.name), np.zeros((H // 2, W // 2), np.uint8))
    reader = KittiReader(odom, "00")
    reader[1]
    with pytest.raises(ImageError, match="000002.png: frame 2 is 20x15 pixels, the sequence's frames 40x30") as err:
        reader[2]
    assert err.value.path == path


def test_poses_with_wrong_line_count(odom: Path):
    path = odom / "poses" / "00.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(DatasetError, match=r"00.txt: expected 3 poses \(one per frame\), found 2"):
        KittiReader(odom, "00")


def test_unknown_sequence_lists_found(odom: Path):
    (odom / "sequences" / "05").mkdir()
    assert len(open_sequence("kitti", odom, "00")) == N
    with pytest.raises(SequenceSelectionError, match="no sequence '99' .*found: 00, 05"):
        open_sequence("kitti", odom, "99")


# --- synthetic KITTI raw: IMU through the reader ------------------------------------------

DRIVE, DATE = "2000_01_01_drive_0001", "2000_01_01"
BASE_NS = calendar.timegm((2000, 1, 1, 0, 0, 0)) * 10**9
SYNC_NS = BASE_NS + 1_000_000_123 + np.arange(N) * 100_000_000  # odd ns: exact parsing
OXTS_NS = BASE_NS + 950_000_000 + np.arange(31) * 10_000_000  # 100 Hz, 0.95 s .. 1.25 s
R_CAM_IMU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
R_RECT = Rotation.from_euler("zyx", [1.0, -0.5, 0.3], degrees=True).as_matrix()


def imu_signal(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ax and wz linear in time (interpolation is exact), the other axes constant."""
    s = (np.asarray(t_ns) - BASE_NS) / 1e9
    return 0.5 + 2.0 * s, -0.1 + 0.3 * s


def fmt(a) -> str:
    return " ".join(f"{v:.17g}" for v in np.ravel(a))


def write_raw(raw: Path) -> None:
    date = raw / DATE
    date.mkdir(parents=True)
    (raw / "odometry_mapping.txt").write_text(f"00 {DRIVE} 0 2\n")
    (date / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 01-Jan-2000 00:00:00\nR: {fmt(np.eye(3))}\nT: -0.81 0.32 -0.80\n"
    )
    (date / "calib_velo_to_cam.txt").write_text(f"R: {fmt(R_CAM_IMU)}\nT: 0.0 -0.08 -0.27\n")
    P0 = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    (date / "calib_cam_to_cam.txt").write_text(f"calib_time: x\nR_rect_00: {fmt(R_RECT)}\nP_rect_00: {fmt(P0)}\n")
    write_stamps(date / f"{DRIVE}_sync" / "image_02" / "timestamps.txt", SYNC_NS)
    oxts = date / f"{DRIVE}_extract" / "oxts"
    write_stamps(oxts / "timestamps.txt", OXTS_NS)
    (oxts / "data").mkdir()
    ax, wz = imu_signal(OXTS_NS)
    for k in range(len(OXTS_NS)):
        fields = np.zeros(30)
        fields[11:14] = ax[k], 0.2, 9.81  # ax, ay, az
        fields[17:20] = 0.01, -0.02, wz[k]  # wx, wy, wz
        (oxts / "data" / f"{k:010d}.txt").write_text(fmt(fields) + "\n")


def expected_T_cam0_imu() -> np.ndarray:
    T_velo_imu = make_T(np.eye(3), [-0.81, 0.32, -0.80])
    T_cam_velo = make_T(R_CAM_IMU, [0.0, -0.08, -0.27])
    return make_T(R_RECT, np.zeros(3)) @ T_cam_velo @ T_velo_imu


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    write_raw(tmp_path / "raw")
    return tmp_path / "raw"


def test_raw_imu_through_reader(odom: Path, raw: Path):
    reader = KittiReader(odom, "00", raw_root=raw)
    assert reader.imu_status.startswith(f"100 Hz raw oxts ({DRIVE}_extract), 0 gaps")
    np.testing.assert_array_equal(reader.times_ns, SYNC_NS)  # raw stamps replace times.txt
    assert is_rigid(reader.T_cam_imu)
    np.testing.assert_allclose(reader.T_cam_imu, expected_T_cam0_imu(), atol=1e-12)
    assert reader[0].imu is None and reader[0].t_ns == SYNC_NS[0]
    for i in (1, 2):
        frame = reader[i]
        s = frame.imu
        assert frame.t_ns == SYNC_NS[i]
        assert s.valid and s.reason is None
        assert (s.t_ns[0], s.t_ns[-1]) == (SYNC_NS[i - 1], SYNC_NS[i])
        assert len(s) == 12  # 10 measured inside + 2 interpolated ends
        ax, wz = imu_signal(s.t_ns)
        np.testing.assert_allclose(s.accel[:, 0], ax, atol=1e-9)
        np.testing.assert_allclose(s.gyro[:, 2], wz, atol=1e-9)
        np.testing.assert_allclose(s.accel[:, 1:], np.tile([0.2, 9.81], (12, 1)), atol=1e-12)
        np.testing.assert_allclose(s.gyro[:, :2], np.tile([0.01, -0.02], (12, 1)), atol=1e-12)
        np.testing.assert_array_equal(frame.T_cam_imu, reader.T_cam_imu)


def test_raw_imu_colour_extrinsics(odom: Path, raw: Path):
    reader = KittiReader(odom, "00", raw_root=raw, colour=True)
    t2 = np.linalg.solve(P_matrices()["P2"][:, :3], P_matrices()["P2"][:, 3])
    expected = make_T(np.eye(3), t2) @ expected_T_cam0_imu()
    np.testing.assert_allclose(reader.T_cam_imu, expected, atol=1e-12)


def test_raw_imu_nan_gyro_names_the_file(odom: Path, raw: Path):
    path = raw / DATE / f"{DRIVE}_extract" / "oxts" / "data" / "0000000005.txt"
    fields = path.read_text().split()
    fields[19] = "nan"  # wz
    path.write_text(" ".join(fields) + "\n")
    with pytest.raises(ImuError, match="0000000005.txt: NaN or infinite IMU field") as err:
        KittiReader(odom, "00", raw_root=raw)
    assert err.value.path == path


def test_times_shorter_than_the_images_names_times_txt(odom: Path):
    times = odom / "sequences" / "00" / "times.txt"
    times.write_text("0.000000e+00\n1.000000e-01\n")  # 2 times, 3 images, 3 poses
    with pytest.raises(DatasetError, match="times.txt has 2 times, image_0 has 3 images") as info:
        KittiReader(odom, "00")
    assert info.value.path == times


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_pose_names_file_and_line(odom: Path, value: str):
    poses = odom / "poses" / "00.txt"
    lines = poses.read_text().splitlines()
    lines.insert(0, "")  # a blank line: the message counts file lines, not data rows
    lines[2] = " ".join([value] + lines[2].split()[1:])
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="line 3: the pose holds NaN or infinite numbers") as info:
        KittiReader(odom, "00")
    assert info.value.path == poses


def test_empty_sequences_folder_fails(tmp_path: Path):
    (tmp_path / "sequences").mkdir()
    with pytest.raises(DatasetError, match="no sequences") as info:
        KittiReader.sequences(tmp_path)
    assert info.value.path == tmp_path / "sequences"
