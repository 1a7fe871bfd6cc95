"""Depth stage: disparity -> depth -> points -> projection round trip (eqs. 1-2)."""

from __future__ import annotations

import numpy as np

from labelgen.stages.depth import DepthBand, back_project, band_mask, disparity_to_depth, project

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
