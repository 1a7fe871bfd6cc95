"""KITTI / TUM pose files: association by time, round trips, malformed and missing files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from trajectories import curve, kitti_00

from labelgen.errors import DatasetError, MetricsError
from labelgen.eval.evo import ape
from labelgen.eval.trajectory_io import Trajectory, associate, matched_poses, read_trajectory, write_kitti, write_tum


def test_tum_files_associated_by_time_give_the_kitti_figures(realdata, tmp_path):
    gt, est = kitti_00(realdata, "ORB")
    t_ns = np.round(np.loadtxt(realdata / "evo" / "KITTI_00_gt_times.txt") * 1e9).astype(np.int64)
    write_tum(tmp_path / "gt.txt", t_ns, gt)
    keep = np.arange(len(est)) % 7 != 3  # the estimate lacks some frames and is stamped 3 ms late
    write_tum(tmp_path / "est.txt", t_ns[keep] + 3_000_000, est[keep])
    gt_tum, est_tum = read_trajectory(tmp_path / "gt.txt", "tum"), read_trajectory(tmp_path / "est.txt", "tum")
    gt_matched, est_matched = matched_poses(gt_tum, est_tum)
    assert len(gt_matched) == keep.sum()
    np.testing.assert_allclose(gt_matched[:, :3, 3], gt[keep, :3, 3], atol=1e-9)
    assert ape(gt_matched, est_matched).stats.rmse == pytest.approx(ape(gt[keep], est[keep]).stats.rmse, rel=1e-9)


def test_association_matches_evo_semantics():
    t_ref = np.array([0, 100, 200, 300], dtype=np.int64) * 1_000_000  # 10 Hz
    t_est = np.array([5, 112, 295, 900], dtype=np.int64) * 1_000_000  # 112 and 900 ms are too far
    i_ref, i_est = associate(t_ref, t_est, max_diff_s=0.01)
    assert i_ref.tolist() == [0, 3] and i_est.tolist() == [0, 2]


def test_unequal_kitti_files_and_no_common_times_raise(tmp_path):
    gt = Trajectory(curve(20), None, tmp_path / "gt.txt")
    with pytest.raises(MetricsError, match="20 poses .* 19"):
        matched_poses(gt, Trajectory(gt.poses[:-1], None, tmp_path / "est.txt"))
    times = np.arange(20, dtype=np.int64) * 100_000_000
    with pytest.raises(MetricsError, match="no time"):
        matched_poses(Trajectory(gt.poses, times, gt.path), Trajectory(gt.poses, times + 50_000_000, gt.path))


def test_kitti_and_tum_files_round_trip(tmp_path):
    poses = curve(30)
    t_ns = 1_403_715_274_302_142_976 + np.arange(30, dtype=np.int64) * 50_000_000
    write_kitti(tmp_path / "k.txt", poses)
    write_tum(tmp_path / "t.txt", t_ns, poses)
    kitti, tum = read_trajectory(tmp_path / "k.txt", "kitti"), read_trajectory(tmp_path / "t.txt", "tum")
    assert kitti.t_ns is None and tum.t_ns.tolist() == t_ns.tolist()
    np.testing.assert_allclose(kitti.poses, poses, atol=1e-8)
    np.testing.assert_allclose(tum.poses, poses, atol=1e-8)


@pytest.mark.parametrize(
    ("fmt", "text", "message"),
    [
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", "line 2: expected 12 numbers"),
        ("kitti", "# header\n\n1 0 0 0 0 1 0 0 0 0 1 x\n", "line 3: expected a number for tz, found 'x'"),
        ("kitti", "1 0 0 nan 0 1 0 0 0 0 1 0\n", "line 1: expected a number for tx"),
        ("tum", "# t x y z qx qy qz qw\n0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n", "line 3: expected 8 numbers"),
        ("tum", "0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", "line 3: times must increase"),
        ("tum", "# only a comment\n", "no poses"),
        ("tum", "0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 0\n", "line 2: zero quaternion"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n", "line 2: the 3x3 block is not a rotation"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 -1 0\n", "line 1: the 3x3 block is not a rotation"),  # a reflection
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0.01 0 0 0 1 0 0 0 0 1 0\n", "line 2: .*not a rotation"),
    ],
)
def test_malformed_trajectory_files_name_the_file_and_line(tmp_path, fmt, text, message):
    path = tmp_path / "traj.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as error:
        read_trajectory(path, fmt)
    assert str(path) in str(error.value)


def test_rotations_printed_to_seven_digits_pass(tmp_path):
    """Real KITTI files are orthonormal to ~3e-7 only (printed digits); such rows are accepted."""
    R = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    row = " ".join(f"{v:.6e}" for v in np.hstack([R, [[1.0], [2.0], [3.0]]]).ravel())
    (tmp_path / "k.txt").write_text(row + "\n")
    assert read_trajectory(tmp_path / "k.txt", "kitti").poses.shape == (1, 4, 4)


def test_a_missing_trajectory_file_is_named(tmp_path):
    with pytest.raises(DatasetError, match="trajectory file is missing") as error:
        read_trajectory(tmp_path / "nope.txt", "kitti")
    assert "nope.txt" in str(error.value)
