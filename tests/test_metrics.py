"""Trajectory metrics: the KITTI devkit and evo APE / RPE against their own figures, algebra, files, CLI."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from labelgen.core import se3
from labelgen.core.geometry import inv_T, make_T
from labelgen.errors import DatasetError, MetricsError
from labelgen.eval.evo import ErrorStats, Similarity, ape, pairs_by_frames, pairs_by_path, rpe, umeyama
from labelgen.eval.kitti_devkit import (
    SegmentErrors,
    chain,
    combine_sequences,
    concat_segment_errors,
    errors_by_length,
    errors_by_speed,
    kitti_segment_errors,
)
from labelgen.eval.trajectory_io import Trajectory, associate, matched_poses, read_trajectory, write_kitti, write_tum
from labelgen.readers.kitti import read_kitti_poses
from trainer.cli import main


def test_orb_slam2_on_kitti_00_matches_the_devkit(realdata):
    gt = read_kitti_poses(realdata / "evo" / "KITTI_00_gt.txt")
    est = read_kitti_poses(realdata / "evo" / "KITTI_00_ORB.txt")
    errors = kitti_segment_errors(gt, est)
    assert len(errors) == 3283
    assert errors.t_rel == pytest.approx(0.699734, rel=1e-4)
    assert errors.r_rel == pytest.approx(0.253352, rel=1e-4)


def test_constant_scale_drift_gives_the_analytic_t_rel():
    step = make_T(np.eye(3), [0.0, 0.0, 1.0])  # 1 m forward per frame
    gt = chain(np.repeat(step[None], 1000, axis=0))
    est = gt.copy()
    est[:, :3, 3] *= 1.02  # 2 % too long everywhere
    errors = kitti_segment_errors(gt, est)
    # the devkit ends a segment at the first frame beyond `length` m: length + 1 frames of 1 m,
    # so each segment's error is 0.02 (length + 1) / length; segments start every 10 frames
    per_length = {length: len(range(0, 1001 - (length + 1), 10)) for length in range(100, 900, 100)}
    expected = sum(n * 2.0 * (length + 1) / length for length, n in per_length.items()) / sum(per_length.values())
    assert len(errors) == sum(per_length.values())
    assert errors.t_rel == pytest.approx(expected, rel=1e-9)
    assert errors.r_rel == pytest.approx(0.0, abs=1e-6)


# ---------------------------------------------------------------- devkit breakdowns


def _straight_drift(frames: int = 1000, scale: float = 1.02) -> tuple[np.ndarray, np.ndarray]:
    """gt 1 m forward per frame, est the same path `scale` times too long."""
    gt = chain(np.repeat(make_T(np.eye(3), [0.0, 0.0, 1.0])[None], frames, axis=0))
    est = gt.copy()
    est[:, :3, 3] *= scale
    return gt, est


def test_per_length_errors_of_a_constant_scale_drift():
    by_length = errors_by_length(kitti_segment_errors(*_straight_drift()))
    lengths = np.arange(100, 900, 100)
    np.testing.assert_array_equal(by_length.centre, lengths)
    np.testing.assert_allclose(by_length.t_rel, 2.0 * (lengths + 1) / lengths, rtol=1e-9)  # see the test above
    np.testing.assert_array_equal(by_length.count, [len(range(0, 1001 - (n + 1), 10)) for n in lengths])


def test_speed_bins_follow_the_devkit():
    # 1 m per frame: a segment of L m spans L + 2 frames, speed L / (0.1 (L + 2)) in 9.80..9.98 m/s,
    # inside the overlapping bins at 8 and 10 m/s (|v - centre| < 2) and no other
    errors = kitti_segment_errors(*_straight_drift())
    by_speed = errors_by_speed(errors)
    np.testing.assert_array_equal(by_speed.centre, np.arange(2, 25, 2))
    filled = by_speed.centre[by_speed.count > 0]
    assert filled.tolist() == [8.0, 10.0]
    assert by_speed.count[by_speed.centre == 8.0][0] == len(errors)
    assert np.isnan(by_speed.t_rel[by_speed.count == 0]).all()
    assert by_speed.t_rel[by_speed.centre == 10.0][0] == pytest.approx(errors.t_rel, rel=1e-12)


def test_bins_with_fewer_than_three_segments_have_no_mean():
    errors = SegmentErrors(
        np.arange(4), np.array([100.0, 100.0, 200.0, 200.0]), np.zeros(4), np.full(4, 0.01), np.full(4, 5.0)
    )
    by_length = errors_by_length(errors)
    assert by_length.count[:3].tolist() == [2, 2, 0]
    assert np.isnan(by_length.t_rel).all()


def test_pooled_and_per_sequence_means_differ_as_they_should():
    def constant(n: int, t_err: float) -> SegmentErrors:
        return SegmentErrors(np.arange(n), np.full(n, 100.0), np.zeros(n), np.full(n, t_err), np.full(n, 5.0))

    empty = constant(0, 0.0)
    combined = combine_sequences([constant(3, 0.01), constant(1, 0.05), empty])
    assert combined.pooled_segments == 4 and combined.sequences_with_segments == 2
    assert combined.pooled_t_rel == pytest.approx(100 * (3 * 0.01 + 0.05) / 4)
    assert combined.sequence_mean_t_rel == pytest.approx(100 * (0.01 + 0.05) / 2)
    assert len(concat_segment_errors([constant(3, 0.01), empty])) == 3


def test_orb_slam2_per_length_table_adds_up_to_the_devkit_figure(realdata):
    errors = kitti_segment_errors(*_kitti_00(realdata, "ORB"))
    by_length = errors_by_length(errors)
    assert by_length.count.sum() == len(errors) == 3283
    assert by_length.count[0] == 445
    pooled = np.sum(by_length.t_rel * by_length.count) / by_length.count.sum()
    assert pooled == pytest.approx(errors.t_rel, rel=1e-9)
    assert by_length.t_rel[0] == pytest.approx(1.0090, abs=1e-4)


# ---------------------------------------------------------------- evo APE and RPE against evo's own result files


def _kitti_00(realdata, system: str) -> tuple[np.ndarray, np.ndarray]:
    folder = realdata / "evo"
    return read_kitti_poses(folder / "KITTI_00_gt.txt"), read_kitti_poses(folder / f"KITTI_00_{system}.txt")


def _evo_result(realdata, name: str) -> tuple[dict, np.ndarray]:
    """stats.json and error_array of an evo result zip (the arrays are .npy files named .npz)."""
    with zipfile.ZipFile(realdata / "evo" / "res_files" / name) as archive:
        stats = json.loads(archive.read("stats.json"))
        errors = np.load(io.BytesIO(archive.read("error_array.npz")))
    return stats, errors


def _assert_stats(stats: ErrorStats, evo: dict, rel: float = 1e-6) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert getattr(stats, key) == pytest.approx(evo[key], rel=rel), key


@pytest.mark.parametrize("system", ["ORB", "SPTAM"])
def test_ape_with_se3_alignment_matches_evo(realdata, system):
    gt, est = _kitti_00(realdata, system)
    result = ape(gt, est, "se3")
    evo_stats, evo_errors = _evo_result(realdata, f"{system.lower()}_ape.zip")
    _assert_stats(result.stats, evo_stats)
    np.testing.assert_allclose(result.errors, evo_errors, rtol=1e-6, atol=1e-9)
    if system == "ORB":
        assert result.stats.rmse == pytest.approx(1.303450, rel=1e-6)


@pytest.mark.parametrize("system", ["ORB", "SPTAM"])
def test_rpe_over_10_m_matches_evo(realdata, system):
    gt, est = _kitti_00(realdata, system)
    result = rpe(gt, est, 10.0, "m")
    evo_stats, evo_errors = _evo_result(realdata, f"{system.lower()}_rpe.zip")
    assert len(result.pairs) == len(evo_errors)  # 353 for ORB-SLAM2
    _assert_stats(result.stats, evo_stats)
    np.testing.assert_allclose(result.errors, evo_errors, rtol=1e-6, atol=1e-9)


def test_rpe_of_orb_slam2_over_1_frame_and_from_the_first_pose(realdata):
    gt, est = _kitti_00(realdata, "ORB")
    assert rpe(gt, est, 1, "frames").stats.rmse == pytest.approx(0.028120, rel=1e-4)
    # counting pose 0 as a pair start too adds the first 10 m: the brief's 354 pairs and rmse 0.236763
    from_first = rpe(gt, est, 10.0, "m", start_at_first_pose=True)
    assert len(from_first.pairs) == 354
    assert from_first.stats.rmse == pytest.approx(0.236763, rel=1e-5)
    assert from_first.pairs[0, 0] == 0


def test_tum_files_associated_by_time_give_the_kitti_figures(realdata, tmp_path):
    gt, est = _kitti_00(realdata, "ORB")
    t_ns = np.round(np.loadtxt(realdata / "evo" / "KITTI_00_gt_times.txt") * 1e9).astype(np.int64)
    write_tum(tmp_path / "gt.txt", t_ns, gt)
    keep = np.arange(len(est)) % 7 != 3  # the estimate lacks some frames and is stamped 3 ms late
    write_tum(tmp_path / "est.txt", t_ns[keep] + 3_000_000, est[keep])
    gt_tum, est_tum = read_trajectory(tmp_path / "gt.txt", "tum"), read_trajectory(tmp_path / "est.txt", "tum")
    gt_matched, est_matched = matched_poses(gt_tum, est_tum)
    assert len(gt_matched) == keep.sum()
    np.testing.assert_allclose(gt_matched[:, :3, 3], gt[keep, :3, 3], atol=1e-9)
    assert ape(gt_matched, est_matched).stats.rmse == pytest.approx(ape(gt[keep], est[keep]).stats.rmse, rel=1e-9)


# ---------------------------------------------------------------- algebra on synthetic trajectories


def _curve(n: int = 200, seed: int = 0) -> np.ndarray:
    """A seeded wiggly 3D trajectory (n, 4, 4): about 1 m forward per pose, turning a few degrees."""
    rng = np.random.default_rng(seed)
    omega = 0.05 * rng.normal(size=(n - 1, 3))  # rad
    rho = [0.0, 0.0, 1.0] + 0.1 * rng.normal(size=(n - 1, 3))  # m
    return chain(se3.exp(np.concatenate([omega, rho], axis=1)))


def _random_similarity(seed: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    rng = np.random.default_rng(seed)
    R = se3.exp(np.concatenate([np.zeros(3), rng.normal(size=3)]))[:3, :3]
    return R, rng.normal(size=3) * 20.0, 0.37


def test_sim3_alignment_recovers_a_known_similarity():
    R, t, s = _random_similarity()
    source = np.random.default_rng(4).normal(size=(50, 3))
    found = umeyama(source, s * source @ R.T + t, with_scale=True)
    np.testing.assert_allclose(found.R, R, atol=1e-12)
    np.testing.assert_allclose(found.t, t, atol=1e-10)
    assert found.scale == pytest.approx(s, rel=1e-12)


def test_ape_of_a_moved_copy_is_zero_after_alignment():
    gt = _curve()
    R, t, s = _random_similarity()
    moved = Similarity(R, t, 1.0).apply_poses(gt)
    assert ape(gt, moved, "se3").stats.max == pytest.approx(0.0, abs=1e-9)
    assert ape(gt, moved, "none").stats.min > 1.0
    shrunk = Similarity(R, t, s).apply_poses(gt)
    result = ape(gt, shrunk, "sim3")
    assert result.stats.max == pytest.approx(0.0, abs=1e-9)
    assert result.alignment.scale == pytest.approx(1.0 / s, rel=1e-12)
    assert ape(gt, shrunk, "se3").stats.rmse > 1.0


def test_rpe_of_a_constant_per_frame_error_is_that_error():
    gt = _curve()
    D = make_T(se3.exp(np.array([0.002, 0.0, -0.001, 0.0, 0.0, 0.0]))[:3, :3], [0.03, -0.04, 0.0])  # |t| = 0.05 m
    est = chain(np.array([inv_T(a) @ b @ D for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    result = rpe(gt, est, 1, "frames")
    assert len(result.pairs) == len(gt) - 1
    np.testing.assert_allclose(result.errors, 0.05, rtol=1e-9)
    assert result.stats.rmse == pytest.approx(0.05, rel=1e-9) and result.stats.std == pytest.approx(0.0, abs=1e-9)
    assert rpe(gt, gt, 5, "frames").stats.max == pytest.approx(0.0, abs=1e-9)


def test_pairs_by_path_restart_at_each_pair_end():
    z = np.array([0.0, 0.5, 1.0, 1.4, 2.0, 2.5, 3.1])  # steps 0.5 0.5 0.4 0.6 0.5 0.6
    poses = np.tile(np.eye(4), (len(z), 1, 1))
    poses[:, 2, 3] = z
    assert pairs_by_path(poses, 1.0).tolist() == [[2, 4], [4, 6]]
    assert pairs_by_path(poses, 1.0, start_at_first_pose=True).tolist() == [[0, 2], [2, 4], [4, 6]]
    assert pairs_by_frames(7, 3).tolist() == [[0, 3], [3, 6]]


def test_association_matches_evo_semantics():
    t_ref = np.array([0, 100, 200, 300], dtype=np.int64) * 1_000_000  # 10 Hz
    t_est = np.array([5, 112, 295, 900], dtype=np.int64) * 1_000_000  # 112 and 900 ms are too far
    i_ref, i_est = associate(t_ref, t_est, max_diff_s=0.01)
    assert i_ref.tolist() == [0, 3] and i_est.tolist() == [0, 2]


def test_unequal_kitti_files_and_no_common_times_raise(tmp_path):
    gt = Trajectory(_curve(20), None, tmp_path / "gt.txt")
    with pytest.raises(MetricsError, match="20 poses .* 19"):
        matched_poses(gt, Trajectory(gt.poses[:-1], None, tmp_path / "est.txt"))
    times = np.arange(20, dtype=np.int64) * 100_000_000
    with pytest.raises(MetricsError, match="no time"):
        matched_poses(Trajectory(gt.poses, times, gt.path), Trajectory(gt.poses, times + 50_000_000, gt.path))


# ---------------------------------------------------------------- pose files


def test_kitti_and_tum_files_round_trip(tmp_path):
    poses = _curve(30)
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
    ],
)
def test_malformed_trajectory_files_name_the_file_and_line(tmp_path, fmt, text, message):
    path = tmp_path / "traj.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as error:
        read_trajectory(path, fmt)
    assert str(path) in str(error.value)


def test_a_missing_trajectory_file_is_named(tmp_path):
    with pytest.raises(DatasetError, match="trajectory file is missing") as error:
        read_trajectory(tmp_path / "nope.txt", "kitti")
    assert "nope.txt" in str(error.value)


# ---------------------------------------------------------------- trainer metrics


def _kitti_pair(tmp_path: Path, frames: int = 300) -> tuple[Path, Path]:
    gt = _curve(frames)
    est = chain(np.array([inv_T(a) @ b @ se3.exp(np.full(6, 1e-3)) for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "est.txt", est)
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def test_trainer_metrics_prints_the_report(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    result = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(est)])
    assert result.exit_code == 0, result.output
    assert "KITTI devkit: t_rel" in result.output and "APE (se3 alignment" in result.output
    assert "RPE over 1 frame (299 pairs)" in result.output and "RPE over 10 m" in result.output
    assert len([line for line in result.output.splitlines() if line.startswith("  ") and "00 " in line]) == 8


def test_trainer_metrics_json(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    args = ["metrics", "--gt", str(gt), "--est", str(est), "--json", "--align", "sim3", "--rpe-delta", "5"]
    result = CliRunner().invoke(main, [*args, "--rpe-unit", "m"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["poses"] == 300 and report["ape"]["align"] == "sim3"
    assert [(r["delta"], r["unit"]) for r in report["rpe"]] == [(5.0, "m")]
    assert report["kitti_devkit"]["segments"] > 0 and len(report["kitti_devkit"]["by_length"]) == 8
    expected = ape(read_kitti_poses(gt), read_kitti_poses(est), "sim3").stats.rmse
    assert report["ape"]["rmse"] == pytest.approx(expected, rel=1e-12)


def test_trainer_metrics_errors_are_one_line(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    missing = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(tmp_path / "none.txt")])
    assert missing.exit_code == 1 and "none.txt: trajectory file is missing" in missing.output
    est.write_text("\n".join(est.read_text().splitlines()[:-1]) + "\n")
    short = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(est)])
    assert short.exit_code == 1 and "300 poses" in short.output and "Traceback" not in short.output
    assert len(short.output.strip().splitlines()) == 1
