"""Disparity stage: SGBM accuracy on synthetic stereo, the backend registry."""

from __future__ import annotations

import numpy as np
import pytest

from labelgen.errors import ConfigError
from labelgen.stages.disparity import DisparityConfig, compute_disparity


def test_sgbm_on_synthetic_stereo_is_subpixel(street):
    frame, truth = street[1], street.truth(1)
    for scale, limit in ((1.0, 0.5), (0.5, 0.8)):
        d = compute_disparity(frame.left, frame.right, DisparityConfig(scale=scale, num_disparities=64))
        m = np.isfinite(d) & (truth.disparity > 0)
        assert m.mean() > 0.4
        assert np.median(np.abs(d[m] - truth.disparity[m])) < limit


def test_unknown_disparity_backend_lists_the_valid_ones():
    img = np.zeros((32, 64), np.uint8)
    with pytest.raises(ConfigError, match="psmnet, sgbm|sgbm, psmnet"):
        compute_disparity(img, img, DisparityConfig(backend="nope"))
