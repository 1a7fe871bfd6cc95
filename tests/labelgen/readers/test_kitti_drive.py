"""KITTI raw drives as a dataset: the real calibration and oxts files, a synthetic drive from
``labelgen synth --layout kitti-raw`` labelled end to end, and malformed drives."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from labelgen.cli import main
from labelgen.core.geometry import inv_T, is_rigid, rotation_angle_deg
from labelgen.errors import CalibrationError, DatasetError, ImuError, SequenceSelectionError
from labelgen.readers import SequenceReader, open_sequence
from labelgen.readers.kitti_calib import raw_T_cam_imu, rectified_projection, rectified_size
from labelgen.readers.kitti_drive import KittiDriveReader, oxts_to_poses, poses_at_stamps
from labelgen.readers.kitti_raw import parse_kitti_timestamps, read_oxts_records, read_oxts_table
from labelgen.report.trajectory import sequence_records
from labelgen.synth.config import SynthConfig
from labelgen.synth.layouts import KITTI_T_CAM_IMU
from labelgen.synth.sequence import render_sequence
from labelgen.synth.world import make_trajectory
from labelgen.synth.writers import KITTI_EPOCH_NS

REAL_DRIVE = "2011_09_26_drive_0001"
DRIVE = "2000_01_01_drive_0001"
# Half the KITTI raw resolution (and focal length) keeps labelling fast.
SMALL_RAW = dict(frames=8, width=621, height=188, fx=360.77, fy=360.77, cx=304.53, cy=86.18, moving=2, seed=3)


def real_date(realdata: Path) -> Path:
    folder = realdata / "kitti-raw-2011_09_26" / "2011_09_26"
    if not folder.is_dir():
        pytest.skip(f"{folder} is missing from DEEPVIO_REALDATA")
    return folder


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """A rendered KITTI raw drive: root/2000_01_01/{calib, DRIVE_sync, DRIVE_extract}, meta.json, truth/."""
    root = tmp_path_factory.mktemp("raw") / "d"
    render_sequence(SynthConfig.preset("kitti-raw", **SMALL_RAW), root)
    return root


@pytest.fixture(scope="module")
def sync_only(drive, tmp_path_factory) -> Path:
    """The same drive without its _extract folder (IMU from the 10 Hz sync oxts)."""
    root = tmp_path_factory.mktemp("raw10")
    (root / "2000_01_01").mkdir()
    for item in (drive / "2000_01_01").iterdir():
        if not item.name.endswith("_extract"):
            (root / "2000_01_01" / item.name).symlink_to(item)
    return root


@pytest.fixture(scope="module")
def labelled(drive, tmp_path_factory) -> tuple[Path, str]:
    """`labelgen kitti-raw` on the synthetic drive: the output folder and the command's output."""
    out = tmp_path_factory.mktemp("raw_labels") / "labels"
    args = ["kitti-raw", "--root", str(drive), "--drive", DRIVE, "--out", str(out), "--shard-size", "4"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    return out, result.output


def true_camera_poses(drive: Path, t_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) exact left-camera poses at KITTI stamps t_ns, in the camera frame of the first stamp."""
    cfg = SynthConfig(**json.loads((drive / "meta.json").read_text())["config"])
    T = make_trajectory(cfg).pose((t_ns - KITTI_EPOCH_NS) / 1e9)
    return inv_T(T[0]) @ T


def pair_errors(T_prev_cur: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation (m) and rotation (deg) errors of (N-1, 4, 4) labels against (N, 4, 4) poses."""
    gt = inv_T(poses[:-1]) @ poses[1:]
    E = inv_T(gt) @ T_prev_cur
    return np.linalg.norm(E[:, :3, 3], axis=1), np.array([rotation_angle_deg(R) for R in E[:, :3, :3]])


# --- real files ------------------------------------------------------------------------------


def test_real_calibration_gives_the_rectified_pairs_and_the_imu_chain(realdata):
    date = real_date(realdata)
    path = date / "calib_cam_to_cam.txt"
    P0, P1, P2, P3 = (rectified_projection(path, i) for i in range(4))
    assert P0[0, 0] == pytest.approx(721.5377) and P0[:, :3].tolist() == P1[:, :3].tolist()
    assert -P1[0, 3] / P1[0, 0] == pytest.approx(0.5371, abs=1e-4)  # grey baseline
    assert (P2[0, 3] - P3[0, 3]) / P2[0, 0] == pytest.approx(0.5327, abs=1e-4)  # colour baseline
    assert rectified_size(path, 0) == (1242, 375)
    T = raw_T_cam_imu(date.parent, date.name, camera=0)
    assert is_rigid(T)
    # IMU origin in cam0 by hand: R_velo_to_cam @ T_imu_to_velo + T_velo_to_cam, then R_rect_00 (0.7 deg)
    assert T[:3, 3] == pytest.approx([-0.324, 0.723, -1.081], abs=0.03)
    assert T[:3, :3] @ [1.0, 0.0, 0.0] == pytest.approx([0.0, 0.0, 1.0], abs=0.03)  # IMU forward = camera z


def test_real_oxts_record_parses_and_converts_with_the_devkit_mercator(realdata):
    date = real_date(realdata)
    (record,) = read_oxts_records([date / f"{REAL_DRIVE}_sync" / "oxts" / "data" / "0000000000.txt"])
    assert record[0] == pytest.approx(49.015003823272) and record[5] == pytest.approx(-2.6087069803847)
    north = record.copy()
    north[0] += 1e-5  # 1e-5 deg north: 6378137 * radians(1e-5) = 1.1132 m at any latitude (scale cancels)
    north[5] += 0.1  # and a 0.1 rad turn
    poses = oxts_to_poses(np.stack([record, north]))
    assert np.allclose(poses[0], np.eye(4), atol=1e-8)  # Mercator metres are ~1e6: float residue
    assert np.linalg.norm(poses[1, :3, 3]) == pytest.approx(6378137 * np.radians(1e-5), rel=1e-4)
    assert rotation_angle_deg(poses[1, :3, :3]) == pytest.approx(np.degrees(0.1), abs=1e-6)
    heading = poses[1, :3, 3] / np.linalg.norm(poses[1, :3, 3])
    yaw = record[5]  # world north seen from the first IMU (x forward, y left): rotate by -yaw
    assert heading[:2] == pytest.approx([np.cos(np.pi / 2 - yaw), np.sin(np.pi / 2 - yaw)], abs=1e-3)


def test_real_stamps_show_why_ground_truth_is_interpolated(realdata):
    sync = real_date(realdata) / f"{REAL_DRIVE}_sync"
    images = parse_kitti_timestamps(sync / "image_00" / "timestamps.txt")
    oxts = parse_kitti_timestamps(sync / "oxts" / "timestamps.txt")
    assert len(images) == len(oxts) == 108
    assert set(np.round(np.diff(oxts) / 1e7).astype(int)) == {10, 11}  # 0.100 / 0.110 s
    assert np.median(np.diff(images)) / 1e6 == pytest.approx(103.1, abs=0.3)
    assert 3.0 < np.abs(images - oxts).max() / 1e6 < 5.1  # up to 5 ms apart


def test_real_drive_without_images_names_the_missing_images(realdata):
    date = real_date(realdata)
    with pytest.raises(DatasetError, match="108 stamps, data/ has 0 images"):
        KittiDriveReader(date.parent, REAL_DRIVE)


# --- the synthetic drive -----------------------------------------------------------------------


def test_synthetic_drive_reads_like_a_raw_drive(drive):
    assert KittiDriveReader.sequences(drive) == [DRIVE]
    reader = open_sequence("kitti-raw", drive, DRIVE)
    assert isinstance(reader, SequenceReader) and len(reader) == SMALL_RAW["frames"]
    assert reader.image_size == (SMALL_RAW["width"], SMALL_RAW["height"])
    assert reader.K[0, 0] == pytest.approx(SMALL_RAW["fx"]) and reader.baseline == pytest.approx(0.5371657)
    assert np.allclose(reader.T_cam_imu, KITTI_T_CAM_IMU, atol=1e-9)
    assert reader.imu_status.startswith("100 Hz raw oxts (2000_01_01_drive_0001_extract)")
    frame = reader[3]
    assert frame.dataset == "kitti-raw" and frame.left.shape == (188, 621) and len(frame.imu) >= 10
    synthetic = open_sequence("synthetic", drive.parent, "d")  # the same drive with its exact truth
    assert len(synthetic) == len(reader) and synthetic.truth(0).depth.shape == (188, 621)


def test_synthetic_stamps_step_like_the_real_sync_folders(drive):
    sync = drive / "2000_01_01" / f"{DRIVE}_sync"
    images = parse_kitti_timestamps(sync / "image_00" / "timestamps.txt")
    oxts = parse_kitti_timestamps(sync / "oxts" / "timestamps.txt")
    assert np.allclose(np.diff(images), 103_150_000, atol=10)
    assert set(np.round(np.diff(oxts) / 1e7).astype(int)) == {10, 11}
    assert 3.0 < np.abs(images - oxts).max() / 1e6 <= 5.0


def test_ground_truth_is_exact_at_oxts_stamps_and_interpolated_to_image_stamps(drive):
    reader = open_sequence("kitti-raw", drive, DRIVE)
    t_oxts, records, _ = read_oxts_table(reader.folder / "oxts")
    at_oxts = oxts_to_poses(records) @ inv_T(reader.T_cam_imu)
    t_err, r_err = pair_errors(inv_T(at_oxts[:-1]) @ at_oxts[1:], true_camera_poses(drive, t_oxts))
    assert t_err.max() < 1e-6 and r_err.max() < 1e-4  # convertOxtsToPose inverts the writer exactly
    truth = true_camera_poses(drive, reader.times_ns)
    assert np.allclose(reader.T_world_cam[0], np.eye(4), atol=1e-12)  # rebased to the first frame
    position = np.linalg.norm(reader.T_world_cam[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert position.max() < 0.005  # linear interpolation across <= 0.11 s of a curving car
    stale = inv_T(at_oxts[0]) @ at_oxts  # the oxts poses taken as the image poses
    assert np.linalg.norm(stale[:, :3, 3] - truth[:, :3, 3], axis=1).max() > 5 * position.max()


def test_pose_interpolation_extrapolates_only_near_the_ends():
    t_keys = np.array([0, 100, 210], dtype=np.int64) * 1_000_000
    T_keys = np.tile(np.eye(4), (3, 1, 1))
    T_keys[:, 0, 3] = [0.0, 1.0, 2.1]  # 10 m/s along x
    T, valid = poses_at_stamps(np.array([-4, 50, 215, 300], dtype=np.int64) * 1_000_000, t_keys, T_keys)
    assert valid.tolist() == [True, True, True, False]
    assert T[:3, 0, 3] == pytest.approx([-0.04, 0.5, 2.15])


def test_labels_agree_with_the_interpolated_ground_truth_not_with_the_oxts_stamps(drive, labelled):
    out, output = labelled
    records = sequence_records(out, DRIVE)
    labels = np.array([r.T_prev_cur for r in records])
    reader = open_sequence("kitti-raw", drive, DRIVE)
    t_interp, r_interp = pair_errors(labels, reader.T_world_cam)
    _, records_oxts, _ = read_oxts_table(reader.folder / "oxts")
    t_stale, _ = pair_errors(labels, oxts_to_poses(records_oxts) @ inv_T(reader.T_cam_imu))
    assert np.median(t_interp) < 0.015 and np.median(r_interp) < 0.1  # ~1 m steps
    assert np.median(t_stale) > 2 * np.median(t_interp) and np.median(t_stale) > 0.02
    gt = np.array([r.gt_T_prev_cur for r in records])  # the shards carry the interpolated ground truth
    assert np.allclose(gt, inv_T(reader.T_world_cam[:-1]) @ reader.T_world_cam[1:], atol=1e-9)
    assert all(r.imu_valid and len(r.imu_t_ns) == 11 for r in records)


def test_kitti_raw_command_labels_a_drive_end_to_end(drive, labelled, tmp_path):
    out, output = labelled
    assert f"{DRIVE} IMU: 100 Hz raw oxts" in output and "t err cm" in output
    assert "label step / true step median" in output  # errors against the oxts ground truth
    assert len(list(out.glob(f"{DRIVE}_*.mcap"))) == 2 and (out / "manifest.json").is_file()
    runner = CliRunner()
    seen = runner.invoke(main, ["inspect", str(out)])
    assert seen.exit_code == 0 and f"kitti-raw {DRIVE}: 7 pairs in 2 mcap shard(s)" in seen.output
    assert "ground truth in 7" in seen.output
    exported = runner.invoke(main, ["export-poses", str(out), "--out", str(tmp_path / "poses")])
    assert exported.exit_code == 0, exported.output
    assert np.loadtxt(tmp_path / "poses" / f"{DRIVE}.txt").shape == (8, 12)
    info = runner.invoke(main, ["info", "kitti-raw", "--root", str(drive)])
    assert info.exit_code == 0 and f"kitti-raw {DRIVE}: 8 frames" in info.output and "ground truth: yes" in info.output


def test_sync_oxts_imu_is_used_without_extract_and_called_too_coarse(sync_only):
    reader = open_sequence("kitti-raw", sync_only, DRIVE)
    assert reader.imu_status.startswith("10 Hz raw oxts (2000_01_01_drive_0001_sync)")
    assert "too coarse for the LSTM-IMU input" in reader.imu_status
    assert len(reader[4].imu) <= 4  # the two interpolated ends and at most 2 measured samples
    info = CliRunner().invoke(main, ["info", "kitti-raw", "--root", str(sync_only)])
    assert info.exit_code == 0 and "too coarse" in info.output


# --- malformed drives --------------------------------------------------------------------------


def broken_copy(drive: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the drive's date folder (without truth/) to break: (root, sync folder)."""
    root = tmp_path / "broken"
    shutil.copytree(drive / "2000_01_01", root / "2000_01_01")
    return root, root / "2000_01_01" / f"{DRIVE}_sync"


def drop_last_line(path: Path) -> None:
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:-1]))


@pytest.mark.parametrize("name", ["calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"])
def test_missing_calibration_file_is_a_calibration_error(drive, tmp_path, name):
    root, _ = broken_copy(drive, tmp_path)
    (root / "2000_01_01" / name).unlink()
    with pytest.raises(CalibrationError, match="calibration file is missing") as info:
        KittiDriveReader(root, DRIVE)
    assert info.value.path.name == name


def test_oxts_count_unlike_the_image_count_is_named(drive, tmp_path):
    root, sync = broken_copy(drive, tmp_path)
    drop_last_line(sync / "oxts" / "timestamps.txt")
    (sync / "oxts" / "data" / "0000000007.txt").unlink()
    with pytest.raises(DatasetError, match="oxts has 7 records, image_00 has 8 frames"):
        KittiDriveReader(root, DRIVE)
    (sync / "oxts" / "data" / "0000000006.txt").unlink()  # and stamps without their record
    with pytest.raises(ImuError, match=r"one data/\*.txt per line of timestamps.txt \(7\), found 6"):
        KittiDriveReader(root, DRIVE)


@pytest.mark.parametrize(
    ("where", "edit", "message"),
    [
        ("image_00", lambda lines: [*lines[:2], "2000-01-01 12:00:xx", *lines[3:]], "line 3: expected 'YYYY-MM-DD"),
        ("image_00", lambda lines: [lines[0], lines[2], lines[1], *lines[3:]], "must increase strictly; line 3"),
        ("image_01", lambda lines: lines[:-1], "has 7 stamps, data/ has 8 images"),
        ("oxts", lambda lines: [lines[0], lines[0], *lines[2:]], "oxts timestamps must increase strictly; line 2"),
        ("oxts", lambda lines: [*lines[:4], "2000-13-01 12:00:00.1", *lines[5:]], "line 5: invalid date or time"),
    ],
)
def test_bad_timestamps_are_dataset_errors_naming_the_line(drive, tmp_path, where, edit, message):
    root, sync = broken_copy(drive, tmp_path)
    path = sync / where / "timestamps.txt"
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    with pytest.raises(DatasetError, match=message) as info:
        KittiDriveReader(root, DRIVE)
    assert info.value.path == path


def test_implausible_baseline_is_a_calibration_error(drive, tmp_path):
    root, _ = broken_copy(drive, tmp_path)
    calib = root / "2000_01_01" / "calib_cam_to_cam.txt"
    lines = calib.read_text().splitlines()
    left = next(line for line in lines if line.startswith("P_rect_00:"))
    right = [left.replace("P_rect_00", "P_rect_01") if line.startswith("P_rect_01:") else line for line in lines]
    calib.write_text("\n".join(right) + "\n")  # the right camera on top of the left one: baseline 0
    with pytest.raises(CalibrationError, match="implausible baseline"):
        KittiDriveReader(root, DRIVE)


def test_images_of_another_size_than_s_rect_are_named(drive, tmp_path):
    root, _ = broken_copy(drive, tmp_path)
    calib = root / "2000_01_01" / "calib_cam_to_cam.txt"
    calib.write_text(calib.read_text().replace("S_rect_00: 6.210000000000e+02", "S_rect_00: 1.242000000000e+03"))
    with pytest.raises(DatasetError, match="images are 621x188, S_rect_00 in calib_cam_to_cam.txt says 1242x188"):
        KittiDriveReader(root, DRIVE)


def test_unknown_drive_and_the_command_line_give_one_line_errors(drive, tmp_path):
    with pytest.raises(SequenceSelectionError, match=f"found: {DRIVE}"):
        open_sequence("kitti-raw", drive, "2000_01_01_drive_0002")
    with pytest.raises(DatasetError, match="expected a drive name such as 2011_09_26_drive_0001"):
        KittiDriveReader(drive, "drive_0001")
    with pytest.raises(DatasetError, match="image folder for the colour pair is missing"):
        KittiDriveReader(drive, DRIVE, colour=True)  # rendered grey only: no image_02/03
    root, _ = broken_copy(drive, tmp_path)
    (root / "2000_01_01" / "calib_velo_to_cam.txt").unlink()
    result = CliRunner().invoke(main, ["kitti-raw", "--root", str(root), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1].endswith("calib_velo_to_cam.txt: calibration file is missing")
