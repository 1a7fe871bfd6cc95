"""Figures of integrated trajectories per method (numpy only): the KITTI devkit t_rel / r_rel, and APE /
RPE as evo computes them, per sequence and averaged, as `trainer eval` writes them to metrics.json;
and :class:`SequenceResult`, the trajectories they are computed from."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from labelgen.eval import evo
from labelgen.eval.kitti_devkit import combine_sequences, kitti_segment_errors


@dataclass
class SequenceResult:
    """One sequence: timestamps (M + 1,) ns, trajectories (M + 1, 4, 4) by method ('gt' included),
    per-call model latency in ms, and what the perturbations did: a summary line and, for those that
    keep the pairs, how far they moved the integrated gyro (see trainer.faults.gyro_change; None else).
    status: (M, 6) the bias state S each pair was fed (VIO models; None for VO-F)."""

    sequence: str
    t_ns: np.ndarray
    poses: dict[str, np.ndarray]
    latency_ms: list[float] = field(default_factory=list)
    perturbation: str = ""
    gyro_change: dict | None = None
    status: np.ndarray | None = None


def metrics_table(results: Sequence[SequenceResult]) -> dict:
    """Figures per method: per sequence the devkit {t_rel, r_rel, segments} (None on paths under 100 m),
    APE after SE(3) and Sim(3) alignment and the 1-frame RPE (translation RMSE, m, and rotation RMSE, deg,
    as evo computes them: :func:`trajectory_errors`);
    and the averages (mean over sequences, as the paper's Table I; devkit also pooled over segments)."""
    methods = [m for m in results[0].poses if m != "gt"]
    table = {}
    for method in methods:
        errors = {r.sequence: kitti_segment_errors(r.poses["gt"], r.poses[method]) for r in results}
        combined = combine_sequences(list(errors.values()))
        per = {s: {"t_rel": e.t_rel, "r_rel": e.r_rel, "segments": len(e)} for s, e in errors.items()}
        for r in results:
            per[r.sequence].update(trajectory_errors(r.poses["gt"], r.poses[method]))
        mean = {"t_rel": combined.sequence_mean_t_rel, "r_rel": combined.sequence_mean_r_rel}
        mean |= {k: float(np.mean([per[s][k] for s in per])) for k in TRAJECTORY_ERRORS}
        table[method] = {
            "sequences": per,
            "mean": mean,
            "pooled": {"t_rel": combined.pooled_t_rel, "r_rel": combined.pooled_r_rel},
        }
    return table


TRAJECTORY_ERRORS = ("ape_se3_m", "ape_sim3_m", "rpe_m", "ape_rot_deg", "rpe_rot_deg")


def trajectory_errors(gt: np.ndarray, est: np.ndarray) -> dict:
    """RMSE of the APE after SE(3) and after Sim(3) Umeyama alignment (m), of the 1-frame RPE (m), and of
    the rotation angles of the APE after SE(3) alignment and of the 1-frame RPE (deg) (labelgen.eval.evo,
    as evo_ape / evo_rpe with -r trans_part and -r angle_deg): figures that hold on paths too short for
    the devkit."""
    absolute, relative = evo.ape(gt, est, "se3"), evo.rpe(gt, est, 1)
    return {
        "ape_se3_m": absolute.stats.rmse,
        "ape_sim3_m": evo.ape(gt, est, "sim3").stats.rmse,
        "rpe_m": relative.stats.rmse,
        "ape_rot_deg": absolute.rotation_stats.rmse,
        "rpe_rot_deg": relative.rotation_stats.rmse,
    }
