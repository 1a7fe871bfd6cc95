"""SE(3) exponential and logarithm in torch, in the project's one convention (labelgen.core.se3).

Convention: ``se3 = [omega, rho]`` (..., 6), rotation first: ``omega`` is the
rotation vector (axis * angle, rad) and ``rho`` the se(3) translation part,
``T = expm([[hat(omega), rho], [0, 0]])``, so the translation of ``T`` is
``t = V(omega) @ rho`` (not ``rho``). Batched over any leading dimensions,
float32 or float64, and differentiable everywhere including zero rotation:
near zero the coefficients are Taylor series in ``theta^2`` (never
``sqrt`` of zero), and every division has a guarded denominator so the
branch that ``torch.where`` discards cannot poison the gradient with NaN.
"""

from __future__ import annotations

import math

import torch


def _small_angle(dtype: torch.dtype) -> float:
    """Angle (rad) below which the Taylor series replace the closed forms.

    float64: 1e-3 (series truncation < 1e-19, closed-form cancellation < 1e-9 relative).
    float32: 0.05, because (1 - A / 2B) / theta^2 loses all digits to cancellation near 1e-2.
    """
    return 1e-3 if dtype == torch.float64 else 5e-2


def hat(w: torch.Tensor) -> torch.Tensor:
    """w: [... x 3] -> [... x 3 x 3] skew-symmetric, hat(w) @ x == cross(w, x)."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    rows = (torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1))
    return torch.stack(rows, -2)


def vee(M: torch.Tensor) -> torch.Tensor:
    """M: [... x 3 x 3] -> [... x 3], vee(M - M^T) = 2 * axial vector of the skew part."""
    return torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)


def _coefficients(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """theta2 (squared angle) -> A = sin/theta, B = (1-cos)/theta^2, C = (1-A)/theta^2, same shape."""
    small = theta2 < _small_angle(theta2.dtype) ** 2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = t2.sqrt()
    a = torch.sin(t) / t
    A = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, a)
    B = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, 2 * torch.sin(t / 2) ** 2 / t2)
    C = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040, (1 - a) / t2)
    return A, B, C


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation vector w: [... x 3] (rad) -> R: [... x 3 x 3] (Rodrigues)."""
    A, B, _ = (c[..., None, None] for c in _coefficients((w * w).sum(-1)))
    W = hat(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + A * W + B * (W @ W)


def exp(xi: torch.Tensor) -> torch.Tensor:
    """se3 xi: [... x 6] [omega, rho] -> T: [... x 4 x 4], t = V(omega) rho."""
    w, rho = xi[..., :3], xi[..., 3:]
    A, B, C = (c[..., None, None] for c in _coefficients((w * w).sum(-1)))
    W = hat(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + A * W + B * W2
    t = ((eye + B * W + C * W2) @ rho[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], -1)  # [... x 3 x 4]
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """R: [... x 3 x 3] -> rotation vector [... x 3], angle in [0, pi].

    Three branches: Taylor near zero (polynomial in the skew part), the
    closed form theta / (2 sin theta) * vee(R - R^T), and near pi the axis
    from the symmetric part (sign from the skew part).
    """
    thr = _small_angle(R.dtype)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    s = vee(R)  # 2 sin(theta) * axis
    q = (s * s).sum(-1) / 4  # sin^2(theta)
    sin = torch.where(q > 0, torch.where(q > 0, q, torch.ones_like(q)).sqrt(), torch.zeros_like(q))
    theta = torch.atan2(sin, cos)
    small, near_pi = theta < thr, theta > math.pi - thr
    theta2 = q + q**2 / 3 + 8 * q**3 / 45  # asin(x)^2 series, x^2 = q; used only when small
    A_small = 1 - theta2 / 6 + theta2**2 / 120
    regular = ~(small | near_pi)
    factor = torch.where(regular, theta / torch.where(regular, sin, torch.ones_like(sin)), 1 / A_small)
    w = s * (factor / 2)[..., None]
    return torch.where(near_pi[..., None], _so3_log_near_pi(R, cos, theta, s, near_pi), w)


def _so3_log_near_pi(R, cos, theta, s, near_pi) -> torch.Tensor:
    """Rotation vector for angles near pi: (R + R^T)/2 - cos I = (1 - cos) a a^T; [... x 3]."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    S = (R + R.transpose(-1, -2)) / 2 - cos[..., None, None] * eye  # (1 - cos) a a^T
    i = S.diagonal(dim1=-2, dim2=-1).argmax(-1)  # the axis component farthest from zero
    col = torch.take_along_dim(S, i[..., None, None].expand(*i.shape, 3, 1), dim=-1)[..., 0]  # (1-cos) a a_i
    col_i = torch.take_along_dim(col, i[..., None], dim=-1)[..., 0]  # (1 - cos) a_i^2
    denom = torch.where(near_pi, (1 - cos) * col_i, torch.ones_like(cos)).clamp_min(torch.finfo(R.dtype).tiny)
    a = col / denom.sqrt()[..., None]  # unit axis, up to sign
    sign = torch.where((a * s).sum(-1) < 0, -torch.ones_like(cos), torch.ones_like(cos))
    return a * (sign * theta)[..., None]


def log(T: torch.Tensor) -> torch.Tensor:
    """T: [... x 4 x 4] -> se3 [... x 6] [omega, rho], rho = V(omega)^-1 t; angle in [0, pi]."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    theta2 = (w * w).sum(-1)
    A, B, _ = _coefficients(theta2)
    small = theta2 < _small_angle(T.dtype) ** 2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    D = torch.where(small, 1 / 12 + theta2 / 720 + theta2**2 / 30240, (1 - A / (2 * B)) / t2)
    W = hat(w)
    V_inv = torch.eye(3, dtype=T.dtype, device=T.device) - 0.5 * W + D[..., None, None] * (W @ W)
    return torch.cat([w, (V_inv @ t[..., None])[..., 0]], -1)
