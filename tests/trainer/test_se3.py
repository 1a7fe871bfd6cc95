"""trainer.se3 (torch) against labelgen.core.se3 (numpy): same convention, same numbers, usable gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from labelgen.core import se3 as ref
from trainer import se3


def random_se3(n: int, seed: int = 0) -> np.ndarray:
    """(n, 6) [omega, rho]: random axes, angles over [0, pi) with tiny and near-pi ones included."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, math.pi - 1e-6, n)
    angle[:20] = 10.0 ** rng.uniform(-12, -3, 20)  # tiny: Taylor branches
    angle[20:30] = math.pi - 10.0 ** rng.uniform(-7, -2, 10)  # near pi
    angle[30] = 0.0
    return np.concatenate([axis * angle[:, None], rng.normal(scale=3.0, size=(n, 3))], 1)


def test_exp_matches_labelgen():
    xi = random_se3(200)
    np.testing.assert_allclose(se3.exp(torch.from_numpy(xi)).numpy(), ref.exp(xi), rtol=0, atol=1e-12)


def test_log_matches_labelgen_and_inverts_exp():
    xi = random_se3(200, seed=1)
    T = ref.exp(xi)
    got = se3.log(torch.from_numpy(T)).numpy()
    np.testing.assert_allclose(got, xi, rtol=0, atol=1e-11)
    away = np.linalg.norm(xi[:, :3], axis=1) < math.pi - 1e-2
    np.testing.assert_allclose(got[away], ref.log(T[away]), rtol=0, atol=1e-11)
    # labelgen loses ~1e-9 near pi (scipy's rotvec); trainer.se3 recovers xi there to 1e-11 (above)
    np.testing.assert_allclose(got[~away], ref.log(T[~away]), rtol=0, atol=1e-8)


def test_tiny_angles_match_labelgen():
    rng = np.random.default_rng(2)
    xi = rng.normal(size=(50, 6))
    xi[:, :3] *= 10.0 ** rng.uniform(-10, -3, (50, 1)) / np.linalg.norm(xi[:, :3], axis=1, keepdims=True)
    T = ref.exp(xi)
    np.testing.assert_allclose(se3.exp(torch.from_numpy(xi)).numpy(), T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3.log(torch.from_numpy(T)).numpy(), ref.log(T), rtol=0, atol=1e-12)


def test_exp_of_log_round_trip_batched():
    T = ref.exp(random_se3(48, seed=3)).reshape(2, 3, 8, 4, 4)
    back = se3.exp(se3.log(torch.from_numpy(T)))
    assert back.shape == (2, 3, 8, 4, 4)
    np.testing.assert_allclose(back.numpy(), T, rtol=0, atol=1e-12)


def test_float32_close_to_float64():
    xi = random_se3(200, seed=4)
    T = ref.exp(xi)
    np.testing.assert_allclose(se3.exp(torch.tensor(xi, dtype=torch.float32)).numpy(), T, atol=5e-6)
    np.testing.assert_allclose(se3.log(torch.tensor(T, dtype=torch.float32)).numpy(), xi, atol=1e-5)


def test_so3_log_of_exp():
    w = torch.from_numpy(random_se3(100, seed=5)[:, :3])
    torch.testing.assert_close(se3.so3_log(se3.so3_exp(w)), w, rtol=0, atol=1e-11)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_finite_at_zero_rotation(dtype):
    xi = torch.zeros(3, 6, dtype=dtype)
    xi[:, 3:] = torch.tensor([1.0, -2.0, 0.5], dtype=dtype)
    xi.requires_grad_(True)
    (grad,) = torch.autograd.grad(se3.exp(xi).sum(), xi)
    assert torch.isfinite(grad).all()
    T = torch.eye(4, dtype=dtype).repeat(3, 1, 1).requires_grad_(True)
    (grad,) = torch.autograd.grad(se3.log(T).square().sum() + se3.log(T).sum(), T)
    assert torch.isfinite(grad).all()


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.3, 2.5])
def test_gradients_match_finite_differences(angle):
    xi = torch.tensor([[angle * 0.6, angle * 0.0, -angle * 0.8, 0.3, -1.0, 2.0]], dtype=torch.float64)
    xi.requires_grad_(True)
    assert torch.autograd.gradcheck(se3.exp, (xi,))
    assert torch.autograd.gradcheck(lambda v: se3.log(se3.exp(v)), (xi,))
