"""The KITTI devkit metric against the official figures and an analytic drift."""

from __future__ import annotations

import numpy as np
import pytest

from labelgen.geometry import make_T
from labelgen.metrics import chain, kitti_segment_errors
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
