"""Summaries of labelled sequences: the table printed at the end of a run and by ``inspect``."""

from __future__ import annotations

import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import inv_T, rotation_angle_deg
from labelgen.eval.kitti_devkit import chain, kitti_segment_errors


def sequence_summary(sequence: str, stats: list) -> dict:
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
    gt = [g for s in stats for g in s.gt_se3]
    if pairs and all(g is not None for g in gt):
        out.update(_pose_figures(np.array([x for s in stats for x in s.se3]), np.array(gt)))
    return out


def _pose_figures(est_se3: np.ndarray, gt_se3: np.ndarray) -> dict:
    est, gt = se3.exp(est_se3), se3.exp(gt_se3)
    t_err, r_err = [], []
    for E in inv_T(gt) @ est:
        t_err.append(np.linalg.norm(E[:3, 3]))
        r_err.append(rotation_angle_deg(E[:3, :3]))
    figures = {"t_err_med_cm": float(np.median(t_err) * 100), "r_err_med_deg": float(np.median(r_err))}
    segments = kitti_segment_errors(chain(gt), chain(est))
    if len(segments):
        figures.update(t_rel=segments.t_rel, r_rel=segments.r_rel, segments=len(segments))
    return figures


def format_table(rows: list[dict]) -> str:
    """A plain-text table, one line per sequence."""
    header = [
        "sequence",
        "pairs",
        "rejected",
        "fitness",
        "coverage",
        "t err cm",
        "r err deg",
        "t_rel %",
        "r_rel deg/100m",
        "flow EPE px",
    ]
    lines = [header]
    for r in rows:
        lines.append(
            [
                r["sequence"],
                str(r["pairs"]),
                str(r["rejected"]),
                f"{r['fitness']:.3f}",
                f"{100 * r['coverage']:.1f} %",
                _fmt(r, "t_err_med_cm", "{:.2f}"),
                _fmt(r, "r_err_med_deg", "{:.4f}"),
                _fmt(r, "t_rel", "{:.3f}"),
                _fmt(r, "r_rel", "{:.3f}"),
                _fmt(r, "flow_epe", "{:.3f}"),
            ]
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = ["  ".join(cell.rjust(w) for cell, w in zip(line, widths, strict=True)) for line in lines]
    for r in rows:
        if r["reasons"]:
            text.append(f"{r['sequence']} rejected: " + ", ".join(f"{k} x{n}" for k, n in sorted(r["reasons"].items())))
        if "segments" not in r and "t_err_med_cm" in r:
            text.append(f"{r['sequence']}: t_rel/r_rel need a path of more than 100 m")
    return "\n".join(text)


def _fmt(row: dict, key: str, spec: str) -> str:
    return spec.format(row[key]) if key in row else "-"
