"""evo result zips: written from labelgen.eval.evo, read back by the installed evo's own loaders."""

from __future__ import annotations

import numpy as np
import pytest
from trajectories import curve

from labelgen.core import se3
from labelgen.core.geometry import chain, inv_T
from labelgen.eval.evo import ape, rpe
from labelgen.eval.evo_results import write_ape_results, write_rpe_results

evo_files = pytest.importorskip("evo.tools.file_interface", reason="evo is in the dev extra (pip install -e '.[dev]')")


def _drifting(n: int = 120) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gt = curve(n, seed=2)
    drift = se3.exp(np.array([0.002, 0.001, -0.003, 0.01, -0.02, 0.0]))
    est = chain(np.array([inv_T(a) @ b @ drift for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    return gt, est, 1_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000


def _evo(gt, est, relation: str, delta: float = 0.0, unit: str = ""):
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PosePath3D
    from evo.main_ape import ape as evo_ape
    from evo.main_rpe import rpe as evo_rpe

    paths = PosePath3D(poses_se3=list(gt), name="gt"), PosePath3D(poses_se3=list(est), name="est")
    if not unit:
        return evo_ape(*paths, PoseRelation[relation], align=True)
    evo_unit = Unit.meters if unit == "m" else Unit.frames
    return evo_rpe(*paths, PoseRelation[relation], delta=delta, delta_unit=evo_unit, align=True)


def _assert_same(ours, theirs) -> None:
    assert ours.info == theirs.info
    assert ours.stats == pytest.approx(theirs.stats, rel=1e-9)
    np.testing.assert_allclose(ours.np_arrays["error_array"], theirs.np_arrays["error_array"], rtol=1e-9, atol=1e-12)


def test_ape_results_load_in_evo_as_evos_own(tmp_path):
    gt, est, t_ns = _drifting()
    absolute = ape(gt, est, "se3")
    written = write_ape_results(tmp_path, "run", absolute, gt, est, "se3", "gt", "est", t_ns)
    assert [p.relative_to(tmp_path).as_posix() for p in written] == ["ape_trans_m/run.zip", "ape_angle_deg/run.zip"]
    for path, relation in zip(written, ("translation_part", "rotation_angle_deg"), strict=True):
        loaded = evo_files.load_res_file(path)
        _assert_same(loaded, _evo(gt, est, relation))
        np.testing.assert_allclose(loaded.np_arrays["seconds_from_start"], np.arange(len(gt)) * 0.1, atol=1e-12)
        sim3 = loaded.np_arrays["alignment_transformation_sim3"]
        np.testing.assert_allclose(sim3[:3, :3], absolute.alignment.R, atol=1e-12)


@pytest.mark.parametrize(("delta", "unit"), [(1, "frames"), (10.0, "m")])
def test_rpe_results_load_in_evo_as_evos_own(tmp_path, delta, unit):
    gt, est, t_ns = _drifting()
    aligned = ape(gt, est, "se3").alignment.apply_poses(est)
    relative = rpe(gt, aligned, delta, unit)
    written = write_rpe_results(tmp_path, "run", relative, gt, aligned, delta, unit, "gt", "est", t_ns, align="se3")
    for path, relation in zip(written, ("translation_part", "rotation_angle_deg"), strict=True):
        loaded = evo_files.load_res_file(path)
        _assert_same(loaded, _evo(gt, est, relation, delta, unit))
        assert len(loaded.np_arrays["timestamps"]) == len(relative.pairs)


def test_evo_res_reads_a_folder_of_results_side_by_side(tmp_path):
    """evo_res's own loader (pandas_bridge) takes results of several estimates under one title."""
    pandas_bridge = pytest.importorskip("evo.tools.pandas_bridge")
    gt, est, t_ns = _drifting()
    for name, poses in (("drift", est), ("exact", gt)):
        write_rpe_results(tmp_path, name, rpe(gt, poses, 1), gt, poses, 1, "frames", "gt", name, t_ns)
    files = sorted(str(p) for p in (tmp_path / "rpe_angle_deg").glob("*.zip"))
    frame = pandas_bridge.load_results_as_dataframe(files)
    assert list(frame.columns) == ["drift", "exact"]
    assert frame.loc[("stats", "max"), "exact"] == pytest.approx(0.0, abs=1e-9)
    assert frame.loc[("stats", "rmse"), "drift"] == pytest.approx(rpe(gt, est, 1).rotation_stats.rmse, rel=1e-12)
