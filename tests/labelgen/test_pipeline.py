"""label_pair end to end on a small synthetic street, and the quality gate on broken pairs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labelgen.config import LabelConfig
from labelgen.core import se3
from labelgen.core.geometry import inv_T, rotation_angle_deg
from labelgen.pipeline import frame_geometry, label_pair, label_sequence
from labelgen.readers import open_sequence
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_sequence


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    cfg = SynthConfig.preset(
        "kitti", frames=5, width=620, height=188, fx=359.4, fy=359.4, cx=303.6, cy=92.6, moving=3, seed=4
    )
    render_sequence(cfg, root / "s")
    return open_sequence("synthetic", root, "s")


@pytest.fixture(scope="module")
def labels(street):
    return list(label_sequence(street, LabelConfig()))


def test_pairs_are_labelled_close_to_ground_truth(labels):
    assert len(labels) == 4
    for prev, cur, res in labels:
        T_gt = inv_T(prev.T_world_cam) @ cur.T_world_cam
        E = inv_T(T_gt) @ res.T_prev_cur
        assert res.valid_pair, res.reject_reason
        assert np.linalg.norm(E[:3, 3]) < 0.05 and rotation_angle_deg(E[:3, :3]) < 0.2
        assert np.allclose(se3.exp(res.se3), res.T_prev_cur, atol=1e-9)


def test_flow_labels_have_the_training_resolution(labels):
    res = labels[0][2]
    assert res.flow.shape == (192, 640, 2) and res.flow.dtype == np.float32
    assert res.valid.shape == res.dynamic.shape == (192, 640)
    assert 0.5 < res.valid.mean() < 1.0
    assert not (res.valid & res.dynamic).any()
    assert np.all(res.flow[~res.valid] == 0)


def test_gate_rejects_a_blank_right_image(street):
    cfg = LabelConfig()
    prev, cur = street[1], street[2]
    blank = replace(cur, right=np.zeros_like(cur.right))
    res = label_pair(prev, blank, frame_geometry(prev, cfg), frame_geometry(blank, cfg), None, cfg)
    assert not res.valid_pair
    assert "inliers" in res.reject_reason or "fitness" in res.reject_reason


def test_gate_rejects_swapped_frames(street, labels):
    cfg = LabelConfig()
    previous_T = labels[1][2].T_prev_cur  # the motion of pair (1, 2)
    a, b = street[3], street[2]  # frames in the wrong order
    res = label_pair(a, b, frame_geometry(a, cfg), frame_geometry(b, cfg), previous_T, cfg)
    assert not res.valid_pair
    assert "jump" in res.reject_reason or "gyro" in res.reject_reason


def test_icp_runs_only_where_pnp_has_no_solution_unless_asked(street, labels):
    assert {res.registration.backend for _, _, res in labels} == {"none"}  # PnP solved every pair
    cfg = LabelConfig()
    always = replace(cfg, registration=replace(cfg.registration, icp="always"))
    prev, cur = street[0], street[1]
    res = label_pair(prev, cur, frame_geometry(prev, always), frame_geometry(cur, always), None, always)
    assert res.registration.backend == "o3d-gicp" and res.valid_pair


def test_image_normals_score_the_gate_as_open3d_normals_do(street, labels):
    # the default fits the normals to the depth image's windows; 'open3d' searches the cloud (the code before)
    cfg = LabelConfig()
    by_kd_tree = replace(cfg, registration=replace(cfg.registration, normals="open3d"))
    prev, cur, res = labels[1]
    image = [np.asarray(frame_geometry(f, cfg).cloud.normals) for f in (prev, cur)]
    kd_tree = [np.asarray(frame_geometry(f, by_kd_tree).cloud.normals) for f in (prev, cur)]
    for a, b in zip(image, kd_tree, strict=True):
        assert a.shape == b.shape and np.median(np.abs(np.einsum("ij,ij->i", a, b))) > 0.9
    other = label_pair(prev, cur, frame_geometry(prev, by_kd_tree), frame_geometry(cur, by_kd_tree), None, by_kd_tree)
    assert np.array_equal(other.T_prev_cur, res.T_prev_cur) and other.valid_pair == res.valid_pair
    # the windows of the depth image fit the surface better: a lower RMSE (0.74 of it here), never a higher
    assert 0.6 < res.registration.inlier_rmse / other.registration.inlier_rmse < 1.05


@pytest.fixture(scope="module")
def highway(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    # full KITTI resolution: at half resolution the stereo depth of the 10-30 m band is too coarse
    cfg = SynthConfig.preset("kitti", scene="highway", frames=5, seed=5)
    render_sequence(cfg, root / "h")
    return open_sequence("synthetic", root, "h")


def test_highway_labels_keep_the_scale_and_the_single_pass_is_flagged(highway):
    # At 25 m/s near features leave the tracker's reach; the guided second pass brings them back.
    cfg = LabelConfig()
    single = replace(cfg, registration=replace(cfg.registration, guided_below=0))
    for label_cfg, guided in ((cfg, True), (single, False)):
        ratios, errors, flagged = [], [], 0
        for prev, cur, res in label_sequence(highway, label_cfg):
            T_gt = inv_T(prev.T_world_cam) @ cur.T_world_cam
            step = np.linalg.norm(T_gt[:3, 3])
            ratios.append(np.linalg.norm(res.T_prev_cur[:3, 3]) / step)
            errors.append(np.linalg.norm(res.T_prev_cur[:3, 3] - T_gt[:3, 3]) / step)
            flagged += "scale rests on far points" in (res.reject_reason or "")
        if guided:
            assert abs(np.median(ratios) - 1.0) < 0.02 and np.median(errors) < 0.03 and flagged == 0
        else:
            assert flagged >= 3


def test_a_range_starting_mid_sequence_masks_its_first_pair_as_a_full_run_does(street):
    """The three-frame mask of pair (1, 2) needs frame 0: a range starting at 1 reads it."""
    cfg = LabelConfig()
    *_, (_, _, full) = label_sequence(street, cfg, stop=3)
    ((_, _, part),) = label_sequence(street, cfg, start=1, stop=3)
    assert np.array_equal(part.dynamic, full.dynamic) and np.array_equal(part.valid, full.valid)


def test_warm_up_pairs_are_registered_only_and_the_next_pair_labels_as_in_a_full_run(street):
    """labels_from: a piece's warm-up pair (0, 1) only carries the motion state and frame 0 to pair (1, 2)."""
    cfg = LabelConfig()
    full = [res for _, _, res in label_sequence(street, cfg, stop=3)]
    warm, labelled = (res for _, _, res in label_sequence(street, cfg, stop=3, labels_from=2))
    assert warm.labels is None and np.array_equal(warm.T_prev_cur, full[0].T_prev_cur)
    assert warm.valid_pair == full[0].valid_pair and "flow" not in warm.seconds
    assert np.array_equal(labelled.T_prev_cur, full[1].T_prev_cur)
    for name in ("flow", "valid", "dynamic"):
        assert np.array_equal(getattr(labelled, name), getattr(full[1], name))
