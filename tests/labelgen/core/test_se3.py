"""labelgen.core.se3: the project's se3 order is scipy's exponential coordinates; exp/log round trip."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import RigidTransform

from labelgen.core import se3


def test_se3_order_is_scipy_exp_coords_and_round_trips():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(500, 6)) * [0.7, 0.7, 0.7, 2.0, 2.0, 2.0]
    xi[:3, :3] = [[0, 0, 0], [1e-9, 0, 0], [0, np.pi - 1e-6, 0]]
    T = se3.exp(xi)
    assert np.allclose(T, RigidTransform.from_exp_coords(xi).as_matrix(), atol=1e-12)
    assert np.allclose(se3.exp(se3.log(T)), T, atol=1e-10)
    # rho is not the translation: t = V(omega) rho
    one = se3.exp([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    assert not np.allclose(one[:3, 3], [1.0, 0.0, 0.0])
