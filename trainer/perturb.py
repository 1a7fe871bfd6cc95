"""Robustness perturbations of one sequence's label records (DeepVIO, Table IV).

The paper tests a trained network against four faults; here they act on the
records of one sequence, in order, at evaluation (or training) time:

- ``miscalib=X``: the IMU is rotated X degrees away from the camera-IMU
  extrinsic the model learnt (table label ``Mis-c:X°``);
- ``imu-offset=X``: the IMU clock is off by X ms, unsynchronised (``Unsyn:Xms``);
- ``imu-drop=X``: a fraction X of the IMU samples is lost (``IMU-D:X%``);
- ``cam-drop=X``: a fraction X of the camera frames is lost (``Cam-D:X%``).

:func:`parse_perturbations` reads a spec such as ``"miscalib=10,imu-drop=90%"``;
:func:`apply_perturbations` applies it with seeded randomness and returns new
records and a :class:`PerturbationReport`. numpy only (no torch).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import reduce
from numbers import Integral, Real

import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import linear
from labelgen.shards import PairLabel
from labelgen.shards.record import record_problems


@dataclass(frozen=True)
class _Kind:
    """One perturbation kind: table label, unit suffixes (suffix -> divisor), valid range and its wording."""

    label: str
    suffixes: dict[str, float]
    valid: Callable[[float], bool]
    expects: str
    show: Callable[[float], str]


def _is_angle(x: float) -> bool:
    return 0 <= x <= 180


def _is_fraction(x: float) -> bool:
    return 0 <= x < 1


def _percent(x: float) -> str:
    return f"{100 * x:g}%"


_FRACTION = "a fraction in [0, 1) or a percentage in [0, 100), e.g. 0.9 or 90%"
_KINDS: dict[str, _Kind] = {
    "miscalib": _Kind("Mis-c", {"deg": 1, "°": 1}, _is_angle, "degrees in [0, 180], e.g. 10", "{:g}°".format),
    "imu-offset": _Kind("Unsyn", {"ms": 1}, math.isfinite, "a finite offset in ms, e.g. 20 or 20ms", "{:g}ms".format),
    "imu-drop": _Kind("IMU-D", {"%": 100}, _is_fraction, _FRACTION, _percent),
    "cam-drop": _Kind("Cam-D", {"%": 100}, _is_fraction, _FRACTION, _percent),
}
_NEEDS_IMU = ("miscalib", "imu-offset", "imu-drop")


def _valid_forms() -> str:
    return "; ".join(f"{name}=<{kind.expects}>" for name, kind in _KINDS.items())


@dataclass(frozen=True)
class Perturbation:
    """One robustness perturbation.

    kind: 'miscalib', 'imu-offset', 'imu-drop' or 'cam-drop'. value: degrees
    (miscalib), milliseconds (imu-offset, negative: the IMU clock is early) or
    a fraction in [0, 1) (the two drops). Checked on construction.
    """

    kind: str
    value: float

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"unknown perturbation {self.kind!r}; valid: {_valid_forms()}")
        ok = isinstance(self.value, Real) and not isinstance(self.value, bool) and _KINDS[self.kind].valid(self.value)
        if not ok:
            raise ValueError(f"{self.kind} takes {_KINDS[self.kind].expects}, found {self.value!r}")

    @property
    def label(self) -> str:
        """Column label as in the paper's tables: 'Mis-c:10°', 'Unsyn:20ms', 'IMU-D:90%', 'Cam-D:50%'."""
        kind = _KINDS[self.kind]
        return f"{kind.label}:{kind.show(self.value)}"


def parse_perturbations(text: str) -> tuple[Perturbation, ...]:
    """'miscalib=10,imu-offset=20ms,imu-drop=90%,cam-drop=0.5' -> Perturbations, in the order given.

    A blank text gives (). Each kind may appear once. Raises ValueError naming
    the bad item and the valid names and ranges.
    """
    if not text.strip():
        return ()
    out = tuple(_parse_item(item.strip()) for item in text.split(","))
    _check_unique(out)
    return out


def _parse_item(item: str) -> Perturbation:
    name, sep, raw = (part.strip() for part in item.partition("="))
    if not sep or name not in _KINDS:
        raise ValueError(f"bad perturbation item {item!r}: expected name=value, one of {_valid_forms()}")
    try:
        return Perturbation(name, _number(_KINDS[name], raw))
    except ValueError as exc:
        raise ValueError(f"bad perturbation item {item!r}: {name} takes {_KINDS[name].expects}") from exc


def _number(kind: _Kind, raw: str) -> float:
    """'90%' -> 0.9, '20ms' -> 20.0, '10' -> 10.0 (float() raises ValueError on anything else)."""
    for suffix, divisor in kind.suffixes.items():
        if raw.endswith(suffix):
            return float(raw[: -len(suffix)].strip()) / divisor
    return float(raw)


def _check_unique(perturbations: Sequence[Perturbation]) -> None:
    kinds = [p.kind for p in perturbations]
    twice = sorted({k for k in kinds if kinds.count(k) > 1})
    if twice:
        raise ValueError(f"each perturbation may be given once, found {', '.join(twice)} more than once")


@dataclass(frozen=True)
class PerturbationReport:
    """What :func:`apply_perturbations` did to one sequence; None where that perturbation was not applied.

    sequence: 'dataset/sequence'; applied: the labels, in the order applied.
    imu_samples_*: samples of the de-duplicated IMU stream of the valid
    intervals: dropped, eligible (all but the two ends of each continuous
    stretch) and total. frames_*: camera frames dropped, eligible (frames
    shared by two consecutive records, i.e. not the first or last) and total.
    rotation_axis: unit axis (3,) in the IMU frame; rotation_deg: angle, deg.
    offset_ns: IMU clock offset, ns (readings stamped t are those of t + offset).
    """

    sequence: str
    applied: tuple[str, ...] = ()
    imu_samples_dropped: int | None = None
    imu_samples_eligible: int | None = None
    imu_samples_total: int | None = None
    frames_dropped: int | None = None
    frames_eligible: int | None = None
    frames_total: int | None = None
    rotation_axis: tuple[float, float, float] | None = None
    rotation_deg: float | None = None
    offset_ns: int | None = None

    def summary(self) -> str:
        """One line for logs and evaluation tables."""
        parts = []
        if self.rotation_axis is not None:
            axis = ", ".join(f"{a:.3f}" for a in self.rotation_axis)
            parts.append(f"IMU rotated {self.rotation_deg:g}° about [{axis}]")
        if self.offset_ns is not None:
            parts.append(f"IMU clock offset {self.offset_ns} ns")
        if self.imu_samples_dropped is not None:
            parts.append(f"dropped {self.imu_samples_dropped}/{self.imu_samples_eligible} IMU samples")
        if self.frames_dropped is not None:
            parts.append(f"dropped {self.frames_dropped}/{self.frames_eligible} camera frames")
        return f"{self.sequence} [{', '.join(self.applied) or 'none'}]: {'; '.join(parts) or 'unchanged'}"


def apply_perturbations(
    records: list[PairLabel], perturbations: Sequence[Perturbation], seed: int
) -> tuple[list[PairLabel], PerturbationReport]:
    """Apply perturbations, in order, to the records of one sequence (in frame order).

    Randomness comes from numpy Generators seeded by (seed, kind), so a kind
    draws the same axis or drop pattern whatever else is applied with it.
    The input records are not changed. Raises ValueError when the records
    are not one well-formed sequence, or an IMU perturbation meets a sequence
    without IMU.
    """
    name = _check_sequence(records)
    _check_unique(perturbations)
    if not isinstance(seed, Integral) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, found {seed!r}")
    out, facts = list(records), {}
    for p in perturbations:
        if p.kind in _NEEDS_IMU and not out[0].has_imu:
            raise ValueError(f"{p.label} perturbs IMU readings, but sequence {name} has no IMU")
        rng = np.random.default_rng([seed, list(_KINDS).index(p.kind)])
        out, found = _STEPS[p.kind](out, p.value, rng)
        facts |= found
    problems = [f"record {i}: {p}" for i, r in enumerate(out) for p in record_problems(r)]
    assert not problems, f"perturbed records of {name} are malformed: {'; '.join(problems)}"
    return out, PerturbationReport(name, tuple(p.label for p in perturbations), **facts)


def _check_sequence(records: Sequence[PairLabel]) -> str:
    """'dataset/sequence' of well-formed records of one sequence in frame order, all with IMU or none."""
    if not records:
        raise ValueError("expected the records of one sequence, found none")
    name = f"{records[0].dataset}/{records[0].sequence}"
    for i, r in enumerate(records):
        problems = record_problems(r)
        if problems:
            raise ValueError(f"record {i} of {name} is malformed: {'; '.join(problems)}")
        if f"{r.dataset}/{r.sequence}" != name:
            raise ValueError(f"expected records of one sequence, record {i} is {r.dataset}/{r.sequence}, not {name}")
        if i and r.index_prev < records[i - 1].index_cur:
            raise ValueError(f"record {i} of {name} starts at frame {r.index_prev}, before record {i - 1} ends")
        if r.has_imu != records[0].has_imu:
            raise ValueError(f"record {i} of {name} {'has' if r.has_imu else 'has no'} IMU, unlike record 0")
    return name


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


_STEPS: dict[str, Callable[[list[PairLabel], float, np.random.Generator], tuple[list, dict]]] = {
    "miscalib": _miscalibrate,
    "imu-offset": _shift_clock,
    "imu-drop": _drop_imu,
    "cam-drop": _drop_frames,
}
