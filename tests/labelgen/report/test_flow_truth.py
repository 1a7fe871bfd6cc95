"""Labels against exact synthetic flow (labelgen.report.flow_truth) and the run table's figures of
them (labelgen.run.summary, labelgen.report.table): each check can fail."""

from __future__ import annotations

import numpy as np

from labelgen.core.geometry import inv_T, make_T
from labelgen.report.flow_truth import FlowScore, exact_rigid_flow, label_truth, score_labels
from labelgen.report.table import format_table
from labelgen.run.records import ShardStats
from labelgen.run.summary import sequence_summary


def _plane_with_mover():
    """A wall 10 m ahead, the camera 1 m forward; a block of it moves 10 px to the right on top."""
    K = np.array([[200.0, 0.0, 40.0], [0.0, 200.0, 30.0], [0.0, 0.0, 1.0]])
    depth = np.full((60, 80), 10.0)
    T = make_T(np.eye(3), [0.0, 0.0, 1.0])
    flow = exact_rigid_flow(depth, K, T)
    dynamic = np.zeros(depth.shape, bool)
    dynamic[20:40, 20:40] = True
    flow[dynamic] += [10.0, 0.0]
    return depth, flow, dynamic, K, T


def test_exact_rigid_flow_is_the_true_flow_off_the_movers(street):
    gt = street.truth(0)
    T = inv_T(street[0].T_world_cam) @ street[1].T_world_cam
    rigid = exact_rigid_flow(gt.depth, street.K, T)
    off = ~gt.dynamic & np.isfinite(rigid).all(-1)
    assert off.mean() > 0.5 and np.abs(rigid[off] - gt.flow[off]).max() < 0.01


def test_true_labels_are_clean_and_unmasked_movers_contaminate():
    depth, flow, dynamic, K, T = _plane_with_mover()
    truth = label_truth(depth, flow, dynamic, K, T, (40, 30))  # half size: the block is off by 5 px
    assert truth.harmful[11:19, 11:19].all() and not (truth.harmful & truth.static).any()
    assert not truth.harmful[:, 25:].any()
    clean = score_labels(truth.flow, truth.static, truth).figures()
    assert clean["contamination_pct"] == 0 and clean["outliers_pct"] == 0 and clean["static_coverage_pct"] == 100
    everything = truth.static | truth.moving
    rigid = label_truth(depth, exact_rigid_flow(depth, K, T), dynamic * 0, K, T, (40, 30)).flow
    dirty = score_labels(rigid, everything, truth).figures()  # the rigid flow everywhere, nothing masked
    assert dirty["harmful_left_valid_pct"] == 100 and 5 < dirty["contamination_pct"] < 15
    assert dirty["epe_moving_pairs"] > 0.3 and np.isnan(dirty["epe_still_pairs"])
    total = score_labels(truth.flow, truth.static, truth) + score_labels(rigid, everything, truth)
    assert total.pairs == 2 and FlowScore(**total.to_dict()) == total


def test_the_run_table_sums_the_truth_figures_of_its_shards():
    a = FlowScore(pairs=1, valid=1000, harmful=40, harmful_valid=10, static=900, static_valid=900, moving_pairs=1)
    b = FlowScore(pairs=1, valid=1000, harmful=60, harmful_valid=0, static=950, static_valid=900)
    shards = [
        ShardStats(pairs=1, gt_se3=[None], truth=a.to_dict()),
        ShardStats(pairs=1, gt_se3=[None], truth=b.to_dict()),
    ]
    row = sequence_summary("s", shards)
    figures = row["against_truth"]
    assert figures["contamination_pct"] == 0.5 and figures["harmful_left_valid_pct"] == 10.0
    assert "s labels against the true flow: contamination 0.50 %" in format_table([row])
    assert "against_truth" not in sequence_summary("s", [ShardStats(pairs=1, gt_se3=[None])])
