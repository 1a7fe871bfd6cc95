"""The KITTI devkit metric against its own figures: drift algebra, per-length and per-speed bins, pooling."""

from __future__ import annotations

import numpy as np
import pytest
from trajectories import kitti_00

from labelgen.core.geometry import chain, make_T
from labelgen.eval.kitti_devkit import (
    SegmentErrors,
    combine_sequences,
    concat_segment_errors,
    errors_by_length,
    errors_by_speed,
    kitti_segment_errors,
)
from labelgen.readers.kitti import read_kitti_poses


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
    errors = kitti_segment_errors(*kitti_00(realdata, "ORB"))
    by_length = errors_by_length(errors)
    assert by_length.count.sum() == len(errors) == 3283
    assert by_length.count[0] == 445
    pooled = np.sum(by_length.t_rel * by_length.count) / by_length.count.sum()
    assert pooled == pytest.approx(errors.t_rel, rel=1e-9)
    assert by_length.t_rel[0] == pytest.approx(1.0090, abs=1e-4)
