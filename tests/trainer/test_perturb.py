"""Robustness perturbations (trainer.perturb): spec parsing, exact counts, exact shifts and rotations, pose chains."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labelgen.core import se3
from labelgen.core.geometry import chain, make_T, relative_pose, rotation_angle_deg
from labelgen.shards import PairLabel
from labelgen.shards.record import record_problems
from trainer.perturb import Perturbation, apply_perturbations, parse_perturbations

H, W, N = 6, 8, 11  # training size (px) and IMU samples per pair
FRAME_NS = 100_000_000  # 10 Hz camera


def wavy(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gyro (rad/s) and accel (m/s^2) (K, 3) at times t (K,) s: sinusoids, and t^2 (convex: no chord meets it)."""
    gyro = np.stack([np.sin(2 * t), np.cos(3 * t), t**2], axis=1)
    accel = np.stack([0.5 * t, 9.81 + 0.1 * np.sin(t), np.cos(t)], axis=1)
    return gyro, accel


def ramp(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gyro and accel (K, 3) linear in t (K,) s: linear interpolation reproduces them exactly."""
    return np.stack([0.1 * t, -0.2 * t + 1, 0.3 * t - 2], axis=1), np.stack([t, 2 * t, 9.81 - t], axis=1)


def pose(k: int) -> np.ndarray:
    """T_world_cam (4, 4) of frame k on a smooth curve: yaw and pitch oscillate, forward 1 m/s."""
    t = k * FRAME_NS / 1e9
    R = se3.exp(np.array([0.1 * np.sin(t), 0.3 * np.sin(0.7 * t), 0.0, 0, 0, 0]))[:3, :3]
    return make_T(R, [0.2 * np.sin(t), 0.05 * t, t])


def make_pair(rng, k: int, signal, imu: bool, reason: str | None, sequence: str) -> PairLabel:
    """Pair (k-1, k): ground truth from :func:`pose`, the label a little off it; IMU on a uniform grid of N."""
    gt = relative_pose(pose(k - 1), pose(k))
    T = gt @ se3.exp(rng.normal(size=6) * 1e-3)
    t_ns = np.linspace((k - 1) * FRAME_NS, k * FRAME_NS, N).round().astype(np.int64)
    gyro, accel = signal(t_ns / 1e9)
    return PairLabel(
        dataset="synthetic",
        sequence=sequence,
        index_prev=k - 1,
        index_cur=k,
        t_prev_ns=(k - 1) * FRAME_NS,
        t_cur_ns=k * FRAME_NS,
        T_prev_cur=T,
        se3=se3.log(T),
        valid_pair=reason is None,
        reject_reason=reason,
        fitness=float(rng.uniform(0.5, 1)),
        inlier_rmse=float(rng.uniform(0.01, 0.05)),
        inliers=int(rng.integers(100, 1000)),
        flow=rng.normal(size=(H, W, 2)).astype(np.float16),
        valid=np.ones((H, W), bool),
        dynamic=np.zeros((H, W), bool),
        image_prev=np.full((H, W, 3), k - 1, np.uint8),
        image_cur=np.full((H, W, 3), k, np.uint8),
        imu_t_ns=t_ns if imu else None,
        imu_gyro=gyro if imu else None,
        imu_accel=accel if imu else None,
        imu_valid=True if imu else None,
        T_cam_imu=make_T(np.eye(3), [0.1, 0, 0]) if imu else None,
        gt_T_prev_cur=gt,
    )


def make_sequence(pairs: int = 20, signal=wavy, imu: bool = True, sequence: str = "s01") -> list[PairLabel]:
    """Records of pairs (0,1) ... (pairs-1, pairs); pairs 5 and 6 are rejected."""
    rng = np.random.default_rng(7)
    reasons = {5: "low fitness 0.20 < 0.30", 6: "too few inliers 12 < 500"}
    return [make_pair(rng, k, signal, imu, reasons.get(k), sequence) for k in range(1, pairs + 1)]


def with_gap(records: list[PairLabel], i: int) -> list[PairLabel]:
    """Record i gets an IMU gap: imu_valid False, NaN readings (as labelgen writes them)."""
    nan = np.full((len(records[i].imu_t_ns), 3), np.nan)
    return [*records[:i], replace(records[i], imu_valid=False, imu_gyro=nan, imu_accel=nan), *records[i + 1 :]]


def stream(records: list[PairLabel], field: str = "imu_gyro") -> dict[int, np.ndarray]:
    """Timestamp (ns) -> reading (3,), over all records (shared end samples once)."""
    return {int(t): v for r in records for t, v in zip(r.imu_t_ns, getattr(r, field), strict=True)}


# --- parsing ----------------------------------------------------------------------------------------


def test_parse_values_and_labels():
    ps = parse_perturbations(" miscalib=10, imu-offset=20ms, imu-drop=90%, cam-drop=0.5 ")
    assert [(p.kind, p.value) for p in ps] == [
        ("miscalib", 10),
        ("imu-offset", 20),
        ("imu-drop", 0.9),
        ("cam-drop", 0.5),
    ]
    assert [p.label for p in ps] == ["Mis-c:10°", "Unsyn:20ms", "IMU-D:90%", "Cam-D:50%"]
    assert parse_perturbations("imu-drop=0.9,imu-offset=-2.5") == (
        Perturbation("imu-drop", 0.9),
        Perturbation("imu-offset", -2.5),
    )
    assert parse_perturbations("  ") == ()


@pytest.mark.parametrize(
    "bad",
    ["miscalib=abc", "miscalib=200", "imu-drop=1", "imu-drop=100%", "cam-drop=-0.1", "imu-offset=nan", "miscalib", ""],
)
def test_parse_errors_name_the_item(bad):
    with pytest.raises(ValueError, match="bad perturbation item") as info:
        parse_perturbations(f"cam-drop=0.5,{bad}")
    assert repr(bad) in str(info.value)


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="'speed=3'") as info:
        parse_perturbations("speed=3")
    for name in ("miscalib=", "imu-offset=", "imu-drop=", "cam-drop="):
        assert name in str(info.value)
    with pytest.raises(ValueError, match="miscalib more than once"):
        parse_perturbations("miscalib=1,miscalib=2")
    with pytest.raises(ValueError, match=r"fraction in \[0, 1\)"):
        Perturbation("cam-drop", 1.0)


# --- IMU perturbations ------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.9])
def test_imu_drop_count_matches_fraction(fraction):
    records = make_sequence()
    out, report = apply_perturbations(records, [Perturbation("imu-drop", fraction)], seed=3)
    total = len(stream(records))  # 20 pairs of 11 samples sharing ends: 201
    dropped = round(fraction * (total - 2))
    assert (report.imu_samples_total, report.imu_samples_eligible, report.imu_samples_dropped) == (
        total,
        total - 2,
        dropped,
    )
    before, after = stream(records), stream(out)
    assert before.keys() == after.keys()  # the grids stay where they were
    changed = [t for t in before if not np.allclose(before[t], after[t], rtol=0, atol=1e-12)]
    assert len(changed) == dropped  # t^2 is convex: an interpolated sample never equals the original
    assert min(before) not in changed and max(before) not in changed
    assert all(not record_problems(r) for r in out)


def test_imu_drop_of_a_linear_signal_changes_nothing_and_is_seeded():
    records = make_sequence(signal=ramp)
    out, _ = apply_perturbations(records, [Perturbation("imu-drop", 0.9)], seed=1)
    for a, b in zip(records, out, strict=True):
        np.testing.assert_allclose(b.imu_gyro, a.imu_gyro, atol=1e-12)
    wavy_records = make_sequence()
    runs = [apply_perturbations(wavy_records, [Perturbation("imu-drop", 0.5)], seed=s)[0] for s in (1, 1, 2)]
    assert np.array_equal(runs[0][4].imu_gyro, runs[1][4].imu_gyro)
    assert not all(np.array_equal(a.imu_gyro, b.imu_gyro) for a, b in zip(runs[0], runs[2], strict=True))


def test_imu_drop_never_interpolates_across_a_gap():
    records = with_gap(make_sequence(), 9)
    out, report = apply_perturbations(records, [Perturbation("imu-drop", 0.9)], seed=0)
    stretches = (9 * (N - 1) + 1, 10 * (N - 1) + 1)  # records 0-8 and 10-19
    assert report.imu_samples_total == sum(stretches)
    assert report.imu_samples_eligible == sum(n - 2 for n in stretches)
    assert report.imu_samples_dropped == round(0.9 * report.imu_samples_eligible)
    assert out[9].imu_valid is False and np.isnan(out[9].imu_gyro).all()
    assert all(np.isfinite(r.imu_gyro).all() for i, r in enumerate(out) if i != 9)


@pytest.mark.parametrize("offset_ms", [20.0, -20.0, 2.5])
def test_imu_offset_shifts_a_ramp_by_exactly_the_offset(offset_ms):
    records = make_sequence(signal=ramp)
    out, report = apply_perturbations(records, [Perturbation("imu-offset", offset_ms)], seed=0)
    offset_ns = round(offset_ms * 1e6)
    assert report.offset_ns == offset_ns
    first, last = records[0].imu_t_ns[0], records[-1].imu_t_ns[-1]
    for a, b in zip(records, out, strict=True):
        assert np.array_equal(a.imu_t_ns, b.imu_t_ns)
        shifted = np.clip(a.imu_t_ns + offset_ns, first, last)  # beyond the stream's ends the end value is held
        for got, want in zip((b.imu_gyro, b.imu_accel), ramp(shifted / 1e9), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert all(not record_problems(r) for r in out)


def test_imu_offset_keeps_invalid_records_invalid():
    records = with_gap(make_sequence(signal=ramp), 9)
    out, _ = apply_perturbations(records, [Perturbation("imu-offset", 20)], seed=0)
    assert out[9].imu_valid is False and np.isnan(out[9].imu_accel).all()
    # record 8 ends a stretch: its shifted samples past the gap hold the stretch's end value
    np.testing.assert_allclose(out[8].imu_gyro[-1], records[8].imu_gyro[-1], atol=1e-12)
    assert all(np.isfinite(r.imu_gyro).all() for i, r in enumerate(out) if i != 9)


def test_miscalib_rotates_readings_by_exactly_the_angle():
    records = make_sequence()
    out, report = apply_perturbations(records, [Perturbation("miscalib", 10)], seed=5)
    before = np.concatenate([np.concatenate([r.imu_gyro, r.imu_accel]) for r in records])  # (K, 3)
    after = np.concatenate([np.concatenate([r.imu_gyro, r.imu_accel]) for r in out])
    R = np.linalg.lstsq(before, after, rcond=None)[0].T  # after = before @ R.T
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert rotation_angle_deg(R) == pytest.approx(10, abs=1e-9) and report.rotation_deg == 10
    axis = np.array(report.rotation_axis)
    np.testing.assert_allclose(R @ axis, axis, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(after, axis=1), np.linalg.norm(before, axis=1), rtol=1e-12)
    flat = [before - np.outer(before @ axis, axis), after - np.outer(after @ axis, axis)]  # parts across the axis
    cos = np.einsum("ij,ij->i", *flat) / np.prod([np.linalg.norm(f, axis=1) for f in flat], axis=0)
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(cos, -1, 1))), 10, atol=1e-6)
    assert all(np.array_equal(a.T_cam_imu, b.T_cam_imu) for a, b in zip(records, out, strict=True))


@pytest.mark.parametrize("spec", ["miscalib=10", "imu-offset=20", "imu-drop=0.5"])
def test_imu_perturbations_need_imu(spec):
    with pytest.raises(ValueError, match="synthetic/cam_only has no IMU"):
        apply_perturbations(make_sequence(imu=False, sequence="cam_only"), parse_perturbations(spec), seed=0)


# --- camera frame drop ------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.8])
def test_cam_drop_count_and_pose_chain(fraction):
    records = make_sequence()
    out, report = apply_perturbations(records, [Perturbation("cam-drop", fraction)], seed=2)
    dropped = round(fraction * 19)  # 21 frames, all but the first and last may go
    assert (report.frames_total, report.frames_eligible, report.frames_dropped) == (21, 19, dropped)
    assert len(out) == 20 - dropped
    assert (out[0].index_prev, out[-1].index_cur) == (0, 20)
    assert all(a.index_cur == b.index_prev and a.t_cur_ns == b.t_prev_ns for a, b in zip(out, out[1:], strict=False))
    for name in ("T_prev_cur", "gt_T_prev_cur"):
        want = chain(np.stack([getattr(r, name) for r in records]))[-1]
        np.testing.assert_allclose(chain(np.stack([getattr(r, name) for r in out]))[-1], want, atol=1e-12)
    assert all(not record_problems(r) for r in out)


def test_cam_drop_merges_consecutive_frames():
    records = make_sequence()
    out, _ = apply_perturbations(records, [Perturbation("cam-drop", 0.8)], seed=2)
    by_cur = {r.index_cur: r for r in records}
    before = stream(records)
    assert max(r.index_cur - r.index_prev for r in out) >= 3  # at least two frames in a row dropped
    for r in out:
        k = r.index_cur - r.index_prev
        parts = [by_cur[i] for i in range(r.index_prev + 1, r.index_cur + 1)]
        np.testing.assert_allclose(r.T_prev_cur, chain(np.stack([p.T_prev_cur for p in parts]))[-1], atol=1e-12)
        np.testing.assert_allclose(se3.exp(r.se3), r.T_prev_cur, atol=1e-9)
        assert len(r.imu_t_ns) == k * (N - 1) + 1 and np.all(np.diff(r.imu_t_ns) > 0)
        assert (r.imu_t_ns[0], r.imu_t_ns[-1]) == (r.t_prev_ns, r.t_cur_ns)
        np.testing.assert_array_equal(r.imu_gyro, [before[int(t)] for t in r.imu_t_ns])
        assert (r.image_prev[0, 0, 0], r.image_cur[0, 0, 0]) == (r.index_prev, r.index_cur)
        assert r.valid.any() == (k == 1) and (k == 1 or not np.any(r.flow))
        assert r.valid_pair == all(p.valid_pair for p in parts)
        assert r.inliers == sum(p.inliers for p in parts) and r.fitness == min(p.fitness for p in parts)


def test_cam_drop_joins_reject_reasons():
    records = make_sequence(pairs=3)  # pairs (0, 1), (1, 2), (2, 3)
    records[1] = replace(records[1], valid_pair=False, reject_reason="low fitness")
    out, report = apply_perturbations(records, [Perturbation("cam-drop", 0.99)], seed=0)
    assert report.frames_dropped == 2 and len(out) == 1
    assert out[0].valid_pair is False and out[0].reject_reason == "1-2: low fitness"
    assert len(out[0].imu_t_ns) == 3 * (N - 1) + 1


def test_cam_drop_works_without_imu():
    out, report = apply_perturbations(make_sequence(imu=False), [Perturbation("cam-drop", 0.5)], seed=0)
    assert report.frames_dropped == round(0.5 * 19) and all(not r.has_imu for r in out)


# --- composition and input checks -------------------------------------------------------------------


def test_perturbations_compose_in_order_with_per_kind_seeds():
    records = make_sequence()
    spec = parse_perturbations("cam-drop=0.5,imu-offset=20,imu-drop=0.5,miscalib=5")
    out, report = apply_perturbations(records, spec, seed=4)
    step = records
    for p in spec:  # one at a time with the same seed: the same records
        step, _ = apply_perturbations(step, [p], seed=4)
    for a, b in zip(out, step, strict=True):
        assert np.array_equal(a.imu_gyro, b.imu_gyro) and np.array_equal(a.T_prev_cur, b.T_prev_cur)
    assert report.applied == ("Cam-D:50%", "Unsyn:20ms", "IMU-D:50%", "Mis-c:5°")
    assert None not in (report.frames_dropped, report.offset_ns, report.imu_samples_dropped, report.rotation_axis)
    assert report.summary().startswith("synthetic/s01 [Cam-D:50%, Unsyn:20ms, IMU-D:50%, Mis-c:5°]: IMU rotated 5°")
    assert all(not record_problems(r) for r in out)


def test_inputs_are_left_alone():
    records = make_sequence()
    gyro = [r.imu_gyro.copy() for r in records]
    apply_perturbations(records, parse_perturbations("miscalib=10,imu-drop=0.5,cam-drop=0.5"), seed=0)
    assert len(records) == 20 and all(np.array_equal(g, r.imu_gyro) for g, r in zip(gyro, records, strict=True))


def test_bad_sequences_and_seeds_raise():
    one = [Perturbation("cam-drop", 0.5)]
    with pytest.raises(ValueError, match="found none"):
        apply_perturbations([], one, seed=0)
    with pytest.raises(ValueError, match="record 1 is synthetic/s02, not synthetic/s01"):
        apply_perturbations([make_sequence()[0], make_sequence(sequence="s02")[1]], one, seed=0)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        apply_perturbations(make_sequence(), one, seed=-1)
    with pytest.raises(ValueError, match="more than once"):
        apply_perturbations(make_sequence(), one * 2, seed=0)
