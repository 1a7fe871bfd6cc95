"""Trajectory metrics, numpy only: the KITTI devkit's t_rel / r_rel with its breakdowns, and one evaluation
(devkit, APE, RPE) as ``trainer metrics`` prints it.

KITTI devkit: a faithful port of ``evaluate_odometry.cpp``: segment lengths
100..800 m starting every 10 frames, distances along the GROUND TRUTH, the
segment error E = inv(inv(est[f]) est[l]) (inv(gt[f]) gt[l]), and means
pooled over all segments; plus its per-length and per-speed plot data.
Poses are (N, 4, 4) T_world_cam.

Like the devkit, poses are inverted with a general matrix inverse, not the
rigid R^T shortcut: pose files are printed to ~9 digits and are not exactly
orthonormal, and the rotation error of near-identity segments (acos of a
trace close to 3) is sensitive to it. On ORB-SLAM2 / KITTI 00 the general
inverse gives the devkit's r_rel 0.253352 deg/100 m to 1e-4; the rigid
shortcut gives 0.25356. APE / RPE: labelgen.eval.evo; pose files:
labelgen.eval.trajectory_io.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.core.geometry import trajectory_distances
from labelgen.eval.evo import ErrorStats, ape, rpe
from labelgen.eval.evo_results import write_ape_results, write_rpe_results
from labelgen.eval.trajectory_io import Trajectory, matched_poses

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)  # m
STEP = 10  # frames between segment starts


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment: first frame, length (m), rotation error (rad/m),
    translation error (m/m) and speed (m/s at the devkit's 10 Hz)."""

    first: np.ndarray
    length: np.ndarray
    r_err: np.ndarray
    t_err: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return len(self.first)

    @property
    def t_rel(self) -> float:
        """Mean translational error over all segments, percent."""
        return float(100.0 * self.t_err.mean()) if len(self) else float("nan")

    @property
    def r_rel(self) -> float:
        """Mean rotational error over all segments, degrees per 100 m."""
        return float(np.degrees(self.r_err.mean()) * 100.0) if len(self) else float("nan")


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray, dtype=np.float64) -> SegmentErrors:
    """Devkit segment errors of est against gt, both (N, 4, 4) with the same N, computed in dtype."""
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) pose arrays of equal N, found {gt.shape} and {est.shape}")
    gt, est = gt.astype(dtype), est.astype(dtype)
    dist = trajectory_distances(gt)
    rows = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            beyond = np.flatnonzero(dist[first:] > dist[first] + length)
            if not len(beyond):
                continue
            last = first + int(beyond[0])
            E = np.linalg.inv(np.linalg.inv(est[first]) @ est[last]) @ (np.linalg.inv(gt[first]) @ gt[last])
            cos = np.clip(dtype(0.5) * (E[0, 0] + E[1, 1] + E[2, 2] - dtype(1.0)), -1.0, 1.0)
            speed = length / (0.1 * (last - first + 1))
            rows.append((first, length, np.arccos(cos) / length, np.linalg.norm(E[:3, 3]) / length, speed))
    data = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return SegmentErrors(data[:, 0].astype(np.int64), data[:, 1], data[:, 2], data[:, 3], data[:, 4])


# ---------------------------------------------------------------- devkit breakdowns (the tl/rl and ts/rs plot data)

SPEEDS = tuple(float(s) for s in range(2, 25, 2))  # m/s: the devkit's speed bin centres, 2..24
MIN_BIN_COUNT = 3  # the devkit leaves out bins with fewer segments ("num > 2.5")


@dataclass(frozen=True)
class BinnedErrors:
    """Devkit errors per bin: centre (B,) in m (lengths) or m/s (speeds), mean t_rel (B,) in percent,
    mean r_rel (B,) in deg/100 m, and count (B,) int64; the means are nan where count < MIN_BIN_COUNT."""

    centre: np.ndarray
    t_rel: np.ndarray
    r_rel: np.ndarray
    count: np.ndarray


def _binned(values: np.ndarray, errors: SegmentErrors, centres: tuple, half_width: float) -> BinnedErrors:
    """Means over the segments with |value - centre| < half_width, as the devkit's saveErrorPlots."""
    inside = np.abs(values[None, :] - np.asarray(centres)[:, None]) < half_width  # (B, segments)
    count = inside.sum(axis=1)
    enough = count >= MIN_BIN_COUNT
    divisor = np.maximum(count, 1)
    t_err = np.where(enough, (inside * errors.t_err).sum(axis=1) / divisor, np.nan)
    r_err = np.where(enough, (inside * errors.r_err).sum(axis=1) / divisor, np.nan)
    return BinnedErrors(np.asarray(centres, dtype=np.float64), 100.0 * t_err, np.degrees(r_err) * 100.0, count)


def errors_by_length(errors: SegmentErrors) -> BinnedErrors:
    """Mean errors per segment length 100..800 m (the devkit's tl/rl data: |length - L| < 1 m)."""
    return _binned(errors.length, errors, LENGTHS, 1.0)


def errors_by_speed(errors: SegmentErrors) -> BinnedErrors:
    """Mean errors per speed 2..24 m/s (the devkit's ts/rs data: |speed - v| < 2 m/s, so bins overlap).

    The speeds are the devkit's length / (0.1 s x frames): they assume 10 Hz poses.
    """
    return _binned(errors.speed, errors, SPEEDS, 2.0)


def concat_segment_errors(per_sequence: list[SegmentErrors]) -> SegmentErrors:
    """The segments of several sequences as one SegmentErrors (the devkit's total_err)."""
    if not per_sequence:
        raise ValueError("expected the SegmentErrors of at least one sequence, found none")
    fields = ("first", "length", "r_err", "t_err", "speed")
    return SegmentErrors(*(np.concatenate([getattr(e, f) for e in per_sequence]) for f in fields))


@dataclass(frozen=True)
class CombinedErrors:
    """Devkit figures over several sequences, two ways.

    pooled_*: the devkit's summary, the mean over all segments of all sequences (long
    sequences weigh more). sequence_mean_*: the mean of the per-sequence t_rel / r_rel over
    the sequences that have at least one segment (their number: sequences_with_segments).
    """

    pooled_t_rel: float  # percent
    pooled_r_rel: float  # deg / 100 m
    pooled_segments: int
    sequence_mean_t_rel: float  # percent
    sequence_mean_r_rel: float  # deg / 100 m
    sequences_with_segments: int


def combine_sequences(per_sequence: list[SegmentErrors]) -> CombinedErrors:
    """Pooled and per-sequence-averaged devkit errors of several sequences."""
    pooled = concat_segment_errors(per_sequence)
    evaluated = [e for e in per_sequence if len(e)]
    t_rels, r_rels = [e.t_rel for e in evaluated], [e.r_rel for e in evaluated]
    return CombinedErrors(
        pooled.t_rel,
        pooled.r_rel,
        len(pooled),
        float(np.mean(t_rels)) if evaluated else float("nan"),
        float(np.mean(r_rels)) if evaluated else float("nan"),
        len(evaluated),
    )


# ---------------------------------------------------------------- one evaluation, as printed by ``trainer metrics``

DEFAULT_RPE = ((1.0, "frames"), (10.0, "m"))


def _number(x: float) -> float | None:
    """A JSON-safe float: None for nan."""
    return None if np.isnan(x) else float(x)


def _bins(binned: BinnedErrors, centre_name: str) -> list[dict]:
    rows = zip(binned.centre, binned.t_rel, binned.r_rel, binned.count, strict=True)
    keys = (centre_name, "t_rel_percent", "r_rel_deg_per_100m")
    return [{**dict(zip(keys, map(_number, (c, t, r)), strict=True)), "segments": int(n)} for c, t, r, n in rows]


def _devkit_figures(segments: SegmentErrors) -> dict:
    return {
        "t_rel_percent": _number(segments.t_rel),
        "r_rel_deg_per_100m": _number(segments.r_rel),
        "segments": len(segments),
        "by_length": _bins(errors_by_length(segments), "length_m"),
        "by_speed": _bins(errors_by_speed(segments), "speed_m_s"),
    }


def _stats_dict(stats: ErrorStats) -> dict:
    return {k: (v if k == "count" else _number(v)) for k, v in vars(stats).items()}


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    align: str = "se3",
    rpe_deltas=DEFAULT_RPE,
    max_diff_s: float = 0.01,
    evo_2018: bool = False,
    results_folder: Path | None = None,
) -> dict:
    """Devkit t_rel / r_rel with its per-length and per-speed data, APE and RPE of est against gt, as a JSON-able dict.

    The poses are matched first (matched_poses). The devkit runs on the unaligned poses;
    APE and RPE on est aligned onto gt with `align` (evo_ape / evo_rpe with --align, and
    --correct_scale for sim3). rpe_deltas: (delta, unit) pairs, unit 'frames' or 'm'; pairs in
    metres as evo 1.38, or as evo's 2018 releases with evo_2018 (labelgen.eval.evo.pairs_by_path).
    Statistics are in m; each 'rotation_deg' holds those of the rotation angle in degrees (evo's
    -r angle_deg); nan values become None. results_folder: also write evo's result files there
    (labelgen.eval.evo_results: ape_*/est.zip, rpe_*/est_<delta><unit>.zip, evo_res reads them).
    """
    gt_poses, est_poses = matched_poses(gt, est, max_diff_s)
    absolute = ape(gt_poses, est_poses, align)
    aligned = absolute.alignment.apply_poses(est_poses)
    relative = [(d, u, rpe(gt_poses, aligned, d, u, evo_2018)) for d, u in rpe_deltas]
    if results_folder is not None:
        names = {"ref_name": str(gt.path), "est_name": str(est.path)}
        write_ape_results(results_folder, "est", absolute, gt_poses, est_poses, align, **names)
        for d, u, r in relative:
            write_rpe_results(results_folder, f"est_{d:g}{u}", r, gt_poses, aligned, d, u, align=align, **names)
    return {
        "gt": str(gt.path),
        "est": str(est.path),
        "poses": len(gt_poses),
        "matched_by_time": gt.t_ns is not None and est.t_ns is not None,
        "kitti_devkit": _devkit_figures(kitti_segment_errors(gt_poses, est_poses)),
        "ape": {
            "align": align,
            "scale": absolute.alignment.scale,
            **_stats_dict(absolute.stats),
            "rotation_deg": _stats_dict(absolute.rotation_stats),
        },
        "rpe": [
            {
                "delta": d,
                "unit": u,
                "pairs": len(r.pairs),
                **_stats_dict(r.stats),
                "rotation_deg": _stats_dict(r.rotation_stats),
            }
            for d, u, r in relative
        ],
    }


def _fmt(x: float | None, spec: str = ".6f") -> str:
    return "n/a" if x is None else format(x, spec)


def _stats_line(stats: dict) -> str:
    return "  ".join(f"{k} {_fmt(stats[k])}" for k in ("rmse", "mean", "median", "std", "min", "max"))


def format_evaluation(result: dict) -> str:
    """The text report of an evaluate() result."""
    kitti = result["kitti_devkit"]
    how = "matched by time" if result["matched_by_time"] else "one per frame"
    lines = [
        f"{result['est']} against {result['gt']}: {result['poses']} poses ({how})",
        f"KITTI devkit: t_rel {_fmt(kitti['t_rel_percent'], '.4f')} %"
        f"  r_rel {_fmt(kitti['r_rel_deg_per_100m'], '.4f')} deg/100m"
        f"  over {kitti['segments']} segments (segments start every 10 poses; speeds assume 10 Hz)",
        "  length m   t_rel %   r_rel deg/100m   segments",
    ]
    for row in kitti["by_length"]:
        t, r = _fmt(row["t_rel_percent"], ".4f"), _fmt(row["r_rel_deg_per_100m"], ".4f")
        lines.append(f"  {row['length_m']:8.0f}  {t:>8}  {r:>15}  {row['segments']:9d}")
    ape_ = result["ape"]
    lines.append(f"APE ({ape_['align']} alignment, scale {ape_['scale']:.6f}) m: {_stats_line(ape_)}")
    lines.append(f"APE rotation angle deg: {_stats_line(ape_['rotation_deg'])}")
    for r in result["rpe"]:
        unit = "frame" if r["unit"] == "frames" and r["delta"] == 1 else r["unit"]
        lines.append(f"RPE over {r['delta']:g} {unit} ({r['pairs']} pairs) m: {_stats_line(r)}")
        lines.append(f"RPE over {r['delta']:g} {unit} rotation angle deg: {_stats_line(r['rotation_deg'])}")
    return "\n".join(lines)
