"""Depth stage: disparity -> depth -> points -> projection round trip (eqs. 1-2)."""

from __future__ import annotations

import numpy as np
import pytest

from labelgen.config import LabelConfig
from labelgen.errors import ConfigError
from labelgen.stages.depth import DepthBand, back_project, band_mask, disparity_to_depth, pixel_rays, project

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 48.0], [0.0, 0.0, 1.0]])


def test_disparity_depth_points_projection_round_trip():
    rng = np.random.default_rng(1)
    disparity = rng.uniform(1.0, 60.0, size=(96, 320)).astype(np.float32)
    disparity[:5, :5] = np.nan
    depth = disparity_to_depth(disparity, K[0, 0], 0.54)
    assert np.all(np.isinf(depth[:5, :5]))
    mask = band_mask(depth, DepthBand(0.5, 100.0))
    points, index = back_project(depth, K, mask)
    uv, z = project(points, K)
    v, u = np.divmod(index, 320)
    assert np.allclose(uv, np.stack([u, v], axis=1), atol=1e-9)
    assert np.allclose(z * disparity.reshape(-1)[index], K[0, 0] * 0.54, rtol=1e-6)


def test_pixel_rays_are_shared_read_only_and_follow_K():
    rays = pixel_rays(K, 320, 96)
    v, u = 10, 250
    assert np.allclose(rays[v, u], np.linalg.inv(K) @ [u, v, 1.0])
    assert pixel_rays(K.copy(), 320, 96) is rays  # one array per K and size
    with pytest.raises(ValueError, match="read-only"):
        rays[0, 0, 0] = 1.0
    other = K.copy()
    other[0, 2] += 1.0
    assert not np.allclose(pixel_rays(other, 320, 96), rays)
    with pytest.raises(ValueError, match=r"\(3, 3\) intrinsics matrix, found shape \(2, 3\)"):
        pixel_rays(K[:2], 320, 96)


def test_a_bad_band_fails_by_one_rule_built_or_in_the_config():
    assert DepthBand(0.5, 100.0).problems() == []
    with pytest.raises(ConfigError, match=r"0 <= d_min < d_max, found 5.0, 1.0"):
        DepthBand(5.0, 1.0)
    assert LabelConfig(band=(0.5, 100.0)).problems() == []
    assert LabelConfig(band=(5.0, 1.0)).problems() == [
        "band: expected (d_min, d_max) with 0 <= d_min < d_max m, found (5.0, 1.0)"
    ]
