"""LSTM-IMU, the preintegration network (paper Sec. III-C1): IMU samples and bias state -> IMU-se3.

IMU sample order: [accel (3) m/s^2, gyro (3) rad/s], the same order as the
bias state S = [b_a, b_g] (paper's S[Ba, Bg]), so that ``imu - S`` is the
bias-corrected reading component by component.

Scaling (ours; the paper gives none): accelerations carry gravity (~9.8 m/s^2)
beside gyro rates of 0.01-0.5 rad/s, and a KITTI pair rotates ~0.01 rad but
moves ~1 m. The buffers ``imu_mean`` / ``imu_std`` standardise each input
channel (S is divided by the same std: it lives in reading units) and
``se3_mean`` / ``se3_std`` map the head's standardised output back to
[omega, rad; rho, m]. They are set from the training shards before training
(:meth:`set_statistics`), travel in the state dict, and stay 0 / 1 (no
scaling) when never set.

Duration (ours): IMU-se3 is a motion over one interval, so a pair that spans
k training intervals (a camera frame lost between them) moves about k times
as far at the same rates. The buffer ``intervals`` holds the training pairs'
IMU sampling intervals (samples - 1); when set, the output is scaled by
(N - 1) / intervals, which is exactly 1 on data sampled as in training.
0 (never set, or a checkpoint from before) leaves the output unscaled.
"""

from __future__ import annotations

import torch
from torch import nn


class LSTMIMU(nn.Module):
    """2-layer LSTM (hidden 6) over [imu, S] (N x 12), then a 6 -> 6 linear head.

    Why a head although hidden == 6: an LSTM output is o * tanh(c), bounded
    to (-1, 1), while a KITTI pair moves up to ~3 m (rho) in 0.1 s; the
    linear head unbounds and rescales the last hidden state into IMU-se3
    [omega, rho] (42 parameters, no change to the paper's LSTM sizes).
    The paper's dropout between the layers is 0.5; ours defaults to 0 (see ModelConfig).
    """

    def __init__(
        self,
        imu_dim: int = 6,
        hidden: int = 6,
        layers: int = 2,
        dropout: float = 0.0,
        skip: bool = False,
        subtract: bool = False,
    ) -> None:
        super().__init__()
        self.imu_dim, self.subtract = imu_dim, subtract
        # subtract: S enters as what it stands for, the bias taken off the readings (imu - S), and not
        # as 6 more inputs beside them (the paper), which the network may use as a memory of its own
        inputs = imu_dim if subtract else 2 * imu_dim
        self.lstm = nn.LSTM(inputs, hidden, num_layers=layers, dropout=dropout, batch_first=True)
        self.head = nn.Linear(hidden, 6)
        # skip: a linear path from the interval's mean [reading, S] to IMU-se3 beside the LSTM, the
        # first-order preintegration (rotation ~ R_cam_imu * mean (gyro - b_g) * dt); zero at the start.
        self.skip = nn.Linear(inputs, 6) if skip else None
        if self.skip is not None:
            nn.init.zeros_(self.skip.weight)
            nn.init.zeros_(self.skip.bias)
        self.register_buffer("imu_mean", torch.zeros(imu_dim))
        self.register_buffer("imu_std", torch.ones(imu_dim))
        self.register_buffer("se3_mean", torch.zeros(6))
        self.register_buffer("se3_std", torch.ones(6))
        self.register_buffer("intervals", torch.zeros(()))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # checkpoints written before the duration scaling have no 'intervals': unscaled, as they were trained
        state_dict.setdefault(prefix + "intervals", torch.zeros(()))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_statistics(self, imu_mean, imu_std, se3_mean, se3_std, preintegration=None, intervals=0.0) -> None:
        """Per-channel input (imu_dim,) and output (6,) statistics of the training data; preintegration:
        (6, imu_dim + 1) [W | b] starts the skip path on the bias-corrected mean reading: the S half of
        its input starts at -W, so that the path computes W (reading - S - mean) / std and S acts as
        the bias [b_a, b_g] it stands for (the status update, eqs. 8-10, then moves a physical bias);
        intervals: IMU sampling intervals of a training pair (see the module docstring)."""
        self.intervals.fill_(float(intervals))
        for name, value in (("imu_mean", imu_mean), ("imu_std", imu_std), ("se3_mean", se3_mean), ("se3_std", se3_std)):
            buffer = getattr(self, name)
            buffer.copy_(torch.as_tensor(value, dtype=buffer.dtype))
        if self.skip is not None and preintegration is not None:
            W = torch.as_tensor(preintegration, dtype=self.skip.weight.dtype)  # [6 x imu_dim + 1]
            with torch.no_grad():
                self.skip.weight.zero_()
                self.skip.weight[:, : self.imu_dim] = W[:, : self.imu_dim]
                if not self.subtract:
                    self.skip.weight[:, self.imu_dim :] = -W[:, : self.imu_dim]
                self.skip.bias.copy_(W[:, self.imu_dim])

    def forward(
        self,
        imu: torch.Tensor,
        bias: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """imu: [B x N x 6] samples of one frame interval (both ends included; NaN: missing), bias: [B x 6] S,
        hidden: (h, c) each [layers x B x hidden] from the previous pair, or None (zeros)
        -> (imu_se3: [B x 6] [omega, rho], hidden: (h, c) after the last sample)."""
        # [B x N x 6], standardised; a missing interval (NaN, trainer.data) reads as the mean training reading
        dtype = self.lstm.weight_ih_l0.dtype  # the weights' own precision, also under autocast
        if self.subtract:  # [B x N x 6]: the bias-corrected readings
            x = torch.nan_to_num((imu - bias[:, None, :] - self.imu_mean) / self.imu_std, nan=0.0).to(dtype)
        else:
            readings = torch.nan_to_num((imu - self.imu_mean) / self.imu_std, nan=0.0)
            state = (bias / self.imu_std)[:, None, :].expand(-1, imu.shape[1], -1)  # [B x N x 6]
            x = torch.cat([readings, state], -1).to(dtype)  # [B x N x 12]
        hidden = None if hidden is None else tuple(h.to(dtype) for h in hidden)
        with torch.autocast(x.device.type, enabled=False):  # tiny, and oneDNN has no bf16 LSTM on many CPUs
            out, hidden = self.lstm(x, hidden)  # out: [B x N x hidden]
        y = self.head(out[:, -1])  # [B x 6], standardised
        if self.skip is not None:
            y = y + self.skip(x.mean(1))
        se3 = y * self.se3_std + self.se3_mean  # [B x 6] over one training interval
        # a longer pair moves proportionally further (module docstring); tensor ops: no host sync
        scale = torch.where(self.intervals > 0, (imu.shape[1] - 1) / self.intervals.clamp_min(1.0), 1.0)
        return se3 * scale.to(se3.dtype), hidden
