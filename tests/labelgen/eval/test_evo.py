"""evo-style APE / RPE and Umeyama alignment against evo's own result files and on synthetic trajectories."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from trajectories import curve, kitti_00

from labelgen.core import se3
from labelgen.core.geometry import chain, inv_T, make_T
from labelgen.eval.evo import (
    ErrorStats,
    Similarity,
    ape,
    pairs_by_frames,
    pairs_by_path,
    rotation_angles_deg,
    rpe,
    umeyama,
)


def _evo_result(realdata, name: str) -> tuple[dict, np.ndarray]:
    """stats.json and error_array of an evo result zip (the arrays are .npy files named .npz)."""
    with zipfile.ZipFile(realdata / "evo" / "res_files" / name) as archive:
        stats = json.loads(archive.read("stats.json"))
        errors = np.load(io.BytesIO(archive.read("error_array.npz")))
    return stats, errors


def _assert_stats(stats: ErrorStats, evo: dict, rel: float = 1e-6) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert getattr(stats, key) == pytest.approx(evo[key], rel=rel), key


@pytest.mark.parametrize("system", ["ORB", "SPTAM"])
def test_ape_with_se3_alignment_matches_evo(realdata, system):
    gt, est = kitti_00(realdata, system)
    result = ape(gt, est, "se3")
    evo_stats, evo_errors = _evo_result(realdata, f"{system.lower()}_ape.zip")
    _assert_stats(result.stats, evo_stats)
    np.testing.assert_allclose(result.errors, evo_errors, rtol=1e-6, atol=1e-9)
    if system == "ORB":
        assert result.stats.rmse == pytest.approx(1.303450, rel=1e-6)


@pytest.mark.parametrize("system", ["ORB", "SPTAM"])
def test_rpe_over_10_m_with_the_2018_pairs_matches_evos_2018_result_files(realdata, system):
    gt, est = kitti_00(realdata, system)
    result = rpe(gt, est, 10.0, "m", evo_2018=True)
    evo_stats, evo_errors = _evo_result(realdata, f"{system.lower()}_rpe.zip")
    assert len(result.pairs) == len(evo_errors)  # 353 for ORB-SLAM2
    _assert_stats(result.stats, evo_stats)
    np.testing.assert_allclose(result.errors, evo_errors, rtol=1e-6, atol=1e-9)


def test_rpe_of_orb_slam2_over_1_frame_and_10_m(realdata):
    gt, est = kitti_00(realdata, "ORB")
    assert rpe(gt, est, 1, "frames").stats.rmse == pytest.approx(0.028120, rel=1e-4)
    # evo 1.38 counts pose 0 as a pair start: one pair more than its 2018 result files
    result = rpe(gt, est, 10.0, "m")
    assert len(result.pairs) == 354 and result.pairs[0, 0] == 0
    assert result.stats.rmse == pytest.approx(0.236763, rel=1e-5)


@pytest.mark.parametrize(("system", "expected"), [("SPTAM", 0.296390), ("ORB", 0.114974)])
def test_rotation_rpe_over_1_frame_in_degrees_is_evos_figure(realdata, system, expected):
    gt, est = kitti_00(realdata, system)
    result = rpe(gt, est, 1, "frames")
    assert result.rotation_stats.rmse == pytest.approx(expected, abs=1e-6)
    assert result.rotation_stats.count == len(gt) - 1


def _evo_library():
    return pytest.importorskip("evo.main_rpe", reason="evo is in the dev extra (pip install -e '.[dev]')")


def _real_evo(
    gt: np.ndarray, est: np.ndarray, delta: float, unit: str, align: str, relation: str = "translation_part"
) -> tuple[dict, dict]:
    """APE and RPE (translation part, or the relation named as evo's PoseRelation) of est against gt as the
    installed evo computes them."""
    _evo_library()
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PosePath3D
    from evo.main_ape import ape as evo_ape
    from evo.main_rpe import rpe as evo_rpe

    def paths():
        return PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))

    options = {"align": align != "none", "correct_scale": align == "sim3"}
    absolute = evo_ape(*paths(), PoseRelation[relation], **options)
    evo_unit = Unit.meters if unit == "m" else Unit.frames
    relative = evo_rpe(*paths(), PoseRelation[relation], delta=delta, delta_unit=evo_unit, **options)
    return absolute, relative


def _assert_like_evo(result, evo_result, rotation: bool = False) -> None:
    stats, errors = (result.rotation_stats, result.rotation_errors) if rotation else (result.stats, result.errors)
    _assert_stats(stats, evo_result.stats, rel=1e-9)
    np.testing.assert_allclose(errors, evo_result.np_arrays["error_array"], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("system", ["ORB", "SPTAM"])
@pytest.mark.parametrize(("delta", "unit", "align"), [(1, "frames", "se3"), (10.0, "m", "sim3")])
def test_rotation_angles_equal_the_installed_evo_on_kitti_00(realdata, system, delta, unit, align):
    gt, est = kitti_00(realdata, system)
    evo_ape, evo_rpe = _real_evo(gt, est, delta, unit, align, "rotation_angle_deg")
    absolute = ape(gt, est, align)
    _assert_like_evo(absolute, evo_ape, rotation=True)
    _assert_like_evo(rpe(gt, absolute.alignment.apply_poses(est), delta, unit), evo_rpe, rotation=True)


@pytest.mark.parametrize(("delta", "unit", "align"), [(10.0, "m", "se3"), (1, "frames", "se3"), (25.0, "m", "sim3")])
def test_ape_and_rpe_equal_the_installed_evo_on_orb_slam2(realdata, delta, unit, align):
    gt, est = kitti_00(realdata, "ORB")
    evo_ape, evo_rpe = _real_evo(gt, est, delta, unit, align)
    absolute = ape(gt, est, align)
    _assert_like_evo(absolute, evo_ape)
    _assert_like_evo(rpe(gt, absolute.alignment.apply_poses(est), delta, unit), evo_rpe)
    if (delta, unit) == (10.0, "m"):
        assert len(evo_rpe.np_arrays["error_array"]) == 354


@pytest.mark.parametrize(("delta", "unit", "align"), [(7.0, "m", "se3"), (3, "frames", "none"), (12.0, "m", "sim3")])
def test_ape_and_rpe_equal_the_installed_evo_on_a_synthetic_drift(delta, unit, align):
    gt = curve(150, seed=5)
    drift = se3.exp(np.array([0.003, -0.002, 0.001, 0.02, 0.0, -0.03]))
    est = Similarity(*_random_similarity(7)).apply_poses(
        chain(np.array([inv_T(a) @ b @ drift for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    )
    absolute = ape(gt, est, align)
    relative = rpe(gt, absolute.alignment.apply_poses(est), delta, unit)
    for relation in ("translation_part", "rotation_angle_deg"):
        evo_ape, evo_rpe = _real_evo(gt, est, delta, unit, align, relation)
        _assert_like_evo(absolute, evo_ape, rotation=relation != "translation_part")
        _assert_like_evo(relative, evo_rpe, rotation=relation != "translation_part")


def _random_similarity(seed: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    rng = np.random.default_rng(seed)
    R = se3.exp(np.concatenate([np.zeros(3), rng.normal(size=3)]))[:3, :3]
    return R, rng.normal(size=3) * 20.0, 0.37


def test_sim3_alignment_recovers_a_known_similarity():
    R, t, s = _random_similarity()
    source = np.random.default_rng(4).normal(size=(50, 3))
    found = umeyama(source, s * source @ R.T + t, with_scale=True)
    np.testing.assert_allclose(found.R, R, atol=1e-12)
    np.testing.assert_allclose(found.t, t, atol=1e-10)
    assert found.scale == pytest.approx(s, rel=1e-12)


def test_ape_of_a_moved_copy_is_zero_after_alignment():
    gt = curve()
    R, t, s = _random_similarity()
    moved = Similarity(R, t, 1.0).apply_poses(gt)
    assert ape(gt, moved, "se3").stats.max == pytest.approx(0.0, abs=1e-9)
    assert ape(gt, moved, "none").stats.min > 1.0
    shrunk = Similarity(R, t, s).apply_poses(gt)
    result = ape(gt, shrunk, "sim3")
    assert result.stats.max == pytest.approx(0.0, abs=1e-9)
    assert result.alignment.scale == pytest.approx(1.0 / s, rel=1e-12)
    assert ape(gt, shrunk, "se3").stats.rmse > 1.0


def test_rpe_of_a_constant_per_frame_error_is_that_error():
    gt = curve()
    D = make_T(se3.exp(np.array([0.002, 0.0, -0.001, 0.0, 0.0, 0.0]))[:3, :3], [0.03, -0.04, 0.0])  # |t| = 0.05 m
    est = chain(np.array([inv_T(a) @ b @ D for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    result = rpe(gt, est, 1, "frames")
    assert len(result.pairs) == len(gt) - 1
    np.testing.assert_allclose(result.errors, 0.05, rtol=1e-9)
    assert result.stats.rmse == pytest.approx(0.05, rel=1e-9) and result.stats.std == pytest.approx(0.0, abs=1e-9)
    assert rpe(gt, gt, 5, "frames").stats.max == pytest.approx(0.0, abs=1e-9)


def test_rotation_angles_of_known_rotations_and_of_a_constant_per_frame_rotation_error():
    axes = np.random.default_rng(8).normal(size=(5, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([0.0, 1e-7, 0.3, 2.0, np.pi - 1e-9])  # rad, up to a half turn
    R = np.stack([se3.exp(np.concatenate([a * w, np.zeros(3)]))[:3, :3] for a, w in zip(angles, axes, strict=True)])
    np.testing.assert_allclose(rotation_angles_deg(R), np.degrees(angles), rtol=1e-9, atol=1e-12)
    gt = curve()
    D = make_T(se3.exp(np.array([0.002, 0.0, -0.001, 0.0, 0.0, 0.0]))[:3, :3], [0.03, -0.04, 0.0])
    est = chain(np.array([inv_T(a) @ b @ D for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    np.testing.assert_allclose(rpe(gt, est, 1).rotation_errors, np.degrees(np.sqrt(0.002**2 + 0.001**2)), rtol=1e-9)
    assert ape(gt, gt, "none").rotation_stats.max == pytest.approx(0.0, abs=1e-9)


def test_pairs_by_path_restart_at_each_pair_end():
    z = np.array([0.0, 0.5, 1.0, 1.4, 2.0, 2.5, 3.1])  # steps 0.5 0.5 0.4 0.6 0.5 0.6
    poses = np.tile(np.eye(4), (len(z), 1, 1))
    poses[:, 2, 3] = z
    assert pairs_by_path(poses, 1.0).tolist() == [[0, 2], [2, 4], [4, 6]]
    assert pairs_by_path(poses, 1.0, evo_2018=True).tolist() == [[2, 4], [4, 6]]
    assert pairs_by_frames(7, 3).tolist() == [[0, 3], [3, 6]]
