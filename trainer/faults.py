"""The four faults of the robustness tests (DeepVIO, Table IV) as functions of one sequence's records.

``STEPS`` maps a perturbation kind to ``step(records, value, rng) -> (records, facts)``: mis-calibration
(the IMU rotated), a clock offset, dropped IMU samples, dropped camera frames (pairs merged across a
lost frame) and an IMU outage of some seconds. :func:`trainer.perturb.apply_perturbations` chains
them; :func:`gyro_change` measures how far one moved the rotation the IMU reports. numpy only (no torch).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import reduce

import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import linear
from labelgen.shards import PairLabel
from trainer.baselines import gyro_integral, usable

# --- the IMU stream ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Stream:
    """One continuous IMU stream: t_ns (M,) int64 strictly increasing; gyro (M, 3) rad/s, accel (M, 3) m/s^2."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    @classmethod
    def of(cls, records: Sequence[PairLabel]) -> _Stream:
        """The records' samples end to end; a shared end sample is kept once (from the earlier record)."""
        t = np.concatenate([r.imu_t_ns for r in records])
        keep = _first_of_each_time(t)
        gyro, accel = (np.concatenate([getattr(r, n) for r in records])[keep] for n in ("imu_gyro", "imu_accel"))
        return cls(t[keep], gyro, accel)

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gyro and accel (K, 3) float64 at t_ns (K,) int64, linearly interpolated.

        Beyond the stream's ends the end value is held (np.interp): nothing
        is extrapolated, so an offset clock reads a constant there.
        """
        x, xp = (np.asarray(t - self.t_ns[0], dtype=np.float64) for t in (t_ns, self.t_ns))
        return tuple(np.stack([np.interp(x, xp, v[:, k]) for k in range(3)], axis=1) for v in (self.gyro, self.accel))

    def subset(self, keep: np.ndarray) -> _Stream:
        return _Stream(self.t_ns[keep], self.gyro[keep], self.accel[keep])


def _first_of_each_time(t_ns: np.ndarray) -> np.ndarray:
    """(M,) bool: True for the samples later than every sample before them (drops repeated shared ends)."""
    latest = np.maximum.accumulate(t_ns)
    return np.concatenate([[True], t_ns[1:] > latest[:-1]]) if len(t_ns) else np.zeros(0, bool)


def _runs(records: Sequence[PairLabel]) -> list[list[int]]:
    """Indices of the records with valid IMU, in stretches whose intervals join end to start.

    A record with invalid IMU (a gap, NaN readings) or a missing pair ends a
    stretch: nothing is interpolated across a gap, and invalid records keep
    their readings.
    """
    runs: list[list[int]] = []
    for i, r in enumerate(records):
        if not r.imu_valid:
            continue
        if runs and runs[-1][-1] == i - 1 and records[i - 1].index_cur == r.index_prev:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def _resampled(record: PairLabel, stream: _Stream, t_ns: np.ndarray) -> PairLabel:
    """The record with the stream's readings at t_ns (its grid, possibly shifted); timestamps unchanged."""
    gyro, accel = stream.at(t_ns)
    return replace(record, imu_gyro=gyro, imu_accel=accel)


# --- the four perturbations -------------------------------------------------------------------------


def _miscalibrate(records: list[PairLabel], degrees: float, rng: np.random.Generator) -> tuple[list, dict]:
    """Rotate gyro and accel by R (degrees about a random unit axis, IMU frame): x' = R @ x. T_cam_imu is kept."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R = se3.exp(np.concatenate([axis * math.radians(degrees), np.zeros(3)]))[:3, :3]
    out = [replace(r, imu_gyro=linear(R, r.imu_gyro), imu_accel=linear(R, r.imu_accel)) for r in records]
    return out, {"rotation_axis": tuple(float(a) for a in axis), "rotation_deg": float(degrees)}


def _shift_clock(records: list[PairLabel], offset_ms: float, rng: np.random.Generator) -> tuple[list, dict]:
    """Readings stamped t become the stream's readings at t + offset (held beyond the stream's ends)."""
    offset_ns = round(offset_ms * 1e6)
    out = list(records)
    for run in _runs(records):
        stream = _Stream.of([records[i] for i in run])
        for i in run:
            out[i] = _resampled(records[i], stream, records[i].imu_t_ns + offset_ns)
    return out, {"offset_ns": offset_ns}


def _drop_imu(records: list[PairLabel], fraction: float, rng: np.random.Generator) -> tuple[list, dict]:
    """Drop round(fraction * eligible) stream samples at random (never a stretch's ends); re-sample each grid."""
    runs = _runs(records)
    streams = [_Stream.of([records[i] for i in run]) for run in runs]
    sizes = [len(s.t_ns) for s in streams]
    eligible = sum(max(n - 2, 0) for n in sizes)
    dropped = round(fraction * eligible)
    keeps = _keep_masks(sizes, rng.choice(eligible, size=dropped, replace=False))
    out = list(records)
    for run, stream, keep in zip(runs, streams, keeps, strict=True):
        for i in run:
            out[i] = _resampled(records[i], stream.subset(keep), records[i].imu_t_ns)
    return out, {"imu_samples_dropped": dropped, "imu_samples_eligible": eligible, "imu_samples_total": sum(sizes)}


def _keep_masks(sizes: Sequence[int], drop: np.ndarray) -> list[np.ndarray]:
    """One (n,) bool keep mask per stream of n samples; drop indexes the streams' interiors end to end."""
    starts = np.cumsum([0, *sizes])
    interiors = [np.arange(1, n - 1) + s for n, s in zip(sizes, starts[:-1], strict=True)]
    keep = np.ones(starts[-1], dtype=bool)
    keep[np.concatenate([np.zeros(0, np.int64), *interiors])[drop]] = False
    return np.split(keep, starts[1:-1])


def _drop_frames(records: list[PairLabel], fraction: float, rng: np.random.Generator) -> tuple[list, dict]:
    """Drop round(fraction * eligible) frames shared by two records at random; merge the pairs around each."""
    shared = [i for i in range(len(records) - 1) if _joins(records[i], records[i + 1])]
    dropped = round(fraction * len(shared))
    gone = {shared[j] for j in rng.choice(len(shared), size=dropped, replace=False)}
    out, group = [], []
    for i, r in enumerate(records):
        group.append(r)
        if i not in gone:
            out.append(_merge(group))
            group = []
    frames = len({r.index_prev for r in records} | {r.index_cur for r in records})
    return out, {"frames_dropped": dropped, "frames_eligible": len(shared), "frames_total": frames}


def _joins(a: PairLabel, b: PairLabel) -> bool:
    return (a.index_cur, a.t_cur_ns) == (b.index_prev, b.t_prev_ns)


def _merge(group: list[PairLabel]) -> PairLabel:
    """One record for the pair (first frame, last frame) of consecutive records whose inner frames were dropped.

    Poses chain: T_a_c = T_a_b @ T_b_c (label and ground truth; None if any
    is None); se3 = log(T). image_prev from the first record, image_cur from
    the last. Flow is not defined across the gap: zeros, valid and dynamic
    all False. IMU samples run end to end over the merged interval, shared
    end samples once: k merged records of N samples give k(N - 1) + 1, so
    after cam-drop the IMU length varies from record to record.
    """
    if len(group) == 1:
        return group[0]
    first, last = group[0], group[-1]
    T = reduce(np.matmul, [r.T_prev_cur for r in group])
    gts = [r.gt_T_prev_cur for r in group]
    return replace(
        first,
        index_cur=last.index_cur,
        t_cur_ns=last.t_cur_ns,
        T_prev_cur=T,
        se3=se3.log(T),
        gt_T_prev_cur=None if any(g is None for g in gts) else reduce(np.matmul, gts),
        image_cur=last.image_cur,
        flow=np.zeros_like(first.flow),
        valid=np.zeros_like(first.valid),
        dynamic=np.zeros_like(first.dynamic),
        **_merged_quality(group),
        **_merged_imu(group),
    )


def _merged_quality(group: list[PairLabel]) -> dict:
    """Valid only if every pair is (reasons joined, tagged 'prev-cur:'); worst fitness; inliers summed, RMSE pooled."""
    reasons = [f"{r.index_prev}-{r.index_cur}: {r.reject_reason}" for r in group if not r.valid_pair]
    inliers = sum(r.inliers for r in group)
    squares = sum(r.inliers * r.inlier_rmse**2 for r in group)
    return {
        "valid_pair": not reasons,
        "reject_reason": "; ".join(reasons) if reasons else None,
        "fitness": float(min(r.fitness for r in group)),
        "inlier_rmse": float(math.sqrt(squares / inliers)) if inliers else 0.0,
        "inliers": int(inliers),
    }


def _merged_imu(group: list[PairLabel]) -> dict:
    """IMU fields of the merged interval: samples end to end, shared ends once; valid only if every interval is."""
    if not group[0].has_imu:
        return {}
    t = np.concatenate([r.imu_t_ns for r in group])
    keep = _first_of_each_time(t)
    return {
        "imu_t_ns": t[keep],
        "imu_gyro": np.concatenate([r.imu_gyro for r in group])[keep],
        "imu_accel": np.concatenate([r.imu_accel for r in group])[keep],
        "imu_valid": all(bool(r.imu_valid) for r in group),
    }


def _gap_imu(records: list[PairLabel], seconds: float, rng: np.random.Generator) -> tuple[list, dict]:
    """An IMU outage of `seconds` in the middle of the sequence: every pair whose interval overlaps it is
    marked as a gap (imu_valid False), as labelgen marks the pairs of a real one. rng is unused."""
    t0, t1 = records[0].t_prev_ns, records[-1].t_cur_ns
    start = (t0 + t1) // 2 - round(seconds * 5e8)
    end = start + round(seconds * 1e9)
    out = [replace(r, imu_valid=False) if r.t_cur_ns > start and r.t_prev_ns < end else r for r in records]
    return out, {"imu_pairs_gapped": sum(a is not b for a, b in zip(out, records, strict=True))}


STEPS: dict[str, Callable[[list[PairLabel], float, np.random.Generator], tuple[list, dict]]] = {
    "miscalib": _miscalibrate,
    "imu-offset": _shift_clock,
    "imu-drop": _drop_imu,
    "cam-drop": _drop_frames,
    "imu-gap": _gap_imu,
}


# --- what a fault did -------------------------------------------------------------------------------


def gyro_change(clean: Sequence[PairLabel], perturbed: Sequence[PairLabel], run: int = 100) -> dict | None:
    """How much a perturbation changed the rotation the IMU reports, over the pairs with usable IMU in
    both: d_k = integral of the perturbed gyro - integral of the clean gyro of pair k (rad, IMU frame).

    Returns {'pair_rms_deg': RMS over pairs of |d_k|, 'run_deg': median over runs of ``run`` consecutive
    pairs (stride run // 10; all pairs when fewer) of |sum of d_k|}: a systematic change adds up over a
    run, a random one averages out. None when the perturbation changed the pairs themselves (dropped
    frames) or no pair has IMU.
    """
    if len(clean) != len(perturbed):
        return None
    both = [(a, b) for a, b in zip(clean, perturbed, strict=True) if usable(a) and usable(b)]
    if not both:
        return None
    d = np.array([gyro_integral(b) - gyro_integral(a) for a, b in both])  # [K x 3]
    n = min(run, len(d))
    sums = [np.linalg.norm(d[i : i + n].sum(0)) for i in range(0, len(d) - n + 1, max(1, n // 10))]
    return {
        "pair_rms_deg": float(np.degrees(np.sqrt(np.mean(np.sum(d**2, axis=1))))),
        "run_deg": float(np.degrees(np.median(sums))),
    }
