"""The dynamic mask (labelgen.stages.movers): the photometric check, regions, growth and the moving
mask over several frames; each check can fail."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labelgen.core.geometry import inv_T, make_T
from labelgen.stages import movers
from labelgen.stages.flow import FlowConfig, GridFrame, camera_points
from labelgen.stages.movers import grid_grey, moving_mask


def test_photometric_check_flags_a_wrong_rigid_flow_and_passes_a_right_one():
    rng = np.random.default_rng(0)
    a = movers.grid_image((rng.random((80, 120)) * 255).astype(np.uint8), 1, 0.5)
    b = np.roll(a, 3, axis=1)  # the scene moved 3 px to the right
    right, wrong = np.zeros((80, 120, 2)), np.zeros((80, 120, 2))
    right[..., 0] = 3.0
    for flow, expect in ((right, 0.0), (wrong, 1.0)):
        zncc, var = movers.warp_zncc(a, b, flow, 9)
        mask = movers.photometric_mask(zncc, var, 0.7, 4.0, 1)
        assert abs(mask[10:-10, 10:-10].mean() - expect) < 0.02
    assert np.isnan(movers.warp_zncc(a, b, right + 200, 9)[0]).all()  # no check where the window leaves b


def test_window_zncc_takes_frame_a_statistics_made_once():
    rng = np.random.default_rng(2)
    a = movers.grid_image((rng.random((50, 70)) * 255).astype(np.uint8), 1, 0.5)
    flow = rng.normal(0, 2, (50, 70, 2)).astype(np.float32)
    flow[:5] = np.nan  # no flow there: the warped image is NaN, the check gives NaN
    warped = movers.warp(np.roll(a, 2, axis=0), flow)
    zncc, var = movers.window_zncc(a, warped, 9)
    stats = movers.window_stats(a, 9)
    again, var_again = movers.window_zncc(a, warped, 9, stats)
    assert np.array_equal(zncc, again, equal_nan=True) and np.array_equal(var, var_again)
    assert np.isnan(zncc[:5]).all() and np.isfinite(zncc[15:-15, 15:-15]).all()
    # the variance is that of each 9 x 9 window (reflected at the border)
    assert np.isclose(stats[1][25, 35], a[21:30, 31:40].var(), rtol=1e-3)


def test_a_static_pixel_beside_a_mover_is_judged_by_its_own_surface():
    rng = np.random.default_rng(1)
    a = movers.grid_image((rng.random((60, 90)) * 255).astype(np.uint8), 1, 0.5)
    depth = np.full(a.shape, 20.0)
    depth[20:40, 30:60] = 8.0  # a car in front of a wall; the camera stands still: the rigid flow is 0
    b = a.copy()
    b[20:40, 33:63] = a[20:40, 30:60]  # the car drove 3 px to the right,
    b[20:40, 30:33] = rng.random((20, 3)) * 255  # uncovering the wall behind it
    warped = movers.warp(b, np.zeros((*a.shape, 2)))
    zncc, var = movers.window_zncc(a, warped, 9)
    flagged = movers.photometric_mask(zncc, var, 0.7, 4.0, 0)
    cleared = movers.SameDepthWindows(a, depth, 9, 0.05).clear(flagged, warped, 0.7, 0.2, 4.0)
    beside = np.zeros(a.shape, bool)
    beside[16:20, 34:56] = beside[40:44, 34:56] = True  # the wall above and below the car, seen in both frames
    assert flagged[beside].mean() > 0.5  # whole windows take the car's part of them for the wall's
    assert not cleared[beside].any()
    assert cleared[21:39, 31:59].all() and (cleared[20:40, 30:60] == flagged[20:40, 30:60]).all()  # the car stays
    assert (cleared[:, :25] == flagged[:, :25]).all()  # far from any step nothing changes
    assert not movers.SameDepthWindows(a, depth, 9, 0.05).clear(flagged, warped, 0.7, 0.9, 4.0)[beside].all()


def test_groups_grow_over_weak_evidence_only_and_holes_fill():
    depth = np.full((40, 60), 20.0)
    depth[10:30, 10:30] = 8.0  # a car in front of a wall
    mask = np.zeros(depth.shape, bool)
    mask[12:20, 12:28] = True  # detected in part
    car = movers.depth_regions(depth, 0.05, within=np.ones_like(mask))
    grown = movers.grow_to_regions(mask, car, 0.3)
    assert grown[11:30, 11:30].all() and not grown[:, 35:].any()  # whole car (its step pixels aside), no wall
    few = movers.depth_regions(depth, 0.05, within=mask)
    assert (movers.grow_to_regions(mask, few, 0.3) == mask).all()  # no weak evidence: nothing grows
    ring = np.zeros(depth.shape, bool)
    ring[5:25, 5:25], ring[8:22, 8:22] = True, False
    assert movers.fill_holes(ring)[5:25, 5:25].all() and not movers.fill_holes(ring)[30:].any()


def test_moving_mask_catches_a_sliding_textured_mover_the_geometry_cannot_see(street):
    """A textured wall patch that slides within its own plane: the rigid points land on the same
    surface (the geometric check passes), the texture does not match."""
    gt = street.truth(0)
    T = inv_T(street[0].T_world_cam) @ street[1].T_world_cam
    s = FlowConfig().stride
    depth = np.where(gt.dynamic, np.inf, gt.depth)[::s, ::s]
    grid_K = street.K.copy()
    grid_K[:2] /= s
    points = camera_points(depth, grid_K)
    cur_depth = np.where(street.truth(1).dynamic, np.inf, street.truth(1).depth)[::s, ::s]
    image_a, image_b = street[0].left.copy(), street[1].left.copy()
    patch = (slice(30, 70), slice(60, 140))
    image_b[patch] = np.roll(image_b[patch], 8, axis=1)  # the texture there slid 8 px
    a, b = GridFrame(points, image_a), GridFrame(camera_points(cur_depth, grid_K), image_b)
    mask = moving_mask(a, [(b, inv_T(T))], depth, grid_K, street.baseline, FlowConfig())
    inner = np.zeros(mask.shape, bool)
    inner[18:32, 36:64] = True
    inner &= np.isfinite(depth)
    assert inner.sum() > 50 and mask[inner].mean() > 0.8
    assert mask[np.isfinite(depth)].mean() < 0.35
    # the grid images a frame carries (made once per frame by the pipeline) are the ones compared
    cfg = FlowConfig()
    carried = [GridFrame(f.points, f.image, grid_grey(f.image, cfg)) for f in (a, b)]
    assert np.array_equal(moving_mask(carried[0], [(carried[1], inv_T(T))], depth, grid_K, street.baseline, cfg), mask)
    unslid = GridFrame(b.points, b.image, grid_grey(street[1].left, cfg))
    assert not moving_mask(carried[0], [(unslid, inv_T(T))], depth, grid_K, street.baseline, cfg)[inner].any()
    assert grid_grey(image_a, replace(cfg, photo_min_zncc=-1.0)) is None  # no photometric check, no grid image
    coarse = GridFrame(a.points, a.image, grid_grey(a.image, replace(cfg, stride=2 * cfg.stride)))
    with pytest.raises(ValueError, match="made with another stride"):
        moving_mask(coarse, [(carried[1], inv_T(T))], depth, grid_K, street.baseline, cfg)


def _wall_scene(rng):
    """A textured wall 10 m ahead of a still camera (80 x 60 grid, K, stride 1): (K, depth, image)."""
    K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
    return K, np.full((60, 80), 10.0), (rng.random((60, 80)) * 255).astype(np.uint8)


def test_a_point_hidden_by_a_mover_is_static_when_another_frame_sees_it():
    """Frame t shows a box 5 m ahead where frame t-1 sees the wall: the wall points there are hidden by
    a mover in t, and frame t-2, which sees the wall, vouches for them; with t alone they stay masked."""
    rng = np.random.default_rng(3)
    K, wall, image = _wall_scene(rng)
    block = (slice(15, 45), slice(20, 50))
    depth_t, image_t = wall.copy(), image.copy()
    depth_t[block] = 5.0
    image_t[block] = (rng.random((30, 30)) * 255).astype(np.uint8)
    a = GridFrame(camera_points(wall, K), image)
    t = GridFrame(camera_points(depth_t, K), image_t)
    t2 = GridFrame(camera_points(wall, K), image)
    cfg = FlowConfig(stride=1)
    still = np.eye(4)
    inner = np.zeros(wall.shape, bool)
    inner[22:38, 27:43] = True
    both = moving_mask(a, [(t, still), (t2, still)], wall, K, 0.5, cfg)
    alone = moving_mask(a, [(t, still)], wall, K, 0.5, cfg)
    old_rule = moving_mask(a, [(t, still), (t2, still)], wall, K, 0.5, replace(cfg, confirm_hidden=False))
    assert not both[inner].any() and both.mean() < 0.1
    assert alone[inner].all() and old_rule[inner].all()


def _hidden_box(rng, band: bool = False):
    """Frame t shows a box 5 m ahead where frame t-1 sees the wall (30 x 30 px hidden, no other frame to
    vouch for them); band: the wall beside the box untextured (weak evidence, 12 px wide by the 9 px window)."""
    K, wall, image = _wall_scene(rng)
    if band:
        image[:, 46:66] = 128
    depth_t, image_t = wall.copy(), image.copy()
    depth_t[15:45, 20:50] = 5.0
    image_t[15:45, 20:50] = (rng.random((30, 30)) * 255).astype(np.uint8)
    return K, wall, GridFrame(camera_points(wall, K), image), GridFrame(camera_points(depth_t, K), image_t)


def test_hidden_points_no_frame_vouches_for_seed_no_region():
    """The hidden wall points are masked, but they do not take the untextured strip beside them along
    as a region half masked (hidden_seeds_regions, the rule before, does)."""
    K, wall, a, t = _hidden_box(np.random.default_rng(5), band=True)
    cfg = FlowConfig(stride=1)
    now = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, cfg)
    before = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, replace(cfg, hidden_seeds_regions=True))
    assert now[17:43, 22:48].all() and before[17:43, 22:48].all()
    assert not now[:, 51:].any() and before[15:45, 50:62].all()  # now: the box and its 1 px dilation


def test_only_the_masks_large_parts_grow_behind_and_by_dilation():
    K, wall, a, t = _hidden_box(np.random.default_rng(6))
    cfg = FlowConfig(stride=1, along_px=0)
    box = np.zeros(wall.shape, bool)
    box[15:45, 20:50] = True
    small = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, replace(cfg, grow_min_px=2000))  # a 900 px part
    large = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, replace(cfg, grow_min_px=500))
    assert small[box].mean() > 0.95 and not small[~box].any()
    ring = movers.dilate(box, 1) & ~box  # the dilation (the wall around is not behind the box)
    assert large[ring].mean() > 0.9 and (large | ~small).all()


def test_a_speck_of_the_mask_takes_no_region():
    """Frame t measures a 10 x 10 px patch of the wall 10 m farther (flagged) and the 10 x 6 px beside it
    1.3 m farther (about 2 sigma: weak evidence). The patch is 62 % of that depth-continuous region, but
    it is smaller than group_min_px: it stays as it is (opened, not grown); with every part taking
    regions (0, as before) the weak strip goes with it."""
    rng = np.random.default_rng(7)
    K, wall, image = _wall_scene(rng)
    depth_t = wall.copy()
    depth_t[24:34, 36:46] = 20.0
    depth_t[24:34, 46:52] = 11.3
    a, t = GridFrame(camera_points(wall, K), image), GridFrame(camera_points(depth_t, K), image)
    cfg = FlowConfig(stride=1)
    now = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, cfg)
    before = moving_mask(a, [(t, np.eye(4))], wall, K, 0.5, replace(cfg, group_min_px=0))
    assert cfg.group_min_px > 100
    assert now[24:34, 36:46].mean() > 0.9 and not now[:, 46:].any() and not now[:, :36].any()
    assert before[24:34, 36:52].all() and not before[:, 53:].any()


def test_regions_grow_over_pixels_no_frame_can_check():
    """A box 5 m ahead at the left border drives off; the camera moves 1 m to the right, so the box's
    left 20 px leave frame t: unchecked, they are masked with the rest of the box only when
    group_unchecked is on."""
    rng = np.random.default_rng(4)
    K, wall, image = _wall_scene(rng)
    depth_a, image_a = wall.copy(), image.copy()
    depth_a[10:50, :50] = 5.0
    image_a[10:50, :50] = (rng.random((40, 50)) * 255).astype(np.uint8)
    T_t_a = make_T(np.eye(3), [-1.0, 0.0, 0.0])  # a's points in t's camera: the wall moves 10 px, the box 20 px left
    a = GridFrame(camera_points(depth_a, K), image_a)
    cur = GridFrame(camera_points(wall, K), np.roll(image, -10, axis=1))  # the box is gone in t
    cfg = FlowConfig(stride=1)
    grown = moving_mask(a, [(cur, T_t_a)], depth_a, K, 0.5, cfg)
    plain = moving_mask(a, [(cur, T_t_a)], depth_a, K, 0.5, replace(cfg, group_unchecked=False))
    left = np.zeros(wall.shape, bool)
    left[12:48, 2:18] = True
    assert grown[left].mean() > 0.95 and plain[left].mean() < 0.5
    assert plain[12:48, 24:48].mean() > 0.95  # the part that stays in view is caught either way
    assert not grown[:, 60:].any() and not plain[:, 60:].any()


def test_the_mask_grows_over_what_lies_behind_its_outline_only():
    depth = np.full((60, 80), 10.0)
    depth[:, 30:] = 5.0  # a car at 5 m in front of a wall; the car's surface goes on to the right
    depth[50:, :30] = np.inf  # no depth there
    mask = np.zeros(depth.shape, bool)
    mask[20:55, 30:40] = True
    out = movers.dilate_behind(mask, depth, 3, 0.05)
    assert out[20:55, 27:30].all() and not out[:, :26].any()  # 3 px into the wall and the pixels without depth
    assert not (out & ~mask)[:, 30:].any()  # not along the car's own surface
    assert (movers.dilate_behind(mask, depth, 0, 0.05) == mask).all()


def test_the_mask_grows_along_a_movers_own_surface_from_its_large_parts_only():
    depth = np.full((60, 80), 10.0)
    depth[10:50, 30:60] = 5.0  # a box 5 m ahead of a wall; its edge strip 30:34 passed every check
    depth[40:50, 60:70] = 4.0  # something nearer beside it
    mask = np.zeros(depth.shape, bool)
    mask[10:50, 34:60] = True
    mask[2:4, 2:4] = True  # a speck on the wall
    out = movers.dilate_along(mask, depth, 4, 0.05, min_px=100)
    assert out[10:50, 30:34].all()  # the box's own edge
    assert not (out & ~mask)[:, :30].any()  # not over the wall behind it, nor around the speck
    assert out[40:50, 60:64].all() and not out[40:50, 64:].any()  # what is nearer, within the radius
    assert (movers.dilate_along(mask, depth, 4, 0.05, min_px=2000) == mask).all()  # no part that large
    assert movers.dilate_along(mask, depth, 2, 0.05)[0:6, 0:6].sum() > mask[0:6, 0:6].sum()  # every part
    assert (movers.dilate_along(mask, depth, 0, 0.05) == mask).all()


def test_a_region_taken_whole_is_taken_near_the_mask_only():
    depth = np.full((20, 100), 8.0)  # one depth-continuous region, 100 px wide
    mask = np.zeros(depth.shape, bool)
    mask[:, :60] = True  # 60 % of it masked
    regions = movers.depth_regions(depth, 0.05, within=np.ones(depth.shape, bool))
    whole = movers.grow_to_regions(mask, regions, 0.5)
    near = movers.grow_to_regions(mask, regions, 0.5, reach_px=10)
    assert whole.all()
    assert near[:, :70].all() and not near[:, 71:].any()


def test_the_mask_settings_reject_negative_sizes():
    assert FlowConfig().problems() == []
    assert "along_min_px" in " ".join(FlowConfig(along_min_px=-1).problems())
    assert "grow_min_px" in " ".join(FlowConfig(grow_min_px=-1).problems())
    assert "group_reach_px" in " ".join(FlowConfig(group_reach_px=-1).problems())
    assert "group_min_px" in " ".join(FlowConfig(group_min_px=-1).problems())
    assert "photo_depth_share" in " ".join(FlowConfig(photo_depth_share=0).problems())
    assert FlowConfig(along_px=-1).problems()
