"""LSTM-IMU, the preintegration network (paper Sec. III-C1): IMU samples and bias state -> IMU-se3.

IMU sample order: [accel (3) m/s^2, gyro (3) rad/s], the same order as the
bias state S = [b_a, b_g] (paper's S[Ba, Bg]), so that ``imu - S`` is the
bias-corrected reading component by component.
"""

from __future__ import annotations

import torch
from torch import nn


class LSTMIMU(nn.Module):
    """2-layer LSTM (hidden 6, dropout 0.5 between layers) over [imu, S] (N x 12), then a 6 -> 6 linear head.

    Why a head although hidden == 6: an LSTM output is o * tanh(c), bounded
    to (-1, 1), while a KITTI pair moves up to ~3 m (rho) in 0.1 s; the
    linear head unbounds and rescales the last hidden state into IMU-se3
    [omega, rho] (42 parameters, no change to the paper's LSTM sizes).
    """

    def __init__(self, imu_dim: int = 6, hidden: int = 6, layers: int = 2, dropout: float = 0.5) -> None:
        super().__init__()
        self.imu_dim = imu_dim
        self.lstm = nn.LSTM(2 * imu_dim, hidden, num_layers=layers, dropout=dropout, batch_first=True)
        self.head = nn.Linear(hidden, 6)

    def forward(
        self,
        imu: torch.Tensor,
        bias: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """imu: [B x N x 6] samples of one frame interval (both ends included), bias: [B x 6] state S,
        hidden: (h, c) each [layers x B x hidden] from the previous pair, or None (zeros)
        -> (imu_se3: [B x 6] [omega, rho], hidden: (h, c) after the last sample)."""
        x = torch.cat([imu, bias[:, None, :].expand(-1, imu.shape[1], -1)], -1)  # [B x N x 12]
        out, hidden = self.lstm(x, hidden)  # out: [B x N x hidden]
        return self.head(out[:, -1]), hidden
