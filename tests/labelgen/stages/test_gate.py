"""The quality gate's verdict: each check's words and code, the code read back from the words, and
rejections counted by check (not by their figures) in a run's table and in a folder's summary."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from labelgen.cli import main
from labelgen.config import load_config
from labelgen.core.geometry import make_T
from labelgen.run import label_dataset
from labelgen.shards import find_shards, iter_records
from labelgen.stages.gate import CHECKS, MIN_MATCH_SHARE, UNKNOWN, Verdict, motion_verdict, quality_gate, reason_code
from labelgen.stages.guess import Guess, PnpSolution
from labelgen.stages.registration import RegistrationResult
from labelgen.stages.registration_config import RegistrationConfig

STEP = make_T(np.eye(3), [0.0, 0.0, 1.0])


def result(T: np.ndarray = STEP, fitness: float = 0.5, rmse: float = 0.01, inliers: int = 5000) -> RegistrationResult:
    return RegistrationResult(T, fitness, rmse, inliers, None, 0.0, "none")


def test_every_check_has_its_code_and_the_words_give_it_back():
    cfg = RegistrationConfig()
    turned = Rotation.from_euler("y", 3.0, degrees=True).as_matrix()
    cases = {
        "not-rigid": quality_gate(result(2 * STEP), cfg),
        "few-inliers": quality_gate(result(inliers=10), cfg),
        "low-fitness": quality_gate(result(fitness=0.05), cfg),
        "high-rmse": quality_gate(result(rmse=0.091), cfg),
        "jump": quality_gate(result(), cfg, previous_T=make_T(np.eye(3), [0.0, 0.0, 2.0])),
        "gyro": quality_gate(result(), cfg, gyro_T=turned),
        "no-pnp": quality_gate(result(), cfg, guess=Guess(STEP)),
        "far-scale": quality_gate(result(), cfg, guess=Guess(STEP, PnpSolution(STEP, 300, 3))),
        "unexplained": motion_verdict(0.12),
    }
    assert set(cases) == set(CHECKS)
    for code, verdict in cases.items():
        assert not verdict.valid and verdict.code == code and verdict.reason.startswith(CHECKS[code])
        assert reason_code(verdict.reason) == code
    assert quality_gate(result(), cfg, STEP, np.eye(3), Guess(STEP, PnpSolution(STEP, 300, 300))) == Verdict(
        True, None, None
    )


def test_the_motion_check_passes_right_poses_and_what_it_cannot_judge():
    assert motion_verdict(0.12).reason == (
        "pose explains little of the image motion: 12 % of the textured points match where it moves them < 50 %"
    )
    assert motion_verdict(MIN_MATCH_SHARE) == motion_verdict(0.95) == motion_verdict(None) == Verdict(True, None, None)


def test_a_pose_off_by_a_whole_step_explains_little_of_the_street_and_the_true_one_most(street):
    """rigid_match_share on a rendered street: the true pose, a pose 5 % of the step off and no motion."""
    from labelgen.config import load_config
    from labelgen.pipeline import frame_geometry
    from labelgen.stages.flow import grid_K
    from labelgen.stages.movers import rigid_match_share

    cfg = load_config().labels
    a, b = street[0], street[1]
    geo_a, geo_b = frame_geometry(a, cfg), frame_geometry(b, cfg)
    T_true = np.linalg.inv(a.T_world_cam) @ b.T_world_cam
    K = grid_K(b.K, cfg.flow.stride)

    def share(T):
        return rigid_match_share(geo_a.grid, geo_a.grid_depth, geo_b.grid, np.linalg.inv(T), K, b.baseline, cfg.flow)

    assert np.linalg.norm(T_true[:3, 3]) > 0.5  # the car moves
    assert share(T_true) > 0.8 and share(T_true @ make_T(np.eye(3), 0.05 * T_true[:3, 3])) > MIN_MATCH_SHARE
    assert share(np.eye(4)) < 0.3


def test_two_rmse_rejections_with_different_figures_have_one_code():
    cfg = RegistrationConfig()
    a, b = quality_gate(result(rmse=0.091), cfg), quality_gate(result(rmse=0.047), cfg)
    assert a.reason != b.reason and a.code == b.code == "high-rmse"
    assert reason_code(a.reason) == reason_code(b.reason) == "high-rmse"
    both = quality_gate(result(fitness=0.05, rmse=0.091), cfg)
    assert both.code == "low-fitness+high-rmse" == reason_code(both.reason)
    assert reason_code("too few points") == reason_code(None) == UNKNOWN  # words no check writes


def test_a_run_and_a_folder_count_rejections_by_check(tmp_path, render_street):
    """Every pair fails the RMSE limit with its own figure: one bucket in the run's table (the
    manifest's per-shard figures) and one in the summary of the folder (read from the shards)."""
    render_street(tmp_path / "data" / "s", frames=5)
    cfg = load_config(None, {"labels.registration.max_inlier_rmse": 1e-4, "labels.flow.width": 320})
    cfg = replace(cfg, labels=replace(cfg.labels, flow=replace(cfg.labels.flow, height=96)), shard_size=2)
    run = label_dataset("synthetic", tmp_path / "data", tmp_path / "out", config=cfg)
    reasons = {r.reject_reason for shard in find_shards([tmp_path / "out"]) for r in iter_records(shard)}
    assert len(reasons) > 1 and all(reason_code(r) == "high-rmse" for r in reasons)
    assert run.rows[0]["reasons"] == {"high-rmse": 4}
    inspect = CliRunner().invoke(main, ["inspect", str(tmp_path / "out"), "--json"])
    assert inspect.exit_code == 0, inspect.output
    assert json.loads(inspect.output)["s"]["rejected"] == {"high-rmse": 4}
