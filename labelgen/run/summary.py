"""What a labelling run made: the figures of each sequence from its shards' :class:`ShardStats` (the rows
of the run's table) and the medians of where a pair's time went."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import chain, inv_T, rotation_angle_deg
from labelgen.eval.kitti_devkit import kitti_segment_errors
from labelgen.report.flow_truth import FlowScore
from labelgen.run.label import STAGES
from labelgen.run.records import ShardStats


@dataclass(frozen=True)
class RunSummary:
    """What a labelling run made: one row of figures per sequence (:func:`sequence_summary`, in
    selection order), each reader's IMU status, the shards skipped as finished, and the output folder.
    seconds: the median seconds per pair of each stage (labelgen.run.label.STAGES) over the timed_pairs
    pairs this run labelled, and under 'pair' the median of their sums (empty when it labelled none)."""

    out: Path
    rows: list[dict]
    imu_status: dict[str, str]
    skipped: list[str]
    seconds: dict[str, float] = field(default_factory=dict)
    timed_pairs: int = 0


def sequence_summary(sequence: str, stats: list[ShardStats]) -> dict:
    """Figures of one sequence from its shards' ShardStats, in pair order."""
    pairs = sum(s.pairs for s in stats)
    rejected: dict[str, int] = {}
    for s in stats:
        for reason, n in s.rejected.items():
            rejected[reason] = rejected.get(reason, 0) + n
    out = {
        "sequence": sequence,
        "pairs": pairs,
        "rejected": sum(rejected.values()),
        "reasons": rejected,
        "fitness": sum(s.fitness_sum for s in stats) / max(pairs, 1),
        "coverage": sum(s.coverage_sum for s in stats) / max(pairs, 1),
    }
    epe_pairs = sum(s.epe_pairs for s in stats)
    if epe_pairs:
        out["flow_epe"] = sum(s.epe_sum for s in stats) / epe_pairs
    scores = [FlowScore(**s.truth) for s in stats if s.truth]
    if scores:
        out["against_truth"] = sum(scores, FlowScore()).figures()
    gt = [g for s in stats for g in s.gt_se3]
    if pairs and all(g is not None for g in gt):
        out.update(_pose_figures(np.array([x for s in stats for x in s.se3]), np.array(gt)))
    return out


MOVING_STEP_M = 0.05  # pairs whose true step is shorter do not enter the scale ratio


def _pose_figures(est_se3: np.ndarray, gt_se3: np.ndarray) -> dict:
    """Per-pair label errors against the ground truth (median and 95th percentile), the scale ratio
    |t_label| / |t_gt| (median, 5th and 95th percentiles over pairs that move), chained t_rel / r_rel."""
    est, gt = se3.exp(est_se3), se3.exp(gt_se3)
    t_err, r_err = [], []
    for E in inv_T(gt) @ est:
        t_err.append(np.linalg.norm(E[:3, 3]))
        r_err.append(rotation_angle_deg(E[:3, :3]))
    figures = {
        "t_err_med_cm": float(np.median(t_err) * 100),
        "t_err_p95_cm": float(np.percentile(t_err, 95) * 100),
        "r_err_med_deg": float(np.median(r_err)),
        "r_err_p95_deg": float(np.percentile(r_err, 95)),
    }
    step_est, step_gt = (np.linalg.norm(T[:, :3, 3], axis=1) for T in (est, gt))
    moving = step_gt > MOVING_STEP_M
    if moving.any():
        ratio = step_est[moving] / step_gt[moving]
        figures.update(scale_med=float(np.median(ratio)), scale_p05=float(np.percentile(ratio, 5)))
        figures["scale_p95"] = float(np.percentile(ratio, 95))
    segments = kitti_segment_errors(chain(gt), chain(est))
    if len(segments):
        figures.update(t_rel=segments.t_rel, r_rel=segments.r_rel, segments=len(segments))
    return figures


def stage_medians(pair_seconds: list[dict[str, float]]) -> dict[str, float]:
    """RunSummary.seconds of the pairs' stage seconds (one dict per pair)."""
    if not pair_seconds:
        return {}
    stages = [s for s in STAGES if any(s in p for p in pair_seconds)]
    medians = {s: statistics.median(p.get(s, 0.0) for p in pair_seconds) for s in stages}
    return medians | {"pair": statistics.median(sum(p.values()) for p in pair_seconds)}
