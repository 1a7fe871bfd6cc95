"""Flow stage: 2D flow against exact synthetic flow, resizing, the dynamic mask, rigid flow of a rotation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, make_T
from labelgen.stages.consistency import rigid_consistency
from labelgen.stages.flow import FlowConfig, camera_points, project_flow, resize_labels, rigid_flow_3d
from labelgen.stages.movers import dynamic_mask

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 48.0], [0.0, 0.0, 1.0]])


def test_2d_flow_from_gt_depth_and_pose_reproduces_synthetic_flow(street):
    for k in range(len(street) - 1):
        truth = street.truth(k)
        T_prev_cur = inv_T(street[k].T_world_cam) @ street[k + 1].T_world_cam
        points = camera_points(truth.depth, street.K)
        flow, front = project_flow(points, rigid_flow_3d(points, T_prev_cur), street.K)
        static = np.isfinite(truth.depth) & ~truth.dynamic & front
        assert static.mean() > 0.5
        assert np.abs(flow[static] - truth.flow[static]).max() < 0.01


def test_resize_scales_vectors_and_keeps_masks():
    flow = np.zeros((376, 1240, 2), np.float32)
    flow[..., 0], flow[..., 1] = 10.0, -4.0
    valid = np.ones((376, 1240), bool)
    valid[:, :620] = False
    dynamic = np.zeros_like(valid)
    dynamic[100:200, 700:900] = True
    small, v, d = resize_labels(flow, valid, dynamic, 620, 188)
    assert small.shape == (188, 620, 2) and small.dtype == np.float32
    assert np.allclose(small[v], [5.0, -2.0])
    assert not v[:, :309].any() and (v | d)[:, 311:].all() and not (v & d).any()
    assert d[60:90, 360:440].all() and not d[:40].any()


def test_dynamic_mask_finds_an_injected_mover_and_leaves_the_static_scene(street):
    truth = street.truth(0)
    T_prev_cur = inv_T(street[0].T_world_cam) @ street[1].T_world_cam
    depth_prev = np.where(truth.dynamic, np.inf, truth.depth)  # a static world
    points_prev = camera_points(depth_prev, street.K)
    moved = points_prev + rigid_flow_3d(points_prev, T_prev_cur)
    # the current frame as the camera sees the static world, rendered by forward splatting
    h, w = depth_prev.shape
    uv = (moved @ street.K.T)[..., :2] / moved[..., 2:3]
    cur = np.full((h, w, 3), np.nan)
    ok = np.isfinite(uv).all(-1)
    u, v = np.round(uv[ok]).astype(int).T
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    cur[v[inside], u[inside]] = moved[ok][inside]
    # inject a box of points that moved 0.8 m sideways at 8-12 m depth
    box = np.zeros((h, w), bool)
    box[40:80, 150:230] = True
    box &= np.isfinite(depth_prev) & (depth_prev > 3.0) & (depth_prev < 25.0)
    assert box.sum() > 500
    cur_box = np.round(uv[box]).astype(int)
    cur[cur_box[:, 1].clip(0, h - 1), cur_box[:, 0].clip(0, w - 1)] = moved[box] + [0.8, 0.0, 0.0]
    cfg = FlowConfig()
    forward = rigid_consistency(points_prev, inv_T(T_prev_cur), cur, street.K, street.baseline, cfg)
    backward = rigid_consistency(cur, T_prev_cur, points_prev, street.K, street.baseline, cfg)
    mask = dynamic_mask(forward, backward, cfg)
    interior = np.zeros_like(box)
    interior[43:77, 153:227] = True  # the opening may eat the outermost pixels
    interior &= box
    recall = (mask & interior).sum() / interior.sum()
    false_alarm = (mask & ~box & np.isfinite(depth_prev)).sum() / (~box & np.isfinite(depth_prev)).sum()
    assert recall > 0.9 and false_alarm < 0.01


def test_rigid_flow_of_pure_rotation_matches_homography():
    R = Rotation.from_euler("y", 3.0, degrees=True).as_matrix()
    T_prev_cur = make_T(R, [0.0, 0.0, 0.0])
    depth = np.full((96, 320), 7.0, np.float32)
    points = camera_points(depth, K)
    flow, _ = project_flow(points, rigid_flow_3d(points, T_prev_cur), K)
    H = K @ R.T @ np.linalg.inv(K)
    x = np.array([100.0, 30.0, 1.0])
    y = H @ x
    assert np.allclose(flow[30, 100], y[:2] / y[2] - x[:2], atol=1e-9)


def test_rigid_consistency_of_a_subset_and_of_float32_points_agrees_with_the_whole(street):
    truth = street.truth(0)
    T_prev_cur = inv_T(street[0].T_world_cam) @ street[1].T_world_cam
    a, b = camera_points(truth.depth, street.K), camera_points(street.truth(1).depth, street.K)
    cfg = FlowConfig()
    whole = rigid_consistency(a, inv_T(T_prev_cur), b, street.K, street.baseline, cfg)
    assert np.isfinite(whole.score).mean() > 0.5 and np.isnan(whole.flow[~np.isfinite(a[..., 2])]).all()
    same = rigid_consistency(a, inv_T(T_prev_cur), b.astype(np.float32), street.K, street.baseline, cfg)
    for name in ("score", "nearer", "target", "flow"):
        assert np.array_equal(getattr(whole, name), getattr(same, name), equal_nan=True), name
    only = np.flatnonzero(np.random.default_rng(0).random(a.shape[:2]) < 0.3)
    part = rigid_consistency(a, inv_T(T_prev_cur), b, street.K, street.baseline, cfg, only=only)
    # (OpenCV's vector code may round a point's projection by the last bit differently at another place
    # in the array: a threshold or a rounding may then go the other way)
    assert np.allclose(part.score.ravel()[only], whole.score.ravel()[only], rtol=1e-4)
    for name in ("nearer", "target"):
        assert np.mean(getattr(part, name).ravel()[only] == getattr(whole, name).ravel()[only]) > 0.999, name
    flow = part.flow.reshape(-1, 2)
    assert np.allclose(flow[only], whole.flow.reshape(-1, 2)[only], atol=1e-4, equal_nan=True)
    rest = np.setdiff1d(np.arange(flow.shape[0]), only)
    assert np.isnan(flow[rest]).all() and np.isinf(part.score.ravel()[rest]).all()
