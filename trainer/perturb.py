"""Robustness perturbations of one sequence's label records (DeepVIO, Table IV).

The paper tests a trained network against four faults; here they act on the
records of one sequence, in order, at evaluation (or training) time:

- ``miscalib=X``: the IMU is rotated X degrees away from the camera-IMU
  extrinsic the model learnt (table label ``Mis-c:X°``);
- ``imu-offset=X``: the IMU clock is off by X ms, unsynchronised (``Unsyn:Xms``);
- ``imu-drop=X``: a fraction X of the IMU samples is lost (``IMU-D:X%``);
- ``cam-drop=X``: a fraction X of the camera frames is lost (``Cam-D:X%``);
- ``imu-gap=X``: the IMU is silent for X seconds in the middle of the sequence (``IMU-G:Xs``; ours).

:func:`parse_perturbations` reads a spec such as ``"miscalib=10,imu-drop=90%"``;
:func:`apply_perturbations` applies it with seeded randomness and returns new
records and a :class:`PerturbationReport` (the faults themselves are in
:mod:`trainer.faults`). numpy only (no torch).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np

from labelgen.core import configtree
from labelgen.shards import PairLabel
from labelgen.shards.record import record_problems
from trainer.faults import STEPS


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
    "imu-gap": _Kind("IMU-G", {"s": 1}, lambda x: 0 < x < math.inf, "seconds > 0, e.g. 1 or 1s", "{:g}s".format),
}
_NEEDS_IMU = ("miscalib", "imu-offset", "imu-drop", "imu-gap")


def _valid_forms() -> str:
    return "; ".join(f"{name}=<{kind.expects}>" for name, kind in _KINDS.items())


@dataclass(frozen=True)
class Perturbation:
    """One robustness perturbation.

    kind: 'miscalib', 'imu-offset', 'imu-drop', 'cam-drop' or 'imu-gap'. value: degrees
    (miscalib), milliseconds (imu-offset, negative: the IMU clock is early),
    a fraction in [0, 1) (the two drops) or seconds (imu-gap). Checked on construction.
    """

    kind: str
    value: float

    def __post_init__(self) -> None:
        configtree.validate(self, ValueError)

    def problems(self) -> list[str]:
        """What is wrong with this perturbation (empty list: nothing)."""
        if self.kind not in _KINDS:
            return [f"unknown perturbation {self.kind!r}; valid: {_valid_forms()}"]
        ok = isinstance(self.value, Real) and not isinstance(self.value, bool) and _KINDS[self.kind].valid(self.value)
        return [] if ok else [f"{self.kind} takes {_KINDS[self.kind].expects}, found {self.value!r}"]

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
    offset_ns: IMU clock offset, ns (readings stamped t are those of t + offset). imu_pairs_gapped: pairs
    marked as an IMU gap by imu-gap.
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
    imu_pairs_gapped: int | None = None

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
        if self.imu_pairs_gapped is not None:
            parts.append(f"IMU gap over {self.imu_pairs_gapped} pairs")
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
        out, found = STEPS[p.kind](out, p.value, rng)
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
